bus: {interface: virtual, bitrate: 1000000, warn_load_percent: 150}
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1}
