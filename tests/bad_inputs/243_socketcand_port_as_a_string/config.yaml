bus:
  interface: socketcand
  channel: can0
  options: {host: 127.0.0.1, port: "29536"}
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1}
