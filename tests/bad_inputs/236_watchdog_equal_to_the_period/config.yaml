# the watchdog fires when a write is later than 1 ms: every cycle's is
bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
tx: {command_timeout_ms: 1}
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1}
