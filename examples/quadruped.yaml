# A quadruped: 8 MIT-mode actuators split over two 1 Mbit/s buses (4 each at
# 1 kHz: ~89 % of a bus before stuffing), an IMU broadcasting on the front bus,
# a power board answering queries on the rear bus. All simulated.
#   canplug run examples/quadruped.yaml --duration 5
buses:
  - {name: front, interface: virtual, channel: canplug-quad-front, bitrate: 1000000}
  - {name: rear,  interface: virtual, channel: canplug-quad-rear,  bitrate: 1000000}
loop:
  rate_hz: 1000
# Prompt wake-ups: keep idle CPUs out of deep sleep states while running (needs
# root or write access to /dev/cpu_dma_latency; if refused, a warning and on).
timing: {cpu_latency_us: 0}
devices:
  - {name: fl_hip,  type: cubemars_ak70_10, bus: front, node_id: 1, joint: fl_hip}
  - {name: fl_knee, type: cubemars_ak80_9,  bus: front, node_id: 2, joint: fl_knee}
  - {name: fr_hip,  type: cubemars_ak70_10, bus: front, node_id: 3, joint: fr_hip}
  - {name: fr_knee, type: cubemars_ak80_9,  bus: front, node_id: 4, joint: fr_knee}
  - {name: rl_hip,  type: cubemars_ak70_10, bus: rear,  node_id: 1, joint: rl_hip}
  - {name: rl_knee, type: cubemars_ak80_9,  bus: rear,  node_id: 2, joint: rl_knee}
  - {name: rr_hip,  type: cubemars_ak70_10, bus: rear,  node_id: 3, joint: rr_hip}
  - {name: rr_knee, type: cubemars_ak80_9,  bus: rear,  node_id: 4, joint: rr_knee}
  - {name: imu,   type: canplug_imu,         bus: front, node_id: 1}
  - {name: power, type: canplug_power_board, bus: rear,  node_id: 1}
controller:
  # a trot: diagonal legs in phase
  fl_hip:  {kind: sine, amplitude: 0.3, frequency_hz: 1.0, phase_deg: 0,   kp: 40, kd: 1.5}
  rr_hip:  {kind: sine, amplitude: 0.3, frequency_hz: 1.0, phase_deg: 0,   kp: 40, kd: 1.5}
  fr_hip:  {kind: sine, amplitude: 0.3, frequency_hz: 1.0, phase_deg: 180, kp: 40, kd: 1.5}
  rl_hip:  {kind: sine, amplitude: 0.3, frequency_hz: 1.0, phase_deg: 180, kp: 40, kd: 1.5}
  fl_knee: {kind: sine, amplitude: 0.5, offset: -1.0, frequency_hz: 1.0, phase_deg: 90,  kp: 40, kd: 1.5}
  rr_knee: {kind: sine, amplitude: 0.5, offset: -1.0, frequency_hz: 1.0, phase_deg: 90,  kp: 40, kd: 1.5}
  fr_knee: {kind: sine, amplitude: 0.5, offset: -1.0, frequency_hz: 1.0, phase_deg: 270, kp: 40, kd: 1.5}
  rl_knee: {kind: sine, amplitude: 0.5, offset: -1.0, frequency_hz: 1.0, phase_deg: 270, kp: 40, kd: 1.5}
simulate: true
