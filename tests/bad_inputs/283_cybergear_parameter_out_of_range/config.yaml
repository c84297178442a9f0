# the host id is 8 bits of the id
bus: {interface: virtual, channel: canplug-bad-input, parameters: {host_id: 0x1FD}}
devices:
  - {name: m1, type: cybergear, node_id: 1, joint: j1}
simulate: true
