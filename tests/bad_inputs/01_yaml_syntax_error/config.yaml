# a value followed by another mapping value on one line
devices:
  - name: m1
    type: cubemars_ak80_9: x
    node_id: 1
