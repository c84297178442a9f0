# a write every 10 ms, a watchdog of 5 ms: it fires between every two writes
bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
loop: {rate_hz: 100}
tx: {command_timeout_ms: 5}
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1}
