bus: {interface: virtual, bitrate: 1Mbit}
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1}
