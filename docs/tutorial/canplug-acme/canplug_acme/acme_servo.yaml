# The ACME servo as a pure-YAML device type: no Python needed.
name: acme_servo
description: ACME servo (tutorial), position/velocity/torque with PD gains
dbc: acme_servo.dbc            # relative to this file
pattern: command_response
messages:
  command:  {message: ACME_Command,  addressing: {scheme: shift, shift: 5}}
  feedback: {message: ACME_Feedback, addressing: {scheme: shift, shift: 5}}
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
special_frames:
  enter_motor_mode: "01"
  exit_motor_mode: "00"
  set_zero: "02"
on_activate: [enter_motor_mode]
on_deactivate: [exit_motor_mode]
safe_frames: [exit_motor_mode]
zero_command: {position: 0, velocity: 0, kp: 0, kd: 0, effort: 0}
policy: {stale_timeout_ms: 20, lost_timeout_ms: 500}
sim_model: actuator
