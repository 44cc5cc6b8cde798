"""Recorded sessions: the chunk container (:mod:`.container`), the session directory (:mod:`.session`), the
recorder sink that writes one from the live pipeline (:mod:`.recorder`) and the export to C3D, TRC and CSV
(:mod:`.export`). docs/recording.md specifies the format."""
