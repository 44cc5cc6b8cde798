"""The published messages as frozen dataclasses (docs/protocol.md, "Publishing socket"; docs/schema/ has every key).

Each is built by :func:`from_json` from what :func:`mocapd.daemon.wire.messages.parse` returns (which checks the topic,
the major version and the top-level keys) and keeps that JSON object as ``raw``, for the keys not typed here.
Positions are mm in the global coordinate system, angles degrees, times integer ns of the host's
``CLOCK_MONOTONIC`` (``time.monotonic_ns()``); a value the daemon does not know is None. ``t_receive_ns`` is when
this client received the message (None for a command's result).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

from mocapd.daemon.core.errors import ProtocolError
from mocapd.daemon.wire import messages

Vector = tuple[float, float, float]
Matrix = tuple[Vector, Vector, Vector]
SIDES = {"right": "r_", "left": "l_"}
"""A joint's side → the prefix of its name in the marker sets (``r_knee``, ``l_knee``)."""


@dataclasses.dataclass(frozen=True)
class Angles:
    """A joint's angles, degrees, in the protocol's order (``angle_order``; None when not known)."""

    flexion: float | None
    adduction: float | None
    rotation: float | None


@dataclasses.dataclass(frozen=True)
class Segment:
    """A segment's pose: ``origin_mm`` (3,) and ``R`` (3×3, rows the segment's unit axes in the GCS: ``P_gcs = Rᵀ
    P_lcs + origin``), both None when it is not tracked; the fit's RMS residual (mm) and the markers it used."""

    name: str
    tracked: bool
    origin_mm: Vector | None
    R: Matrix | None
    residual_mm: float | None
    markers_used: int


@dataclasses.dataclass(frozen=True)
class Pose:
    """A ``pose`` message: one frame set's segment poses (by name, in the marker set's order) and joint angles (by
    joint name: ``r_knee``...)."""

    frame: int
    """Frame sets counted from 0 since the daemon started, without gaps (a gap is a frame this client missed)."""
    run: int | None
    trigger_index: int | None
    """The trigger pulse ``(run, trigger_index)`` of the frame set (None in software sync)."""
    t_trigger_ns: int
    t_complete_ns: int
    t_publish_ns: int
    t_receive_ns: int | None
    mode: str
    recording: bool
    segments: Mapping[str, Segment]
    joint_angles_deg: Mapping[str, Angles]
    raw: Mapping[str, Any] = dataclasses.field(repr=False, compare=False)

    def angles(self, joint: str, side: str | None = None) -> Angles:
        """The angles of ``joint`` (``"knee"`` with ``side`` ``"right"`` or ``"left"``, or a full name such as
        ``"r_knee"`` without a side); KeyError naming the joints when the pose has no such joint."""
        name = SIDES[side] + joint if side is not None else joint
        try:
            return self.joint_angles_deg[name]
        except KeyError:
            raise KeyError(f"no joint {name!r} in this pose (joints: {', '.join(self.joint_angles_deg)})") from None


@dataclasses.dataclass(frozen=True)
class Marker:
    """A labelled marker: ``xyz_mm`` ``(x, y, z)`` mm (None when occluded), its residual (mm), the cameras whose
    rays made it, its ``flags`` (``occluded``, ``predicted``, ``reidentified``) and how its label was obtained
    (``source``)."""

    name: str
    xyz_mm: Vector | None
    residual_mm: float | None
    cameras: tuple[str, ...]
    flags: tuple[str, ...]
    source: str | None


@dataclasses.dataclass(frozen=True)
class Markers:
    """A ``markers`` message: the labelled markers by name (in the marker set's order), the unlabelled points
    (``(x, y, z)`` mm each), each segment's identification confidence (0 to 1), and when an identification of the
    subject was answered in this frame set, how many frame sets after its question (``identification_age``; None
    otherwise, and from a daemon older than wire protocol 1.5)."""

    frame: int
    trigger_index: int | None
    t_trigger_ns: int
    t_publish_ns: int
    t_receive_ns: int | None
    labelled: Mapping[str, Marker]
    unlabelled: tuple[Vector, ...]
    confidence: Mapping[str, float]
    identification_age: int | None
    raw: Mapping[str, Any] = dataclasses.field(repr=False, compare=False)


@dataclasses.dataclass(frozen=True)
class Status:
    """A ``status`` message (about once a second; also the ``status`` command's result): the daemon's rate (Hz),
    the frame sets so far, the frames-complete → publish latency (ms; None before the first frame), and in ``raw``
    the cameras', stages', trigger's, jobs' and identification's counters."""

    t_publish_ns: int
    t_receive_ns: int | None
    mode: str
    recording: bool
    rate_hz: float | None
    frames: int
    latency_p50_ms: float | None
    latency_p99_ms: float | None
    latency_max_ms: float | None
    calibration: Calibration | None
    """The latest live calibration's progress or outcome (None when none has run)."""
    raw: Mapping[str, Any] = dataclasses.field(repr=False, compare=False)


@dataclasses.dataclass(frozen=True)
class SegmentInfo:
    name: str
    parent: str | None
    side: str | None


@dataclasses.dataclass(frozen=True)
class Joint:
    name: str
    proximal: str
    distal: str


@dataclasses.dataclass(frozen=True)
class Description:
    """A ``description`` message (every second and on change; also the ``description`` command's result): the
    names the other messages use, in their order."""

    markerset: str
    segments: tuple[SegmentInfo, ...]
    joints: tuple[Joint, ...]
    markers: tuple[str, ...]
    cameras: tuple[str, ...]
    angle_order: tuple[str, ...]
    t_receive_ns: int | None
    raw: Mapping[str, Any] = dataclasses.field(repr=False, compare=False)


