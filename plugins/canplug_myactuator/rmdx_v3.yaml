# MyActuator RMD-X, driver V3, CAN protocol V4.2: three device types, one per control
# command, written as data alone (no Python). Facts and sources: docs/devices/myactuator-rmdx.md.
#
# Every request goes on 0x140 + node id and every reply comes on 0x240 + node id; byte 0,
# the command byte, multiplexes both (the DBC's multiplexer `command`). A stream, a query
# and an action is one frame of a message: the frames whose `command` is a given byte.
# Units: the DBC gives degrees and amperes; the interfaces are radians (scale: pi/180) and
# the motor's current, an effort in N·m once a device sets its model's torque constant
# (`interface_scales: {effort: {scale: ...}}`, N·m per A; the type's 1 leaves amperes).

- &position
  name: rmdx_position
  description: MyActuator RMD-X (driver V3, protocol V4.2), absolute position control (0xA4)
  dbc: myactuator_rmdx_v3.dbc
  message_addressing:
    RMD_Request: {scheme: offset, base: 0x140}
    RMD_Reply: {scheme: offset, base: 0x240}
  feedback:
    # the control command's reply: the status-2 layout (temperature, iq, speed 1 deg/s,
    # angle 1 deg), with the command byte of the command it answers
    reply: {message: RMD_Reply, kind: reply, match: {command: 164}}
    <<: &streams
      # queries on the request id, answered on the reply id: told apart by the command byte
      status1: {message: RMD_Reply, kind: query, request: RMD_Request, payload: {command: 154},
                match: {command: 154}, rate_hz: 10, timeout_ms: 20, retries: 1}
      status2: {message: RMD_Reply, kind: query, request: RMD_Request, payload: {command: 156},
                match: {command: 156}, rate_hz: 10, timeout_ms: 20, retries: 1}
      fine_angle: {message: RMD_Reply, kind: query, request: RMD_Request,
                   payload: {command: 146}, match: {command: 146}, rate_hz: 10,
                   timeout_ms: 20, retries: 1}
      version: {message: RMD_Reply, kind: query, request: RMD_Request, payload: {command: 178},
                match: {command: 178}, timeout_ms: 50, retries: 3}
      # the answers to actions: owed only when one goes out, never late for being quiet
      motor_off_echo: {message: RMD_Reply, kind: reply, match: {command: 128}}
      stop_echo: {message: RMD_Reply, kind: reply, match: {command: 129}}
      zero_offset: {message: RMD_Reply, kind: reply, match: {command: 100}}
      brake_release_echo: {message: RMD_Reply, kind: reply, match: {command: 119}}
      brake_lock_echo: {message: RMD_Reply, kind: reply, match: {command: 120}}
  commands:
    position: {message: RMD_Request, signals: {command: 164}, reply: reply}
  state_interfaces:
    position: {signal: angle, scale: pi/180}             # 1 deg -> rad (reply, status 2)
    velocity: {signal: speed, scale: pi/180}             # 1 deg/s -> rad/s
    effort: {signal: torque_current}                     # A (x the torque constant: N·m)
    temperature: {signal: temperature, scope: device}    # degC
    voltage: {signal: voltage, scope: device, stream: status1}        # V
    brake: {signal: brake, scope: device, stream: status1}            # 1 released, 0 locked
    error_state: {signal: error_state, scope: device, stream: status1}
    fine_position: {signal: multi_turn_angle, scope: device, scale: pi/180, unit: rad}  # 0.01 deg -> rad
    firmware_date: {signal: version_date, scope: device}              # yyyymmdd
    encoder_offset: {signal: encoder_offset, scope: device, stream: zero_offset}  # pulses
  command_interfaces:
    position: {signal: position_target, scale: pi/180}   # rad -> 0.01 deg, multi-turn
    max_velocity: {signal: max_speed, default: 0, scale: pi/180, unit: rad/s}   # 0: the drive's own
  actions:
    motor_off: {message: RMD_Request, signals: {command: 128}, reply: motor_off_echo}
    stop: {message: RMD_Request, signals: {command: 129}, reply: stop_echo}
    set_zero: {message: RMD_Request, signals: {command: 100}, reply: zero_offset}  # ROM; after reset
    reset: {message: RMD_Request, signals: {command: 118}}   # the drive reboots: no reply
    brake_release: {message: RMD_Request, signals: {command: 119}, reply: brake_release_echo}
    brake_lock: {message: RMD_Request, signals: {command: 120}, reply: brake_lock_echo}
  # no enabling frame: a control command starts the drive's loop; motor off stops it
  on_deactivate: [motor_off]
  on_watchdog: [motor_off]
  faults:
    error: {signal: error_state, kind: bitmask, stream: status1}   # names from the DBC
  policy: {stale_timeout_ms: 20, lost_timeout_ms: 500, max_missed: 3}
  sim: {position: position, values: {voltage: 48, firmware_date: 20220206},
        states: {fine_position: position}}

- <<: *position
  name: rmdx_velocity
  description: MyActuator RMD-X (driver V3, protocol V4.2), speed control (0xA2)
  feedback:
    reply: {message: RMD_Reply, kind: reply, match: {command: 162}}
    <<: *streams
  commands:
    velocity: {message: RMD_Request, signals: {command: 162}, reply: reply}
  command_interfaces:
    velocity: {signal: speed_target, scale: pi/180}      # rad/s -> 0.01 deg/s
  zero_command: {velocity: 0}
  sim: {velocity: velocity, values: {voltage: 48, firmware_date: 20220206},
        states: {fine_position: position}}

- <<: *position
  name: rmdx_torque
  description: MyActuator RMD-X (driver V3, protocol V4.2), torque (current) control (0xA1)
  feedback:
    reply: {message: RMD_Reply, kind: reply, match: {command: 161}}
    <<: *streams
  commands:
    torque: {message: RMD_Request, signals: {command: 161}, reply: reply}
  command_interfaces:
    effort: {signal: torque_current}                     # A (x the torque constant: N·m)
  zero_command: {effort: 0}
  sim: {effort: effort, values: {voltage: 48, firmware_date: 20220206},
        states: {fine_position: position}}
