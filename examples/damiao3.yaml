# Three Damiao DM-J joint motors in MIT mode (a DM-J4310-2EC, a DM-J4340-2EC and a
# DM-J8009-2EC) on one 1 Mbit/s bus, a 1 kHz loop, each following a sine with its own
# gains, simulated. Commands go to each motor's CAN_ID (the node id); the first two
# answer on the shared master id 0, told apart by byte 0's id nibble; the third has a
# master id of its own (0x13). Enable (FF..FC) goes out at activation, disable (FF..FD)
# at every exit and from the command watchdog. The state nibble is the fault: 0 and 1
# are no faults (disabled, enabled), 8..14 are. Device types from
# plugins/canplug_damiao/damiao_dm_j.yaml (no Python); see docs/devices/damiao.md.
#   canplug run examples/damiao3.yaml --duration 5 --json
bus: {name: dm, interface: virtual, channel: canplug-damiao3, bitrate: 1000000}
loop: {rate_hz: 1000}
tx: {command_timeout_ms: 100}   # the watchdog: zero torque and disable when writes stop
devices:
  - {name: hip, type: damiao_dm_j8009, node_id: 1, joint: hip}
  - {name: knee, type: damiao_dm_j4340, node_id: 2, joint: knee}
  - {name: ankle, type: damiao_dm_j4310, node_id: 3, joint: ankle,
     message_addressing: {DM_Feedback: {scheme: fixed, wire_id: 0x13}}}   # MST_ID 0x13
controller:
  hip:   {kind: sine, amplitude: 0.8, frequency_hz: 0.5, kp: 40, kd: 1.5}
  knee:  {kind: sine, amplitude: -1.2, frequency_hz: 0.5, phase_deg: 90, kp: 30, kd: 1}
  ankle: {kind: sine, amplitude: 0.5, frequency_hz: 1.0, kp: 10, kd: 0.5}
simulate: true
