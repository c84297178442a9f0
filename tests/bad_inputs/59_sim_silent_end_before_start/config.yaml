bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
devices:
  - name: m1
    type: cubemars_ak80_9
    node_id: 1
    sim:
      silent: [[0.5, 1.5], [3.0, 2.0]]
simulate: true
