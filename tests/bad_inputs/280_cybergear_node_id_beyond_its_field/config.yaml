# the CyberGear's motor id is an 8-bit field of the id
bus: {interface: virtual, channel: canplug-bad-input}
devices:
  - {name: m1, type: cybergear, node_id: 1, joint: j1}
  - {name: m2, type: cybergear, node_id: 300, joint: j2}
simulate: true
