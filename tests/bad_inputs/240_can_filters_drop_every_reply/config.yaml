# the filter keeps 0x100 only: every MIT reply (host id 0) is dropped
bus:
  interface: virtual
  channel: canplug-bad-input
  options:
    can_filters: [{can_id: 0x100, can_mask: 0x7FF}]
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1}
