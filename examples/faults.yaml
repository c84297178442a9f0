# Freshness and safety policies at work: two simulated actuators, the second
# unplugged from 1 s to 2 s and reporting an over-temperature fault from 3 s.
#   canplug run examples/faults.yaml --duration 4 --json
# shows m2 go stale, then lost, get its policy (zero torque), and recover.
bus: {interface: virtual, channel: canplug-faults, bitrate: 1000000}
loop: {rate_hz: 500}
tx: {command_timeout_ms: 100}
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1}
  - name: m2
    type: cubemars_ak80_9
    node_id: 2
    joint: j2
    policy: {on_stale: zero, stale_timeout_ms: 20, lost_timeout_ms: 300, recover_after: 5}
    out_of_range: {position: reject}
    sim:
      silent: [[1.0, 2.0]]
      fault: [[3.0, 1]]
controller:
  j1: {kind: sine, amplitude: 1.0, frequency_hz: 0.5}
  j2: {kind: sine, amplitude: 0.5, frequency_hz: 0.5}
simulate: true
