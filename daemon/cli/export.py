"""mocapd export SESSION --c3d OUT.c3d --trc OUT.trc --csv OUT.csv: a recorded session's published results as
files other tools read (docs/recording.md, "Export").

The results are the pose and markers messages recorded with each frame set, exactly as published. One row per
frame set from the first recorded to the last; a frame set that was not recorded (dropped, or lost to damage) is a
row of gaps. The first frame is the first set's frame + 1 (C3D and TRC count frames from 1); the frame rate is the
manifest's rate_hz.

- C3D: the labelled markers; per segment its origin <segment>_O and the ends of its unit axes scaled to AXIS_MM
  (100 mm), <segment>_X, _Y, _Z (O + AXIS_MM · i'...), all mm; the joint angles as points <joint>_angles (flexion,
  adduction, rotation, degrees) listed in POINT:ANGLES. Gaps: residual −1 and coordinates 0, as the C3D format says.
  The event markers recorded (the ``event`` command's) as the C3D's events (EVENT:LABELS, EVENT:TIMES).
- TRC: the labelled markers (mm), for OpenSim. Gaps are nan, as OpenSim writes them: its reader drops trailing empty
  fields, so a row ending in a gap written empty has too few columns for it.
- CSV: the poses, one row per frame: frame, time_s, then per segment tracked, the origin, the quaternion [w, x, y, z]
  of R.T and the residual, then per joint the three angles. Gaps are empty fields.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import logging
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mocapd.daemon.core.errors import ProtocolError, SessionError, TrialError
from mocapd.daemon.io.record.records import FrameSetRecord
from mocapd.daemon.io.record.session import DATA, SessionReader
from mocapd.daemon.io.trials import Trial, write_trial
from mocapd.daemon.wire import messages

log = logging.getLogger(__name__)

AXIS_MM = 100.0
"""Segment axes are exported as points this far from the origin along each LCS axis."""


@dataclasses.dataclass(frozen=True, eq=False)
class Results:
    """The published results of a session, F rows (one per frame set from the first to the last recorded; NaN,
    or False, in rows of sets not recorded)."""

    frames: np.ndarray
    """(F,) the sets' ``frame`` numbers (consecutive)."""
    rate_hz: float
    marker_names: tuple[str, ...]
    markers_mm: np.ndarray
    """(F, M, 3) labelled markers, mm."""
    segments: tuple[str, ...]
    tracked: np.ndarray
    """(F, S) bool."""
    origin_mm: np.ndarray
    """(F, S, 3)."""
    R: np.ndarray
    """(F, S, 3, 3) GCS → LCS: its rows are the segment's unit axes i', j', k' in the GCS."""
    quaternion_wxyz: np.ndarray
    """(F, S, 4) of ``R.T``."""
    residual_mm: np.ndarray
    """(F, S)."""
    joints: tuple[str, ...]
    angles_deg: np.ndarray
    """(F, J, 3) flexion, adduction, rotation."""
    recorded: int
    """Frame sets with results in the session."""
    events: tuple[tuple[str, float], ...] = ()
    """The event markers recorded: label and time, s, on the C3D's clock (frame n at (n − 1) / rate)."""

    @property
    def first_frame(self) -> int:
        """The first row's frame number as C3D and TRC count (from 1)."""
        return int(self.frames[0]) + 1 if len(self.frames) else 1


def _names(seen: dict[str, None], names: Iterable[str]) -> None:
    for name in names:
        seen.setdefault(name, None)


def _values(value: Any, shape: tuple[int, ...]) -> np.ndarray:
    """A JSON number array (None for NaN, a null for all-NaN) as float64 of ``shape``."""
    if value is None:
        return np.full(shape, np.nan)
    return np.array(value, dtype=float).reshape(shape)


