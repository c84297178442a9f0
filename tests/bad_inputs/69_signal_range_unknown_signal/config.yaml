bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
devices:
  - name: m1
    type: cubemars_ak80_9
    node_id: 1
    signal_ranges:
      MIT_Command.velocity: {minimum: -30, maximum: 30}
