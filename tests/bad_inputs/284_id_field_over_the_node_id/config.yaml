# the torque field's bits 7..4 are the node id's
device_types: [gear.yaml]
bus: {interface: virtual, channel: canplug-bad-input}
devices:
  - {name: m1, type: my_gear, node_id: 1, joint: j1}
