# Xiaomi CyberGear micromotor, private CAN protocol (manual chapter 4; firmware 1.2.1.5 for
# the parameters 0x7019..0x7020), operation control (MIT) mode. Written as data alone (no
# Python). Facts and sources: docs/devices/cybergear.md.
#
# 29-bit ids: bits 28..24 the communication type (the DBC message), 23..8 data area 2, 7..0
# the destination. Host -> motor: the motor id (the node id) in bits 7..0, the host's id in
# 15..8 (type 1 has the feed-forward torque there instead); motor -> host: the motor id in
# 15..8, the host's id in 7..0, and in the feedback the mode (23..22) and six fault bits
# (21..16). The DBC's ids have every such field 0; the fields are declared here. The host's
# id is a device parameter (default 0xFD, set per device or per bus: parameters: {host_id: ..}).

name: cybergear
description: Xiaomi CyberGear micromotor, operation control (MIT; torque feed-forward in the id)
dbc: xiaomi_cybergear.dbc
parameters:
  host_id: {default: 0xFD, minimum: 0, maximum: 255, description: "the host's CAN id"}
addressing: {scheme: field, lsb: 0, width: 8}           # host -> motor: motor id, bits 7..0
message_addressing:                                      # motor -> host: motor id, bits 15..8
  Motor_Feedback: {scheme: field, lsb: 8, width: 8}
  Fault_Feedback: {scheme: field, lsb: 8, width: 8}
  Device_Id: {scheme: field, lsb: 8, width: 8}           # bits 7..0 the constant 0xFE (DBC id)
id_fields:
  Motion_Control:                                        # type 1: no host id, the torque instead
    torque: {lsb: 8, width: 16, scale: 24/65535, offset: -12, minimum: -12, maximum: 12,
             unit: N.m}
  Motor_Feedback:                                        # type 2
    mode: {lsb: 22, width: 2, names: {0: reset, 1: calibration, 2: run}}
    fault_bits: {lsb: 16, width: 6,
                 names: {1: under_voltage, 2: over_current, 4: over_temperature,
                         8: magnetic_encoder_fault, 16: hall_encoder_fault, 32: not_calibrated}}
    host_id: &host_low {lsb: 0, width: 8, parameter: host_id}
  Fault_Feedback: {host_id: *host_low}                   # type 21
  Get_Device_Id: &host_high {host_id: {lsb: 8, width: 8, parameter: host_id}}   # type 0
  Enable: *host_high                                     # type 3
  Stop: *host_high                                       # type 4
  Set_Zero: *host_high                                   # type 6
  Read_Param: *host_high                                 # type 17, the request
  Write_Param: *host_high                                # type 18
received:
  Read_Param:                                            # type 17, the reply: the ids swapped
    addressing: {scheme: field, lsb: 8, width: 8}
    id_fields:
      host_id: *host_low
      read_status: {lsb: 16, width: 8}                   # RobStride: 0 success, 1 failure
feedback:
  feedback: {message: Motor_Feedback, kind: reply}       # the answer to types 1, 3, 4, 6, 18
  fault_report: {message: Fault_Feedback, kind: event}   # type 21: sent on a fault
  # parameter reads (type 17): one message for the request and the reply, matched by index
  mech_pos: {message: Read_Param, kind: query, request: Read_Param, payload: {index: 0x7019},
             match: {index: 0x7019}, rate_hz: 10, timeout_ms: 20, retries: 1}
  vbus: {message: Read_Param, kind: query, request: Read_Param, payload: {index: 0x701C},
         match: {index: 0x701C}, rate_hz: 2, timeout_ms: 20, retries: 1}
  run_mode: {message: Read_Param, kind: query, request: Read_Param, payload: {index: 0x7005},
             match: {index: 0x7005}, timeout_ms: 50, retries: 3}                # once
  device_id: {message: Device_Id, kind: query, request: Get_Device_Id,
              timeout_ms: 50, retries: 3}                                         # once
commands:
  mit: {message: Motion_Control, reply: feedback}
state_interfaces:
  position: {signal: angle}                               # rad (load side)
  velocity: {signal: velocity}                            # rad/s
  effort: {signal: torque, stream: feedback}              # N·m
  temperature: {signal: temperature, scope: device}       # degC
  mode: {signal: mode, scope: device}                     # 0 reset, 1 calibration, 2 run (id)
  mech_position: {signal: mech_pos, scope: device}        # rad, multi-turn (0x7019)
  bus_voltage: {signal: vbus, scope: device}              # V (0x701C)
  run_mode: {signal: run_mode, scope: device}             # 0 operation control (0x7005)
  mcu_uid: {signal: mcu_uid, scope: device}               # 64-bit, exact (type 0)
  fault_word: {signal: fault, scope: device}              # type 21's fault word
command_interfaces:
  position: {signal: angle}                               # required: no frame until it is set
  velocity: {signal: velocity, default: 0}
  effort: {signal: torque, default: 0}                    # the id field: bits 23..8
  kp: {signal: kp, default: 0}
  kd: {signal: kd, default: 0}
actions:
  operation_mode: {message: Write_Param, signals: {index: 0x7005, run_mode: 0}, reply: feedback}
  enable: {message: Enable, reply: feedback}
  stop: {message: Stop, signals: {clear_fault: 0}, reply: feedback}
  clear_fault: {message: Stop, signals: {clear_fault: 1}, reply: feedback}
  set_zero: {message: Set_Zero, signals: {set_zero: 1}, reply: feedback}
on_activate: [operation_mode, enable]     # the mode is switched only while stopped
on_deactivate: [stop]
on_watchdog: [stop]
on_recover: [clear_fault, operation_mode, enable]
zero_command: {position: 0, velocity: 0, kp: 0, kd: 0, effort: 0}   # no torque
faults:
  motor: {signal: fault_bits, kind: bitmask, stream: feedback}     # the id's six bits
  report: {signal: fault, kind: bitmask, stream: fault_report}     # type 21's word
policy: {stale_timeout_ms: 20, lost_timeout_ms: 500, max_missed: 3}
sim:
  {position: position, velocity: velocity, effort: effort, kp: kp, kd: kd,   # the MIT law
   status: {signal: mode, enabled: 2, disabled: 0}, fault: [motor, report],
   events: {fault_report: fault}, zero: [set_zero], values: {bus_voltage: 24},
   states: {mech_position: position}}
