bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
# YAML 1.1 reads an unquoted no as false
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: no}
