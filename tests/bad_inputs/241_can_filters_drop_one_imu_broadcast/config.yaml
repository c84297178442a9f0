# the filters pass the IMU's orientation and angular rate, not its acceleration
bus:
  interface: virtual
  channel: canplug-bad-input
  options:
    can_filters:
      - {can_id: 0x301, can_mask: 0x7FF}
      - {can_id: 0x311, can_mask: 0x7FF}
devices:
  - {name: imu, type: canplug_imu, node_id: 1}
