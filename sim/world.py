"""The simulated world: a rig, a subject, a trigger line, faults, and the ground truth of every frame.

A session starts with the subject standing still (``static_s``, for the subject calibration), then blends into an
endless treadmill walk driven by a real trial. In the ``wand`` scene (``scene = "wand"``, :class:`~.wand.WandScene`)
there is no subject: an L-frame lies on the floor, then a wand is waved through the volume (``sim/wand.py``). At any
time ``t_s`` (s since the session started) the world gives the true 3-D markers, their projections, which camera
sees which marker (in the image, not occluded by the body, not removed), and the true segment poses (the model of
``mocapd.daemon.stages.model`` applied to the noise-free markers).
Each simulated camera renders its own view of that state. Same spec and seed, same frames, bit for bit.

The spec, the truth and the render requests are plain data of :mod:`~mocapd.sim.spec` (the names are also this
module's); the world's cameras are :class:`~mocapd.sim.device.SimCamera` (:meth:`SimWorld.camera`), and its render
workers :class:`~mocapd.sim.render_workers.RenderWorkers`.
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from typing import NamedTuple

import numpy as np

from mocapd.daemon.core.errors import ConfigError
from mocapd.daemon.stages.model.markerset import load_markerset

from . import motion, occlusion, rig
from .bundled import open_trial
from .device import SimCamera
from .pulses import PulseLine
from .render import FramePool, Job, Layout, Lending, SpotRenderer, paint, rows
from .render_workers import RenderWorkers
from .spec import FaultSpec, RenderRequest, SimSpec, StrayMarkerSpec, StraySpec, StrayTruth, Truth, load_spec
from .wand import LiveWand

__all__ = [
    "FaultSpec",
    "RenderRequest",
    "SimSpec",
    "SimWorld",
    "StrayMarkerSpec",
    "StraySpec",
    "StrayTruth",
    "Truth",
    "default_world",
    "fire_installed",
    "install",
    "load_spec",
]

log = logging.getLogger(__name__)

REFERENCE_DEPTH_MM = 3000.0
REFERENCE_EXPOSURE_US = 500.0


class _Scene(NamedTuple):
    """The spots of the cameras a world renders at one instant (:meth:`SimWorld.prepare`): their ``layout`` in the
    frames, and each spot's brightness ``factors``: the marker's (reference depth / depth)², which the peak
    brightness of the exposure and gain multiplies, or where ``stray`` (None: none) the stray's peak, which the
    exposure and gain's scale multiplies."""

    layout: Layout
    factors: np.ndarray
    stray: np.ndarray | None


