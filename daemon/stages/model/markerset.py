"""Marker sets: which markers exist, what other conventions call them, and how they make segments and joints.

A marker set is a TOML file (format in ``docs/markersets.md``). Two are bundled as package data,
``lower-extremity`` (the seed's names) and ``bmc-cortex`` (the Cortex names of the BMC walking trials). A marker
set's markers are the model's marker order: :meth:`MarkerSet.positions` turns a :class:`~mocapd.daemon.io.trials.Trial`
into an
``(F, M, 3)`` array in that order, whatever the file called them.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import logging
import re
import tomllib
from pathlib import Path
from typing import Literal, Mapping, Protocol

import numpy as np

from mocapd.daemon.core import config
from mocapd.daemon.core.errors import ConfigError

from . import segments
from .geometry import rigid_matches
from .rigid import COLLINEAR_MM, Pose
from .segments import ROLES

log = logging.getLogger(__name__)


class Trajectories(Protocol):
    """Named marker trajectories, as a :class:`~mocapd.daemon.io.trials.Trial` holds them."""

    labels: tuple[str, ...]
    markers: np.ndarray
    """``(F, M, 3)`` mm, NaN for gaps."""
    source: str

    @property
    def n_frames(self) -> int: ...


def axis_map(spec: tuple[str, str, str] | list[str]) -> np.ndarray:
    """``(3, 3)`` signed permutation taking file coordinates to GCS coordinates.

    ``spec[i]`` names the file axis (``X``, ``Y`` or ``Z``, optionally with a sign) that becomes GCS axis i. The
    result may be a reflection (determinant −1), for files stored mirrored.
    """
    if len(spec) != 3:
        raise ValueError(f"an axis map names 3 axes, got {list(spec)}")
    matrix = np.zeros((3, 3))
    for row, name in enumerate(spec):
        m = re.fullmatch(r"([+-]?)([XYZxyz])", str(name).strip())
        if not m:
            raise ValueError(f"axis {name!r} is not one of X, Y, Z, -X, -Y, -Z")
        matrix[row, "XYZ".index(m.group(2).upper())] = -1.0 if m.group(1) == "-" else 1.0
    if not np.allclose(np.abs(matrix).sum(axis=0), 1):
        raise ValueError(f"axis map {list(spec)} must use each of X, Y and Z once")
    return matrix


Builder = Literal["pelvis", "thigh", "shank", "foot"]
JOINT_KIND = {"thigh": "hip", "shank": "knee", "foot": "ankle"}
"""A joint's kind follows from its distal segment's builder; the kind fixes the sign conventions (angles.py)."""
CONFUSABLE_MM = min(config.LabellingConfig().cluster_mm, config.TrackingConfig().rigid_mm)
"""Two rigid clusters whose nominal geometries fit each other within this (every inter-marker distance, and every
marker placed by the rigid motion of three) cannot be told apart by their geometry in any stage of the
identification: it is the tightest tolerance the identification holds a cluster's geometry to (the static
labelling's ``cluster_mm``, the tracker's ``rigid_mm``, at their defaults; the acquisition's ``TOL_MM``, 12 mm, is
looser), so within it each cluster fits the other's points as well as its own in every stage. Clusters further
apart than this but within ``TOL_MM`` (the bundled ``lower-extremity`` thigh and shank plates, 10.7 mm) are told
apart by the static labelling's distances, and then by the joints."""


@dataclasses.dataclass(frozen=True)
class MarkerDef:
    description: str = ""
    aliases: tuple[str, ...] = ()
    """Names other conventions give this marker; a trial label matches the name or any alias."""
    position_mm: tuple[float, float, float] | None = None
    """Nominal position in the LCS of the segment it tracks (rigid clusters), mm; optional."""


@dataclasses.dataclass(frozen=True)
class SegmentDef:
    builder: Builder
    landmarks: Mapping[str, str]
    """Builder role → marker name (roles in ``segments.ROLES``)."""
    tracking: tuple[str, ...]
    """The markers whose rigid fit gives the segment's pose in dynamic trials (three or more, not collinear)."""
    side: Literal["right", "left"] | None = None
    markers: tuple[str, ...] = ()
    """Other markers carried by the segment: their LCS coordinates are stored in the subject too."""


@dataclasses.dataclass(frozen=True)
class JointDef:
    proximal: str
    distal: str


