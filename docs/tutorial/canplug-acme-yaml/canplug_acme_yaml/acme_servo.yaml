# The ACME servo as a pure-YAML device type: no Python needed.
name: acme_servo
description: ACME servo (tutorial), position/velocity/torque with PD gains
dbc: acme_servo.dbc            # relative to this file
addressing: {scheme: shift, shift: 5}   # wire id = node id << 5 | DBC id, for every message
feedback:                               # what the servo sends: a reply to each command
  reply: {message: ACME_Feedback, kind: reply}
commands:                               # what the control loop sends, and the reply it owes
  servo: {message: ACME_Command, reply: reply}
state_interfaces:
  position: {signal: position}
  velocity: {signal: velocity}
  effort:   {signal: torque}
  temperature: {signal: temperature, scope: device}
command_interfaces:
  position: {signal: position}
  velocity: {signal: velocity, default: 0}
  effort:   {signal: torque, default: 0}
  kp:       {signal: kp, default: 0}
  kd:       {signal: kd, default: 0}
actions:                                # named frames: raw payloads on the command's id
  enter_motor_mode: {message: ACME_Command, raw: "01", reply: reply}
  exit_motor_mode:  {message: ACME_Command, raw: "00", reply: reply}
  set_zero:         {message: ACME_Command, raw: "02", reply: reply}
on_activate: [enter_motor_mode]
on_deactivate: [exit_motor_mode]
on_watchdog: [exit_motor_mode]
zero_command: {position: 0, velocity: 0, kp: 0, kd: 0, effort: 0}
policy: {stale_timeout_ms: 20, lost_timeout_ms: 500}
sim_model: actuator
sim:                                    # what the simulator cannot derive from the roles:
  {position: position, velocity: velocity, effort: effort, kp: kp, kd: kd,   # the MIT law
   zero: [set_zero]}                    # and which action sets the zero
