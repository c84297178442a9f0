bus:
  interface: virtual
  channel: canplug-bad-input
  options: {receive_own_messages: "no"}
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1}
