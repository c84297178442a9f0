bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
devices:
  - {name: imu, type: canplug_imu, node_id: 1, command_rate_hz: 100}