class SimWorld:
    """The world of ``spec``. ``buffers`` (camera index → its pool's ``(frame_buffers, h, w)`` uint8 buffers, in
    shared memory say; None with ``centroids_only``) makes it render those cameras only, into those buffers: a render
    worker's world. Otherwise it renders every camera (into pools of its own with ``frame_buffers``; with
    ``centroids_only``, its cameras' frames carry :meth:`centroids` instead of an image), or none when render
    workers do, scheduled for a daemon whose frame path is real-time with ``beside_realtime``
    (:class:`~mocapd.sim.render_workers.RenderWorkers`)."""

    def __init__(
        self,
        spec: SimSpec = SimSpec(),
        *,
        realtime: bool = False,
        buffers: Mapping[int, np.ndarray] | None = None,
        beside_realtime: bool = False,
    ):
        self.spec = spec
        self.realtime = realtime
        self.cameras = rig.build(spec.rig)
        self.markerset = load_markerset(spec.markerset)
        trial = open_trial(spec.trial)
        self.motion = motion.from_trial(trial, load_markerset(spec.trial_markerset), self.markerset)
        self.standing = motion.standing(self.motion)
        self.body = occlusion.Body(self.markerset, self.standing)
        carried = [s for s in spec.stray_markers if s.segment is not None]
        unknown = sorted({s.segment for s in carried} - set(self.markerset.segments))
        if unknown:
            raise ConfigError(
                f"sim: stray_markers: no segment {', '.join(map(repr, unknown))} in the marker set "
                f"{self.markerset.name!r} (its segments: {', '.join(self.markerset.segments)})"
            )

        def figure(positions: np.ndarray) -> np.ndarray:
            capsules = self.body.capsules(positions)
            poses = self.markerset.build(positions) if carried else {}
            on = [poses[s.segment].to_gcs(np.array(s.position_mm, float))[:, None] for s in carried]
            return np.concatenate([positions, capsules.start, capsules.end, *on], axis=1)

        self._standing_figure, self._walking_figure = figure(self.standing[None])[0], figure(self.motion.positions)
        """The subject's markers ``(M, 3)`` mm, then the starts and the ends of its K capsules' axes ``(K, 3)``
        each, then the stray markers carried by its segments, standing, and at each frame of the walk
        ``(F, M + 2K + S', 3)``: the capsules and those strays are interpolated with the markers."""
        lab = [s for s in spec.stray_markers if s.segment is None]
        self._lab_strays = np.array([s.position_mm for s in lab], float).reshape(-1, 3)
        self._stray_order = np.argsort(
            [i for on in (True, False) for i, s in enumerate(spec.stray_markers) if (s.segment is not None) == on]
        )
        """Where each of ``spec.stray_markers`` is among the carried ones, then those fixed in the lab."""
        self._point_radius_mm = 0.5 * np.array(
            [spec.marker_diameter_mm] * len(self.markerset.names)
            + [spec.marker_diameter_mm if s.diameter_mm is None else s.diameter_mm for s in spec.stray_markers]
        )
        """The radius of each marker, then of each stray marker, mm."""
        self.line = PulseLine()
        self._worn_after = np.array([n not in spec.remove_after_static for n in self.markerset.names])
        self.wand = LiveWand(spec.wand, seed=spec.seed) if spec.scene == "wand" else None
        """The wand scene's L-frame and wand (None when the subject walks)."""
        unknown = sorted(set(spec.remove_after_static) - set(self.markerset.names))
        if unknown:
            raise ConfigError(f"sim: remove_after_static: unknown markers {', '.join(unknown)}")
        if self.wand is not None and (spec.stray_markers or spec.occluders):
            raise ConfigError('sim: stray_markers and occluders are for the walk scene, not scene = "wand"')
        for i, o in enumerate(spec.occluders):
            if o.height_mm < 2 * o.radius_mm:
                raise ConfigError(
                    f"sim: occluders[{i}]: height_mm {o.height_mm:g} is less than twice its radius_mm {o.radius_mm:g}"
                )
        if spec.render_processes and not spec.centroids_only and not (spec.frame_buffers >= 2 and spec.noise):
            raise ConfigError(
                "sim: render_processes needs frame_buffers >= 2 and noise (the workers render into buffer pools)"
            )
        ids = [c.id for c in self.cameras]
        for item in (*spec.faults, *spec.strays):
            if item.camera not in ids:
                raise ConfigError(
                    f"sim: camera {item.camera!r} of a fault or stray is not in the rig ({', '.join(ids)})"
                )
        self.renderers = [
            SpotRenderer(
                c.resolution,
                read_noise_dn=spec.read_noise_dn,
                shot_noise=spec.shot_noise,
                psf_sigma_px=spec.psf_sigma_px,
                seed=spec.seed * 1000 + i,
            )
            for i, c in enumerate(self.cameras)
            if not spec.centroids_only  # (each has a background of its camera's size, noise drawn)
        ]
        self._every = tuple(range(len(self.cameras)))
        if buffers is not None:
            self.renders = tuple(sorted(buffers))
        else:
            self.renders = () if spec.render_processes else self._every
        """The indices of the cameras whose frames (or centroids) this world makes, in this process."""
        self.pools = None
        if spec.frame_buffers and not spec.centroids_only:
            if buffers is None:  # one block: the boxes of its frames are painted together
                w, h = spec.rig.resolution
                buffers = dict(zip(self.renders, np.empty((len(self.renders), spec.frame_buffers, h, w), np.uint8)))
            self.pools = {i: FramePool(self.renderers[i], spec.frame_buffers, buffers=buffers[i]) for i in self.renders}
        self._centres = np.array([c.center_mm for c in self.cameras])
        self._P = None if any(c.distorted for c in self.cameras) else np.stack([c.P for c in self.cameras])
        """The cameras' matrices K [R | t] ``(C, 3, 4)``, which project them all at once (None: one has a lens
        model, and each projects through its own)."""
        self._focal = np.array([c.K[0, 0] for c in self.cameras])
        self._cache: OrderedDict[tuple[float, tuple[int, ...]], Truth] = OrderedDict()
        self._scenes: OrderedDict[float, _Scene] = OrderedDict()
        self._rows = {camera: row for row, camera in enumerate(self.renders)}
        """Camera index → its row in the truth of the cameras this world renders."""
        strays = [[s for s in spec.strays if s.camera == self.cameras[i].id] for i in self.renders]
        self._strays = (
            None
            if not any(strays)
            else (
                np.array([len(s) for s in strays]),
                np.array([(s.u_px, s.v_px) for each in strays for s in each]),
                np.array([s.diameter_px for each in strays for s in each]),
                np.array([s.peak_dn for each in strays for s in each]),
            )
        )
        """The strays of the cameras this world renders: how many each, their centres, diameters and peaks."""
        self._reflections = [
            np.array([(s.u_px, s.v_px, s.diameter_px) for s in spec.strays if s.camera == c.id], float).reshape(-1, 3)
            for c in self.cameras
        ]
        """Each camera's static reflections: ``(K, 3)`` u, v px and diameter px (for :meth:`centroids`)."""
        self._centroid_noise = functools.lru_cache(maxsize=16)(self._draw_centroid_noise)
        """:meth:`_draw_centroid_noise`, cached: the cameras exposed on one pulse share it."""
        self._lock = threading.Lock()
        self._rendering = threading.Lock()
        self._sim_cameras: dict[str, SimCamera] = {}
        self.now_s = 0.0
        """The latest session time any camera or pulse has reached."""
        self._painted_ns: dict[int, int] = {}
        self._workers = (
            RenderWorkers(spec, len(self.cameras), beside_realtime=beside_realtime) if spec.render_processes else None
        )

    def close(self) -> None:
        """Stop the render workers, if any (the world renders no more)."""
        if self._workers is not None:
            self._workers.close()

    @property
    def in_workers(self) -> bool:
        """Whether render workers render the frames (:mod:`~mocapd.sim.render_workers`), outside this process."""
        return self._workers is not None

    def lending(self, camera: int) -> Lending | None:
        """How camera ``camera``'s pool of buffers is lent (in this process, or in its render worker), None when
        each of its frames is a new array (no ``frame_buffers``, or no noise)."""
        if not (self.spec.frame_buffers and self.spec.noise) or self.spec.centroids_only:
            return None
        return self.pools[camera].lending if self._workers is None else self._workers.lending[camera]

    def calibration(self):
        """The rig's calibration (:func:`mocapd.sim.rig.calibration`): what the rest of mocapd is given."""
        return rig.calibration(self.cameras, notes=f"seed {self.spec.seed}")

    def index(self, camera_id: str) -> int:
        return [c.id for c in self.cameras].index(camera_id)

    def markers_at(self, t_s: float) -> np.ndarray:
        """``(M, 3)`` mm, every marker's true position at session time ``t_s`` (in the wand scene, the L-frame's
        and the wand's: :meth:`LiveWand.markers_at`)."""
        if self.wand is not None:
            return self.wand.markers_at(t_s)
        return self._figure_at(t_s)[: len(self.markerset.names)]

    def _figure_at(self, t_s: float) -> np.ndarray:
        """A new ``(M + 2K, 3)`` mm: the subject's markers and its capsules' axes (as ``_walking_figure``) at
        session time ``t_s``: standing, blending into the walk, walking."""
        s = self.spec
        if s.walk_in_mm:
            walk = self.motion.sample(self._walking_figure, t_s * s.walk_speed)
            walk[:, 1] += self.motion.progression_mm_s * s.walk_speed * t_s - s.walk_in_mm
            return walk
        if t_s < s.static_s:
            return self._standing_figure.copy()
        walk = self.motion.sample(self._walking_figure, (t_s - s.static_s) * s.walk_speed)
        if t_s < s.static_s + s.blend_s:
            w = (t_s - s.static_s) / s.blend_s
            w = w * w * (3 - 2 * w)  # smooth start and end of the blend
            return (1 - w) * self._standing_figure + w * walk
        return walk

    def truth(self, t_s: float, cameras: tuple[int, ...] | None = None) -> Truth:
        """The world at ``t_s`` seen by the cameras of indices ``cameras`` (default: every one). Cached: every camera
        exposed on one pulse asks for the same instant, and the first to ask computes it while the others wait; a
        world renders with the truth of the cameras it renders (:attr:`renders`) only."""
        key = (t_s, self._every if cameras is None else cameras)
        with self._lock:
            truth = self._cache.get(key)
            if truth is None:
                truth = self._cache[key] = self._truth(*key)
                while len(self._cache) > 16:
                    self._cache.popitem(last=False)
                self.now_s = max(self.now_s, t_s)
            else:
                self._cache.move_to_end(key)
            return truth

    def _truth(self, t_s: float, cameras: tuple[int, ...]) -> Truth:
        if self.wand is not None:
            points, worn = self.wand.markers_at(t_s), self.wand.shown(t_s)
            m = len(points)
        else:
            figure, m, k = self._figure_at(t_s), len(self.markerset.names), len(self.body.names)
            points = figure[:m]
            if self.spec.stray_markers:  # then the strays: those carried, those in the lab, in order
                strays = np.concatenate([figure[m + 2 * k :], self._lab_strays])[self._stray_order]
                points = np.concatenate([points, strays])
            worn = self._worn_after if t_s >= self.spec.static_s or self.spec.walk_in_mm else np.ones(m, bool)
            worn = np.append(worn, np.ones(len(points) - m, bool))  # strays are always there
        radius = self.spec.marker_diameter_mm / 2 if self.wand is not None else self._point_radius_mm
        proj, depth = self._project(points, cameras)
        focal = self._focal[list(cameras), None]
        with np.errstate(invalid="ignore", divide="ignore"):
            diameters = np.where(depth > 0, focal * 2 * radius / depth, np.nan)
        w, h = self.spec.rig.resolution
        inside = (
            (depth > 0)
            & (proj[..., 0] >= -0.5)
            & (proj[..., 0] <= w - 0.5)
            & (proj[..., 1] >= -0.5)
            & (proj[..., 1] <= h - 0.5)
        )
        seen = inside & worn[None, :]
        if self.wand is None and (self.spec.occlusion or self.spec.occluders):
            capsules = (
                [
                    occlusion.Capsules(
                        self.body.names, figure[None, m : m + k], figure[None, m + k : m + 2 * k], self.body.radius_mm
                    )
                ]
                if self.spec.occlusion
                else []
            )
            if self.spec.occluders:
                capsules.append(occlusion.occluders_at(self.spec.occluders, t_s))
            seen &= occlusion.visible(
                self._centres[list(cameras)], points, occlusion.joined(*capsules), 0, marker_radius_mm=radius
            )
        strays = StrayTruth(points[m:], proj[:, m:], seen[:, m:], diameters[:, m:], depth[:, m:])
        return Truth(
            t_s,
            self.markerset,
            points[:m],
            proj[:, :m],
            seen[:, :m],
            diameters[:, :m],
            depth[:, :m],
            cameras,
            strays,
            names=None if self.wand is None else self.wand.names,
        )

    def _project(self, markers: np.ndarray, cameras: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        """The image points ``(C, M, 2)`` px of ``markers`` ``(M, 3)`` mm in the cameras of indices ``cameras`` (NaN
        behind a camera, as :meth:`~mocapd.daemon.rig.cameras.Camera.project` has them) and their depths
        ``(C, M)`` mm."""
        if self._P is None:
            models = [self.cameras[i] for i in cameras]
            return np.stack([c.project(markers) for c in models]), np.stack([c.depth_mm(markers) for c in models])
        P = self._P[list(cameras)]
        image = markers @ P[:, :, :3].transpose(0, 2, 1) + P[:, None, :, 3]  # (C, M, 3): (z·u, z·v, z)
        depth = image[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(depth[..., None] > 0, image[..., :2] / image[..., 2:], np.nan), depth

    def centroids(self, camera: int, t_s: float) -> tuple[np.ndarray, ...]:
        """What camera ``camera`` (its index) sees at ``t_s`` as a detector gives it, without an image (for
        ``centroids_only``): ``raw_px`` (N, 2) px, ``area_px``, ``diameter_px``, ``roundness`` (N,) float64 and
        ``flags`` (N,) uint8 of the markers and stray markers it sees and of its static reflections, row by row as
        a detector meets them. Each centroid is the projection moved by a normal noise of ``centroid_noise_px``,
        the instant's draw for that camera and point (:meth:`_centroid_noise`); its area that of a disk of its
        projected diameter, its roundness 1, no flags. Unlike an image's, markers never merge and none is too faint
        or too small to be found. The truth is that of the cameras this world makes (:attr:`renders`; every
        camera's in a world whose workers make them): the cameras exposed on one pulse share it."""
        row = self._rows.get(camera)
        truth = self.truth(t_s, self._every if row is None else self.renders)
        row = camera if row is None else row
        more, own = truth.strays, self._reflections[camera]
        points = np.concatenate([truth.projections_px[row], more.projections_px[row], own[:, :2]])
        diameters = np.concatenate([truth.diameters_px[row], more.diameters_px[row], own[:, 2]])
        seen = np.concatenate([truth.visible[row], more.visible[row], np.ones(len(own), bool)])
        raw = points[seen] + self._centroid_noise(t_s, len(points) - len(own))[camera, : len(points)][seen]
        order = np.lexsort((raw[:, 0], raw[:, 1]))
        raw, d = raw[order], diameters[seen][order]
        return raw, np.pi / 4 * d**2, d, np.ones(len(d)), np.zeros(len(d), np.uint8)

    def _draw_centroid_noise(self, t_s: float, points: int) -> np.ndarray:
        """The centroids' noise at ``t_s``: ``(C, P, 2)`` px for each camera of the rig and each point a camera can
        see (the ``points`` in the world, markers then stray markers, then its static reflections), drawn from the
        seed and the instant (µs) alone: the same in any world of the scenario, whatever its cameras exposed before
        or which of them it makes. Read-only (shared by the cameras)."""
        shape = (len(self.cameras), points + max(len(r) for r in self._reflections), 2)
        rng = np.random.default_rng([self.spec.seed, 4, round(t_s * 1e6)])  # (4: the cameras use 1–3)
        noise = rng.normal(0.0, self.spec.centroid_noise_px, shape)
        noise.flags.writeable = False
        return noise

    def sense(self, camera: int, t_s: float) -> Callable[[], tuple[np.ndarray, ...]]:
        """:meth:`centroids` in two steps, as :meth:`expose` gives a frame: this call starts them, and calling what it
        returns gives them (with render workers, they are computed in between, outside this process). The
        centroids of one camera are given in the order asked."""
        if self._workers is not None:
            self.now_s = max(self.now_s, t_s)
            return self._workers.sense(camera, t_s)
        return functools.partial(self._sense_here, camera, t_s)

    def _sense_here(self, camera: int, t_s: float) -> tuple[np.ndarray, ...]:
        found = self.centroids(camera, t_s)
        self._painted_ns[camera] = time.monotonic_ns()
        return found

    def render(self, camera: int, t_s: float, *, exposure_us: float, gain_db: float) -> np.ndarray:
        """Camera ``camera``'s ``(h, w)`` uint8 image of the world at ``t_s`` (a buffer of its pool, when there is
        one). One camera renders at a time: the renders are many small numpy calls, and threads doing them at once
        only slow each other down; with render workers, each worker renders one batch at a time, outside this
        process."""
        return self.expose(camera, t_s, exposure_us=exposure_us, gain_db=gain_db)()

    def expose(self, camera: int, t_s: float, *, exposure_us: float, gain_db: float) -> Callable[[], np.ndarray]:
        """:meth:`render`'s frame in two steps: this call starts it, and calling what it returns gives it (with
        render workers, the frame is rendered in between, outside this process; in process, by that call). The
        frames of one camera are given in the order they are exposed."""
        if self._workers is not None:
            self.now_s = max(self.now_s, t_s)
            return self._workers.expose(camera, t_s, exposure_us=exposure_us, gain_db=gain_db)
        return functools.partial(self._render_here, RenderRequest(camera, t_s, exposure_us, gain_db))

    def _render_here(self, request: RenderRequest) -> np.ndarray:
        (frame,) = self.render_many([request])
        if isinstance(frame, Exception):
            raise frame
        self._painted_ns[request.camera] = time.monotonic_ns()
        return frame

    def painted_ns(self, camera: int) -> int:
        """When the frame that camera ``camera`` was given last (by what :meth:`expose` or :meth:`sense` returned)
        was painted or its centroids computed (host ``time.monotonic_ns``; 0: none yet)."""
        return self._painted_ns.get(camera, 0) if self._workers is None else self._workers.painted_ns[camera]

    def render_many(self, requests: Sequence[RenderRequest]) -> list[np.ndarray | Exception]:
        """The frames of ``requests`` (of cameras this world renders, :attr:`renders`), in order, or for a request
        that failed its error, which leaves the others as they would be without it. Their spots are laid out once
        per instant for all the cameras (:meth:`prepare`) and painted together (:func:`~.render.paint`: every
        patch of one size in one go), and each frame is the one :meth:`render` gives alone, bit for bit: each
        camera's renderer draws its random numbers in the order of its requests. What a render worker does with
        the requests waiting for it."""
        frames: list[np.ndarray | Exception] = []
        jobs: list[Job] = []
        cameras: set[int] = set()
        with self._rendering:
            for r in requests:
                if r.camera in cameras:  # its second frame here: the first painted before, into its buffer
                    paint(jobs)
                    jobs, cameras = [], set()
                try:
                    frame, job = self._job(r)
                except Exception as e:
                    frames.append(e)
                    continue
                jobs.append(job)
                cameras.add(r.camera)
                frames.append(frame.view())  # the consumer's Frame makes its view read-only, not the buffer
            paint(jobs)
        return frames

    def prepare(self, t_s: float) -> None:
        """Lay out the spots of every camera this world renders at ``t_s`` in their frames (cached: all that their
        frames need but the brightness, from the exposure and gain, and the noise); with ``centroids_only``, compute
        the truth their centroids come from (cached)."""
        if self.spec.centroids_only:
            self.truth(t_s, self.renders)
            return
        with self._rendering:
            self._scene(t_s)

    def _scene(self, t_s: float) -> _Scene:
        """The spots of :meth:`prepare` (the caller holds ``_rendering``)."""
        scene = self._scenes.get(t_s)
        if scene is not None:
            return scene
        truth = self.truth(t_s, self.renders)
        seen, centres, diameters, depth = truth.visible, truth.projections_px, truth.diameters_px, truth.depth_mm
        if self.spec.stray_markers:  # drawn as markers are, each camera's after its markers
            more = truth.strays
            seen, centres, diameters, depth = (
                np.concatenate(pair, axis=1)
                for pair in (
                    (seen, more.visible),
                    (centres, more.projections_px),
                    (diameters, more.diameters_px),
                    (depth, more.depth_mm),
                )
            )
        centres, diameters = centres[seen], diameters[seen]
        factors = (REFERENCE_DEPTH_MM / depth[seen]) ** 2
        counts = seen.sum(axis=1)
        stray = None
        if self._strays is not None:  # each camera's strays after its markers
            per_camera, stray_centres, stray_diameters, stray_peaks = self._strays
            at = np.repeat(np.cumsum(counts), per_camera)
            stray = np.insert(np.zeros(len(factors), bool), at, True)
            centres = np.insert(centres, at, stray_centres, axis=0)
            diameters = np.insert(diameters, at, stray_diameters)
            factors = np.insert(factors, at, stray_peaks)
            counts = counts + per_camera
        where = self.renderers[self.renders[0]].layout(counts.tolist(), centres, diameters)
        if len(where.centres_px) < len(centres):
            factors = factors[where.keep]
            stray = None if stray is None else stray[where.keep]
        scene = self._scenes[t_s] = _Scene(where, factors, stray)
        while len(self._scenes) > 16:
            self._scenes.popitem(last=False)
        return scene

    def _job(self, r: RenderRequest) -> tuple[np.ndarray, Job]:
        """The frame of request ``r`` (a buffer of its camera's pool, or a new one) and the job that paints it."""
        where, factors, stray = self._scene(r.t_s)
        row = self._rows[r.camera]
        a, b = where.starts[row], where.starts[row + 1]
        scale = (r.exposure_us / REFERENCE_EXPOSURE_US) * 10 ** (r.gain_db / 20)
        marker = self.spec.brightness_dn * scale
        peaks = factors[a:b] * (marker if stray is None else np.where(stray[a:b], scale, marker))
        renderer, pooled = self.renderers[r.camera], self.pools is not None and self.spec.noise
        frame = None if pooled else renderer.blank(noise=self.spec.noise)  # its draw first, as in render
        spots = renderer.spots_in(
            where.boxes[row], where.centres_px[a:b], where.diameters_px[a:b], peaks, noise=self.spec.noise
        )
        return self.pools[r.camera].take(spots) if pooled else (frame, Job(rows(frame), spots))

    def camera(self, camera_id: str) -> SimCamera:
        """The simulated camera ``camera_id`` of this world (one object per id)."""
        if camera_id not in self._sim_cameras:
            self._sim_cameras[camera_id] = SimCamera(self, self.index(camera_id))
        return self._sim_cameras[camera_id]

    def faults(self, camera_id: str) -> FaultSpec:
        return next((f for f in self.spec.faults if f.camera == camera_id), FaultSpec(camera_id))


_default: SimWorld | None = None


def default_world() -> SimWorld:
    """The world ``sim://`` URLs resolve against: the default spec, unless :func:`install` set another."""
    global _default
    if _default is None:
        _default = SimWorld(realtime=True)
    return _default


def install(world: SimWorld | None) -> None:
    """Make ``world`` the one ``sim://camN`` URLs resolve against (None: the default one again)."""
    global _default
    _default = world


def fire_installed(index: int, t_board_us: int, t_host_ns: int | None = None) -> None:
    """Fire pulse ``index`` on the trigger line of the installed world (what ``sim-trigger://`` boards are wired
    to, so that they expose ``sim://`` cameras); nothing when no world is installed."""
    if _default is not None:
        _default.line.fire(index, t_board_us, t_host_ns)
