"""Every message mocapd puts on the wire, built and parsed here and nowhere else (docs/protocol.md is the spec).

Publishing (ZeroMQ PUB): multipart ``[topic, json]`` with the topics :data:`POSE`, :data:`MARKERS`, :data:`STATUS`,
:data:`DESCRIPTION` and :data:`CALIBRATION`. Control (ZeroMQ REP): a request ``{"cmd": ..., "args": {...}}`` (and the
``token`` of the commands that act) answered by
``{"ok": true, "result": ...}`` or ``{"ok": false, "error": {"code": ..., "message": ...}}``. Every JSON object
mocapd sends carries ``schema_version`` (:data:`SCHEMA_VERSION`, not the package version): a client accepts the
same major version and ignores keys it does not know.

The builders take the stages' own outputs (:class:`~mocapd.daemon.stages.assemble.FrameSet`, the assembler's
:class:`~mocapd.daemon.stages.assemble.CameraSyncStats`, :class:`~mocapd.daemon.stages.model.pose.Kinematics`, the
identifier's
``LabelledMarkers``, the :class:`~mocapd.daemon.stages.model.markerset.MarkerSet`) and return bytes; the parsers take
bytes and return plain JSON values, raising :class:`~mocapd.daemon.core.errors.ProtocolError` for anything malformed,
truncated or too long. Positions are mm, angles degrees, times integer ns of the host's ``CLOCK_MONOTONIC``
(``time.monotonic_ns()``, the same for every process on the host); NaN goes out as ``null``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from collections.abc import Iterator, Mapping, Sequence
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import orjson

from mocapd.daemon.core.errors import ProtocolError
from mocapd.daemon.stages.model.rigid import Pose

if TYPE_CHECKING:  # the stages' types: a client (mocapctl) needs none of them
    from mocapd.daemon.stages.assemble import CameraSyncStats, FrameSet
    from mocapd.daemon.stages.identify.tracking import LabelledMarkers
    from mocapd.daemon.stages.model.markerset import MarkerSet
    from mocapd.daemon.stages.model.pose import Kinematics
    from mocapd.daemon.stages.process import IdentificationStatus, Result
    from mocapd.daemon.stages.reconstruct.correspond import Markers3D
    from mocapd.drivers.trigger import TriggerStats

SCHEMA_VERSION = "1.5"
"""``MAJOR.MINOR`` of the wire protocol: MINOR grows when keys are added, MAJOR when a key changes meaning."""

POSE, MARKERS, STATUS, DESCRIPTION, CALIBRATION = b"pose", b"markers", b"status", b"description", b"calibration"
EVENT = b"event"
TOPICS = (POSE, MARKERS, STATUS, DESCRIPTION, CALIBRATION, EVENT)
MAX_MESSAGE_BYTES = 4 * 1024 * 1024
"""A published message longer than this is refused by :func:`parse` (a marker cloud is far smaller)."""
ANGLE_ORDER = ("flexion", "adduction", "rotation")
Mode = Literal["live", "replay"]
Phase = Literal["capturing", "solving", "done", "failed"]
JobState = Literal["running", "done", "failed", "cancelled"]
JOB_ERROR_CODES = ("failed", "internal", "timeout", "cancelled")
"""A finished job's ``error.code``: the work failed (the message says why), a bug in the daemon, its timeout
passed, it was cancelled."""

_REQUIRED = {
    POSE: (
        "frame",
        "trigger_index",
        "t_trigger_ns",
        "t_complete_ns",
        "t_publish_ns",
        "mode",
        "recording",
        "cameras",
        "segments",
        "joint_angles_deg",
    ),
    MARKERS: ("frame", "trigger_index", "t_trigger_ns", "t_publish_ns", "labelled", "unlabelled"),
    STATUS: ("t_publish_ns", "mode", "recording", "rate_hz", "frames", "cameras", "stages", "latency_ms"),
    DESCRIPTION: ("markerset", "segments", "joints", "markers", "cameras", "angle_order"),
    CALIBRATION: (
        "t_publish_ns",
        "run",
        "method",
        "phase",
        "seconds",
        "elapsed_s",
        "seconds_left",
        "frames",
        "grid",
        "cameras",
        "result",
        "error",
    ),
    EVENT: ("t_publish_ns", "label", "t_ns", "source"),
}


# --- values ---------------------------------------------------------------------------------------------------


def _num(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _nums(a: np.ndarray) -> list[list[float | None]]:
    """The rows of a 2-D array as lists of floats, None for each element that is not finite."""
    return [[x if math.isfinite(x) else None for x in r] for r in a.tolist()]


def _points(m3: Markers3D) -> tuple[list, list, list]:
    """Per point of ``m3``, all at once: its position (a list, mm; None when not finite), its residual (mm; None
    when NaN) and the ids of the cameras whose rays made it (points seen by the same cameras share one tuple)."""
    finite = np.isfinite(m3.points_mm).all(axis=1).tolist()
    xyz = [p if ok else None for p, ok in zip(m3.points_mm.tolist(), finite)]
    residual = [r if math.isfinite(r) else None for r in m3.ray_mm.tolist()]
    codes = ((m3.rays >= 0) << np.arange(m3.rays.shape[1])).sum(axis=1).tolist()  # a bit per camera
    named = {code: _cameras_of(m3.camera_ids, code) for code in set(codes)}
    return xyz, residual, [named[code] for code in codes]


@functools.lru_cache(maxsize=4096)
def _cameras_of(camera_ids: tuple[str, ...], code: int) -> tuple[str, ...]:
    """The ids of the cameras whose bits are set in ``code`` (bit k: camera k); the same few sets come back frame
    after frame."""
    return tuple(cid for k, cid in enumerate(camera_ids) if code >> k & 1)


def _dump(obj: dict[str, Any], *, finite: tuple[str, ...] = ()) -> bytes:
    """``obj`` with the :data:`SCHEMA_VERSION` as compact JSON (orjson: a tenth of the time of :mod:`json` for a pose
    or a markers message; keys that are not strings are written as :mod:`json` writes them). ValueError for a float
    that is not finite (:func:`_refuse_non_finite`): orjson would write it as null, so only a message whose JSON has
    a null is looked at, and in it not the values of the keys in ``finite``, which their builder made from arrays
    whose entries that are not finite it turned into None (a pose's segments, a markers message's markers)."""
    message = {"schema_version": SCHEMA_VERSION, **obj}
    try:
        out = orjson.dumps(message, default=_plain, option=orjson.OPT_NON_STR_KEYS)
    except TypeError as e:  # what _plain refused, in its words
        raise (e.__cause__ or e) from None
    if b"null" in out:
        _refuse_non_finite([v for k, v in message.items() if k not in finite])
    return out


def _refuse_non_finite(obj: Any) -> None:
    """ValueError when a float in ``obj`` (dicts' values, lists and tuples, to any depth) is NaN or infinite, as
    ``json.dumps(allow_nan=False)`` refuses them: orjson would write them as null, silently."""
    stack = [obj]
    pop, extend, isfinite = stack.pop, stack.extend, math.isfinite
    while stack:
        x = pop()
        kind = type(x)
        if kind is str:  # the commonest first: camera and marker names
            continue
        if kind is float:
            if not isfinite(x):
                raise ValueError(f"a message holds the float {x!r}, which JSON cannot carry")
        elif kind is list or kind is tuple:
            extend(x)
        elif kind is dict:
            extend(x.values())
        elif kind is not int and kind is not bool and x is not None:
            stack.append(_plain(x))


def _plain(x: Any) -> Any:
    """A subclass of float, dict, list or tuple (``numpy.float64``, a named tuple) as that type, which :mod:`json`
    writes as such; TypeError for anything else, as :mod:`json` (also orjson's ``default``)."""
    for kind in (float, dict, list, tuple):
        if isinstance(x, kind):
            return kind(x)
    raise TypeError(f"{type(x).__name__} is not JSON serializable")


# --- publishing: builders -------------------------------------------------------------------------------------

_POSE_BLOCKS = np.array([0, 3, 12, 16])
"""Where a segment's origin (3), R (9), quaternion (4) and residual (1) start in its row of :func:`pose`'s numbers."""


def pose(
    frame_set: FrameSet,
    kinematics: Kinematics,
    stats: Mapping[str, CameraSyncStats],
    *,
    t_publish_ns: int,
    mode: Mode = "live",
    recording: bool = False,
    row: int = 0,
) -> list[bytes]:
    """The ``pose`` message of one frame set: its timing, per-camera counters (``stats``, the assembler's), and
    frame ``row`` of ``kinematics`` (segment poses and joint angles; the live pipeline's has one row)."""
    present = set(frame_set.present)
    fits = kinematics.segments
    poses = Pose(np.array([f.pose.R[row] for f in fits.values()]), np.array([f.pose.O[row] for f in fits.values()]))
    residual = np.array([f.residual_mm[row] for f in fits.values()], dtype=float)
    numbers = np.concatenate([poses.O, poses.R.reshape(-1, 9), poses.quaternion_wxyz(), residual[:, None]], axis=1)
    tracked = poses.valid
    shown = np.logical_and.reduceat(np.isfinite(numbers), _POSE_BLOCKS, axis=1) & tracked[:, None]  # (S, 4)
    segments = []
    for (name, fit), is_tracked, v, (origin, rot, quaternion, rms) in zip(
        fits.items(), tracked.tolist(), numbers.tolist(), shown.tolist()
    ):
        segments.append(
            {
                "name": name,
                "tracked": is_tracked,
                "origin_mm": v[0:3] if origin else None,
                "R": [v[3:6], v[6:9], v[9:12]] if rot else None,
                "quaternion_wxyz": v[12:16] if quaternion else None,
                "residual_mm": v[16] if rms else None,
                "markers_used": int(fit.markers_used[row]),
            }
        )
    angles = kinematics.angles_deg
    return [
        POSE,
        _dump(
            {
                "frame": frame_set.frame,
                "run": frame_set.run,
                "trigger_index": frame_set.index,
                "t_board_us": frame_set.t_board_us,
                "t_trigger_ns": frame_set.t_trigger_ns,
                "t_complete_ns": frame_set.t_complete_ns,
                "t_publish_ns": t_publish_ns,
                "skew_ns": frame_set.skew_ns,
                "mode": mode,
                "recording": recording,
                "cameras": {
                    cid: {
                        "present": cid in present,
                        "dropped": stats[cid].dropped,
                        "out_of_sync": stats[cid].out_of_sync,
                    }
                    for cid in frame_set.camera_ids
                },
                "segments": segments,
                "joint_angles_deg": dict(
                    zip(angles, _nums(np.array([a[row] for a in angles.values()]).reshape(-1, 3)))
                ),
            },
            finite=("segments", "joint_angles_deg"),
        ),
    ]


CONFIDENCE_DECIMALS = 3
"""A segment's confidence goes out rounded to this many decimals."""


def markers(frame_set: FrameSet, labelled: LabelledMarkers, *, t_publish_ns: int) -> list[bytes]:
    """The ``markers`` message: the identifier's ``LabelledMarkers`` of one frame set (``names``, ``positions_mm``
    (M, 3), ``point`` (M,), ``reidentified`` (M,), ``unlabelled`` (U,), ``markers``, the frame's
    :class:`~mocapd.daemon.stages.reconstruct.correspond.Markers3D`, ``source`` (M,), ``segments`` with their
    ``confidence`` (S,), and ``identification_age``). Each marker carries its residual (the mean distance from the
    point to its rays, mm), the cameras whose rays made it, flags: ``occluded`` (not seen), ``predicted`` (found
    from the tracker's prediction), ``reidentified`` (labelled again after one or more frames unseen), and how its
    label was obtained (``source``, :data:`~mocapd.daemon.stages.identify.tracking.SOURCES`; None when not seen);
    each segment its confidence; and, when an identification of the subject was answered in this frame set, how
    many frame sets after its question (null otherwise)."""
    xyz, residual, seen_by = _points(labelled.markers)
    predicted = (labelled.markers.predicted >= 0).tolist()
    out = []
    for name, i, again, source in zip(
        labelled.names, labelled.point.tolist(), labelled.reidentified.tolist(), labelled.source.tolist()
    ):
        if i < 0:
            out.append(
                {
                    "name": name,
                    "xyz_mm": None,
                    "residual_mm": None,
                    "cameras": [],
                    "flags": ["occluded"],
                    "source": None,
                }
            )
            continue
        flags = (["predicted"] if predicted[i] else []) + (["reidentified"] if again else [])
        out.append(
            {
                "name": name,
                "xyz_mm": xyz[i],
                "residual_mm": residual[i],
                "cameras": seen_by[i],
                "flags": flags,
                "source": source,
            }
        )
    unlabelled = [
        {"xyz_mm": xyz[i], "residual_mm": residual[i], "cameras": seen_by[i]}
        for i in np.asarray(labelled.unlabelled, dtype=int).tolist()
    ]
    confidence = np.round(labelled.confidence, CONFIDENCE_DECIMALS).tolist()
    return [
        MARKERS,
        _dump(
            {
                "frame": frame_set.frame,
                "trigger_index": frame_set.index,
                "t_trigger_ns": frame_set.t_trigger_ns,
                "t_publish_ns": t_publish_ns,
                "labelled": out,
                "unlabelled": unlabelled,
                "confidence": dict(zip(labelled.segments, confidence)),
                "identification_age": labelled.identification_age,
            },
            finite=("labelled", "unlabelled"),
        ),
    ]


@dataclasses.dataclass(frozen=True)
class Latency:
    """Frames-complete → publish latency over the last status period, ms (None before the first frame)."""

    p50: float | None = None
    p99: float | None = None
    max: float | None = None


@dataclasses.dataclass(frozen=True)
class NodeReport:
    """One camera node as the central daemon sees it (``status``'s ``nodes``, docs/nodes.md)."""

    connected: bool
    """Admitted, and not silent."""
    cameras: Mapping[str, str]
    """Its cameras: the node's id (``node://NODE/ID``) → the central daemon's."""
    clock_offset_us: float | None
    """The node's clock minus the central daemon's, now, µs (None before its first exchange)."""
    clock_uncertainty_us: float | None
    """The bound on the offset's error the estimate states, µs."""
    clock_drift_ppm: float | None
    """How much faster the node's clock runs, ppm (0 until the exchanges span a second)."""
    clock_exchanges: int
    latency_p50_us: float | None
    """The link's latency (the node's send time, converted, to its arrival here) over its last frames, µs."""
    latency_p99_us: float | None
    queued: int
    """Frames in the node's queue at its last status, of ``queue_capacity``."""
    queue_capacity: int
    sent: int
    """Frames the node has sent (its count)."""
    dropped: int
    """Frames lost on the way: the node's queue full, and the central daemon's inbox full (``inbox_dropped``)."""
    inbox_dropped: int
    frames: int
    """Frames handed to the assembler."""
    unsynced: int
    """Frames that came before the node's clock was estimated, left out."""
    admissions: int
    refused: int


@dataclasses.dataclass(frozen=True)
class Status:
    """What the ``status`` message reports (about once a second). ``cameras``: the assembler's counters per
    camera, and ``lost`` the cameras that are not connected; ``stages``: per pipeline stage or sink, its counters
    (``dropped`` at least)."""

    mode: Mode
    recording: bool
    rate_hz: float
    frames: int
    cameras: Mapping[str, CameraSyncStats]
    stages: Mapping[str, Mapping[str, int]]
    lost: frozenset[str] = frozenset()
    latency_ms: Latency = Latency()
    trigger: TriggerStats | None = None
    """The trigger board's counters (``board.stats``), when there is one."""
    calibration: CalibrationProgress | None = None
    """The latest live calibration's progress or outcome (None when none has run since the daemon started)."""
    jobs: tuple[Job, ...] = ()
    """The running jobs and the latest finished ones, by id."""
    identification: IdentificationStatus | None = None
    """The subject's identification (None before the processing stage has answered)."""
    nodes: Mapping[str, NodeReport] = dataclasses.field(default_factory=dict)
    """The camera nodes, by name (none without ``[nodes]``)."""


def identification_body(i: IdentificationStatus) -> dict[str, Any]:
    """The ``status``'s ``identification``."""
    return {
        "identified": i.identified,
        "source": i.source,
        "acquisitions": i.acquisitions,
        "reacquisitions": i.reacquisitions,
        "segments_reacquired": i.segments_reacquired,
        "in_doubt": list(i.in_doubt),
        "swaps": {"detected": i.swaps_detected, "corrected": i.swaps_corrected, "dropped": i.swaps_dropped},
        "late": {"answers": i.late_answers, "longest_frame_sets": i.longest_late},
    }


def status_body(s: Status, *, t_publish_ns: int) -> dict[str, Any]:
    """The ``status`` message's object (also the ``status`` command's result)."""
    return {
        "t_publish_ns": t_publish_ns,
        "mode": s.mode,
        "recording": s.recording,
        "rate_hz": _num(s.rate_hz),
        "frames": s.frames,
        "cameras": {
            cid: {"connected": cid not in s.lost, **dataclasses.asdict(stats)} for cid, stats in s.cameras.items()
        },
        "stages": {name: dict(counters) for name, counters in s.stages.items()},
        "latency_ms": {k: None if v is None else _num(v) for k, v in dataclasses.asdict(s.latency_ms).items()},
        "trigger": None if s.trigger is None else dataclasses.asdict(s.trigger),
        "calibration": None if s.calibration is None else calibration_body(s.calibration),
        "jobs": [job_body(j) for j in s.jobs],
        "identification": None if s.identification is None else identification_body(s.identification),
        "nodes": {name: node_body(n) for name, n in s.nodes.items()},
    }


def node_body(n: NodeReport) -> dict[str, Any]:
    """A node of the ``status``'s ``nodes`` (its floats not finite as null)."""
    body = dataclasses.asdict(n)
    return body | {"cameras": dict(n.cameras)} | {k: _num(v) for k, v in body.items() if isinstance(v, float)}


def status(s: Status, *, t_publish_ns: int) -> list[bytes]:
    """The ``status`` message."""
    return [STATUS, _dump(status_body(s, t_publish_ns=t_publish_ns))]


@dataclasses.dataclass(frozen=True)
class Description:
    """What the ``description`` message describes: the marker set and the cameras, in frame-set order."""

    markerset: MarkerSet
    camera_ids: tuple[str, ...]


def description_body(d: Description) -> dict[str, Any]:
    """The ``description`` message's object (also the ``description`` command's result): the names a client
    needs to read the others (segments with their parents in the joint hierarchy, joints, markers, cameras, the
    order of the angles)."""
    ms = d.markerset
    parent = {j.distal: j.proximal for j in ms.joints.values()}
    return {
        "markerset": ms.name,
        "segments": [{"name": name, "parent": parent.get(name), "side": seg.side} for name, seg in ms.segments.items()],
        "joints": [{"name": name, "proximal": j.proximal, "distal": j.distal} for name, j in ms.joints.items()],
        "markers": list(ms.markers),
        "cameras": list(d.camera_ids),
        "angle_order": list(ANGLE_ORDER),
    }


def description(d: Description) -> list[bytes]:
    """The ``description`` message."""
    return [DESCRIPTION, _dump(description_body(d))]


@dataclasses.dataclass(frozen=True, eq=False)
class CameraCoverage:
    """One camera's share of a live calibration capture so far: ``samples`` (frames in which it saw the wand, its
    markers labelled), ``lframe`` (frames in which it saw as many centroids as the L-frame has markers) and
    ``cells`` ``(rows, columns)`` int, the labelled wand markers it saw in each cell of a grid over its image (row 0
    at the top, column 0 on the left)."""

    samples: int
    lframe: int
    cells: np.ndarray

    @property
    def coverage(self) -> float:
        """The fraction of the cells in which the camera saw a wand marker."""
        return float(np.mean(self.cells > 0)) if self.cells.size else 0.0


@dataclasses.dataclass(frozen=True)
class CalibrationProgress:
    """A live calibration (``calibrate-wand``): run number ``run`` (counted from 1 since the daemon started), its
    ``phase``, the ``seconds`` of capture asked for and the ``elapsed_s`` of it, the frame sets captured (``frames``),
    per camera its :class:`CameraCoverage`, and once over the ``result`` (``done``, a JSON object) or the ``error``
    (``failed``, a message naming the problem)."""

    run: int
    phase: Phase
    seconds: float
    elapsed_s: float
    frames: int
    cameras: Mapping[str, CameraCoverage]
    result: Mapping[str, Any] | None = None
    error: str | None = None
    method: Literal["wand"] = "wand"


def calibration_body(p: CalibrationProgress) -> dict[str, Any]:
    """The progress's object (the ``calibration`` message without its ``t_publish_ns``; the ``status``'s
    ``calibration``)."""
    rows, columns = next(iter(p.cameras.values())).cells.shape if p.cameras else (0, 0)
    return {
        "run": p.run,
        "method": p.method,
        "phase": p.phase,
        "seconds": _num(p.seconds),
        "elapsed_s": _num(p.elapsed_s),
        "seconds_left": _num(max(0.0, p.seconds - p.elapsed_s)) if p.phase == "capturing" else 0.0,
        "frames": p.frames,
        "grid": [columns, rows],
        "cameras": {
            cid: {
                "samples": c.samples,
                "lframe": c.lframe,
                "coverage": c.coverage,
                "cells": np.asarray(c.cells, dtype=int).tolist(),
            }
            for cid, c in p.cameras.items()
        },
        "result": None if p.result is None else dict(p.result),
        "error": p.error,
    }


def calibration(p: CalibrationProgress, *, t_publish_ns: int) -> list[bytes]:
    """The ``calibration`` message: a live calibration's progress (a few times a second while it captures, every
    second while it solves) and its outcome (once, when it is over)."""
    return [CALIBRATION, _dump({"t_publish_ns": t_publish_ns, **calibration_body(p)})]


@dataclasses.dataclass(frozen=True)
class Event:
    """An event marker (the ``event`` command's): its ``label``, its time ``t_ns`` on the daemon's clock
    (CLOCK_MONOTONIC, as ``t_trigger_ns``) and what sent it (``source``, None when not said)."""

    label: str
    t_ns: int
    source: str | None = None


def event(e: Event, *, t_publish_ns: int) -> list[bytes]:
    """The ``event`` message: an event marker, published once, when the daemon was told of it."""
    return [EVENT, _dump({"t_publish_ns": t_publish_ns, "label": e.label, "t_ns": e.t_ns, "source": e.source})]


@dataclasses.dataclass(frozen=True)
class Job:
    """A job of the control socket (:mod:`~mocapd.daemon.service.jobs`): number ``id`` (counted from 1 since the daemon
    started), ``kind`` (the command that started it), the ``args`` it runs with, when it started and when its
    timeout passes (``t_start_ns``, ``t_deadline_ns``: host ``CLOCK_MONOTONIC`` ns), its ``state``, and once it is
    over, when it ended (``t_end_ns``) and its ``result`` (``done``: a JSON value) or its ``error`` ``(code,
    message)``, ``code`` one of :data:`JOB_ERROR_CODES`."""

    id: int
    kind: str
    args: Mapping[str, Any]
    t_start_ns: int
    t_deadline_ns: int
    state: JobState = "running"
    t_end_ns: int | None = None
    result: Any = None
    error: tuple[str, str] | None = None


def job_body(j: Job) -> dict[str, Any]:
    """The job's object (the ``job`` command's ``job``, an item of the ``status``'s ``jobs``)."""
    return {
        "id": j.id,
        "kind": j.kind,
        "state": j.state,
        "args": dict(j.args),
        "t_start_ns": j.t_start_ns,
        "t_deadline_ns": j.t_deadline_ns,
        "t_end_ns": j.t_end_ns,
        "result": j.result,
        "error": None if j.error is None else {"code": j.error[0], "message": j.error[1]},
    }


# --- publishing: parser ---------------------------------------------------------------------------------------


def parse(frames: Sequence[bytes]) -> tuple[bytes, dict[str, Any]]:
    """A received PUB message → ``(topic, message)``. ProtocolError when it is not two frames, the topic is
    unknown, it is longer than :data:`MAX_MESSAGE_BYTES`, not a JSON object, of another major version, or
    lacks a key of its topic."""
    if len(frames) != 2:
        raise ProtocolError(f"a published message has 2 frames [topic, json], got {len(frames)}")
    topic, body = bytes(frames[0]), frames[1]
    if topic not in _REQUIRED:
        raise ProtocolError(f"unknown topic {topic[:40]!r} (expected one of {', '.join(t.decode() for t in TOPICS)})")
    message = _load(body, MAX_MESSAGE_BYTES, what=f"{topic.decode()} message")
    check_version(message, what=f"{topic.decode()} message")
    missing = [k for k in _REQUIRED[topic] if k not in message]
    if missing:
        raise ProtocolError(f"{topic.decode()} message lacks {', '.join(missing)}")
    return topic, message


def check_version(message: Mapping[str, Any], *, what: str) -> None:
    """ProtocolError unless ``message`` has a ``schema_version`` of our major version."""
    version = message.get("schema_version")
    if not isinstance(version, str) or version.split(".")[0] != SCHEMA_VERSION.split(".")[0]:
        raise ProtocolError(f"{what}: schema_version {version!r} is not compatible with {SCHEMA_VERSION}")


def _not_json(constant: str) -> None:
    raise ValueError(f"{constant} is not JSON (a number that is not finite is sent as null)")


_DIGITS_AS_ZERO = bytes.maketrans(b"123456789", b"000000000")
_LONG_DIGITS = b"0" * 19
"""A run of digits (every digit made a ``0`` by :data:`_DIGITS_AS_ZERO`) that may be an integer beyond 64 bits,
which orjson would read as the nearest float; the messages mocapd writes have none (their floats have at most 17
digits). Found by ``bytes.translate`` and ``bytes.find`` in a quarter to a half of orjson's time for the text (a
regular expression took several times orjson's)."""


def _load(body: bytes, max_bytes: int, *, what: str) -> dict[str, Any]:
    """The JSON object ``body``, as :mod:`json` parses it: by orjson (a quarter of :mod:`json`'s time for a
    ``markers`` message), and by :mod:`json` itself where orjson refuses the text or could read an integer
    otherwise (:data:`_LONG_DIGITS`). Its verdict stands: it accepts a lone surrogate, keeps an integer of any
    size exact, and names where a text that is not JSON fails."""
    if len(body) > max_bytes:
        raise ProtocolError(f"{what} is {len(body)} bytes, more than {max_bytes}")
    if bytes(body).translate(_DIGITS_AS_ZERO).find(_LONG_DIGITS) >= 0:
        value = _load_slowly(body, what=what)
    else:
        try:
            value = orjson.loads(body)
        except orjson.JSONDecodeError:
            value = _load_slowly(body, what=what)
    if not isinstance(value, dict):
        raise ProtocolError(f"{what} is not a JSON object, but {type(value).__name__}")
    return value


def _load_slowly(body: bytes, *, what: str) -> Any:
    try:
        return json.loads(bytes(body).decode("utf-8"), parse_constant=_not_json)
    except UnicodeDecodeError as e:
        raise ProtocolError(f"{what} is not UTF-8 ({e.reason} at byte {e.start})") from e
    except json.JSONDecodeError as e:
        raise ProtocolError(
            f"{what} is not valid JSON: {e.msg} at character {e.pos}"
            + (" (truncated?)" if e.pos >= len(body) - 1 else "")
        ) from e
    except (ValueError, RecursionError) as e:  # NaN, an integer of more than 4300 digits, deep nesting
        raise ProtocolError(f"{what} is not valid JSON: {str(e)[:200]}") from e


# --- control ----------------------------------------------------------------------------------------------------

ERROR_CODES = (
    "too-large",
    "bad-json",
    "bad-request",
    "unknown-command",
    "unauthorized",
    "bad-args",
    "not-available",
    "failed",
    "internal",
)
"""The ``error.code`` of a failed reply (docs/protocol.md, "Errors")."""


class RequestError(ProtocolError):
    """A control request that cannot be carried out; :attr:`code` is one of :data:`ERROR_CODES`."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


@dataclasses.dataclass(frozen=True)
class Request:
    cmd: str
    args: dict[str, Any]
    token: str | None = None
    """The control token, which commands that act on the daemon need (None: none given)."""


@dataclasses.dataclass(frozen=True)
class Reply:
    """A control reply: ``ok`` and a ``result``, or ``code`` and ``message`` of the error."""

    ok: bool
    result: Any = None
    code: str | None = None
    message: str | None = None


def request(cmd: str, args: Mapping[str, Any] | None = None, *, token: str | None = None) -> bytes:
    """A control request (what ``mocapctl`` sends), with the control ``token`` if given."""
    return _dump({"cmd": cmd, "args": dict(args or {}), **({} if token is None else {"token": token})})


MAX_REQUEST_DEPTH = 16
"""A request's JSON nests arrays and objects at most this deep (``{"cmd": ..., "args": {...}}`` is 2)."""


def json_depth(value: Any) -> int:
    """How deep the lists and dicts of parsed JSON ``value`` nest (0 for a scalar), without recursion."""
    depth, level = 0, [(value, 1)]
    while level:
        item, d = level.pop()
        children = item.values() if isinstance(item, dict) else item if isinstance(item, list) else None
        if children is not None:
            depth = max(depth, d)
            level.extend((c, d + 1) for c in children)
    return depth


def parse_request(body: bytes, *, max_bytes: int) -> Request:
    """A control request → :class:`Request`; :class:`RequestError` (``too-large``, ``bad-json``,
    ``bad-request``) when it is not ``{"cmd": str, "args": object, "token": str}``, or nests deeper than
    :data:`MAX_REQUEST_DEPTH`. A missing ``args`` is ``{}``, a missing ``token`` None (whether the command needs it is
    the server's to say); ``schema_version`` is optional in requests, and checked when present."""
    if len(body) > max_bytes:
        raise RequestError("too-large", f"request is {len(body)} bytes, more than {max_bytes}")
    try:
        message = _load(body, max_bytes, what="request")
    except ProtocolError as e:
        if isinstance(e.__cause__, RecursionError):
            raise RequestError(
                "bad-json",
                f"request nests arrays and objects deeper than {MAX_REQUEST_DEPTH} (deeper than the parser goes)",
            ) from e
        raise RequestError("bad-json", str(e)) from e
    depth = json_depth(message)
    if depth > MAX_REQUEST_DEPTH:
        raise RequestError("bad-json", f"request nests arrays and objects {depth} deep, more than {MAX_REQUEST_DEPTH}")
    if "schema_version" in message:
        try:
            check_version(message, what="request")
        except ProtocolError as e:
            raise RequestError("bad-request", str(e)) from e
    cmd, args, token = message.get("cmd"), message.get("args", {}), message.get("token")
    unknown = sorted(set(message) - {"cmd", "args", "token", "schema_version"})
    if not isinstance(cmd, str) or not cmd:
        raise RequestError("bad-request", 'request has no "cmd" string')
    if not isinstance(args, dict):
        raise RequestError("bad-request", f'"args" must be an object, got {type(args).__name__}')
    if token is not None and not isinstance(token, str):
        raise RequestError("bad-request", f'"token" must be a string, got {type(token).__name__}')
    if unknown:
        raise RequestError("bad-request", f"request has unknown keys: {', '.join(unknown)[:200]}")
    return Request(cmd, args, token)


def reply_ok(result: Any = None) -> bytes:
    return _dump({"ok": True, "result": result})


def reply_error(code: str, message: str) -> bytes:
    if code not in ERROR_CODES:
        raise ValueError(f"unknown error code {code!r}")
    return _dump({"ok": False, "error": {"code": code, "message": message}})


def parse_reply(body: bytes) -> Reply:
    """A control reply → :class:`Reply`; ProtocolError when it is malformed."""
    message = _load(body, MAX_MESSAGE_BYTES, what="reply")
    check_version(message, what="reply")
    ok = message.get("ok")
    if ok is True:
        return Reply(True, message.get("result"))
    error = message.get("error")
    if (
        ok is not False
        or not isinstance(error, dict)
        or not isinstance(error.get("code"), str)
        or not isinstance(error.get("message"), str)
    ):
        raise ProtocolError('reply is neither {"ok": true, "result": ...} nor {"ok": false, "error": {...}}')
    return Reply(False, code=error["code"], message=error["message"])


def of_result(
    result: Result, counters: Mapping[str, CameraSyncStats], *, mode: Mode, recording: bool
) -> Iterator[list[bytes]]:
    """The messages of ``result``, ready to publish, each made when the one before has been taken (so that the
    ``pose`` can go out before the ``markers`` are made): ``pose`` (with the per-camera ``counters``; once there is
    a subject) and ``markers``, stamped with the time they are made."""
    fs = result.frame_set
    if result.kinematics is not None:
        yield pose(fs, result.kinematics, counters, t_publish_ns=time.monotonic_ns(), mode=mode, recording=recording)
    yield markers(fs, result.labelled, t_publish_ns=time.monotonic_ns())
