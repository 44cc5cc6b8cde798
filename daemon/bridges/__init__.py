"""Bridges: processes beside the daemon that relay its stream to the tools a lab already runs, each built on the
client library (:mod:`mocapd.daemon.client`) alone, so a slow bridge or a stalled client loses frames at the
bridge, never at the daemon. ``web/``: the browser display; ``qtm_rt/``: the QTM real-time protocol server;
``lsl/``: the Lab Streaming Layer outlet."""
