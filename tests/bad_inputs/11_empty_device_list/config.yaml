bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
devices: []
