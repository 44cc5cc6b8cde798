"""Marker images: bright, blurred round spots on a dark, noisy sensor.

A marker's image is a disk of the marker's projected diameter, blurred by the lens (a Gaussian point-spread
function), sampled at the pixel centres (pixel (u, v) has its centre at integer coordinates, as in OpenCV)::

    I(ρ) = peak · ½ erfc((ρ − d/2) / (√2 σ))

which is round, flat-topped for large spots and nearly Gaussian for small ones, and whose sampled intensity-weighted
centroid is the projected point to far better than 0.01 px (the profile is smooth at the pixel scale). Spots that
overlap add, as light on a sensor does, so nearby markers merge. The sensor adds read noise and shot noise; values
clip at 255.

Speed: the background (dark level plus read noise) is drawn once into a buffer taller than the image, and each frame
copies the rows from a random offset — one contiguous copy, the floor for a frame the camera must hand out. Spots are
evaluated in small patches of one size per frame, all at once — and those of many frames (:func:`paint`, a render
worker's cameras exposed on one pulse) together, a group per patch size — and added box after box in C
(``sim/_boxes.c``: overlapping spots add up, as light does), which also gives a pooled frame its background back
where its last spots were.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from scipy.special import erfc

from . import _boxes

MARGIN_PX = 3
"""Patch margin beyond the spot's radius, in PSF sigmas (the profile is < 0.2 % of peak there)."""

_TABLE_STEPS = 1024
"""Steps per unit of the edge profile's argument in its look-up table (evaluating erfc itself costs 10× more)."""
_TABLE_REACH = 8.0
_EDGE = erfc(np.arange(-_TABLE_REACH, _TABLE_REACH, 1 / _TABLE_STEPS) + 0.5 / _TABLE_STEPS).astype(np.float32) / 2
"""½ erfc(x) at the centres of steps of 1/1024 over ±8: nearest look-up is within 0.06 % of the peak."""


@functools.lru_cache(maxsize=4)
def _background(w: int, h: int, level: float, noise_sd: float, *, quantise: bool = True) -> np.ndarray:
    """``(h, w)`` of ``level`` plus Gaussian noise of ``noise_sd``: uint8 (quantised) or float32; read-only."""
    noise = level + noise_sd * np.random.default_rng(0).standard_normal((h, w), dtype=np.float32)
    out = np.clip(np.rint(noise), 0, 255).astype(np.uint8) if quantise else noise
    out.flags.writeable = False
    return out


class Boxes(NamedTuple):
    """Boxes of one size wholly inside a frame (or each inside one of the frames that are rows of one canvas,
    :class:`Rows`): their top-left pixels ``corners`` ``(N, 2)`` (x, y) px and their ``size`` ``(h, w)`` px."""

    corners: np.ndarray
    size: tuple[int, int]

    def add(self, patches: np.ndarray, frame: np.ndarray) -> None:
        """Add ``patches`` ``(N, h, w)`` float32 DN ≥ 0, one per box, to ``frame`` ``(H, W)`` uint8 in place,
        rounded and saturating at 255; where boxes overlap, each patch adds to the sum of those before it."""
        _boxes.add(frame, self.corners, patches)


NO_BOXES = Boxes(np.zeros((0, 2), np.int64), (1, 1))


@functools.lru_cache(maxsize=64)
def _steps(n: int, scale: float) -> np.ndarray:
    """``(n,)`` float32, read-only: ``0, scale, 2·scale, ...``."""
    out = (np.arange(n) * scale).astype(np.float32)
    out.flags.writeable = False
    return out


