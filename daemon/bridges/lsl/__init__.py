"""Lab Streaming Layer outlets of the daemon's stream (docs/lsl.md), so that LabRecorder writes mocapd's markers
and segments beside EEG, EMG and force plates on one clock: :mod:`.streams` builds the streams' channels and
metadata (the XDF "MoCap" meta-data convention), :mod:`.clock` maps the daemon's trigger times onto liblsl's clock,
:func:`run` is the bridge's process."""

from .bridge import run

__all__ = ["run"]