def _messages(reader: SessionReader) -> list[tuple[int, int, dict, dict]]:
    """``(frame, t_trigger_ns, pose, markers)`` per recorded frame set with results (an empty dict where one is
    missing)."""
    out = []
    for record in reader.records():
        if not isinstance(record, FrameSetRecord) or not record.published:
            continue
        frame = record.frame_set.frame
        got: dict[bytes, dict] = {}
        for message in record.published:
            try:
                topic, body = messages.parse(message)
            except ProtocolError as e:
                raise SessionError(
                    f"{reader.directory / DATA}: frame set {frame}: a recorded message is not valid: {e}"
                ) from e
            got[topic] = body
        out.append((frame, record.frame_set.t_trigger_ns, got.get(messages.POSE, {}), got.get(messages.MARKERS, {})))
    return out


def read_results(reader: SessionReader) -> Results:
    """The results of the session that ``reader`` opens. SessionError when it holds none, when no marker was
    labelled in it (its unlabelled points have no identity from frame to frame, so no trajectory to export), or
    when a recorded message is malformed."""
    rows = _messages(reader)
    if not rows:
        raise SessionError(f"{reader.directory}: no published results were recorded (nothing to export)")
    markers: dict[str, None] = {}
    segments: dict[str, None] = {}
    joints: dict[str, None] = {}
    for _, _, pose, mk in rows:
        _names(markers, (m["name"] for m in mk.get("labelled", ())))
        _names(segments, (s["name"] for s in pose.get("segments", ())))
        _names(joints, pose.get("joint_angles_deg", {}))
    first, t_first_ns = min((f, t) for f, t, _, _ in rows)
    frames = np.arange(first, max(f for f, _, _, _ in rows) + 1)
    F, M, S, J = len(frames), len(markers), len(segments), len(joints)
    m_at = {n: i for i, n in enumerate(markers)}
    s_at = {n: i for i, n in enumerate(segments)}
    j_at = {n: i for i, n in enumerate(joints)}
    xyz, tracked = np.full((F, M, 3), np.nan), np.zeros((F, S), bool)
    origin, R, quat = np.full((F, S, 3), np.nan), np.full((F, S, 3, 3), np.nan), np.full((F, S, 4), np.nan)
    residual, angles = np.full((F, S), np.nan), np.full((F, J, 3), np.nan)
    for frame, _, pose, mk in rows:
        row = frame - first
        for m in mk.get("labelled", ()):
            xyz[row, m_at[m["name"]]] = _values(m["xyz_mm"], (3,))
        for s in pose.get("segments", ()):
            i = s_at[s["name"]]
            tracked[row, i] = bool(s["tracked"])
            origin[row, i] = _values(s["origin_mm"], (3,))
            R[row, i] = _values(s["R"], (3, 3))
            quat[row, i] = _values(s["quaternion_wxyz"], (4,))
            residual[row, i] = _values(s["residual_mm"], ())
        for name, values in pose.get("joint_angles_deg", {}).items():
            angles[row, j_at[name]] = _values(values, (3,))
    if not np.isfinite(xyz).any():
        unlabelled = sum(len(mk.get("unlabelled", ())) for _, _, _, mk in rows)
        raise SessionError(
            f"{reader.directory}: no marker was labelled in its {len(rows)} frame sets with results "
            f"({unlabelled} unlabelled points): nothing to export"
        )
    return Results(
        frames,
        reader.manifest.rate_hz,
        tuple(markers),
        xyz,
        tuple(segments),
        tracked,
        origin,
        R,
        quat,
        residual,
        tuple(joints),
        angles,
        len(rows),
        tuple((e.label, first / reader.manifest.rate_hz + (e.t_ns - t_first_ns) / 1e9) for e in reader.events()),
    )


def segment_points(r: Results) -> tuple[list[str], np.ndarray]:
    """Per segment the labels ``<segment>_O``, ``_X``, ``_Y``, ``_Z`` and their points ``(F, 4 S, 3)`` mm."""
    labels = [f"{s}_{p}" for s in r.segments for p in "OXYZ"]
    points = np.concatenate([r.origin_mm[:, :, None], r.origin_mm[:, :, None] + AXIS_MM * r.R], axis=2)
    return labels, points.reshape(len(r.frames), 4 * len(r.segments), 3)


def _trial(r: Results, labels: Sequence[str], points: np.ndarray, source: Path) -> Trial:
    return Trial(tuple(labels), points, r.rate_hz, r.first_frame, str(source))


