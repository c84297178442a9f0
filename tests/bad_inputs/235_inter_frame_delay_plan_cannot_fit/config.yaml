# four frames a cycle 400 us apart: the last starts 1200 us into a 1000 us period
bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
loop: {rate_hz: 1000}
tx: {inter_frame_delay_us: 400}
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1}
  - {name: m2, type: cubemars_ak80_9, node_id: 2}
  - {name: m3, type: cubemars_ak80_9, node_id: 3}
  - {name: m4, type: cubemars_ak80_9, node_id: 4}
