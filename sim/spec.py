"""The simulated world's plain data: its spec (:class:`SimSpec` and its parts, :func:`load_spec`: the scenario TOML of
``docs/simulator.md``), the ground truth of an instant (:class:`Truth`) and a frame asked of a renderer
(:class:`RenderRequest`). The world that uses them is :mod:`~mocapd.sim.world`.

Scenario TOML: the keys of :class:`SimSpec`, with ``[rig]`` as in ``sim/rig.py``, and ``[[faults]]`` / ``[[strays]]``
/ ``[[stray_markers]]`` / ``[[occluders]]`` tables.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np

from mocapd.daemon.core import config
from mocapd.daemon.stages.model.markerset import MarkerSet
from mocapd.daemon.stages.model.rigid import Pose

from . import occlusion, rig
from .timing import CameraTiming
from .wand import WandScene


@dataclasses.dataclass(frozen=True)
class FaultSpec:
    """Faults of one camera. Probabilities are per frame (per pulse for ``miss_trigger``)."""

    camera: str
    drop: float = config.setting(0.0, ge=0, le=1)
    """The frame is exposed (the counter advances) but never delivered."""
    incomplete: float = config.setting(0.0, ge=0, le=1)
    """The frame arrives with its lower part missing (zeros), status INCOMPLETE."""
    late: float = config.setting(0.0, ge=0, le=1)
    late_ms: float = config.setting(20.0, ge=0)
    """A late frame is delivered this long after it was due."""
    miss_trigger: float = config.setting(0.0, ge=0, le=1)
    """The camera ignores a trigger pulse: no exposure, no frame."""
    vanish_at_s: float | None = None
    """The camera disappears at this session time (frames() raises DeviceLost; open() fails) ..."""
    vanish_for_s: float = config.setting(1.0, gt=0)
    """... for this long, then can be opened again."""


@dataclasses.dataclass(frozen=True)
class StraySpec:
    """A static reflection: a bright spot fixed in one camera's image."""

    camera: str
    u_px: float
    v_px: float
    diameter_px: float = config.setting(6.0, gt=0)
    peak_dn: float = config.setting(220.0, gt=0)


@dataclasses.dataclass(frozen=True)
class StrayMarkerSpec:
    """Something round and reflective that is not a marker of the marker set, seen by every camera that sees it
    (hidden by the body and occluders as markers are): fixed on a segment of the subject (``segment``: a marker on a
    shoe, moving with the foot), at ``position_mm`` in that segment's anatomical frame, or fixed in the lab
    (``segment`` None: a reflection on the floor, say), at ``position_mm`` in the GCS."""

    position_mm: tuple[float, float, float]
    segment: str | None = None
    diameter_mm: float | None = config.setting(None, gt=0)
    """None: the markers' (``marker_diameter_mm``). Its spot is as bright as a marker's at its depth."""


