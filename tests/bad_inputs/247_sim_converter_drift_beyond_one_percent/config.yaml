# a converter whose clock runs 2 % slow against the host's
buses:
  - name: arm
    interface: virtual
    channel: canplug-bad-input
    sim: {converter: {drift_ppm: 20000}}
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1}
simulate: true
