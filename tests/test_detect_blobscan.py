"""The detector's single pass in C (``mocapd.daemon._blobscan``): blobs against scipy's 8-connected labelling, the
shapes that union-find must join, borders, masks, thresholds, strides, exactness, and the interpreter lock."""

import sys
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays
from scipy import ndimage

from mocapd.daemon import _blobscan

FIELDS = ("u", "v", "area", "uu", "vv", "uv", "x0", "y0", "x1", "y1", "edge")


def scan(pixels, threshold=40, keep=None) -> np.ndarray:
    """The ``(N, 11)`` records of the pass."""
    return np.frombuffer(_blobscan.scan(pixels, threshold, keep), np.float64).reshape(-1, len(FIELDS))


def reference(pixels, threshold, keep=None) -> np.ndarray:
    """The same records from scipy's labelling (8-connected), in the order of each blob's first pixel."""
    bright = pixels > threshold
    if keep is not None:
        bright &= keep.astype(bool)
    labels, n = ndimage.label(bright, np.ones((3, 3)))
    if not n:
        return np.zeros((0, len(FIELDS)))
    flat = labels.ravel()
    v, u = (c.ravel().astype(np.float64) for c in np.indices(pixels.shape))
    w = np.where(bright, pixels.astype(np.float64) - threshold, 0).ravel()

    def total(x):
        return np.bincount(flat, x, minlength=n + 1)[1:]

    s0 = total(w)
    cu, cv = total(w * u) / s0, total(w * v) / s0
    du, dv = u - np.r_[0, cu][flat], v - np.r_[0, cv][flat]
    first = np.full(n + 1, flat.size)
    np.minimum.at(first, flat, np.arange(flat.size))
    lo_u, lo_v, hi_u, hi_v = (np.full(n + 1, init) for init in (np.inf, np.inf, -np.inf, -np.inf))
    np.minimum.at(lo_u, flat, u), np.minimum.at(lo_v, flat, v)
    np.maximum.at(hi_u, flat, u), np.maximum.at(hi_v, flat, v)
    box = np.column_stack([lo_u[1:], lo_v[1:], hi_u[1:] + 1, hi_v[1:] + 1])
    h, wd = pixels.shape
    edge = (box[:, 0] == 0) | (box[:, 1] == 0) | (box[:, 2] == wd) | (box[:, 3] == h)
    records = np.column_stack([cu, cv, np.bincount(flat, minlength=n + 1)[1:], total(w * du * du) / s0,
                               total(w * dv * dv) / s0, total(w * du * dv) / s0, box, edge])
    return records[np.argsort(first[1:])]


@settings(max_examples=150, deadline=None)
@given(pixels=arrays(np.uint8, st.tuples(st.integers(0, 12), st.integers(0, 150)),
                     elements=st.sampled_from([0, 5, 39, 40, 41, 127, 128, 129, 200, 253, 254, 255])),
       threshold=st.sampled_from([0, 1, 40, 127, 128, 200, 253, 254]), masked=st.booleans(), data=st.data())
