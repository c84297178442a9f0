bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
# MIT commands go to wire id = node id; replies come back on wire id 0,
# so node 0's commands would collide with every actuator's replies
devices:
  - {name: m0, type: cubemars_ak80_9, node_id: 0, joint: j0}
