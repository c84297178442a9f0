# Damiao DM-J joint motors in MIT mode: one device type per model, the same protocol,
# differing only in the ranges the MIT packing maps over (PMAX, VMAX, TMAX). Written as
# data alone (no Python). Facts and sources: docs/devices/damiao.md.
#
# Commands go to the motor's CAN_ID (the node id); every command and special frame is
# answered by one feedback frame on the master id (MST_ID). By default every motor shares
# master id 0 and byte 0's low nibble (motor_id, CAN_ID mod 16) names the motor: node ids
# 1..15. A motor with a master id of its own says so in the configuration:
#   message_addressing: {DM_Feedback: {scheme: fixed, wire_id: 0x11}}
# The state nibble is a code: 0 disabled, 1 enabled (no fault), 8..14 faults.

- &j4310
  name: damiao_dm_j4310
  description: Damiao DM-J4310-2EC, MIT mode (12.5 rad, 30 rad/s, 10 N·m)
  dbc: damiao_dm_mit.dbc      # its ranges are the DM-J4310-2EC's
  message_addressing:
    DM_MIT_Command: {scheme: offset, base: 0}          # wire id = CAN_ID = node id
    DM_Feedback: {scheme: payload, signal: motor_id}   # master id 0, shared: the id nibble
  feedback:
    feedback: {message: DM_Feedback, kind: reply}
  commands:
    mit: {message: DM_MIT_Command, reply: feedback}
  state_interfaces:
    position: {signal: position}                       # rad, wraps beyond +-PMAX
    velocity: {signal: velocity}                       # rad/s
    effort: {signal: torque}                           # N·m
    temperature: {signal: t_rotor, scope: device}      # degC, the motor coil
    mos_temperature: {signal: t_mos, scope: device}    # degC, the driver's MOSFETs
    state: {signal: state, scope: device}              # 0 disabled, 1 enabled, 8..14 faults
  command_interfaces:
    position: {signal: p_des}
    velocity: {signal: v_des, default: 0}
    effort: {signal: t_ff, default: 0}
    kp: {signal: kp, default: 0}                       # N·m/rad, 0..500
    kd: {signal: kd, default: 0}                       # N·m·s/rad, 0..5
  actions:   # the special frames: FF x 7, then the code, on the command's id; each answered
    enable: {message: DM_MIT_Command, raw: FFFFFFFFFFFFFFFC, reply: feedback}
    disable: {message: DM_MIT_Command, raw: FFFFFFFFFFFFFFFD, reply: feedback}
    set_zero: {message: DM_MIT_Command, raw: FFFFFFFFFFFFFFFE, reply: feedback}
    clear_error: {message: DM_MIT_Command, raw: FFFFFFFFFFFFFFFB, reply: feedback}
  on_activate: [enable]
  on_deactivate: [disable]
  on_watchdog: [disable]
  on_recover: [clear_error, enable]     # after the watchdog or policy disable
  zero_command: {position: 0, velocity: 0, kp: 0, kd: 0, effort: 0}   # no torque
  faults:
    state: {signal: state, kind: code, ok_codes: [0, 1]}   # names from the DBC's value table
  policy: {stale_timeout_ms: 20, lost_timeout_ms: 500, max_missed: 3}
  sim:
    {position: position, velocity: velocity, effort: effort, kp: kp, kd: kd,   # the MIT law
     status: {signal: state, enabled: 1, disabled: 0}, zero: [set_zero],
     values: {mos_temperature: 35}}

- <<: *j4310
  name: damiao_dm_j4340
  description: Damiao DM-J4340-2EC, MIT mode (12.5 rad, 10 rad/s, 28 N·m)
  signal_ranges:   # the vendor SDK's newer table (an older one gives VMAX 8)
    DM_MIT_Command.v_des: {minimum: -10, maximum: 10}
    DM_MIT_Command.t_ff: {minimum: -28, maximum: 28}
    DM_Feedback.velocity: {minimum: -10, maximum: 10}
    DM_Feedback.torque: {minimum: -28, maximum: 28}

- <<: *j4310
  name: damiao_dm_j8009
  description: Damiao DM-J8009-2EC, MIT mode (12.5 rad, 45 rad/s, 54 N·m)
  signal_ranges:
    DM_MIT_Command.v_des: {minimum: -45, maximum: 45}
    DM_MIT_Command.t_ff: {minimum: -54, maximum: 54}
    DM_Feedback.velocity: {minimum: -45, maximum: 45}
    DM_Feedback.torque: {minimum: -54, maximum: 54}
