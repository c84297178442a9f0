name: my_gear
dbc: xiaomi_cybergear.dbc
addressing: {scheme: field, lsb: 0, width: 8}
id_fields:
  Motion_Control: {torque: {lsb: 4, width: 16, scale: 24/65535, offset: -12}}
feedback: {reply: {message: Motor_Feedback, kind: reply}}
commands: {mit: {message: Motion_Control, reply: reply}}
command_interfaces: {effort: {signal: torque, default: 0}, position: {signal: angle}}
state_interfaces: {position: {signal: angle}}
