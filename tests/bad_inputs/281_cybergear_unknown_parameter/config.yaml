# a misspelt device parameter
bus: {interface: virtual, channel: canplug-bad-input}
devices:
  - {name: m1, type: cybergear, node_id: 1, joint: j1, parameters: {hostid: 0xFD}}
simulate: true
