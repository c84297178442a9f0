# A 4-joint arm: four simulated MIT-mode actuators on one 1 Mbit/s virtual bus,
# a 1 kHz loop, each joint following its own sine trajectory.
bus:
  name: arm
  interface: virtual
  channel: canplug-arm4
  bitrate: 1000000
loop:
  rate_hz: 1000
tx:
  inter_frame_delay_us: 0
  frame_timeout_ms: 1
devices:
  - {name: shoulder_yaw,   type: cubemars_ak80_9, node_id: 1, joint: j1}
  - {name: shoulder_pitch, type: cubemars_ak10_9, node_id: 2, joint: j2}
  - {name: elbow,          type: cubemars_ak70_10, node_id: 3, joint: j3}
  - {name: wrist,          type: cubemars_ak60_6, node_id: 4, joint: j4}
controller:
  j1: {kind: sine, amplitude: 1.0, frequency_hz: 0.25, kp: 20, kd: 1}
  j2: {kind: sine, amplitude: 0.6, frequency_hz: 0.40, phase_deg: 90, kp: 40, kd: 2}
  j3: {kind: sine, amplitude: 0.8, frequency_hz: 0.50, offset: 0.2, kp: 30, kd: 1.5}
  j4: {kind: sine, amplitude: 0.4, frequency_hz: 1.00, kp: 15, kd: 0.8}
simulate: true
