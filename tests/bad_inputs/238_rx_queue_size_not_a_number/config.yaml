# python-can's VirtualBus takes rx_queue_size as an int: "big" ended in a TypeError inside it
bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000, options: {rx_queue_size: big}}
devices:
  - {name: m1, type: cubemars_ak80_9, node_id: 1}