@dataclasses.dataclass(frozen=True)
class MarkerSet:
    name: str
    markers: Mapping[str, MarkerDef]
    segments: Mapping[str, SegmentDef]
    joints: Mapping[str, JointDef]
    description: str = ""
    lab_axes: tuple[str, str, str] = ("X", "Y", "Z")
    """How trial files for this set map to the GCS: GCS X, Y, Z are these file axes (see :func:`axis_map`)."""

    @property
    def names(self) -> tuple[str, ...]:
        """The marker names, in the model's marker order."""
        return tuple(self.markers)

    def index(self, name: str) -> int:
        return self.names.index(name)

    @property
    def axes(self) -> np.ndarray:
        """``(3, 3)`` file → GCS matrix of :attr:`lab_axes`."""
        return axis_map(self.lab_axes)

    def segment_markers(self, segment: str) -> tuple[str, ...]:
        """Every marker whose LCS coordinates the subject stores for ``segment``: landmarks, tracking, others."""
        seg = self.segments[segment]
        return tuple(dict.fromkeys((*seg.landmarks.values(), *seg.tracking, *seg.markers)))

    def pelvis_of(self, thigh: str) -> str:
        """The pelvis a thigh hangs from (its hip joint's proximal segment)."""
        return next(j.proximal for j in self.joints.values() if j.distal == thigh)

    def order(self) -> tuple[str, ...]:
        """Segments in build order: pelvises before the thighs that need their hip centres."""
        return tuple(sorted(self.segments, key=lambda s: self.segments[s].builder != "pelvis"))

    def match(self, labels: tuple[str, ...] | list[str]) -> dict[str, int]:
        """Map marker names to indices of the trial ``labels`` that match them by name or alias. A Vicon subject
        prefix (``A22:LASI``) is ignored. Markers the trial lacks are left out."""
        bare = [lab.rsplit(":", 1)[-1].strip() for lab in labels]
        where = {}
        for name, marker in self.markers.items():
            for candidate in (name, *marker.aliases):
                if candidate in bare:
                    where[name] = bare.index(candidate)
                    break
        return where

    def positions(self, trial: Trajectories) -> np.ndarray:
        """``(F, M, 3)`` mm in the GCS: the trial's markers in this set's order, mapped by :attr:`lab_axes`, NaN for
        markers the trial lacks."""
        where = self.match(trial.labels)
        missing = [n for n in self.names if n not in where]
        if len(missing) == len(self.names):
            raise ConfigError(
                f"marker set {self.name!r} matches none of the markers of {trial.source or 'the trial'}"
                f" (it has {', '.join(trial.labels[:8])}...)"
            )
        if missing:
            log.info(
                "%s lacks %d markers of %s: %s", trial.source or "trial", len(missing), self.name, ", ".join(missing)
            )
        out = np.full((trial.n_frames, len(self.names), 3), np.nan)
        for name, idx in where.items():
            out[:, self.index(name)] = trial.markers[:, idx]
        return out @ self.axes.T

    def build(self, positions: np.ndarray) -> dict[str, Pose]:
        """Every segment's anatomical LCS from the landmarks: ``positions`` ``(F, M, 3)`` mm in this set's order →
        a :class:`~.rigid.Pose` per segment (NaN in frames that lack a landmark)."""

        def at(name: str) -> np.ndarray:
            return positions[:, self.index(name)]

        poses: dict[str, Pose] = {}
        for name in self.order():
            seg = self.segments[name]
            marks = {role: at(marker) for role, marker in seg.landmarks.items()}
            if seg.builder == "pelvis":
                poses[name] = segments.pelvis(**marks)
            elif seg.builder == "thigh":
                pelvis = self.pelvis_of(name)
                asis = self.segments[pelvis].landmarks
                hip = segments.hip_centre(poses[pelvis], at(asis["right_asis"]), at(asis["left_asis"]), seg.side)
                poses[name] = segments.thigh(hip, **marks, side=seg.side)
            else:
                poses[name] = getattr(segments, seg.builder)(**marks, side=seg.side)
        return poses


