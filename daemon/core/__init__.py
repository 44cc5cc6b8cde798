"""What every layer may use: the error tree, the typed TOML loader and the config sections, worker processes, the
log set-up and real-time scheduling. It imports nothing else of mocapd."""
