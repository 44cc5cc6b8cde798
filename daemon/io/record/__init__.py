"""Recorded sessions: the chunk container (:mod:`.container`), the records (:mod:`.records`) and the session
directory (:mod:`.session`). docs/recording.md specifies the format; the recorder sink is
:mod:`mocapd.daemon.service.recorder` and the export :mod:`mocapd.daemon.cli.export`."""
