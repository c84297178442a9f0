bus: {interface: virtual, channel: canplug-bad-input, bitrate: 1000000}
loop: {rate_hz: 500}