def _validate(ms: MarkerSet, source: str) -> None:
    def fail(path: str, message: str) -> None:
        raise ConfigError(f"{source}: {path}: {message}")

    try:
        axis_map(ms.lab_axes)
    except ValueError as e:
        fail("lab_axes", str(e))
    seen_alias: dict[str, str] = {}
    for name, marker in ms.markers.items():
        for alias in (name, *marker.aliases):
            if alias in seen_alias and seen_alias[alias] != name:
                fail(f"markers.{name}", f"name or alias {alias!r} is also used by marker {seen_alias[alias]!r}")
            seen_alias[alias] = name
    if not ms.segments:
        fail("segments", "a marker set needs at least one segment")
    for seg_name, seg in ms.segments.items():
        path = f"segments.{seg_name}"
        roles = ROLES[seg.builder]
        if set(seg.landmarks) != set(roles):
            fail(
                f"{path}.landmarks",
                f"the {seg.builder} builder needs exactly the roles {', '.join(roles)}; "
                f"got {', '.join(seg.landmarks) or 'none'}",
            )
        if (seg.builder == "pelvis") != (seg.side is None):
            fail(
                f"{path}.side",
                "a pelvis has no side" if seg.side else f'a {seg.builder} needs side = "right" or "left"',
            )
        for key, names in (("landmarks", seg.landmarks.values()), ("tracking", seg.tracking), ("markers", seg.markers)):
            for n in names:
                if n not in ms.markers:
                    fail(f"{path}.{key}", f"unknown marker {n!r} (not in [markers])")
        if len(set(seg.tracking)) < 3:
            distinct = tuple(dict.fromkeys(seg.tracking))
            fail(
                f"{path}.tracking",
                f"a segment needs at least three distinct tracking markers, got "
                f"{len(distinct)} ({', '.join(distinct) or 'none'}): a rigid fit of fewer "
                f"cannot fix the {seg_name} segment's pose; list three or more markers it "
                f"carries (not collinear) in tracking",
            )
        nominal = [ms.markers[n].position_mm for n in seg.tracking]
        if all(p is not None for p in nominal):
            pts = np.array(nominal) - np.mean(nominal, axis=0)
            off_line = np.sqrt(np.linalg.eigvalsh(pts.T @ pts)[:2].sum() / len(pts))
            if off_line < COLLINEAR_MM:
                fail(
                    f"{path}.tracking",
                    f"the tracking markers {', '.join(seg.tracking)} are collinear "
                    f"({off_line:.2f} mm off their line): they cannot fix a rotation",
                )
    for first, second, pairs in _confusable(ms):
        fail(
            f"segments.{first}.tracking",
            f"the {first} and {second} segments cannot be told apart: their tracking "
            f"markers have the same geometry within {CONFUSABLE_MM:g} mm ("
            + ", ".join(f"{a} ~ {b}" for a, b in pairs)
            + "), so the "
            f"identification cannot tell by their geometry which cluster is which "
            f"segment (each fits the other's points as well as its own); move "
            f"or add a marker on one of the two plates so that some inter-marker "
            f"distance differs by more than {CONFUSABLE_MM:g} mm",
        )
    for joint_name, joint in ms.joints.items():
        path = f"joints.{joint_name}"
        for end in ("proximal", "distal"):
            if getattr(joint, end) not in ms.segments:
                fail(f"{path}.{end}", f"unknown segment {getattr(joint, end)!r}")
        distal = ms.segments[joint.distal].builder
        if distal not in JOINT_KIND:
            fail(f"{path}.distal", f"a {distal} cannot be the distal segment of a joint")
        if distal == "thigh" and ms.segments[joint.proximal].builder != "pelvis":
            fail(f"{path}.proximal", "a hip's proximal segment must be a pelvis (for Bell's hip centre)")
    for seg_name, seg in ms.segments.items():
        if seg.builder == "thigh" and not any(j.distal == seg_name for j in ms.joints.values()):
            fail(f"segments.{seg_name}", "a thigh needs a hip joint to a pelvis (its origin is the hip centre)")


