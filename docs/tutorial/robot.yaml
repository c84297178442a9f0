# Step 5 of the tutorial: the installed plugin's geared servo.
bus: {name: tutorial, interface: virtual, channel: tutorial-plugin, bitrate: 1000000}
loop: {rate_hz: 500}
devices:
  - {name: elbow, type: acme_servo_geared, node_id: 3, joint: elbow}
controller:
  elbow: {kind: sine, amplitude: 0.5, frequency_hz: 0.5, kp: 200, kd: 20}
simulate: true
