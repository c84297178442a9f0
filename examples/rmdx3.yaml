# Three MyActuator RMD-X motors (driver V3, CAN protocol V4.2) on one 1 Mbit/s bus, a
# 500 Hz loop, one in each control mode, simulated. Requests go on 0x140 + node id,
# replies come on 0x240 + node id, byte 0 (the command byte) multiplexing both: each
# control command is answered with the feedback layout, and status 1 (faults, voltage,
# brake), status 2, the multi-turn angle and the version are read by query on the same
# ids. Motor off (0x80) goes out at every exit and from the command watchdog.
# Device types from plugins/canplug_myactuator/rmdx_v3.yaml (no Python); see
# docs/devices/myactuator-rmdx.md.
#   canplug run examples/rmdx3.yaml --duration 5 --json
bus: {name: rmd, interface: virtual, channel: canplug-rmdx3, bitrate: 1000000}
loop: {rate_hz: 500}
tx: {command_timeout_ms: 100}   # the watchdog: motor off when the loop stops writing
devices:
  - {name: base, type: rmdx_position, node_id: 1, joint: base_yaw}       # 0xA4 position
  - {name: wheel, type: rmdx_velocity, node_id: 2, joint: wheel}         # 0xA2 speed
  # 0xA1 torque (current): the effort is the current times this motor's torque constant,
  # N·m per A (an example value: take your model's from its datasheet)
  - {name: arm, type: rmdx_torque, node_id: 3, joint: arm_pitch,
     interface_scales: {effort: {scale: 2.0}}}
controller:
  base_yaw:  {kind: sine, amplitude: 1.0, frequency_hz: 0.5}
  wheel:     {kind: sine, amplitude: 2.0, frequency_hz: 0.25}   # its velocity: the sine's
  arm_pitch: {kind: sine, amplitude: 0.5, frequency_hz: 0.5, kp: 5, kd: 0.3}   # PD on effort
simulate: true
