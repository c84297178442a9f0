# Step 3 of the tutorial: the pure-YAML device type, no plugin installed.
device_types: [canplug-acme/canplug_acme/acme_servo.yaml]
bus: {name: tutorial, interface: virtual, channel: tutorial-yaml, bitrate: 1000000}
loop: {rate_hz: 500}
devices:
  - {name: left,  type: acme_servo, node_id: 1, joint: left_wheel}
  - {name: right, type: acme_servo, node_id: 2, joint: right_wheel}
controller:
  left_wheel:  {kind: sine, amplitude: 1.0, frequency_hz: 0.5, kp: 20, kd: 1}
  right_wheel: {kind: sine, amplitude: 1.0, frequency_hz: 0.5, phase_deg: 180, kp: 20, kd: 1}
simulate: true
