"""mocapd's processing side, in layers (docs/architecture.md): each package imports only those below it.

- :mod:`.core`: errors, the typed TOML loader and the config sections, worker processes, real-time scheduling;
- :mod:`.rig`: the camera model (DLT, K R t, lens terms) and the calibration file;
- :mod:`.stages`: the frame path as pure stages: detect, assemble, reconstruct, identify, model, process;
- :mod:`.calibration`: calibrating a rig (wand, ChArUco, control points) and importing other tools' files;
- :mod:`.wire`: the messages on the wire and the control token;
- :mod:`.io`: trial files, recorded sessions, recorded files as cameras;
- :mod:`.service`: the live daemon: its threads, worker processes, sockets and jobs;
- :mod:`.client`: the public client library of a running daemon;
- :mod:`.cli`: the ``mocapd`` and ``mocapctl`` commands.
"""
