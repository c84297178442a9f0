# the demo controller drives position commands; an ODrive in velocity control has none
bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
devices:
  - {name: axis0, type: odrive_velocity, node_id: 0, joint: wheel}
controller:
  wheel: {kind: hold, offset: 1.0}
