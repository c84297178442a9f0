# commanded every 10th cycle, the reply comes every 10 ms: reads between two
# replies find it 9 ms old, past its 5 ms stale timeout, so it is never ok
bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
loop: {rate_hz: 1000}
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1, command_rate_hz: 100, policy: {stale_timeout_ms: 5}}
