# the IMU's broadcasts are 0x300, 0x310, 0x320 + node id: node 1248 puts its
# acceleration at 0x800, past the 11-bit id limit 0x7FF
bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
devices:
  - {name: imu, type: canplug_imu, node_id: 1248}
