# One simulated CubeMars AK80-9 in MIT mode, following a sine.
bus:
  interface: virtual
  channel: canplug-single
  bitrate: 1000000
loop:
  rate_hz: 500
devices:
  - name: motor1
    type: cubemars_ak80_9
    node_id: 1
    joint: joint1
controller:
  joint1: {kind: sine, amplitude: 1.0, frequency_hz: 0.5, kp: 20, kd: 1}
simulate: true
