"""The live daemon: the runtime that wires the stages (:mod:`.runtime`), the processing worker, the publisher, the
control server and its jobs, the recorder, the sockets and systemd's notification."""
