"""mocapd's hardware side: camera backends and the serial trigger board."""