def _confusable(ms: MarkerSet) -> list[tuple[str, str, tuple[tuple[str, str], ...]]]:
    """The pairs of rigid clusters (segments whose tracking markers all have ``position_mm``) with the same number
    of tracking markers that fit each other one to one within :data:`CONFUSABLE_MM`, as the identification fits a
    cluster to points (:func:`.geometry.rigid_matches`, every reference triple tried): (segment, segment,
    (its marker, the other's marker) each). Not counted: a segment and its other-side counterpart (same builder,
    opposite side), which the joint to the pelvis tells apart by design (a flat plate fits its mirror image), and
    a correspondence of each marker with itself (two segments tracked by the same markers)."""
    clusters = {
        name: tuple(dict.fromkeys(seg.tracking))
        for name, seg in ms.segments.items()
        if all(ms.markers[m].position_mm is not None for m in seg.tracking)
    }
    out = []
    names = list(clusters)
    for i, first in enumerate(names):
        for second in names[i + 1 :]:
            a, b = ms.segments[first], ms.segments[second]
            if len(clusters[first]) != len(clusters[second]) or (a.builder == b.builder and a.side != b.side):
                continue
            ref = np.array([ms.markers[m].position_mm for m in clusters[first]], dtype=float)
            pts = np.array([ms.markers[m].position_mm for m in clusters[second]], dtype=float)
            for found, _ in rigid_matches(ref, pts, CONFUSABLE_MM, reference_triples=len(ref) ** 3):
                pairs = tuple((m, clusters[second][j]) for m, j in zip(clusters[first], found))
                if (found >= 0).all() and any(x != y for x, y in pairs):
                    out.append((first, second, pairs))
                    break
    return out


def load_markerset(name_or_path: str | Path) -> MarkerSet:
    """A bundled marker set by name (``lower-extremity``, ``bmc-cortex``) or one from a TOML file."""
    return loads_markerset(markerset_text(name_or_path), source=_source(name_or_path))


def markerset_text(name_or_path: str | Path) -> str:
    """The TOML text of a bundled marker set (by name) or of a marker set file (what a recording keeps)."""
    path = Path(name_or_path)
    if path.suffix != ".toml" and not path.exists():
        bundled = importlib.resources.files(__package__) / "markersets" / f"{name_or_path}.toml"
        if not bundled.is_file():
            raise ConfigError(
                f"no marker set {str(name_or_path)!r}: not a file, and the bundled ones are "
                f"{', '.join(bundled_markersets())}"
            )
        return bundled.read_text(encoding="utf-8")
    try:
        return path.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{path}: cannot read marker set: {e.strerror}") from e


def _source(name_or_path: str | Path) -> str:
    path = Path(name_or_path)
    return f"markerset {name_or_path}" if path.suffix != ".toml" and not path.exists() else str(path)


def loads_markerset(text: str, *, source: str) -> MarkerSet:
    """Parse and check marker set TOML ``text``; ``source`` names it in errors. A marker's name is data: quoted
    (``[markers."R.ASIS"]``) or not (``[markers.R.ASIS]``, which TOML reads as a table in a table), a dotted name
    is one marker (:func:`dotted_names`)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML: {e}") from e
    if isinstance(data.get("markers"), dict):
        data["markers"] = dotted_names(
            data["markers"], leaf=lambda v: any(not isinstance(x, dict) for x in v.values()) or not v
        )
    ms = config.from_dict(MarkerSet, data, source=source)
    _validate(ms, source)
    return ms


def dotted_names(table: dict, *, leaf) -> dict:
    """``table`` with the tables TOML made of unquoted dotted names joined back into dotted names:
    ``{"R": {"ASIS": x}}`` → ``{"R.ASIS": x}`` wherever ``leaf(x)`` is false for the inner table (a marker's own
    table has fields that are not tables; its array of coordinates is not a table). Order is kept."""
    out: dict = {}
    for key, value in table.items():
        if isinstance(value, dict) and not leaf(value):
            for sub, inner in dotted_names(value, leaf=leaf).items():
                out[f"{key}.{sub}"] = inner
        elif isinstance(value, dict) and any(isinstance(x, dict) for x in value.values()):
            own = {k: v for k, v in value.items() if not isinstance(v, dict)}  # a marker, and markers below it
            out[key] = own
            for sub, inner in dotted_names({k: v for k, v in value.items() if isinstance(v, dict)}, leaf=leaf).items():
                out[f"{key}.{sub}"] = inner
        else:
            out[key] = value
    return out


def bundled_markersets() -> list[str]:
    folder = importlib.resources.files(__package__) / "markersets"
    return sorted(p.name.removesuffix(".toml") for p in folder.iterdir() if p.name.endswith(".toml"))
