# a signal range on the reply's node signal makes it count in steps of 2
# (raw 0..255 -> 0..510): node 3 is never in a reply
bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
devices:
  - name: m1
    type: cubemars_ak80_9
    node_id: 3
    signal_ranges: {MIT_Reply.driver_id: {minimum: 0, maximum: 510}}
