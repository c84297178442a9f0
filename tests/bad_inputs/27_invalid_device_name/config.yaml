bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
devices:
  - {name: left-knee, type: cubemars_ak80_9, node_id: 1}
