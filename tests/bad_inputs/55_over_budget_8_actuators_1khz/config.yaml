bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
loop: {rate_hz: 1000}
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1}
  - {name: m2, type: cubemars_ak80_9, node_id: 2, joint: j2}
  - {name: m3, type: cubemars_ak80_9, node_id: 3, joint: j3}
  - {name: m4, type: cubemars_ak80_9, node_id: 4, joint: j4}
  - {name: m5, type: cubemars_ak80_9, node_id: 5, joint: j5}
  - {name: m6, type: cubemars_ak80_9, node_id: 6, joint: j6}
  - {name: m7, type: cubemars_ak80_9, node_id: 7, joint: j7}
  - {name: m8, type: cubemars_ak80_9, node_id: 8, joint: j8}
simulate: true