@dataclasses.dataclass(frozen=True)
class SimSpec:
    seed: int = 0
    rig: rig.RigSpec = rig.RigSpec()
    trial: str = "walk1"
    """The trial that drives the subject: a bundled name or a TRC/C3D path."""
    trial_markerset: str = "bmc-cortex"
    markerset: str = "lower-extremity"
    """The marker set the subject wears."""
    marker_diameter_mm: float = config.setting(14.0, gt=0)
    static_s: float = config.setting(2.0, ge=0)
    blend_s: float = config.setting(1.0, ge=0)
    walk_speed: float = config.setting(1.0, gt=0, le=10)
    """The walk plays at this fraction of the trial's own pace (0.5: half as fast, as if captured at twice the rate)."""
    remove_after_static: tuple[str, ...] = ("RMK", "LMK", "RMA", "LMA")
    """Markers taken off after the static calibration (the medial knee and ankle markers, as labs do)."""
    occlusion: bool = True
    """Markers hidden by the subject's own body (:mod:`~mocapd.sim.occlusion`)."""
    noise: bool = True
    read_noise_dn: float = config.setting(1.5, ge=0)
    shot_noise: float = config.setting(0.3, ge=0)
    psf_sigma_px: float = config.setting(0.7, gt=0)
    brightness_dn: float = config.setting(200.0, gt=0)
    """Peak of a marker 3 m away at 500 µs exposure and 0 dB gain; it falls with distance squared (ring light)."""
    clock_drift_ppm: float = config.setting(20.0, ge=0)
    """Each camera's clock runs fast or slow by up to this much."""
    frame_buffers: int = config.setting(0, ge=0, le=64)
    """0: every frame is a new array. N: each camera renders into a pool of N buffers in turn, as a driver's buffer
    pool does (a frame's buffer is lent until the frame is released, as :mod:`mocapd.drivers.camera` says; while
    its frames hold all of them but one, frames come as copies; :class:`~mocapd.sim.render.FramePool`), which costs a
    fraction of a new frame: what ``mocapd run --sim`` uses. A triggered camera whose consumer has N frames
    waiting when the next pulse comes then loses the oldest of them (exposed, counted, not delivered;
    :class:`~mocapd.sim.pulses.Tap`), as a driver that keeps the newest frames does: a consumer that fell behind
    is never more than N frames late."""
    render_processes: int = config.setting(0, ge=0, le=16)
    """0: each camera renders its frames in the thread that reads them. N: N worker processes render them into
    buffer pools in shared memory (:mod:`~mocapd.sim.render_workers`; needs ``frame_buffers`` ≥ 2), so that
    rendering, like a real camera's sensor and driver, takes no time from the daemon's interpreter: what ``mocapd run
    --sim`` uses. With ``centroids_only``, the workers compute the centroids instead."""
    centroids_only: bool = False
    """The cameras render nothing: each frame carries the centroids the scenario projects
    (:meth:`~mocapd.sim.world.SimWorld.centroids`) as a camera that detects on board sends them
    (``Frame.blobs``), with a blank image, and the detector reads no pixels. For rigs of many cameras (camera nodes'
    tests), where rendering and detecting would be the cost, and for the latency of a rig that detects on board;
    computed in the render processes when there are any (``render_processes``), in the camera threads otherwise."""
    centroid_noise_px: float = config.setting(0.05, ge=0)
    """With ``centroids_only``: each centroid's noise, px (the standard deviation on each axis), drawn from the seed
    and the instant alone (every camera's at once), whatever the camera exposed before."""
    knows_trigger_index: bool = False
    """Whether frames carry the trigger pulse index (like depthai) or not (like GigE cameras)."""
    walk_in_mm: float = config.setting(0.0, ge=0)
    """0: the subject stands for ``static_s``, then walks on the spot (a treadmill). More: no standing start — the
    subject walks from the first frame, at the trial's own pace forward (+Y), starting this far behind the middle of
    the volume: it walks in from outside (issue 22's scenarios)."""
    strays: tuple[StraySpec, ...] = ()
    stray_markers: tuple[StrayMarkerSpec, ...] = ()
    """3-D strays (walk scene): not in the marker set nor its arrays (:attr:`Truth.strays`), drawn as markers are."""
    occluders: tuple[occlusion.OccluderSpec, ...] = ()
    """People walking through the volume (walk scene), hiding markers and strays whether or not ``occlusion``
    (the subject's own body) is on."""
    faults: tuple[FaultSpec, ...] = ()
    timing: CameraTiming = CameraTiming()
    """When each camera delivers its frames (:mod:`~mocapd.sim.timing`)."""
    scene: Literal["walk", "wand"] = "walk"
    """What the cameras see: the subject (``walk``: standing, then walking), or a wand calibration (``wand``: the
    L-frame on the floor, then the wand waved through the volume, as ``[wand]`` says; no subject, no body)."""
    wand: WandScene = WandScene()


def load_spec(path: str | Path | None = None) -> SimSpec:
    return config.load(SimSpec, path) if path else SimSpec()


@dataclasses.dataclass(frozen=True, eq=False)
class StrayTruth:
    """The S stray markers of :attr:`SimSpec.stray_markers` at one instant, in its order, seen by the C cameras of
    their :class:`Truth`: ``positions_mm`` ``(S, 3)``, ``projections_px`` ``(C, S, 2)``, ``visible`` ``(C, S)``,
    ``diameters_px`` ``(C, S)``, ``depth_mm`` ``(C, S)``, as the truth's arrays of the markers."""

    positions_mm: np.ndarray
    projections_px: np.ndarray
    visible: np.ndarray
    diameters_px: np.ndarray
    depth_mm: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class Truth:
    """The world at one instant, seen by C cameras: those of the rig whose indices are ``cameras`` (every one, in
    order, unless asked otherwise). ``markers_mm`` ``(M, 3)`` (every marker, removed ones included),
    ``projections_px`` ``(C, M, 2)`` (distorted image coordinates, NaN behind a camera), ``visible`` ``(C, M)``
    (in the image, not occluded, worn), ``diameters_px`` ``(C, M)``, ``depth_mm`` ``(C, M)`` (along each camera's
    optical axis). ``strays`` are the stray markers, which are not markers of the set. In the wand scene ``names``
    are the markers' names (the L-frame's, then the wand's) and there are no segments."""

    t_s: float
    markerset: MarkerSet
    markers_mm: np.ndarray
    projections_px: np.ndarray
    visible: np.ndarray
    diameters_px: np.ndarray
    depth_mm: np.ndarray
    cameras: tuple[int, ...]
    strays: StrayTruth
    names: tuple[str, ...] | None = None

    @property
    def labels(self) -> tuple[str, ...]:
        return self.markerset.names if self.names is None else self.names

    @functools.cached_property
    def poses(self) -> dict[str, Pose]:
        """The true anatomical pose of every segment (one frame), from the noise-free markers (none in the wand
        scene)."""
        return {} if self.names is not None else self.markerset.build(self.markers_mm[None])


class RenderRequest(NamedTuple):
    """A frame to render: camera ``camera``'s (its index in the rig) at session time ``t_s``, exposed
    ``exposure_us`` with a gain of ``gain_db``."""

    camera: int
    t_s: float
    exposure_us: float
    gain_db: float