def write_c3d(r: Results, path: str | Path, *, source: Path) -> None:
    seg_labels, seg_points = segment_points(r)
    trial = _trial(r, [*r.marker_names, *seg_labels], np.concatenate([r.markers_mm, seg_points], axis=1), source)
    angles = {f"{j}_angles": r.angles_deg[:, i] for i, j in enumerate(r.joints)}
    write_trial(trial, path, angles=angles, events=r.events)


def write_trc(r: Results, path: str | Path, *, source: Path) -> None:
    write_trial(_trial(r, r.marker_names, r.markers_mm, source), path)


def csv_columns(r: Results) -> list[str]:
    cols = ["frame", "time_s"]
    for s in r.segments:
        cols += [
            f"{s}_tracked",
            f"{s}_x_mm",
            f"{s}_y_mm",
            f"{s}_z_mm",
            f"{s}_qw",
            f"{s}_qx",
            f"{s}_qy",
            f"{s}_qz",
            f"{s}_residual_mm",
        ]
    for j in r.joints:
        cols += [f"{j}_{a}_deg" for a in messages.ANGLE_ORDER]
    return cols


def write_csv(r: Results, path: str | Path) -> None:
    """The poses, :func:`csv_columns`; empty fields for gaps."""
    F = len(r.frames)
    numbers = np.concatenate([r.origin_mm, r.quaternion_wxyz, r.residual_mm[:, :, None]], axis=2)  # (F, S, 8)
    times = (r.frames - r.frames[0]) / r.rate_hz
    try:
        with open(path, "w", newline="", encoding="utf-8") as f:
            out = csv.writer(f)
            out.writerow(csv_columns(r))
            for k in range(F):
                row: list[Any] = [int(r.frames[k]), f"{times[k]:.6f}"]
                for i in range(len(r.segments)):
                    row += [int(r.tracked[k, i]), *(_field(v) for v in numbers[k, i])]
                row += [_field(v) for v in r.angles_deg[k].ravel()]
                out.writerow(row)
    except OSError as e:
        raise TrialError(f"{path}: cannot write the CSV file: {e.strerror}") from e


def _field(v: float) -> str:
    return "" if np.isnan(v) else repr(float(v))


def run(args: argparse.Namespace) -> int:
    export(args.session, c3d=args.c3d, trc=args.trc, csv=args.csv)
    return 0


def export(
    session: str | Path, *, c3d: str | Path | None = None, trc: str | Path | None = None, csv: str | Path | None = None
) -> None:
    """Write the results of the session at ``session`` to the files named, and say what they hold."""
    if not (c3d or trc or csv):
        raise SessionError("export: name at least one output: --c3d, --trc or --csv")
    reader = SessionReader(session)
    results = read_results(reader)
    source = Path(session)
    for path, write in (
        (c3d, lambda p: write_c3d(results, p, source=source)),
        (trc, lambda p: write_trc(results, p, source=source)),
        (csv, lambda p: write_csv(results, p)),
    ):
        if path:
            write(path)
            print(f"wrote {path}")
    seen = np.isfinite(results.markers_mm).all(axis=2)
    print(
        f"{source}: {len(results.frames)} frames ({results.first_frame}-{results.first_frame + len(results.frames) - 1}"
        f" @ {results.rate_hz:g} Hz), {results.recorded} with results; {len(results.marker_names)} markers "
        f"({100 * seen.mean() if seen.size else 0:.0f} % seen), {len(results.segments)} segments, "
        f"{len(results.joints)} joints"
    )
    print(reader.report())


def register(commands: argparse._SubParsersAction) -> None:
    p = commands.add_parser(
        "export",
        help="a recorded session's markers, poses and angles to C3D, TRC or CSV",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("session", help="the session directory")
    p.add_argument("--c3d", help="write markers, segment origins and axes, and joint angles to this C3D file")
    p.add_argument("--trc", help="write the markers to this TRC file (OpenSim)")
    p.add_argument("--csv", help="write the poses and joint angles to this CSV file")
    p.set_defaults(func=run)
