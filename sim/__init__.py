"""mocapd's simulated world: virtual rig, subjects driven by real trials, emulated trigger board."""