class SpotRenderer:
    """Renders frames of ``resolution`` (w, h) px. ``dark_dn`` is the background level, ``read_noise_dn`` the sensor's
    read noise (SD, DN), ``shot_noise`` scales photon noise (SD = ``shot_noise·√I``), ``psf_sigma_px`` is the
    lens blur. Deterministic given ``seed``, which picks the windows of the noise buffers (shared by all renderers,
    so that many cameras stay in the processor's cache)."""

    def __init__(
        self,
        resolution: tuple[int, int],
        *,
        dark_dn: float = 6.0,
        read_noise_dn: float = 1.5,
        shot_noise: float = 0.3,
        psf_sigma_px: float = 0.7,
        seed: int = 0,
        pad_rows: int = 256,
    ):
        w, h = resolution
        self.resolution = (w, h)
        self.psf_sigma_px = psf_sigma_px
        self.shot_noise = shot_noise
        self.pad_rows = pad_rows
        self._background = _background(w, h + pad_rows, dark_dn, read_noise_dn)
        self._shot_noise = _background(1 << 16, 1, 0.0, shot_noise, quantise=False)[0]
        self._middle, self._half = np.array([(w - 1) / 2, (h - 1) / 2]), np.array([w / 2, h / 2])
        self._scale = _TABLE_STEPS / (np.sqrt(2) * psf_sigma_px)
        """Steps of the edge profile's table per px."""
        self.seed = seed
        self._rng = np.random.default_rng(seed)

    def render(
        self, centres_px: np.ndarray, diameters_px: np.ndarray, peaks_dn: np.ndarray, *, noise: bool = True
    ) -> np.ndarray:
        """A new ``(h, w)`` uint8 frame with a spot per row of ``centres_px`` ``(N, 2)`` (u, v) px, of
        ``diameters_px`` ``(N,)`` and peak brightness ``peaks_dn`` ``(N,)`` DN. Spots off the image, or with NaN
        centres, are skipped; spots cut by the edge are drawn in part. ``noise=False`` gives a black background
        and noise-free spots (for tests)."""
        frame = self.blank(noise=noise)
        self.paint(frame, centres_px, diameters_px, peaks_dn, noise=noise)
        return frame

    def blank(self, *, noise: bool = True) -> np.ndarray:
        """A new ``(h, w)`` uint8 frame without spots: a random window of the noise background (one contiguous
        copy), or black without ``noise``."""
        if noise:
            return self.background(int(self._rng.random() * self.pad_rows)).copy()
        w, h = self.resolution
        return np.zeros((h, w), np.uint8)

    def background(self, offset: int) -> np.ndarray:
        """The read-only ``(h, w)`` noise background whose rows start ``offset`` (< ``pad_rows``) down the buffer."""
        return self._background[offset : offset + self.resolution[1]]

    def paint(
        self,
        frame: np.ndarray,
        centres_px: np.ndarray,
        diameters_px: np.ndarray,
        peaks_dn: np.ndarray,
        *,
        noise: bool = True,
    ) -> Boxes:
        """Add the spots (as :meth:`render` describes them) to ``frame`` ``(h, w)`` uint8 in place, saturating
        at 255; returns the boxes painted (:meth:`spots`, then :func:`paint`)."""
        spots = self.spots(centres_px, diameters_px, peaks_dn, noise=noise)
        paint([Job(rows(frame), spots)])
        return spots.boxes

    def spots(
        self, centres_px: np.ndarray, diameters_px: np.ndarray, peaks_dn: np.ndarray, *, noise: bool = True
    ) -> Spots:
        """The spots of one frame (as :meth:`render` describes them), ready for :func:`paint` (:meth:`layout`,
        then :meth:`spots_in`)."""
        c = np.asarray(centres_px, dtype=np.float64).reshape(-1, 2)
        d = np.asarray(diameters_px, dtype=np.float64).reshape(-1)
        peaks = np.asarray(peaks_dn, dtype=np.float64).reshape(-1)
        where = self.layout([len(d)], c, d)
        return self.spots_in(where.boxes[0], where.centres_px, where.diameters_px, peaks[where.keep], noise=noise)

    def layout(self, counts: Sequence[int], centres_px: np.ndarray, diameters_px: np.ndarray) -> Layout:
        """Where the spots of ``len(counts)`` frames go, frames of this renderer's resolution and PSF (or of any
        renderer like it), all at once: frame f's spots are the next ``counts[f]`` rows of ``centres_px`` ``(K,
        2)`` (u, v) px and ``diameters_px`` ``(K,)`` px, float64 (as :meth:`render` has them). A frame's spots go
        in patches of one size for all of them, the largest spot's, inside the frame: each holds every pixel whose
        centre is within ``(size − 1) / 2`` of its spot's (a patch that crosses the frame's edge is moved inside;
        it still holds its spot's part in the frame)."""
        c, d = centres_px, diameters_px
        reach = d / 2 + MARGIN_PX * self.psf_sigma_px
        keep = (np.abs(c - self._middle) < self._half + reach[:, None]).all(axis=1) & (d > 0)  # NaN: False
        if len(counts) == 1:
            starts = [0, int(np.count_nonzero(keep))]
        else:
            kept = np.zeros(len(d) + 1, np.intp)
            np.cumsum(keep, out=kept[1:])
            starts = kept[list(itertools.accumulate(counts, initial=0))].tolist()
        if starts[-1] < len(d):
            c, d, reach = c[keep], d[keep], reach[keep]
        w, h = self.resolution
        boxes = [NO_BOXES] * len(counts)
        full = [f for f in range(len(counts)) if starts[f + 1] > starts[f]]
        if not full:
            return Layout(keep, c, d, starts, boxes)
        if len(full) == 1:  # one frame's spots: one size, one room for all
            sizes = [math.ceil(2 * reach.max()) + 1]
            shapes = [(min(sizes[0], h), min(sizes[0], w))]
            half, room = (sizes[0] - 1) / 2, (w - shapes[0][1], h - shapes[0][0])
        else:  # each spot's frame's
            sizes = [math.ceil(2 * m) + 1 for m in np.maximum.reduceat(reach, [starts[f] for f in full]).tolist()]
            shapes = [(min(size, h), min(size, w)) for size in sizes]
            lengths = [starts[f + 1] - starts[f] for f in full]
            half = np.repeat([(size - 1) / 2 for size in sizes], lengths)[:, None]
            room = np.repeat([(w - box_w, h - box_h) for box_h, box_w in shapes], lengths, axis=0)
        corners = np.minimum(np.maximum(np.ceil(c - half).astype(np.int64), 0), room)
        for f, shape in zip(full, shapes):
            boxes[f] = Boxes(corners[starts[f] : starts[f + 1]], shape)
        return Layout(keep, c, d, starts, boxes)

    def spots_in(
        self,
        boxes: Boxes,
        centres_px: np.ndarray,
        diameters_px: np.ndarray,
        peaks_dn: np.ndarray,
        *,
        noise: bool = True,
    ) -> Spots:
        """The spots of one frame, one per box of ``boxes`` (of :meth:`layout`), of ``centres_px`` ``(N, 2)``,
        ``diameters_px`` and ``peaks_dn`` ``(N,)``, ready for :func:`paint`. With noise, the shot noise's random
        numbers are drawn here: one draw of this renderer's generator per frame with spots."""
        if not len(boxes.corners) or not noise or self.shot_noise <= 0:
            return Spots(centres_px, diameters_px, peaks_dn, boxes, self._scale, None)
        shot = self._shot_noise_window((len(boxes.corners), *boxes.size))
        return Spots(centres_px, diameters_px, peaks_dn, boxes, self._scale, shot)

    def _shot_noise_window(self, shape: tuple[int, ...]) -> np.ndarray:
        """``(prod(shape),)`` float32 of Gaussian noise of SD ``shot_noise``: a random window of the shared buffer,
        or new draws when it is too short."""
        size = math.prod(shape)
        if size > len(self._shot_noise):
            return self.shot_noise * self._rng.standard_normal(size, dtype=np.float32)
        start = int(self._rng.random() * (len(self._shot_noise) - size))
        return self._shot_noise[start : start + size]


