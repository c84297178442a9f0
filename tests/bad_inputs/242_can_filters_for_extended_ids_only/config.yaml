# extended: true matches 29-bit ids only; the MIT reply is an 11-bit id
bus:
  interface: virtual
  channel: canplug-bad-input
  options:
    can_filters: [{can_id: 0, can_mask: 0, extended: true}]
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1}