def test_the_blobs_are_those_of_an_8_connected_labelling(pixels, threshold, masked, data):
    keep = data.draw(arrays(np.bool_, pixels.shape)) if masked else None
    np.testing.assert_allclose(scan(pixels, threshold, keep), reference(pixels, threshold, keep),
                               rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("density", [0.1, 0.3, 0.45, 0.7])     # 0.45: near 8-connected percolation, tangled blobs
def test_random_frames_of_many_blobs_match_the_labelling(density):
    rng = np.random.default_rng(int(density * 100))
    bright = rng.random((301, 517)) < density
    pixels = np.where(bright, rng.integers(101, 256, bright.shape), rng.integers(0, 101, bright.shape)).astype(np.uint8)
    keep = rng.random(pixels.shape) < 0.9
    for mask in (None, keep):
        records = scan(pixels, 100, mask)
        assert len(records) > 5
        np.testing.assert_allclose(records, reference(pixels, 100, mask), rtol=1e-12, atol=1e-9)


def shape_image(rows: list[str]) -> np.ndarray:
    return np.array([[200 if c == "#" else 0 for c in r] for r in rows], np.uint8)


@pytest.mark.parametrize("rows", [
    ["#.....#", "#.....#", "#.....#", "#.....#", "#######"],          # a U: two branches met by the last row
    ["#.......#", ".#.....#.", "..#...#..", "...#.#...", "....#...."],  # a V, diagonal steps only
    ["#.#.#.#.#", "#.#.#.#.#", "#.#.#.#.#", "#########"],              # a comb: five branches, one run joins all
    ["....#", "...#.", "#.#..", ".#...", "....."],                       # a tick whose older branch starts later
    ["#####", "#...#", "#.#.#", "#...#", "#####"],                       # a ring with a blob in its hole
])
def test_branches_that_meet_late_are_one_blob(rows):
    image = shape_image(rows)
    records = scan(image, 40)
    labels, n = ndimage.label(image > 40, np.ones((3, 3)))
    assert len(records) == n
    big = records[np.argmax(records[:, 2])]
    assert big[2] == np.count_nonzero(labels == labels.flat[np.flatnonzero(image)[0]])
    np.testing.assert_allclose(records, reference(image, 40), rtol=1e-12, atol=1e-12)


def test_pixels_touching_at_a_corner_join_and_a_dark_column_parts():
    image = np.zeros((6, 10), np.uint8)
    image[2, 2] = image[3, 3] = 200                  # diagonal neighbours
    image[2, 6] = image[3, 8] = 200                  # a column apart
    assert scan(image)[:, 2].tolist() == [2.0, 1.0, 1.0]


def test_a_ring_has_the_moments_of_its_pixels_and_not_its_hole():
    v, u = np.mgrid[:60, :70]
    r = np.hypot(u - 30.0, v - 25.0)
    ring = (r < 12) & (r > 6)
    records = scan(np.where(ring, 150, 0).astype(np.uint8), 50)
    assert len(records) == 1
    u_c, v_c, area, uu, vv, uv = records[0, :6]
    assert area == ring.sum()
    np.testing.assert_allclose([u_c, v_c, uu, vv, uv], [30, 25, ((u - 30.0) ** 2)[ring].mean(),
                                                        ((v - 25.0) ** 2)[ring].mean(), 0], atol=1e-9)


@pytest.mark.parametrize("where, edge", [
    ((slice(0, 3), slice(20, 23)), True), ((slice(37, 40), slice(20, 23)), True),
    ((slice(10, 13), slice(0, 3)), True), ((slice(10, 13), slice(47, 50)), True),
    ((slice(1, 4), slice(1, 4)), False), ((slice(36, 39), slice(46, 49)), False),   # a pixel from the border
])
def test_a_blob_touching_the_border_says_so(where, edge):
    image = np.zeros((40, 50), np.uint8)
    image[where] = 90
    (record,) = scan(image)
    assert record[10] == edge
    assert record[6:10].tolist() == [where[1].start, where[0].start, where[1].stop, where[0].stop]


def test_the_mask_darkens_pixels_and_can_cut_a_blob_in_two():
    image = np.zeros((20, 40), np.uint8)
    image[5:10, 5:30] = 100                          # a bar
    keep = np.ones(image.shape, bool)
    keep[:, 15:17] = False                           # a masked stripe across it
    halves = scan(image, 40, keep)
    assert halves[:, 2].tolist() == [50.0, 65.0]
    np.testing.assert_allclose(halves[:, :2], [[9.5, 7], [23, 7]])
    np.testing.assert_array_equal(scan(image, 40, keep.view(np.uint8)), halves)    # uint8 or bool
    assert len(scan(image, 40, np.zeros(image.shape, bool))) == 0
    with pytest.raises(ValueError, match="keep is 40x19 px, pixels 40x20"):
        scan(image, 40, keep[1:])


def test_thresholds_at_the_extremes():
    image = np.array([[0, 1, 254, 255, 255, 0, 128, 129]], np.uint8)
    top = scan(image, 254)
    assert top[:, 2].tolist() == [2.0] and top[0, 0] == 3.5        # only 255s, each weighing 1
    assert scan(image, 0)[:, 2].tolist() == [4.0, 2.0]
    assert scan(image, 128)[:, 2].tolist() == [3.0, 1.0]
    for bad in (-1, 255):
        with pytest.raises(ValueError, match="threshold must be within 0-254"):
            scan(image, bad)


@pytest.mark.parametrize("shape", [(0, 0), (0, 5), (5, 0), (1, 1), (1, 200), (200, 1), (7, 13), (3, 71)])
def test_empty_and_odd_sized_frames(shape):
    assert _blobscan.scan(np.zeros(shape, np.uint8), 40) == b""
    image = np.full(shape, 200, np.uint8)
    records = scan(image)
    assert len(records) == (1 if image.size else 0)
    if image.size:
        assert records[0, 2] == image.size and records[0, 10] == 1
        np.testing.assert_allclose(records[0, :2], [(shape[1] - 1) / 2, (shape[0] - 1) / 2])


def test_a_lone_pixel_is_found_at_every_column_of_a_wide_row():
    row = np.zeros((3, 203), np.uint8)
    for x in range(row.shape[1]):                    # every place within a 64-byte block and an 8-byte word
        row[1, x] = 41
        (record,) = scan(row)
        assert record[:3].tolist() == [x, 1.0, 1.0]
        row[1, x] = 0


def test_a_background_just_below_the_threshold_is_dark_though_its_bits_add_up():
    background = np.tile(np.array([32, 8, 33, 40, 1, 24, 16, 39], np.uint8), (4, 40))  # OR of them: 63 > 40
    assert len(scan(background, 40)) == 0
    background[2, 100] = 41
    assert scan(background, 40)[:, :3].tolist() == [[100.0, 2.0, 1.0]]


@pytest.mark.parametrize("view", [
    lambda a: a[::2, ::3], lambda a: a.T, lambda a: a[::-1, ::-1], lambda a: a[3:-5, 7:-9], lambda a: a[:, ::-2],
])
def test_views_with_any_strides_are_scanned_as_their_copies(view):
    rng = np.random.default_rng(5)
    big = np.zeros((160, 300), np.uint8)
    for u, v in rng.uniform(10, 150, (30, 2)):
        big[int(v) - 3:int(v) + 3, 2 * int(u) - 4:2 * int(u) + 4] = rng.integers(60, 250)
    seen = view(big)
    assert not seen.flags.c_contiguous
    keep = view(np.ones(big.shape, bool))
    np.testing.assert_array_equal(scan(seen, 40, keep), scan(np.ascontiguousarray(seen), 40))


def test_other_buffers_are_refused_clearly():
    with pytest.raises(TypeError, match="pixels must be a 2-D array of uint8"):
        scan(np.zeros((4, 4), np.uint16))
    with pytest.raises(TypeError, match="pixels must be a 2-D array of uint8, not 3-D"):
        scan(np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(TypeError, match="keep must be a 2-D array of uint8 or bool"):
        scan(np.zeros((4, 4), np.uint8), 40, np.zeros((4, 4), np.float32))
    with pytest.raises(ValueError, match="too large for exact moments"):
        scan(np.lib.stride_tricks.as_strided(np.zeros(1, np.uint8), (20000, 20000), (0, 0)))


def test_moments_far_from_the_origin_are_exact():
    image = np.zeros((8192, 8192), np.uint8)         # the largest frame whose sums are checked to stay exact
    image[8180:8190, 8000:8010] = 140
    image[8185, 8005] = 240
    (record,) = scan(image, 40)
    u, v = np.mgrid[8000:8010, 8180:8190]
    w = np.full(u.shape, 100.0)
    w[5, 5] = 200.0
    cu, cv = (w * u).sum() / w.sum(), (w * v).sum() / w.sum()
    np.testing.assert_allclose(record[:6], [cu, cv, 100, (w * (u - cu) ** 2).sum() / w.sum(),
                                            (w * (v - cv) ** 2).sum() / w.sum(),
                                            (w * (u - cu) * (v - cv)).sum() / w.sum()], rtol=1e-13, atol=1e-12)


def test_the_pass_lets_other_threads_run():
    """While one thread scans a large frame, another runs Python: the pass holds no interpreter lock."""
    image = np.zeros((8192, 4096), np.uint8)         # untouched pages, read fast: a few ms a pass
    image[::64, ::64] = 200
    windows, ticks = [], []

    def worker():
        for _ in range(8):
            start = time.perf_counter()
            _blobscan.scan(image, 40)
            windows.append((start, time.perf_counter()))

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-4)
    try:
        thread = threading.Thread(target=worker)
        thread.start()
        while thread.is_alive():
            ticks.append(time.perf_counter())
        thread.join()
    finally:
        sys.setswitchinterval(interval)
    ticks = np.array(ticks)
    # Ticks in the middle third of a pass: none could happen there if the pass held the lock.
    inside = [np.count_nonzero((ticks > a + (b - a) / 3) & (ticks < b - (b - a) / 3)) for a, b in windows]
    assert max(inside) > 10, inside
