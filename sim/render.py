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
evaluated in small patches only, all at once, and added patch by patch (overlapping spots add up).
"""

from __future__ import annotations

import functools

import cv2
import numpy as np
from scipy.special import erfc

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


class SpotRenderer:
    """Renders frames of ``resolution`` (w, h) px. ``dark_dn`` is the background level, ``read_noise_dn`` the sensor's
    read noise (SD, DN), ``shot_noise`` scales photon noise (SD = ``shot_noise·√I``), ``psf_sigma_px`` is the
    lens blur. Deterministic given ``seed``, which picks the windows of the noise buffers (shared by all renderers,
    so that many cameras stay in the processor's cache)."""

    def __init__(self, resolution: tuple[int, int], *, dark_dn: float = 6.0, read_noise_dn: float = 1.5,
                 shot_noise: float = 0.3, psf_sigma_px: float = 0.7, seed: int = 0, pad_rows: int = 256):
        w, h = resolution
        self.resolution = (w, h)
        self.psf_sigma_px = psf_sigma_px
        self.shot_noise = shot_noise
        self.pad_rows = pad_rows
        self._background = _background(w, h + pad_rows, dark_dn, read_noise_dn)
        self._unit_noise = _background(1 << 16, 1, 0.0, 1.0, quantise=False)[0]
        self.seed = seed
        self._rng = np.random.default_rng(seed)

    def render(self, centres_px: np.ndarray, diameters_px: np.ndarray, peaks_dn: np.ndarray,
               *, noise: bool = True) -> np.ndarray:
        """A new ``(h, w)`` uint8 frame with a spot per row of ``centres_px`` ``(N, 2)`` (u, v) px, of
        ``diameters_px`` ``(N,)`` and peak brightness ``peaks_dn`` ``(N,)`` DN. Spots off the image, or with NaN
        centres, are skipped; spots cut by the edge are drawn in part. ``noise=False`` gives a black background
        and noise-free spots (for tests)."""
        w, h = self.resolution
        if noise:
            frame = self.background(int(self._rng.random() * self.pad_rows)).copy()   # one contiguous copy
        else:
            frame = np.zeros((h, w), np.uint8)
        self.paint(frame, centres_px, diameters_px, peaks_dn, noise=noise)
        return frame

    def background(self, offset: int) -> np.ndarray:
        """The read-only ``(h, w)`` noise background whose rows start ``offset`` (< ``pad_rows``) down the buffer."""
        return self._background[offset:offset + self.resolution[1]]

    def paint(self, frame: np.ndarray, centres_px: np.ndarray, diameters_px: np.ndarray, peaks_dn: np.ndarray,
              *, noise: bool = True) -> list[tuple[int, int, int, int]]:
        """Add the spots (as :meth:`render` describes them) to ``frame`` in place; returns the boxes painted,
        ``(y0, x0, y1, x1)`` px, clipped to the frame."""
        w, h = self.resolution
        c = np.asarray(centres_px, dtype=np.float64).reshape(-1, 2)
        d = np.asarray(diameters_px, dtype=np.float64).reshape(-1)
        reach = d / 2 + MARGIN_PX * self.psf_sigma_px
        keep = (np.isfinite(c).all(axis=1) & (c[:, 0] + reach > -0.5) & (c[:, 0] - reach < w - 0.5)
                & (c[:, 1] + reach > -0.5) & (c[:, 1] - reach < h - 0.5) & (d > 0))
        if not keep.any():
            return []
        c, d, reach = c[keep], d[keep], reach[keep]
        peak = np.asarray(peaks_dn, dtype=np.float64).reshape(-1)[keep]
        size = int(np.ceil(2 * reach.max())) + 2
        x0 = np.floor(c[:, 0] - size / 2).astype(int) + 1
        y0 = np.floor(c[:, 1] - size / 2).astype(int) + 1
        steps = np.arange(size)
        du = ((x0[:, None] + steps) - c[:, :1]).astype(np.float32)   # (N, S) pixel-centre offsets, px
        dv = ((y0[:, None] + steps) - c[:, 1:]).astype(np.float32)
        scale = np.float32(_TABLE_STEPS / (np.sqrt(2) * self.psf_sigma_px))
        arg = np.sqrt(np.square(du)[:, None, :] + np.square(dv)[:, :, None])   # (N, S, S) ρ: rows v, columns u
        arg -= (d / 2).astype(np.float32)[:, None, None]
        arg *= scale
        arg += np.float32(_TABLE_REACH * _TABLE_STEPS)
        index = arg.astype(np.intp)
        np.clip(index, 0, len(_EDGE) - 1, out=index)
        spots = _EDGE.take(index)
        spots *= peak.astype(np.float32)[:, None, None]
        if noise and self.shot_noise > 0:
            start = int(self._rng.random() * (len(self._unit_noise) - spots.size))
            spots += self.shot_noise * np.sqrt(spots) * self._unit_noise[start:start + spots.size].reshape(spots.shape)
            np.maximum(spots, 0, out=spots)
        np.minimum(spots, 255, out=spots)
        patches = np.rint(spots).astype(np.uint8)
        boxes = []
        for i, (x, y) in enumerate(zip(x0.tolist(), y0.tolist())):
            ys, xs, ye, xe = max(y, 0), max(x, 0), min(y + size, h), min(x + size, w)
            if ys < ye and xs < xe:
                region = frame[ys:ye, xs:xe]
                cv2.add(region, patches[i, ys - y:ye - y, xs - x:xe - x], dst=region)   # saturating, in place
                boxes.append((ys, xs, ye, xe))
        return boxes


class FramePool:
    """``size`` frames of one renderer, used in turn, like a camera driver's buffer pool: rendering into a buffer
    restores only the boxes its last spots covered, so a frame costs what its spots cost, not its pixels. Each
    buffer keeps its own window of the noise background (so the read noise of a pixel repeats every ``size``
    frames; the shot noise does not). A frame is valid until ``size`` more have been rendered. ``buffers``, ``(size,
    h, w)`` uint8 (shared memory, say), holds the frames; without it the pool allocates its own."""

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
        self._boxes: list[list[tuple[int, int, int, int]]] = [[] for _ in range(size)]
        self._next = 0
        self.latest = -1
        """The index of the buffer rendered last (−1: none yet)."""

    def render(self, centres_px: np.ndarray, diameters_px: np.ndarray, peaks_dn: np.ndarray) -> np.ndarray:
        """The next buffer, with these spots (as :meth:`SpotRenderer.render`, with noise)."""
        i = self.latest = self._next
        self._next = (i + 1) % len(self._frames)
        frame, background = self._frames[i], self._backgrounds[i]
        for ys, xs, ye, xe in self._boxes[i]:
            frame[ys:ye, xs:xe] = background[ys:ye, xs:xe]
        self._boxes[i] = self.renderer.paint(frame, centres_px, diameters_px, peaks_dn)
        return frame.view()                         # the consumer's Frame makes its view read-only, not the buffer
