# scheme field needs the node id's bits: lsb and width
bus: {interface: virtual, channel: canplug-bad-input}
devices:
  - {name: m1, type: cybergear, node_id: 1, joint: j1,
     message_addressing: {Motor_Feedback: {scheme: field, lsb: 8}}}
simulate: true
