bus:
  interface: virtual
  channel: [can0, can1]
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1}
