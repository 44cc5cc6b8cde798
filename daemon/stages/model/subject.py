"""Static (standing) calibration of a subject, and the subject file.

In the static trial, anatomical and tracking markers are captured together. Each segment's LCS is built from its
anatomical landmarks, and every marker the segment carries (landmarks, tracking markers, others) is stored in LCS
coordinates, ``p' = R (p − O)``. In dynamic trials the segment's pose then comes from its tracking markers alone
(:mod:`.pose`).

The LCS coordinates are averaged over the static frames, frame by frame in the segment's own LCS. For a subject
standing still this equals averaging the landmarks first; unlike that, it stays right when the frames chosen are
not perfectly still (a frame range of a walking trial, say).

The subject file is TOML (format in ``docs/subject.md``)::

    markerset = "bmc-cortex"
    static = "walk1.trc, frames 1-30"
    static_frames = 30
    [neutral_deg]
    r_ankle = [-71.2, 3.1, 5.0]          # joint angles in the static pose (flexion, adduction, rotation)
    [segments.r_thigh]
    tracking = ["RGTR", "RLK", "RMK"]
    [segments.r_thigh.markers_mm]        # LCS coordinates, mm
    RGTR = [60.1, -12.3, -85.0]
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Mapping

import numpy as np

from mocapd.daemon.core import config
from mocapd.daemon.core.errors import CalibrationError, ConfigError

from .angles import all_joint_angles_deg
from .markerset import MarkerSet, dotted_names
from .rigid import COLLINEAR_MM


@dataclasses.dataclass(frozen=True)
class SegmentCalibration:
    tracking: tuple[str, ...]
    """The tracking markers that were seen in the static trial, in marker-set order."""
    markers_mm: Mapping[str, tuple[float, float, float]]
    """LCS coordinates (mm) of every marker of the segment that the static trial saw."""

    def reference(self) -> np.ndarray:
        """``(N, 3)`` mm, the tracking markers' LCS coordinates, in :attr:`tracking` order."""
        return np.array([self.markers_mm[n] for n in self.tracking], dtype=float)


@dataclasses.dataclass(frozen=True)
class Subject:
    markerset: str
    segments: Mapping[str, SegmentCalibration]
    neutral_deg: Mapping[str, tuple[float, float, float]]
    """Each joint's angles in the static pose (degrees): subtract them for angles relative to standing."""
    static: str = ""
    """Where the static frames came from (provenance)."""
    static_frames: int = config.setting(1, ge=1)

    def check(self, markerset: MarkerSet, source: str) -> None:
        """Raise :class:`ConfigError` unless the segments here are those of ``markerset`` and every marker named
        here is one of its markers."""
        absent = [s for s in markerset.segments if s not in self.segments]
        if absent:
            raise ConfigError(
                f"{source}: segments: no calibration for segment {absent[0]!r} of marker set {markerset.name!r}"
            )
        for seg, cal in self.segments.items():
            if seg not in markerset.segments:
                raise ConfigError(f"{source}: segments.{seg}: not a segment of marker set {markerset.name!r}")
            for marker in (*cal.tracking, *cal.markers_mm):
                if marker not in markerset.markers:
                    raise ConfigError(
                        f"{source}: segments.{seg}: marker {marker!r} is not in marker set {markerset.name!r}"
                    )
            missing = [m for m in cal.tracking if m not in cal.markers_mm]
            if missing:
                raise ConfigError(
                    f"{source}: segments.{seg}.markers_mm: no coordinates for tracking marker {missing[0]!r}"
                )


