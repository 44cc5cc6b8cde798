"""The client library of a running mocapd: what a feedback display (or any program) imports to read the poses and
to send commands (docs/protocol.md is the spec; ``mocapctl`` is built on it).

- :class:`Subscriber` connects to the publishing socket and yields the messages of the topics it asks for as
  frozen dataclasses: :class:`Pose` (segment poses: ``origin_mm`` (3,) mm, ``R`` 3×3; joint angles in degrees,
  ``pose.angles("knee", "right").flexion``), :class:`Markers`, :class:`Status`, :class:`Description` and
  :class:`Calibration` and :class:`Event`, each with its JSON object as ``raw``; it counts the frames it missed
  (:class:`FrameGaps`).
- :class:`Control` sends the control commands, one method each (``status()``, ``record_start(name)``...), and
  raises :class:`Refused` (a :class:`~mocapd.daemon.core.errors.MocapError`) naming the daemon's refusal;
  :meth:`Control.wait_job` waits for a job (:class:`JobFailed` when it fails).

Both raise :class:`NoAnswer` when the daemon does not answer in time, and ProtocolError for a malformed message.
"""

from mocapd.daemon.core.errors import MocapError, ProtocolError

from .control import DEFAULT_CONTROL, JOB_POLL_S, TOKEN_FILE_ENV, Control, JobFailed, Refused, token_paths
from .subscriber import DEFAULT_PUBLISH, FrameGaps, NoAnswer, Subscriber, curve_keys
from .typed import (
    Angles,
    Calibration,
    Description,
    Event,
    Joint,
    Marker,
    Markers,
    Message,
    Pose,
    Segment,
    SegmentInfo,
    Status,
    from_json,
    parse,
)

__all__ = [
    "DEFAULT_CONTROL",
    "DEFAULT_PUBLISH",
    "JOB_POLL_S",
    "TOKEN_FILE_ENV",
    "Angles",
    "Calibration",
    "Control",
    "Description",
    "Event",
    "FrameGaps",
    "Joint",
    "JobFailed",
    "Marker",
    "Markers",
    "Message",
    "MocapError",
    "NoAnswer",
    "Pose",
    "ProtocolError",
    "Refused",
    "Segment",
    "SegmentInfo",
    "Status",
    "Subscriber",
    "curve_keys",
    "from_json",
    "parse",
    "token_paths",
]
