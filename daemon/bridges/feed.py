"""The daemon's stream as a bridge needs it: each frame set's ``pose`` and ``markers`` messages joined into one
:class:`Frame` of numpy arrays (in the messages' order, which is the marker set's), read by a :class:`Feed` thread
from the client library's :class:`~mocapd.daemon.client.Subscriber` and handed to the bridge's own callbacks.

A bridge never reaches into the daemon: what it serves is what any subscriber receives, so a frame the daemon
publishes is a frame the bridge can relay, and a bridge that falls behind loses frames in its own ZeroMQ queue,
never in the daemon.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import threading
from collections.abc import Callable, Sequence

import numpy as np

from mocapd.daemon.client import Description, Markers, MocapError, Pose, Status, Subscriber

log = logging.getLogger(__name__)

PENDING_FRAMES = 8
"""A ``pose`` waits this many frame numbers at most for its ``markers`` (and the other way round); one whose
partner never came (ZeroMQ dropped it) is given up."""
RECEIVE_TIMEOUT_S = 0.2
""":meth:`Feed.run` looks at its stop flag this often while nothing comes."""


@dataclasses.dataclass(frozen=True)
class Frame:
    """One frame set, from its ``pose`` and ``markers`` messages. Positions mm in the GCS, NaN where unknown. The
    names are the messages' own: a bridge puts the frame in the names of the ``description`` it serves
    (:func:`conform`).

    - ``marker_names`` (M,), ``markers_mm`` (M, 3), ``marker_residual_mm`` (M,): the labelled markers;
    - ``unlabelled_mm`` (U, 3), ``unlabelled_residual_mm`` (U,): the points without a label;
    - ``segment_names`` (S,), ``origin_mm`` (S, 3), ``R`` (S, 3, 3) (rows: the segment's axes in the GCS, as the
      protocol has it: ``P_gcs = Rᵀ P_lcs + origin``), ``quaternion_wxyz`` (S, 4) (of ``Rᵀ``), ``segment_residual_mm``
      (S,): the segments, all NaN for one not tracked;
    - ``joint_names`` (J,), ``angles_deg`` (J, 3): flexion, adduction, rotation.
    """

    frame: int
    t_trigger_ns: int
    mode: str
    recording: bool
    marker_names: tuple[str, ...]
    markers_mm: np.ndarray
    marker_residual_mm: np.ndarray
    unlabelled_mm: np.ndarray
    unlabelled_residual_mm: np.ndarray
    segment_names: tuple[str, ...]
    origin_mm: np.ndarray
    R: np.ndarray
    quaternion_wxyz: np.ndarray
    segment_residual_mm: np.ndarray
    joint_names: tuple[str, ...]
    angles_deg: np.ndarray


def _reindex(values: np.ndarray, names: tuple[str, ...], to: tuple[str, ...]) -> np.ndarray:
    """``values`` (one row per name of ``names``) in the order of ``to``, NaN rows for the names ``names`` lacks."""
    if names == to:
        return values
    where = {n: i for i, n in enumerate(names)}
    out = np.full((len(to), *values.shape[1:]), np.nan)
    for i, n in enumerate(to):
        if n in where:
            out[i] = values[where[n]]
    return out


def conform(frame: Frame, markers: tuple[str, ...], segments: tuple[str, ...], joints: tuple[str, ...]) -> Frame | None:
    """``frame`` with the labelled markers, segments and joints of a ``description`` (``markers``, ``segments``,
    ``joints``), in its order: NaN for a name the frame lacks (the daemon's first frames, before the subject is
    identified, have none). None when the frame has a name the description has not (the daemon's names changed,
    and its new description has not come yet)."""
    if not (set(frame.marker_names) <= set(markers) and set(frame.segment_names) <= set(segments)
            and set(frame.joint_names) <= set(joints)):  # fmt: skip
        return None
    m, s = (frame.marker_names, markers), (frame.segment_names, segments)
    return dataclasses.replace(
        frame,
        marker_names=markers,
        markers_mm=_reindex(frame.markers_mm, *m),
        marker_residual_mm=_reindex(frame.marker_residual_mm, *m),
        segment_names=segments,
        origin_mm=_reindex(frame.origin_mm, *s),
        R=_reindex(frame.R, *s),
        quaternion_wxyz=_reindex(frame.quaternion_wxyz, *s),
        segment_residual_mm=_reindex(frame.segment_residual_mm, *s),
        joint_names=joints,
        angles_deg=_reindex(frame.angles_deg, frame.joint_names, joints),
    )


def _floats(values: Sequence, shape: tuple[int, ...]) -> np.ndarray:
    """``values`` (nested lists, None where unknown) as a float64 array of ``shape``, None → NaN."""
    return np.array(values, dtype=float).reshape(shape) if len(values) else np.zeros(shape)


def _or_nan(value: Sequence | None, n: int) -> Sequence:
    """``value``, or ``n`` NaNs when it is None (a vector or matrix the daemon does not know)."""
    return [np.nan] * n if value is None else value


def join(pose: Pose, markers: Markers) -> Frame:
    """The :class:`Frame` of one frame set's two messages (of the same ``frame``)."""
    segments = pose.raw["segments"]
    labelled = markers.raw["labelled"]
    angles = pose.raw["joint_angles_deg"]
    unlabelled = markers.raw["unlabelled"]
    s, m, u = len(segments), len(labelled), len(unlabelled)
    return Frame(
        frame=pose.frame,
        t_trigger_ns=pose.t_trigger_ns,
        mode=pose.mode,
        recording=pose.recording,
        marker_names=tuple(k["name"] for k in labelled),
        markers_mm=_floats([_or_nan(k["xyz_mm"], 3) for k in labelled], (m, 3)),
        marker_residual_mm=_floats([k["residual_mm"] for k in labelled], (m,)),
        unlabelled_mm=_floats([k["xyz_mm"] for k in unlabelled], (u, 3)),
        unlabelled_residual_mm=_floats([k["residual_mm"] for k in unlabelled], (u,)),
        segment_names=tuple(g["name"] for g in segments),
        origin_mm=_floats([_or_nan(g["origin_mm"], 3) for g in segments], (s, 3)),
        R=_floats([[[np.nan] * 3] * 3 if g["R"] is None else g["R"] for g in segments], (s, 3, 3)),
        quaternion_wxyz=_floats([_or_nan(g["quaternion_wxyz"], 4) for g in segments], (s, 4)),
        segment_residual_mm=_floats([g["residual_mm"] for g in segments], (s,)),
        joint_names=tuple(angles),
        angles_deg=_floats(list(angles.values()), (len(angles), 3)),
    )


