# Three Xiaomi CyberGear micromotors in operation control (MIT) mode on one 1 Mbit/s bus,
# 29-bit ids, a 500 Hz loop, each following a sine with its own gains, simulated. One
# device type for every motor id: the motor id is a bit field of the id (bits 7..0 of a
# command, 15..8 of a reply), the host's id a parameter of the bus (0xFD, as the vendor's
# tool), the feed-forward torque (the effort interface) travels in the command's id, the
# mode and six fault bits in the reply's id. At activation each motor is put in operation
# control mode (parameter 0x7005 = 0) and enabled; at every exit and from the watchdog it is
# stopped. The multi-turn position (0x7019) and the bus voltage (0x701C) are read by query;
# fault reports (type 21) are events. From t = 1.5 s to 2 s the second motor reports a
# fault, in its id's fault bits (raw 2: bit 17, over-current) and in a fault report (the
# simulator puts the same raw code in both: the word's bit 1, driver chip fault). Device type from
# plugins/canplug_cybergear/cybergear.yaml (no Python); see docs/devices/cybergear.md.
#   canplug run examples/cybergear3.yaml --duration 5 --json
bus: {name: cg, interface: virtual, channel: canplug-cybergear3, bitrate: 1000000,
      parameters: {host_id: 0xFD}}
loop: {rate_hz: 500}
tx: {command_timeout_ms: 100}   # the watchdog: zero torque and stop when writes stop
devices:
  - {name: hip, type: cybergear, node_id: 1, joint: hip}
  - {name: knee, type: cybergear, node_id: 2, joint: knee,
     sim: {fault: [[1.5, 2], [2.0, 0]]}}      # raw 2 in each fault field, then none
  - {name: ankle, type: cybergear, node_id: 127, joint: ankle}
controller:
  hip:   {kind: sine, amplitude: 0.8, frequency_hz: 0.5, kp: 40, kd: 1.5}
  knee:  {kind: sine, amplitude: -1.2, frequency_hz: 0.5, phase_deg: 90, kp: 30, kd: 1}
  ankle: {kind: sine, amplitude: 0.5, frequency_hz: 1.0, kp: 10, kd: 0.5}
simulate: true
