# Gelenk für den Ellbogen
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1}
