# MIT replies carry the node id in an 8-bit payload signal (driver_id): node
# 256 would answer as node 0, and this device would be lost for ever
bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 256}