class Layout(NamedTuple):
    """Where the spots of F frames go (:meth:`SpotRenderer.layout`): ``keep`` ``(K,)`` bool, the spots given that
    are drawn (in their frame, of a diameter > 0), whose ``centres_px`` ``(N, 2)`` and ``diameters_px`` ``(N,)``
    follow; frame f's are those from ``starts[f]`` to ``starts[f + 1]``, in its ``boxes[f]``."""

    keep: np.ndarray
    centres_px: np.ndarray
    diameters_px: np.ndarray
    starts: list[int]
    boxes: list[Boxes]


class Spots(NamedTuple):
    """The spots of one frame, ready to paint (:meth:`SpotRenderer.spots`): ``centres_px`` ``(N, 2)`` (u, v) px,
    ``diameters_px`` and ``peaks_dn`` ``(N,)``, their ``boxes``, the renderer's edge-profile ``scale`` (table steps
    per px) and ``shot``, the shot noise's ``(N·h·w,)`` standard normal numbers times its SD (None: no noise)."""

    centres_px: np.ndarray
    diameters_px: np.ndarray
    peaks_dn: np.ndarray
    boxes: Boxes
    scale: float
    shot: np.ndarray | None


class Rows(NamedTuple):
    """A frame ``(h, w)`` as the rows from ``row`` of ``canvas`` ``(R, w)``, an array of the memory that holds it
    (:func:`rows`), which ``key`` names: the boxes of frames on one canvas are copied and painted together."""

    canvas: np.ndarray
    row: int
    key: tuple[int, int]


