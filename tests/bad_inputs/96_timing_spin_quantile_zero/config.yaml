bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
timing: {spin_quantile: 0, cpu_latency_us: 0}
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1, joint: j1}
