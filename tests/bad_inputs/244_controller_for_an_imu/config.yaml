# an IMU takes no commands: a trajectory for it can do nothing
bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1}
  - {name: imu, type: canplug_imu, node_id: 1}
controller:
  j1: {kind: sine, amplitude: 0.5}
  imu: {kind: sine, amplitude: 0.5}