class Joiner:
    """Pairs each frame's ``pose`` with its ``markers`` (they come one after the other, either first) and gives the
    :class:`Frame` once both are in; a message whose partner is :data:`PENDING_FRAMES` frames late is dropped."""

    def __init__(self) -> None:
        self._pending: dict[int, Pose | Markers] = {}

    def add(self, message: Pose | Markers) -> Frame | None:
        other = self._pending.pop(message.frame, None)
        if other is not None and type(other) is not type(message):
            pose, markers = (message, other) if isinstance(message, Pose) else (other, message)
            return join(pose, markers)
        self._pending[message.frame] = message
        for stale in [f for f in self._pending if not message.frame - PENDING_FRAMES < f <= message.frame]:
            del self._pending[stale]  # given up, or from before a restart of the daemon
        return None


class Feed:
    """Reads the daemon's publishing ``endpoint`` and calls ``on_frame`` with each :class:`Frame`, ``on_description``
    with each ``description`` and ``on_status`` with each ``status``: from a thread of its own (:meth:`start`), from
    the caller's (:meth:`run`), or from an asyncio loop's, as the messages come (:meth:`attach`: no hand-over
    between threads, for a bridge whose clients the loop serves). A malformed message is logged and skipped."""

    def __init__(
        self,
        endpoint: str,
        *,
        on_frame: Callable[[Frame], None],
        on_description: Callable[[Description], None] = lambda d: None,
        on_status: Callable[[Status], None] = lambda s: None,
    ):
        self.endpoint = endpoint
        self.on_frame, self.on_description, self.on_status = on_frame, on_description, on_status
        self.frames = 0
        self._joiner = Joiner()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self.run, name="feed", daemon=True)
        self._attached: tuple[asyncio.AbstractEventLoop, Subscriber] | None = None

    def _subscriber(self) -> Subscriber:
        return Subscriber(self.endpoint, ("pose", "markers", "description", "status"), rcvhwm=1000)

    def start(self) -> Feed:
        self._thread.start()
        return self

    def run(self) -> None:
        with self._subscriber() as sub:
            while not self._stop.is_set():
                try:
                    message = sub.receive(RECEIVE_TIMEOUT_S)
                except MocapError as e:
                    self._skipped(e)
                    continue
                if message is not None:
                    self._hand_on(message)

    def attach(self, loop: asyncio.AbstractEventLoop) -> Feed:
        """Read in ``loop``, which must be running in this thread, until :meth:`detach`."""
        sub = self._subscriber()
        sub.attach(loop, self._hand_on, self._skipped)
        self._attached = loop, sub
        return self

    def detach(self) -> None:
        if self._attached is not None:
            loop, sub = self._attached
            sub.detach(loop)
            sub.close()
            self._attached = None

    @staticmethod
    def _skipped(e: MocapError) -> None:
        log.warning("skipped a message: %s", e)

    def _hand_on(self, message) -> None:
        if isinstance(message, (Pose, Markers)):
            frame = self._joiner.add(message)
            if frame is not None:
                self.frames += 1
                self.on_frame(frame)
        elif isinstance(message, Description):
            self.on_description(message)
        elif isinstance(message, Status):
            self.on_status(message)

    def halt(self) -> None:
        """Make :meth:`run` return within :data:`RECEIVE_TIMEOUT_S` (safe in a signal handler)."""
        self._stop.set()

    def stop(self) -> None:
        """Halt the thread :meth:`start` started, and wait for it."""
        self.halt()
        self._thread.join()
