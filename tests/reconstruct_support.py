"""Simulated capture sessions for the reconstruction and identification tests, the benchmark and the quality report
(docs/reconstruction.md): frame sets of centroids with their ground truth, and the scores against it.

Frames come two ways. Rendered: every camera's image is drawn by the simulator and run through the Detector, as in
the daemon (the headline figures). Projected: the true projections of the visible markers plus Gaussian pixel
noise (fast: long runs and the benchmark). Several subjects can share the volume (the benchmark's 80 and 160
markers): copies of the simulated subject, each turned to its own heading and standing at its own place, with
their names prefixed ``S1_``, ``S2_``...

    .venv/bin/python tests/reconstruct_support.py      # prints the figures of docs/reconstruction.md
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from conftest import SHARED_DATA, TEST_DATA, shared_file  # noqa: E402,F401

from mocapd.daemon.io.trials import Trial, read_trial, write_trial  # noqa: E402
from mocapd.daemon.stages import assemble  # noqa: E402
from mocapd.daemon.stages.detect import Centroids, Detector  # noqa: E402
from mocapd.daemon.stages.identify.pipeline import MarkerPipeline  # noqa: E402
from mocapd.daemon.stages.identify.tracking import LabelledMarkers  # noqa: E402
from mocapd.daemon.stages.model.markerset import (  # noqa: E402
    JointDef,
    MarkerDef,
    MarkerSet,
    SegmentDef,
    axis_map,  # noqa: E402
    load_markerset,
)
from mocapd.daemon.stages.reconstruct.correspond import Markers3D  # noqa: E402
from mocapd.daemon.stages.reconstruct.triangulate import Triangulator  # noqa: E402
from mocapd.sim import occlusion  # noqa: E402
from mocapd.sim.rig import RigSpec  # noqa: E402
from mocapd.sim.world import SimSpec, SimWorld  # noqa: E402

MARKERSET_40 = TEST_DATA / "reconstruct" / "lower-extremity-40.toml"
"""lower-extremity plus eight anatomical markers: 44 markers, 40 worn while walking."""
RATE_HZ = 100.0
STATIC_FRAMES = 20
"""Frames of the standing phase given to the static calibration (evenly over it)."""
MATCH_MM = 10.0
"""A point within this of a true marker is that marker; farther from all of them, it is a ghost."""
TRUE_RAY_PX = 1.0
"""A detected centroid within this of a visible marker's true projection is that marker's (rendered frames)."""
SUBJECT_SPACING_MM = 1600.0
DROPOUT_SPAN_S = 120.0
"""Dropouts are drawn for this long into the walk."""
TRIALS = {
    "walk1": ("walk1", "bmc-cortex", MARKERSET_40, None, ()),
    "walk2": ("bmc_duarte/walk2.trc", "bmc-cortex", MARKERSET_40, ("Z", "X", "Y"), (("L.MT1", "L.MT2"),)),
    "c3d.org sample03": ("c3dorg_samples/sample03/gait-pig.c3d", "plug-in gait", "lower-extremity", None, ()),
    "c3d.org sample09": ("c3dorg_samples/sample09/PlugInC3D.c3d", "plug-in gait", "lower-extremity", None, ()),
}
"""The real trials the identification is scored on: the trial (a bundled name or a path in shared/data), the
marker set it is read with, the marker set the simulated subject wears, the trial's own lab axes where they are
not its marker set's, and pairs of labels the trial has exchanged.

