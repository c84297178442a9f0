# the IMU's broadcasts are 0x300, 0x310, 0x320 + node id: node 16's
# orientation is node 0's angular rate, 16 ids on
bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
devices:
  - {name: imu, type: canplug_imu, node_id: 16}
