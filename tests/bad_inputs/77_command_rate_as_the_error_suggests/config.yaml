bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
# 1000 / 3 Hz, written as the error message of case 52 suggests
loop: {rate_hz: 1000}
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1, command_rate_hz: 333.333}