walk2.trc is right-handed (X anterior, Y up, Z to the right), unlike walk1.trc, which is mirrored and for which
``bmc-cortex`` maps its axes: read with ``bmc-cortex``'s axes, walk2 is a mirror image and its subject faces
backwards. Its L.MT1 lies 26 mm lateral of its L.MT2 (on its right foot, and in walk1, the first metatarsal is the
medial one): the static labelling labels them the other way round, by anatomy, so they are exchanged back. The
c3d.org gaits are Plug-in Gait trials: :func:`pig_trial` turns them into landmarks first (sample09 is
VER4C3D.c3d; its processed twin PlugInC3D.c3d holds the same markers plus Plug-in Gait's joint centres)."""
SCENARIO_TRIALS = {
    **TRIALS,
    "cadop step descent": ("pycgm_cadop_vicon_pig/Movement_trial.c3d", "plug-in gait", "lower-extremity", None, ()),
}
"""The trials the identification scenarios of tests/stages/test_acquire.py run on, as :data:`TRIALS`: those, and cadop's
Movement_trial.c3d, a Plug-in Gait descent from a platform at 120 Hz with PSIS markers and a right heel marker
only. The treadmill loops 1.05 s of it (frames 56-182 of 323, in which the pelvis drops 380 mm) at 486 mm/s, the
drop taken out of the loop, so that the subject steps down on the spot about 0.6 m above the simulator's floor. It
is not among :data:`TRIALS`, whose identification targets test_tracking.py checks per trial; test_tracking.py
runs its :func:`quality` run on its own (no wrong label: 2850 before the swap check weighed the labels a segment
has, from the frame the right lateral malleolus came back from a dropout, RMT5 on RTOE's marker and RTOE on
RMT1's)."""


@dataclasses.dataclass(frozen=True, eq=False)
class FrameSet:
    """One frame set: ``centroids`` per camera (n_c, 2) undistorted px, in detection order; ``marker_of`` per camera
    (n_c,) the marker each centroid images (−1: none known); ``truth_mm`` (M, 3); ``visible`` (C, M)."""

    t_s: float
    centroids: tuple[np.ndarray, ...]
    marker_of: tuple[np.ndarray, ...]
    truth_mm: np.ndarray
    visible: np.ndarray


def session_for(trial: str, folder: Path, *, markerset: str | Path | None = None, **kwargs) -> Session:
    """A session driven by one of :data:`SCENARIO_TRIALS` (``folder``: where a derived trial file may be written), the
    subject wearing ``markerset`` (default: the trial's)."""
    source, read_with, worn, axes, exchanged = SCENARIO_TRIALS[trial]
    if read_with == "plug-in gait":
        source, read_with = str(pig_trial(SHARED_DATA / source, folder)), "bmc-cortex"
    elif source != "walk1":
        source = str(bmc_trial(SHARED_DATA / source, folder, axes, exchanged))
    return Session(
        trial=source, trial_markerset=read_with, markerset=worn if markerset is None else markerset, **kwargs
    )


def bmc_trial(
    path: Path, folder: Path, axes: tuple[str, str, str] | None, exchanged: tuple[tuple[str, str], ...] = ()
) -> Path:
    """A copy of the Cortex TRC file ``path`` in ``folder`` that the simulator can read with ``bmc-cortex``: only
    the markers its header counts (NumMarkers: walk2.trc names 27 more, empty V_* virtual markers, and has their
    columns, which ``read_trial`` refuses), the labels of each ``exchanged`` pair swapped, and, when the file has
    its own lab ``axes``, in ``bmc-cortex``'s."""
    lines = path.read_text(encoding="utf-8").splitlines()
    count = int(dict(zip(lines[1].split("\t"), lines[2].split("\t")))["NumMarkers"])
    keep = [*lines[:3]] + ["\t".join(line.split("\t")[: 2 + 3 * count]) for line in lines[3:]]
    names = keep[3].split("\t")
    for a, b in exchanged:
        i, j = names.index(a), names.index(b)
        names[i], names[j] = b, a
    keep[3] = "\t".join(names)
    trimmed = folder / ("trimmed-" + path.name)
    trimmed.write_text("\n".join(keep) + "\n", encoding="utf-8")
    trial = read_trial(trimmed)
    if axes is not None:  # file → GCS by its own axes, GCS → bmc-cortex's file axes
        gcs = trial.markers @ axis_map(axes).T
        trial = dataclasses.replace(trial, markers=gcs @ axis_map(load_markerset("bmc-cortex").lab_axes))
    target = folder / path.name
    write_trial(dataclasses.replace(trial, source=str(path)), target)
    return target


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def pig_trial(path: Path, folder: Path) -> Path:
    """A Plug-in Gait trial (markers plus Plug-in Gait's knee and ankle joint centres, ``*FEO`` and ``*TIO``) as
    the landmarks the ``bmc-cortex`` set reads (its names and file axes), written as TRC to ``folder``, so that the
    simulator can build the segments that carry the lower-extremity clusters. Real markers are copied (ASI, PSI,
    KNE, ANK, TOE as the second metatarsal head, HEE); the others are placed from them: a medial epicondyle
    (malleolus) mirrors the lateral marker through the knee (ankle) joint centre, the first and fifth metatarsal
    heads sit 30 mm either side of the toe marker across the foot, the PSIS, when the trial has none, 45 mm either
    side of the sacral marker, and a heel, when the trial has none, 55 mm behind and 45 mm below the ankle joint
    centre. The walk along the file's +X (right side at −Y) becomes a walk along the GCS's +Y. Only the longest run
    of frames in which every one of these markers is known is kept (the trials' gaps are at their ends, where the
    subject leaves the volume)."""
    trial = read_trial(path)
    index = {label.rsplit(":", 1)[-1].strip(): i for i, label in enumerate(trial.labels)}
    gcs = axis_map(("-Y", "X", "Z"))

    def get(name: str) -> np.ndarray:
        return trial.markers[:, index[name]] @ gcs.T

    out = {}
    if "RPSI" in index and "LPSI" in index:
        out["RPSIS"], out["LPSIS"] = get("RPSI"), get("LPSI")
    else:
        across = _unit(get("RASI") - get("LASI"))
        out["RPSIS"], out["LPSIS"] = get("SACR") + 45.0 * across, get("SACR") - 45.0 * across
    for side, sign in (("R", 1.0), ("L", -1.0)):
        knee, ankle, toe, kjc, ajc = (get(side + n) for n in ("KNE", "ANK", "TOE", "FEO", "TIO"))
        along = _unit(toe - ajc)
        lateral = ankle - ajc
        lateral = _unit(lateral - (lateral * along).sum(axis=1, keepdims=True) * along)
        up = sign * np.cross(lateral, along)
        heel = (
            get(side + "HEE")
            if side + "HEE" in index and np.isfinite(get(side + "HEE")).any()
            else ajc - 55.0 * along - 45.0 * up
        )
        out.update(
            {
                side + "ASIS": get(side + "ASI"),
                side + "LK": knee,
                side + "MK": 2 * kjc - knee,
                side + "LA": ankle,
                side + "MA": 2 * ajc - ankle,
                side + "MT1": toe - 30.0 * lateral,
                side + "MT5": toe + 30.0 * lateral,
                side + "MT2": toe,
                side + "HEEL": heel,
            }
        )
    labels = tuple(out)
    markers = np.stack([out[n] for n in labels], axis=1)
    complete = np.concatenate([[0], np.isfinite(markers).all(axis=(1, 2)).astype(int), [0]])
    starts, ends = np.flatnonzero(np.diff(complete) == 1), np.flatnonzero(np.diff(complete) == -1)
    longest = np.argmax(ends - starts)
    first, last = starts[longest], ends[longest]  # the longest run of whole frames
    cortex = axis_map(load_markerset("bmc-cortex").lab_axes)  # its file → GCS map (a reflection)
    target = folder / (path.stem + "-as-bmc-cortex.trc")
    write_trial(
        Trial(labels, markers[first:last] @ cortex, trial.rate_hz, trial.first_frame + int(first), str(path)), target
    )
    return target


def prefixed(markerset: MarkerSet, copies: int) -> MarkerSet:
    """``copies`` subjects wearing ``markerset``, in one marker set: names prefixed ``S1_``, ``S2_``..."""

    def p(k: int, name: str) -> str:
        return f"S{k + 1}_{name}"

    markers, segments, joints = {}, {}, {}
    for k in range(copies):
        markers.update({p(k, n): MarkerDef(m.description, (), m.position_mm) for n, m in markerset.markers.items()})
        segments.update(
            {
                p(k, n): SegmentDef(
                    s.builder,
                    {r: p(k, m) for r, m in s.landmarks.items()},
                    tuple(p(k, m) for m in s.tracking),
                    s.side,
                    tuple(p(k, m) for m in s.markers),
                )
                for n, s in markerset.segments.items()
            }
        )
        joints.update({p(k, n): JointDef(p(k, j.proximal), p(k, j.distal)) for n, j in markerset.joints.items()})
    return MarkerSet(f"{copies}x {markerset.name}", markers, segments, joints)


class Session:
    """A simulated session (see the module docstring): ``cameras`` in the simulator's ring, ``subjects`` walking
    (the volume grows with their number, so that the marker density in the images stays about the same),
    ``noise`` times the simulator's sensor noise (rendered) or ``pixel_noise_px`` (projected); ``spec``: further keys
    of :class:`~mocapd.sim.world.SimSpec` (``walk_in_mm``, ``occluders``, ``stray_markers``...)."""

    def __init__(
        self,
        *,
        cameras: int = 8,
        subjects: int = 1,
        render: bool = True,
        noise: float = 1.0,
        pixel_noise_px: float = 0.05,
        markerset: str | Path = MARKERSET_40,
        trial: str = "walk1",
        trial_markerset: str = "bmc-cortex",
        occlusion_on: bool = True,
        dropouts_per_s: float = 0.0,
        seed: int = 0,
        rate_hz: float = RATE_HZ,
        remove_after_static: tuple[str, ...] | None = None,
        **spec,
    ):
        if render and subjects != 1:
            raise ValueError("rendered sessions have one subject")
        grid = int(np.ceil(np.sqrt(subjects)))
        volume = (4000.0 + SUBJECT_SPACING_MM * (grid - 1), 3000.0 + SUBJECT_SPACING_MM * (grid - 1), 2000.0)
        if remove_after_static is not None:  # (a marker set of other names than the default's)
            spec["remove_after_static"] = remove_after_static
        self.world = SimWorld(
            SimSpec(
                seed=seed,
                rig=RigSpec(cameras=cameras, volume_mm=volume),
                trial=str(trial),
                trial_markerset=str(trial_markerset),
                markerset=str(markerset),
                occlusion=occlusion_on,
                read_noise_dn=1.5 * noise,
                shot_noise=0.3 * noise,
                **spec,
            )
        )
        self.calibration = self.world.calibration()
        self.render = render
        self.rate_hz = rate_hz
        self.pixel_noise_px = pixel_noise_px * noise
        self.subjects = subjects
        self.markerset = self.world.markerset if subjects == 1 else prefixed(self.world.markerset, subjects)
        self._rng = np.random.default_rng(seed)
        self._detectors = [Detector(camera=c) for c in self.world.cameras]
        self._triangulator = Triangulator(self.calibration.P)
        headings = np.pi / 2 * np.arange(subjects)
        self._turns = [np.array([[np.cos(h), -np.sin(h), 0], [np.sin(h), np.cos(h), 0], [0, 0, 1]]) for h in headings]
        self._offsets = [
            np.array(
                [
                    (k % grid - (grid - 1) / 2) * SUBJECT_SPACING_MM,
                    (k // grid - (grid - 1) / 2) * SUBJECT_SPACING_MM,
                    0.0,
                ]
            )
            for k in range(subjects)
        ]
        self._dropouts = self._schedule(dropouts_per_s)

    def _schedule(self, per_s: float) -> list[np.ndarray]:
        """Per marker, the (start, end) s of the times it is hidden from every camera (a hand over it, say): on
        average ``per_s`` times a second in the walk, for 30-300 ms each."""
        rng = np.random.default_rng(1000 + self.world.spec.seed)
        start = self.world.spec.static_s
        out = []
        for _ in self.markerset.names:
            n = rng.poisson(per_s * DROPOUT_SPAN_S)
            begin = start + np.sort(rng.uniform(0.0, DROPOUT_SPAN_S, n))
            out.append(np.column_stack([begin, begin + rng.uniform(0.03, 0.3, n)]))
        return out

    def _hidden(self, t_s: float) -> np.ndarray:
        """(M,) the markers hidden from every camera at ``t_s`` (:meth:`_schedule`)."""
        return np.array([bool(((d[:, 0] <= t_s) & (t_s < d[:, 1])).any()) for d in self._dropouts])

    # --- frames -------------------------------------------------------------------------------------------------

    def static(self) -> list[FrameSet]:
        """Frame sets evenly over the standing phase."""
        s = self.world.spec.static_s
        return [self.frame(t) for t in np.linspace(0.0, s, STATIC_FRAMES, endpoint=False)]

    def walk(self, seconds: float, start_s: float | None = None) -> Iterator[FrameSet]:
        """Frame sets at ``rate_hz`` for ``seconds`` from ``start_s`` (default: the end of the standing phase)."""
        start = self.world.spec.static_s if start_s is None else start_s
        for k in range(int(round(seconds * self.rate_hz))):
            yield self.frame(start + k / self.rate_hz)

    def frame(self, t_s: float) -> FrameSet:
        if self.render:
            return self._rendered(t_s)
        truth, visible = self._truth(t_s)
        visible = visible & ~self._hidden(t_s)
        cams = self.calibration.cameras
        centroids, marker_of = [], []
        for c, cam in enumerate(cams):
            ids = self._rng.permutation(np.flatnonzero(visible[c]))
            x = cam.project(truth[ids]) + self._rng.normal(0.0, self.pixel_noise_px, (len(ids), 2))
            centroids.append(cam.undistort(x))
            marker_of.append(ids)
        return FrameSet(t_s, tuple(centroids), tuple(marker_of), truth, visible)

    def _truth(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(M, 3) mm and (C, M) visibility of every subject at ``t_s``."""
        one = self.world.truth(t_s)
        if self.subjects == 1:
            return one.markers_mm, one.visible
        worn = ~np.isin(np.array(one.labels), self.world.spec.remove_after_static) | (t_s < self.world.spec.static_s)
        centres = np.array([c.center_mm for c in self.world.cameras])
        mean = np.nanmean(one.markers_mm, axis=0) * np.array([1.0, 1.0, 0.0])
        markers, visible = [], []
        for turn, offset in zip(self._turns, self._offsets):
            m = (one.markers_mm - mean) @ turn.T + mean + offset
            seen = occlusion.visible(
                centres,
                m,
                self.world.body.capsules(m[None]),
                0,
                marker_radius_mm=self.world.spec.marker_diameter_mm / 2,
            )
            proj = self.calibration.project(m)
            w, h = self.world.spec.rig.resolution
            inside = (proj[..., 0] >= 0) & (proj[..., 0] <= w - 1) & (proj[..., 1] >= 0) & (proj[..., 1] <= h - 1)
            markers.append(m)
            visible.append(seen & inside & worn[None, :])
        return np.concatenate(markers), np.concatenate(visible, axis=1)

    def _rendered(self, t_s: float) -> FrameSet:
        truth = self.world.truth(t_s)
        hidden = self._hidden(t_s)
        centroids, marker_of = [], []
        for c, (cam, detector) in enumerate(zip(self.world.cameras, self._detectors)):
            image = self.world.render(c, t_s, exposure_us=500, gain_db=0)
            raw = detector.blobs(image)[0]
            ids = np.full(len(raw), -1)
            seen = np.flatnonzero(truth.visible[c])
            if len(raw) and len(seen):
                d = np.linalg.norm(raw[:, None] - truth.projections_px[c, seen][None], axis=2)
                near = d.min(axis=1) <= TRUE_RAY_PX
                ids[near] = seen[d.argmin(axis=1)[near]]
            keep = ids < 0
            keep[ids >= 0] = ~hidden[ids[ids >= 0]]  # a hidden marker's spot is taken out
            centroids.append(cam.undistort(raw[keep]))
            marker_of.append(ids[keep])
        return FrameSet(t_s, tuple(centroids), tuple(marker_of), truth.markers_mm, truth.visible & ~hidden)

    # --- the true correspondences --------------------------------------------------------------------------------

    def true_points(self, frame: FrameSet) -> np.ndarray:
        """(M, 3) mm: each marker triangulated (maximum likelihood) from its true correspondences, the centroids
        that image it; NaN for markers seen by fewer than two cameras."""
        points2d = np.full((len(frame.centroids), len(frame.truth_mm), 2), np.nan)
        for c, (uv, ids) in enumerate(zip(frame.centroids, frame.marker_of)):
            ok = ids >= 0
            points2d[c, ids[ok]] = uv[ok]
        return self._triangulator.process(points2d).points_mm


def match(points_mm: np.ndarray, truth_mm: np.ndarray) -> np.ndarray:
    """(N,) the true marker each point is (within :data:`MATCH_MM`), −1 for a ghost."""
    if not len(points_mm):
        return np.zeros(0, int)
    d = np.linalg.norm(points_mm[:, None] - truth_mm[None], axis=2)
    d = np.where(np.isfinite(d), d, np.inf)
    return np.where(d.min(axis=1) <= MATCH_MM, d.argmin(axis=1), -1)


@dataclasses.dataclass
class PointScore:
    """The correspondence figures, summed over frames."""

    points: int = 0
    ghosts: int = 0
    seen3: int = 0
    found3: int = 0
    detected3: int = 0
    """Markers whose own centroids were detected in 3+ cameras (not merged with another's, not lost) ..."""
    found_detected3: int = 0
    """... and of those, the ones found: the correspondence's own recall."""
    error2: float = 0.0
    optimal2: float = 0.0
    compared: int = 0

    def add(self, markers: Markers3D, frame: FrameSet, optimal_mm: np.ndarray) -> None:
        who = match(markers.points_mm, frame.truth_mm)
        self.points += len(who)
        self.ghosts += int((who < 0).sum())
        found = np.zeros(len(frame.truth_mm), bool)
        found[who[who >= 0]] = True
        three = frame.visible.sum(axis=0) >= 3
        self.seen3 += int(three.sum())
        self.found3 += int((found & three).sum())
        detected = sum(np.bincount(ids[ids >= 0], minlength=len(found)) > 0 for ids in frame.marker_of) >= 3
        self.detected3 += int(detected.sum())
        self.found_detected3 += int((found & detected).sum())
        real = np.flatnonzero(who >= 0)
        both = real[np.isfinite(optimal_mm[who[real]]).all(axis=1)]
        truth = frame.truth_mm[who[both]]
        self.error2 += float(((markers.points_mm[both] - truth) ** 2).sum())
        self.optimal2 += float(((optimal_mm[who[both]] - truth) ** 2).sum())
        self.compared += len(both)

    @property
    def recall3(self) -> float:
        return self.found3 / max(self.seen3, 1)

    @property
    def ghost_rate(self) -> float:
        return self.ghosts / max(self.points, 1)

    @property
    def rms_mm(self) -> float:
        return float(np.sqrt(self.error2 / max(self.compared, 1)))

    @property
    def optimal_rms_mm(self) -> float:
        return float(np.sqrt(self.optimal2 / max(self.compared, 1)))

    def line(self) -> str:
        return (
            f"recall {100 * self.recall3:.3f} % of {self.seen3} markers seen by 3+ cameras "
            f"({100 * self.found_detected3 / max(self.detected3, 1):.3f} % of those detected in 3+), ghosts "
            f"{self.ghosts} of {self.points} points ({100 * self.ghost_rate:.3f} %), 3-D RMS {self.rms_mm:.4f} "
            f"mm vs {self.optimal_rms_mm:.4f} mm from the true correspondences "
            f"({self.rms_mm / max(self.optimal_rms_mm, 1e-12):.3f}x)"
        )


@dataclasses.dataclass
class LabelScore:
    """The identification figures, summed over frames. A marker is visible when two or more cameras see it."""

    visible: int = 0
    labelled: int = 0
    wrong: int = 0
    swaps: list = dataclasses.field(default_factory=list)
    reappeared: int = 0
    late: int = 0
    worst_delay: int = 0
    _hidden_for: np.ndarray | None = None
    _waiting: np.ndarray | None = None

    def add(self, labels: LabelledMarkers, frame: FrameSet) -> None:
        who = match(labels.markers.points_mm, frame.truth_mm)
        visible = frame.visible.sum(axis=0) >= 2
        has = labels.point >= 0
        truth_of_label = np.where(has, who[np.maximum(labels.point, 0)] if len(who) else -1, -1)
        wrong = has & (truth_of_label != np.arange(len(labels.point)))
        self.wrong += int(wrong.sum())
        self.swaps += [(frame.t_s, labels.names[m], int(truth_of_label[m])) for m in np.flatnonzero(wrong)]
        right = has & ~wrong
        self.visible += int(visible.sum())
        self.labelled += int((visible & right).sum())
        if self._hidden_for is None:
            self._hidden_for = np.zeros(len(visible), int)
            self._waiting = np.full(len(visible), -1)
        back = visible & (self._hidden_for > 0)  # visible again after a frame or more unseen
        self.reappeared += int(back.sum())
        self._waiting[back] = 0  # frames since it came back, not yet labelled
        done = (self._waiting >= 0) & right
        self.worst_delay = max(self.worst_delay, int(self._waiting[done].max(initial=0)))
        self._waiting[done | ~visible] = -1
        still = self._waiting >= 0
        self._waiting[still] += 1
        self.late += int((still & (self._waiting == 2)).sum())
        self.worst_delay = max(self.worst_delay, int(self._waiting[still].max(initial=0)))
        self._hidden_for = np.where(visible, 0, self._hidden_for + 1)

    @property
    def labelled_rate(self) -> float:
        return self.labelled / max(self.visible, 1)

    def line(self) -> str:
        return (
            f"labelled {100 * self.labelled_rate:.3f} % of {self.visible} visible markers, wrong labels "
            f"{self.wrong}, reappearances {self.reappeared} ({self.late} not labelled within 1 frame, worst "
            f"{self.worst_delay} frames)"
        )


DROPOUTS_PER_S = 0.3
"""The quality runs' hand-over-marker occlusions, per marker, on top of the body's (:meth:`Session._schedule`)."""
WALK_S = 10.0


def run(
    session: Session, seconds: float = WALK_S, *, start_s: float | None = None
) -> tuple[PointScore, LabelScore, MarkerPipeline]:
    """Calibrate a pipeline on the session's standing phase, then score ``seconds`` of walking."""
    pipeline = MarkerPipeline(session.calibration, session.markerset)
    pipeline.calibrate_static([f.centroids for f in session.static()])
    points, labels = PointScore(), LabelScore()
    for frame in session.walk(seconds, start_s):
        result = pipeline.process(frame.centroids)
        points.add(result.markers, frame, session.true_points(frame))
        labels.add(result, frame)
    return points, labels, pipeline


def quality(
    cameras: int = 8, noise: float = 1.0, render: bool = True, trial: str = "walk1"
) -> tuple[PointScore, LabelScore]:
    """The scores of a standard quality run (docs/reconstruction.md): walking, the body's occlusion and
    :data:`DROPOUTS_PER_S`, :data:`WALK_S` at 100 Hz after the static; cached, so that the tests that look at the
    same run share it."""
    return _quality(cameras, noise, render, trial)


@functools.lru_cache(maxsize=None)
def _quality(cameras: int, noise: float, render: bool, trial: str) -> tuple[PointScore, LabelScore]:
    with tempfile.TemporaryDirectory() as folder:
        session = session_for(
            trial, Path(folder), cameras=cameras, noise=noise, render=render, dropouts_per_s=DROPOUTS_PER_S
        )
        points, labels, _ = run(session)
    return points, labels


def main() -> None:
    """The figures of docs/reconstruction.md."""
    print(
        f"walking, occlusion by the body and {DROPOUTS_PER_S}/s hand-over-marker dropouts per marker, "
        f"{WALK_S:g} s at {RATE_HZ:g} Hz after a {STATIC_FRAMES}-frame static; rendered and detected frames"
    )
    for label, kwargs in (
        ("8 cameras", {}),
        ("4 cameras", {"cameras": 4}),
        ("16 cameras", {"cameras": 16}),
        ("8 cameras, 2x noise", {"noise": 2.0}),
    ):
        points, labels = quality(**kwargs)
        print(f"{label:20s} {points.line()}\n{'':20s} {labels.line()}")
    for trial in TRIALS:
        _, labels = quality(trial=trial)
        print(f"{trial:20s} {labels.line()}")


if __name__ == "__main__":
    main()


def true_frame_set(world: SimWorld, k: int, t_s: float) -> assemble.FrameSet:
    """Frame set ``k`` (1 run, trigger index ``k``, 100 Hz stamps) of the true projections of the markers
    ``world``'s cameras see at ``t_s``, as the cameras' centroids (50 px, 8 px across, round)."""
    truth, cal = world.truth(t_s), world.calibration()
    members = []
    for c, cam in enumerate(cal.cameras):
        raw = truth.projections_px[c, truth.visible[c]]
        ones = np.ones(len(raw))
        t_ns = k * 10**7
        members.append(
            Centroids(
                cam.id,
                k,
                k,
                t_ns,
                t_ns,
                cam.undistort(raw),
                raw,
                ones * 50,
                ones * 8,
                ones,
                np.zeros(len(raw), np.uint8),
            )
        )
    return assemble.FrameSet(k, 1, k, k * 10_000, k * 10**7, k * 10**7 + 1, cal.ids, tuple(members))
