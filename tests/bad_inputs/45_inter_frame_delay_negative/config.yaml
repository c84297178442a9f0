bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
tx:
  inter_frame_delay_us: -10
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1}