def rows(frame: np.ndarray) -> Rows:
    """``frame`` ``(h, w)`` as rows of the C-contiguous array that holds it (the buffers of many frame pools in one
    block of memory, say), or of itself."""
    root, at = frame, frame.__array_interface__["data"][0]
    while isinstance(root.base, np.ndarray):
        root = root.base
    if root is not frame and root.flags.c_contiguous and root.dtype == frame.dtype:
        pitch, start = frame.strides[0], at - root.__array_interface__["data"][0]
        rows_only = frame.strides == (frame.shape[1] * frame.itemsize, frame.itemsize)
        if rows_only and not root.nbytes % pitch and not start % pitch:
            canvas = root.reshape(-1, frame.shape[1])
            return Rows(canvas, start // pitch, (at - start, len(canvas)))
    return Rows(frame, 0, (at, len(frame)))


class Job(NamedTuple):
    """A frame to paint (:func:`paint`): the ``target`` rows that it is, its ``spots``, and ``restore``: boxes to
    copy first into it from their source rows (a pool's buffer given back its background; None: nothing)."""

    target: Rows
    spots: Spots
    restore: tuple[Rows, Boxes] | None = None


def paint(jobs: Sequence[Job]) -> None:
    """Paint each job's spots into its frame ``(h, w)`` uint8, in place, saturating at 255, once its boxes to
    restore are restored. All the jobs' boxes of one size on one canvas are restored together, their patches are
    computed together (one group per patch size, edge profile, noise or not, and canvas), and added together by
    :meth:`Boxes.add` (boxes in two frames never overlap, and a frame's boxes are added in their order): each frame's
    pixels are those it would get painted alone, bit for bit (the same float32 operations on each number, the same
    additions on each pixel)."""
    restores: dict[tuple, list[Job]] = {}
    groups: dict[tuple, list[Job]] = {}
    for job in jobs:
        if job.restore is not None and len(job.restore[1].corners):
            source, boxes = job.restore
            restores.setdefault((source.key, job.target.key, boxes.size), []).append(job)
        s = job.spots
        if len(s.boxes.corners):
            groups.setdefault((s.boxes.size, s.scale, s.shot is not None, job.target.key), []).append(job)
    for (_, _, size), members in restores.items():
        boxes = [j.restore[1] for j in members]
        x, y = _on_canvas(boxes, [0] * len(members)).T
        source_y = y + _row_of_each(boxes, [j.restore[0].row for j in members])
        target_y = y + _row_of_each(boxes, [j.target.row for j in members])
        source, target = members[0].restore[0].canvas, members[0].target.canvas
        _boxes.copy(target, np.column_stack([x, target_y]), source, np.column_stack([x, source_y]), size)
    for (size, scale, noisy, _), members in groups.items():
        parts = [j.spots for j in members]
        if len(parts) == 1:
            (s,) = parts
            c, d, peaks, corners, shot = s.centres_px, s.diameters_px, s.peaks_dn, s.boxes.corners, s.shot
        else:
            c, d, peaks, corners = (np.concatenate(a) for a in zip(*(s[:3] + (s.boxes.corners,) for s in parts)))
            shot = np.concatenate([s.shot for s in parts]) if noisy else None
        spots = _spots(c, d, peaks, corners, size, scale, shot)
        on_canvas = _on_canvas([s.boxes for s in parts], [j.target.row for j in members])
        Boxes(on_canvas, size).add(spots, members[0].target.canvas)


def _on_canvas(boxes: Sequence[Boxes], rows: Sequence[int]) -> np.ndarray:
    """The corners ``(N, 2)`` of all ``boxes``, each moved down by its frame's first row on their canvas."""
    if len(boxes) == 1:
        return boxes[0].corners + (0, rows[0]) if rows[0] else boxes[0].corners
    corners = np.concatenate([b.corners for b in boxes])
    if any(rows):
        corners[:, 1] += _row_of_each(boxes, rows)
    return corners


def _row_of_each(boxes: Sequence[Boxes], rows: Sequence[int]) -> np.ndarray | int:
    """``rows[i]`` for each box of ``boxes[i]``, ``(N,)`` (or the one row of one set of boxes)."""
    if len(boxes) == 1:
        return rows[0]
    return np.repeat(rows, [len(b.corners) for b in boxes])


def _spots(
    centres_px: np.ndarray,
    diameters_px: np.ndarray,
    peaks_dn: np.ndarray,
    corners: np.ndarray,
    size: tuple[int, int],
    scale: float,
    shot: np.ndarray | None,
) -> np.ndarray:
    """``(N, h, w)`` float32 DN ≥ 0: the spots of ``centres_px`` ``(N, 2)`` (u, v) px, ``diameters_px`` and
    ``peaks_dn`` ``(N,)`` sampled at the pixel centres of their boxes of ``size`` at ``corners`` ``(N, 2)``, with
    the edge profile's table at ``scale`` steps per px, and the shot noise ``shot`` ``(N·h·w,)`` (as
    :class:`Spots` has them) unless None."""
    box_h, box_w = size
    steps = _steps(max(box_h, box_w), scale)
    offsets = ((corners - centres_px) * scale).astype(np.float32)[:, :, None] + steps  # (N, 2, max(h, w))
    np.square(offsets, out=offsets)  # (u, v)² of the boxes' pixels from their spots' centres, steps²
    arg = offsets[:, 1, :box_h, None] + offsets[:, 0, None, :box_w]
    np.sqrt(arg, out=arg)  # ρ in steps: rows v, columns u
    arg += (_TABLE_REACH * _TABLE_STEPS - scale / 2 * diameters_px).astype(np.float32)[:, None, None]
    spots = _EDGE.take(arg.astype(np.intp), mode="clip")
    spots *= peaks_dn.astype(np.float32)[:, None, None]
    if shot is not None:
        noise = np.sqrt(spots)
        noise *= shot.reshape(spots.shape)
        spots += noise
        np.maximum(spots, 0, out=spots)
    return spots


@dataclasses.dataclass(eq=False)
class Lending:
    """How a camera lends the ``size`` buffers of its pool (:mod:`mocapd.drivers.camera` has the rule): ``held``, the
    buffers of the frames it handed out and that were not released yet, into which no frame is rendered; ``latest``,
    the buffer of the frame rendered last (−1: none yet)."""

    size: int
    held: set[int] = dataclasses.field(default_factory=set)
    latest: int = -1


class FramePool:
    """``size`` frames of one renderer, like a camera driver's buffer pool. Frame k (from 0) gets window k mod
    ``size`` of the noise background (so the read noise of a pixel repeats every ``size`` frames; the shot noise
    does not) and goes into the buffer painted longest ago that no frame handed out holds (:attr:`lending`): buffer
    k mod ``size`` while none is held, and never one of the frames rendered ahead of their pulse, the latest. A
    buffer that holds the frame's window already gets back only the boxes its last spots covered, so that a frame
    costs what its spots cost, not its pixels; another one gets the whole window. A frame that no one holds is valid
    until ``size`` more have been rendered. ``buffers``, ``(size, h, w)`` uint8 (shared
    memory, say), holds the frames; without it the pool allocates its own."""

    def __init__(self, renderer: SpotRenderer, size: int, *, buffers: np.ndarray | None = None):
        if size < 1:
            raise ValueError("a frame pool needs at least one buffer")
        self.renderer = renderer
        rng = np.random.default_rng(renderer.seed)
        self._backgrounds = [renderer.background(int(rng.random() * renderer.pad_rows)) for _ in range(size)]
        if buffers is None:
            buffers = np.empty((size, *self._backgrounds[0].shape), np.uint8)
        elif buffers.shape != (size, *self._backgrounds[0].shape) or buffers.dtype != np.uint8:
            raise ValueError(f"a frame pool of {size} needs ({size}, h, w) uint8 buffers, got {buffers.shape}")
        buffers[:] = self._backgrounds
        self._frames = list(buffers)
        self._rows = [rows(f) for f in self._frames]
        self._background_rows = [rows(b) for b in self._backgrounds]
        self._boxes = [NO_BOXES] * size
        self._windows = list(range(size))
        """The window of the noise background in each buffer."""
        self._rendered = 0
        self._painted = list(range(-size, 0))
        """The take that painted each buffer last (before the first, in their order)."""
        self.lending = Lending(size)

    def render(self, centres_px: np.ndarray, diameters_px: np.ndarray, peaks_dn: np.ndarray) -> np.ndarray:
        """The next buffer, with these spots (as :meth:`SpotRenderer.render`, with noise)."""
        frame, job = self.take(self.renderer.spots(centres_px, diameters_px, peaks_dn))
        paint([job])
        return frame.view()  # the consumer's Frame makes its view read-only, not the buffer

    def take(self, spots: Spots) -> tuple[np.ndarray, Job]:
        """The next frame's buffer (it becomes ``lending.latest``), and the job that paints ``spots`` into it once
        the boxes of its last spots are given back their background (:func:`paint`, which must run before this
        pool's next take)."""
        turn, held = self._rendered % len(self._frames), self.lending.held
        i = self.lending.latest = min(set(range(len(self._frames))) - held, key=self._painted.__getitem__)
        self._painted[i] = self._rendered
        self._rendered += 1
        restore = (self._background_rows[turn], self._boxes[i])
        if self._windows[i] != turn:  # off its turn: the background of this frame's, whole
            self._frames[i][:] = self._backgrounds[turn]
            self._windows[i], restore = turn, None
        self._boxes[i] = spots.boxes
        return self._frames[i], Job(self._rows[i], spots, restore)
