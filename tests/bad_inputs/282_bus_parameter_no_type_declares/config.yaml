# a bus parameter that no device type on the bus declares does nothing
bus: {interface: virtual, channel: canplug-bad-input, parameters: {source_address: 0xF9}}
devices:
  - {name: m1, type: cybergear, node_id: 1, joint: j1}
simulate: true