def calibrate(markerset: MarkerSet, positions: np.ndarray, *, static: str = "") -> Subject:
    """Static calibration from ``positions`` ``(F, M, 3)`` mm (GCS, marker-set order) of the standing frames.

    Raises :class:`CalibrationError` naming the segment when its landmarks are never all seen, or when fewer than
    three non-collinear tracking markers were seen.
    """
    poses = markerset.build(positions)
    segments = {}
    for name in markerset.segments:
        pose = poses[name]
        if not pose.valid.any():
            lacking = [
                m
                for m in markerset.segments[name].landmarks.values()
                if np.isnan(positions[:, markerset.index(m)]).all()
            ]
            raise CalibrationError(
                f"static calibration: segment {name}: its landmarks are never all seen "
                f"together in the {len(positions)} static frames"
                + (f" (never seen: {', '.join(lacking)})" if lacking else "")
            )
        carried = markerset.segment_markers(name)
        local = pose.to_lcs(positions[:, [markerset.index(m) for m in carried]])  # (F, n, 3)
        seen = np.isfinite(local).all(axis=2)
        counts = seen.sum(axis=0)
        sums = np.where(seen[..., None], local, 0.0).sum(axis=0)
        mean = {m: tuple(float(v) for v in sums[i] / counts[i]) for i, m in enumerate(carried) if counts[i]}
        tracking = tuple(m for m in markerset.segments[name].tracking if m in mean)
        if len(tracking) < 3:
            raise CalibrationError(
                f"static calibration: segment {name}: only {len(tracking)} of its tracking "
                f"markers ({', '.join(markerset.segments[name].tracking)}) were seen"
            )
        ref = np.array([mean[m] for m in tracking])
        centred = ref - ref.mean(axis=0)
        off_line = float(np.sqrt(np.linalg.eigvalsh(centred.T @ centred)[:2].sum() / len(ref)))
        if off_line < COLLINEAR_MM:
            raise CalibrationError(
                f"static calibration: segment {name}: the tracking markers "
                f"{', '.join(tracking)} are collinear ({off_line:.2f} mm off their line)"
            )
        segments[name] = SegmentCalibration(tracking, mean)
    angles = all_joint_angles_deg(markerset, poses)
    neutral = {}
    for joint, values in angles.items():
        ok = np.isfinite(values).all(axis=1)
        neutral[joint] = tuple(float(v) for v in values[ok].mean(axis=0)) if ok.any() else (0.0, 0.0, 0.0)
    return Subject(markerset.name, segments, neutral, static, len(positions))


def dumps_subject(subject: Subject) -> str:
    """``subject`` as the TOML of a subject file (positions to 1 µm)."""
    lines = [
        "# mocapd subject file: static calibration (docs/subject.md). LCS coordinates in mm, angles in degrees.",
        f"markerset = {config.toml_value(subject.markerset)}",
        f"static = {config.toml_value(subject.static)}",
        f"static_frames = {subject.static_frames}",
        "",
        "[neutral_deg]",
    ]
    key = config.toml_key  # names are data: R.ASIS is one key, not a path
    lines += [f"{key(j)} = {config.toml_value([round(v, 4) + 0.0 for v in a])}" for j, a in subject.neutral_deg.items()]
    for seg, cal in subject.segments.items():
        lines += [
            "",
            f"[segments.{key(seg)}]",
            f"tracking = {config.toml_value(cal.tracking)}",
            f"[segments.{key(seg)}.markers_mm]",
        ]
        lines += [f"{key(m)} = {config.toml_value([round(v, 3) + 0.0 for v in p])}" for m, p in cal.markers_mm.items()]
    return "\n".join(lines) + "\n"


def save_subject(subject: Subject, path: str | Path) -> None:
    """Write ``subject`` to a subject file (:func:`dumps_subject`)."""
    try:
        Path(path).write_text(dumps_subject(subject), encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{path}: cannot write subject file: {e.strerror}") from e


def load_subject(path: str | Path, markerset: MarkerSet) -> Subject:
    """Read a subject file and check it against ``markerset``."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e.strerror}") from e
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from e
    return loads_subject(text, markerset, source=str(path))


def loads_subject(text: str, markerset: MarkerSet, *, source: str) -> Subject:
    """:func:`load_subject` from the file's text (``source`` names it in errors). Marker names written as bare
    dotted keys (``R.ASIS = [...]``, as subject files before names were quoted had them) are read as one name."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML: {e}") from e
    for cal in (data.get("segments") or {}).values() if isinstance(data.get("segments"), dict) else ():
        if isinstance(cal, dict) and isinstance(cal.get("markers_mm"), dict):
            cal["markers_mm"] = dotted_names(cal["markers_mm"], leaf=lambda v: False)
    if isinstance(data.get("neutral_deg"), dict):
        data["neutral_deg"] = dotted_names(data["neutral_deg"], leaf=lambda v: False)
    return _checked(config.from_dict(Subject, data, source=source), markerset, source)


def _checked(subject: Subject, markerset: MarkerSet, source: str) -> Subject:
    if subject.markerset != markerset.name:
        raise ConfigError(
            f"{source}: markerset: the subject was calibrated with {subject.markerset!r}, not {markerset.name!r}"
        )
    subject.check(markerset, source)
    return subject
