bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
# the AK type's stale_timeout_ms is 20: a lost timeout of 5 is below it
devices:
  - name: m1
    type: cubemars_ak80_9
    node_id: 1
    policy:
      lost_timeout_ms: 5
