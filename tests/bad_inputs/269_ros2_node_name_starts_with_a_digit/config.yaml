bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1}
  - {name: m2, type: cubemars_ak80_9, node_id: 2, joint: j2}
ros2:
  node_name: 2canplug
  gains: {j1: {kp: 20, kd: 1}, j2: {kp: 20, kd: 1}}
