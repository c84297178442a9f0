# fd_servo's command and reply are CAN FD frames (fd_servo.dbc), but the bus
# is classic CAN: it lacks `fd: true`
device_types: [fd_servo.yaml]
bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
devices:
  - {name: arm, type: fd_servo, node_id: 1, joint: j1}
