# one cycle in 20 s: no watchdog of a second can be met
bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
loop: {rate_hz: 0.05}
tx: {command_timeout_ms: 1000}
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1}
