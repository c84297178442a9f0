bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
timing:
  spin_us: 20
  cycle_spin_max_us: 5
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1}
