# safe_load refuses arbitrary Python objects
loop: !!python/object/apply:os.system ["true"]
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1}
