bus:
  interface: socketcan_native
  channel: can0
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1}