@dataclasses.dataclass(frozen=True)
class Calibration:
    """A ``calibration`` message: a live calibration's progress (``phase`` ``capturing`` or ``solving``) or outcome
    (``done``, with ``result``; ``failed``, with ``error``). Times in s; per camera in ``raw["cameras"]`` its
    samples, L-frame frames, coverage (0 to 1) and coverage grid."""

    run: int
    method: str
    phase: str
    seconds: float | None
    elapsed_s: float | None
    seconds_left: float | None
    frames: int
    result: Mapping[str, Any] | None
    error: str | None
    t_receive_ns: int | None
    raw: Mapping[str, Any] = dataclasses.field(repr=False, compare=False)

    @property
    def over(self) -> bool:
        """Whether this is the outcome (``done`` or ``failed``)."""
        return self.phase in ("done", "failed")


@dataclasses.dataclass(frozen=True)
class Event:
    """An ``event`` message: an event marker ``label`` at ``t_ns`` (the daemon's clock, as ``t_trigger_ns``), from
    ``source`` (None when not said), published when the daemon was told of it (``t_publish_ns``)."""

    label: str
    t_ns: int
    source: str | None
    t_publish_ns: int
    t_receive_ns: int | None
    raw: Mapping[str, Any] = dataclasses.field(repr=False, compare=False)


Message = Pose | Markers | Status | Description | Calibration | Event


def _vector(v: Sequence[float] | None) -> Vector | None:
    return None if v is None else tuple(v)


def pose(m: Mapping[str, Any], t_receive_ns: int | None = None) -> Pose:
    segments = {
        s["name"]: Segment(
            s["name"],
            s["tracked"],
            _vector(s["origin_mm"]),
            None if s["R"] is None else tuple(tuple(row) for row in s["R"]),
            s["residual_mm"],
            s["markers_used"],
        )
        for s in m["segments"]
    }
    angles = {joint: Angles(*a) for joint, a in m["joint_angles_deg"].items()}
    return Pose(
        m["frame"],
        m.get("run"),
        m["trigger_index"],
        m["t_trigger_ns"],
        m["t_complete_ns"],
        m["t_publish_ns"],
        t_receive_ns,
        m["mode"],
        m["recording"],
        segments,
        angles,
        m,
    )


def markers(m: Mapping[str, Any], t_receive_ns: int | None = None) -> Markers:
    labelled = {
        k["name"]: Marker(
            k["name"], _vector(k["xyz_mm"]), k["residual_mm"], tuple(k["cameras"]), tuple(k["flags"]), k.get("source")
        )
        for k in m["labelled"]
    }
    return Markers(
        m["frame"],
        m["trigger_index"],
        m["t_trigger_ns"],
        m["t_publish_ns"],
        t_receive_ns,
        labelled,
        tuple(_vector(u["xyz_mm"]) for u in m["unlabelled"]),
        dict(m.get("confidence", {})),
        m.get("identification_age"),
        m,
    )


def status(m: Mapping[str, Any], t_receive_ns: int | None = None) -> Status:
    latency = m["latency_ms"]
    progress = m.get("calibration")
    return Status(
        m["t_publish_ns"],
        t_receive_ns,
        m["mode"],
        m["recording"],
        m["rate_hz"],
        m["frames"],
        latency["p50"],
        latency["p99"],
        latency["max"],
        None if progress is None else calibration(progress),
        m,
    )


def description(m: Mapping[str, Any], t_receive_ns: int | None = None) -> Description:
    return Description(
        m["markerset"],
        tuple(SegmentInfo(s["name"], s["parent"], s["side"]) for s in m["segments"]),
        tuple(Joint(j["name"], j["proximal"], j["distal"]) for j in m["joints"]),
        tuple(m["markers"]),
        tuple(m["cameras"]),
        tuple(m["angle_order"]),
        t_receive_ns,
        m,
    )


def calibration(m: Mapping[str, Any], t_receive_ns: int | None = None) -> Calibration:
    return Calibration(
        m["run"],
        m["method"],
        m["phase"],
        m["seconds"],
        m["elapsed_s"],
        m["seconds_left"],
        m["frames"],
        m["result"],
        m["error"],
        t_receive_ns,
        m,
    )


def event(m: Mapping[str, Any], t_receive_ns: int | None = None) -> Event:
    return Event(m["label"], int(m["t_ns"]), m["source"], int(m["t_publish_ns"]), t_receive_ns, m)


_BUILDERS = {
    messages.POSE: pose,
    messages.MARKERS: markers,
    messages.STATUS: status,
    messages.DESCRIPTION: description,
    messages.CALIBRATION: calibration,
    messages.EVENT: event,
}


def from_json(topic: bytes, message: Mapping[str, Any], t_receive_ns: int | None = None) -> Message:
    """The dataclass of a parsed message of ``topic``; ProtocolError naming the topic when a key it needs is
    missing or of the wrong shape."""
    try:
        return _BUILDERS[topic](message, t_receive_ns)
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise ProtocolError(f"{topic.decode()} message: malformed ({type(e).__name__}: {e})") from e


def parse(frames: Sequence[bytes], t_receive_ns: int | None = None) -> Message:
    """A received PUB message (``[topic, json]``) → its dataclass; ProtocolError when it is malformed, of another
    major version or of an unknown topic."""
    topic, message = messages.parse(frames)
    return from_json(topic, message, t_receive_ns)
