"""The detector's passes in C (``mocapd.daemon.stages._blobscan``). ``scan``: blobs against scipy's 8-connected
labelling, the shapes that union-find must join, borders, masks, thresholds, strides, exactness, and the interpreter
lock. ``split``: merged blobs' halves against the same weighted 2-means in numpy, ties, masks, borders, bad arguments,
the lock.
``detect`` (both, and the classification between them: against numpy in ``test_detect.py``): its result's layout, bad
arguments, the lock."""

import sys
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy import ndimage

from mocapd.daemon.stages import _blobscan
from mocapd.sim.render import SpotRenderer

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
    records = np.column_stack(
        [
            cu,
            cv,
            np.bincount(flat, minlength=n + 1)[1:],
            total(w * du * du) / s0,
            total(w * dv * dv) / s0,
            total(w * du * dv) / s0,
            box,
            edge,
        ]
    )
    return records[np.argsort(first[1:])]


@settings(max_examples=150, deadline=None)
@given(
    pixels=arrays(
        np.uint8,
        st.tuples(st.integers(0, 12), st.integers(0, 150)),
        elements=st.sampled_from([0, 5, 39, 40, 41, 127, 128, 129, 200, 253, 254, 255]),
    ),
    threshold=st.sampled_from([0, 1, 40, 127, 128, 200, 253, 254]),
    masked=st.booleans(),
    data=st.data(),
)
def test_the_blobs_are_those_of_an_8_connected_labelling(pixels, threshold, masked, data):
    keep = data.draw(arrays(np.bool_, pixels.shape)) if masked else None
    np.testing.assert_allclose(scan(pixels, threshold, keep), reference(pixels, threshold, keep), rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("density", [0.1, 0.3, 0.45, 0.7])  # 0.45: near 8-connected percolation, tangled blobs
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


@pytest.mark.parametrize(
    "rows",
    [
        ["#.....#", "#.....#", "#.....#", "#.....#", "#######"],  # a U: two branches met by the last row
        ["#.......#", ".#.....#.", "..#...#..", "...#.#...", "....#...."],  # a V, diagonal steps only
        ["#.#.#.#.#", "#.#.#.#.#", "#.#.#.#.#", "#########"],  # a comb: five branches, one run joins all
        ["....#", "...#.", "#.#..", ".#...", "....."],  # a tick whose older branch starts later
        ["#####", "#...#", "#.#.#", "#...#", "#####"],  # a ring with a blob in its hole
    ],
)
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
    image[2, 2] = image[3, 3] = 200  # diagonal neighbours
    image[2, 6] = image[3, 8] = 200  # a column apart
    assert scan(image)[:, 2].tolist() == [2.0, 1.0, 1.0]


def test_a_ring_has_the_moments_of_its_pixels_and_not_its_hole():
    v, u = np.mgrid[:60, :70]
    r = np.hypot(u - 30.0, v - 25.0)
    ring = (r < 12) & (r > 6)
    records = scan(np.where(ring, 150, 0).astype(np.uint8), 50)
    assert len(records) == 1
    u_c, v_c, area, uu, vv, uv = records[0, :6]
    assert area == ring.sum()
    np.testing.assert_allclose(
        [u_c, v_c, uu, vv, uv], [30, 25, ((u - 30.0) ** 2)[ring].mean(), ((v - 25.0) ** 2)[ring].mean(), 0], atol=1e-9
    )


@pytest.mark.parametrize(
    "where, edge",
    [
        ((slice(0, 3), slice(20, 23)), True),
        ((slice(37, 40), slice(20, 23)), True),
        ((slice(10, 13), slice(0, 3)), True),
        ((slice(10, 13), slice(47, 50)), True),
        ((slice(1, 4), slice(1, 4)), False),
        ((slice(36, 39), slice(46, 49)), False),  # a pixel from the border
    ],
)
def test_a_blob_touching_the_border_says_so(where, edge):
    image = np.zeros((40, 50), np.uint8)
    image[where] = 90
    (record,) = scan(image)
    assert record[10] == edge
    assert record[6:10].tolist() == [where[1].start, where[0].start, where[1].stop, where[0].stop]


def test_the_mask_darkens_pixels_and_can_cut_a_blob_in_two():
    image = np.zeros((20, 40), np.uint8)
    image[5:10, 5:30] = 100  # a bar
    keep = np.ones(image.shape, bool)
    keep[:, 15:17] = False  # a masked stripe across it
    halves = scan(image, 40, keep)
    assert halves[:, 2].tolist() == [50.0, 65.0]
    np.testing.assert_allclose(halves[:, :2], [[9.5, 7], [23, 7]])
    np.testing.assert_array_equal(scan(image, 40, keep.view(np.uint8)), halves)  # uint8 or bool
    assert len(scan(image, 40, np.zeros(image.shape, bool))) == 0
    with pytest.raises(ValueError, match="keep is 40x19 px, pixels 40x20"):
        scan(image, 40, keep[1:])


def test_thresholds_at_the_extremes():
    image = np.array([[0, 1, 254, 255, 255, 0, 128, 129]], np.uint8)
    top = scan(image, 254)
    assert top[:, 2].tolist() == [2.0] and top[0, 0] == 3.5  # only 255s, each weighing 1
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
    for x in range(row.shape[1]):  # every place within a 64-byte block and an 8-byte word
        row[1, x] = 41
        (record,) = scan(row)
        assert record[:3].tolist() == [x, 1.0, 1.0]
        row[1, x] = 0


def test_a_background_just_below_the_threshold_is_dark_though_its_bits_add_up():
    background = np.tile(np.array([32, 8, 33, 40, 1, 24, 16, 39], np.uint8), (4, 40))  # OR of them: 63 > 40
    assert len(scan(background, 40)) == 0
    background[2, 100] = 41
    assert scan(background, 40)[:, :3].tolist() == [[100.0, 2.0, 1.0]]


@pytest.mark.parametrize(
    "view",
    [
        lambda a: a[::2, ::3],
        lambda a: a.T,
        lambda a: a[::-1, ::-1],
        lambda a: a[3:-5, 7:-9],
        lambda a: a[:, ::-2],
    ],
)
def test_views_with_any_strides_are_scanned_as_their_copies(view):
    rng = np.random.default_rng(5)
    big = np.zeros((160, 300), np.uint8)
    for u, v in rng.uniform(10, 150, (30, 2)):
        big[int(v) - 3 : int(v) + 3, 2 * int(u) - 4 : 2 * int(u) + 4] = rng.integers(60, 250)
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
    image = np.zeros((8192, 8192), np.uint8)  # the largest frame whose sums are checked to stay exact
    image[8180:8190, 8000:8010] = 140
    image[8185, 8005] = 240
    (record,) = scan(image, 40)
    u, v = np.mgrid[8000:8010, 8180:8190]
    w = np.full(u.shape, 100.0)
    w[5, 5] = 200.0
    cu, cv = (w * u).sum() / w.sum(), (w * v).sum() / w.sum()
    np.testing.assert_allclose(
        record[:6],
        [
            cu,
            cv,
            100,
            (w * (u - cu) ** 2).sum() / w.sum(),
            (w * (v - cv) ** 2).sum() / w.sum(),
            (w * (u - cu) * (v - cv)).sum() / w.sum(),
        ],
        rtol=1e-13,
        atol=1e-12,
    )


def assert_runs_without_the_lock(call, times: int) -> None:
    """While another thread makes ``call()`` ``times`` times, this one runs Python in the middle third of a call:
    none could if the call held the interpreter lock."""
    windows, ticks = [], []

    def worker():
        for _ in range(times):
            start = time.perf_counter()
            call()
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
    inside = [np.count_nonzero((ticks > a + (b - a) / 3) & (ticks < b - (b - a) / 3)) for a, b in windows]
    assert max(inside) > 10, inside


def test_the_pass_lets_other_threads_run():
    """While one thread scans a large frame, another runs Python: the pass holds no interpreter lock."""
    image = np.zeros((8192, 4096), np.uint8)  # untouched pages, read fast: a few ms a pass
    image[::64, ::64] = 200
    assert_runs_without_the_lock(lambda: _blobscan.scan(image, 40), 8)


# ---- split -----------------------------------------------------------------------------------------------------------


def split(pixels, threshold, boxes, centres, angles, keep=None) -> np.ndarray:
    """The ``(2K, 3)`` halves: u, v (px) and pixel count, the K positive-side halves first."""
    out = _blobscan.split(
        pixels,
        threshold,
        np.asarray(boxes, np.float64),
        np.asarray(centres, np.float64),
        np.asarray(angles, np.float64),
        keep,
    )
    return np.frombuffer(out, np.float64).reshape(-1, 3)


def reference_split(pixels, threshold, boxes, centres, angles, keep=None) -> np.ndarray:
    """The same halves in numpy, one blob at a time: the detector's former ``_split``. Each pixel of the box weighs
    its brightness above the threshold (0 at or below it, or masked); every cut between consecutive positions along
    the axis is scored W₁W₂(m₂ − m₁)² from cumulative sums, and the halves are either side of the best one's
    position."""
    halves = np.zeros((2, len(boxes), 3))
    for k, ((x0, y0, x1, y1), (cu, cv), angle) in enumerate(zip(np.asarray(boxes, int), centres, angles)):
        patch = pixels[y0:y1, x0:x1].astype(np.float64)
        bright = patch > threshold
        if keep is not None:
            bright &= keep[y0:y1, x0:x1].astype(bool)
        w = np.where(bright, patch - threshold, 0.0).ravel()
        v, u = np.divmod(np.arange(w.size, dtype=np.float64), max(x1 - x0, 1))
        along = (u - (cu - x0)) * np.cos(angle) + (v - (cv - y0)) * np.sin(angle)
        order = np.argsort(along, kind="stable")
        position, w_sorted = along[order], w[order]
        w_low, s_low = np.cumsum(w_sorted), np.cumsum(w_sorted * position)
        with np.errstate(invalid="ignore", divide="ignore"):
            w_high, s_high = w_low[-1:] - w_low, s_low[-1:] - s_low
            gap = s_high / w_high - s_low / w_low
            between = np.nan_to_num(w_low * w_high * gap * gap)
            upper = along > (position[between.argmax()] if w.size else 0.0)
            for side, part in enumerate((np.where(upper, w, 0.0), np.where(upper, 0.0, w))):
                halves[side, k] = part @ u / part.sum() + x0, part @ v / part.sum() + y0, np.count_nonzero(part)
    return halves.reshape(-1, 3)


def long_axes(records: np.ndarray) -> np.ndarray:
    """The long axes (rad) of scan's records, as the detector takes them."""
    return 0.5 * np.arctan2(2 * records[:, 5], records[:, 3] - records[:, 4])


def merged_pairs(seed: int, pairs: int = 12, size=(640, 480)) -> np.ndarray:
    """A noisy frame of ``pairs`` touching pairs of markers (3–14 px, any direction, their brightness unequal)."""
    rng = np.random.default_rng(seed)
    grid = np.stack(np.meshgrid(np.linspace(50, size[0] - 50, 4), np.linspace(50, size[1] - 50, 3)), -1)
    first = grid.reshape(-1, 2)[:pairs] + rng.uniform(-10, 10, (pairs, 2))
    diameters = rng.uniform(3, 14, (pairs, 2))
    direction = rng.uniform(0, 2 * np.pi, pairs)
    gap = diameters.mean(axis=1) * rng.uniform(0.6, 1.1, pairs)
    second = first + gap[:, None] * np.column_stack([np.cos(direction), np.sin(direction)])
    renderer = SpotRenderer(size, read_noise_dn=3.0, shot_noise=0.3, seed=seed)
    return renderer.render(np.concatenate([first, second]), diameters.T.ravel(), rng.uniform(100, 250, 2 * pairs))


@pytest.mark.parametrize("seed", range(8))
def test_merged_pairs_split_as_the_numpy_2_means_does(seed):
    image = merged_pairs(seed)
    records = scan(image, 40)
    blobs = records[records[:, 2] >= 12]  # the pairs, not the noise's specks
    assert len(blobs) >= 10
    boxes, centres, angles = blobs[:, 6:10], blobs[:, :2], long_axes(blobs)
    halves = split(image, 40, boxes, centres, angles)
    np.testing.assert_allclose(halves, reference_split(image, 40, boxes, centres, angles), rtol=0, atol=1e-9)
    k = len(blobs)
    assert np.all(halves[:, 2] > 0)
    # Every pixel of the box above the threshold is in one half or the other; the positive side's half comes first.
    bright = [np.count_nonzero(image[int(y0) : int(y1), int(x0) : int(x1)] > 40) for x0, y0, x1, y1 in boxes]
    np.testing.assert_array_equal(halves[:k, 2] + halves[k:, 2], bright)
    axis = np.column_stack([np.cos(angles), np.sin(angles)])
    assert np.all(np.sum((halves[:k, :2] - centres) * axis, axis=1) > 0)
    assert np.all(np.sum((halves[k:, :2] - centres) * axis, axis=1) < 0)
    # One blob at a time gives the same halves as all at once.
    for i in range(k):
        np.testing.assert_array_equal(
            split(image, 40, boxes[i : i + 1], centres[i : i + 1], angles[i : i + 1]), halves[[i, k + i]]
        )


def test_two_equal_squares_side_by_side_are_cut_between_them():
    """On the u axis every column is a tie: the cut falls between columns, the best one between the squares."""
    image = np.zeros((12, 20), np.uint8)
    image[3:9, 3:9] = 140
    image[3:9, 9:15] = 90
    (record,) = scan(image, 40)
    assert long_axes(record[None])[0] == 0.0
    halves = split(image, 40, record[None, 6:10], record[None, :2], [0.0])
    np.testing.assert_allclose(halves, [[11.5, 5.5, 36], [5.5, 5.5, 36]], rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        halves, reference_split(image, 40, record[None, 6:10], record[None, :2], [0.0]), rtol=0, atol=1e-12
    )
    turned = split(image.T.copy(), 40, [record[[7, 6, 9, 8]]], [record[[1, 0]]], [np.pi / 2])
    np.testing.assert_allclose(turned, [[5.5, 11.5, 36], [5.5, 5.5, 36]], rtol=0, atol=1e-12)


def test_fewer_than_two_positions_are_not_cut():
    image = np.zeros((5, 5), np.uint8)
    image[2, 1] = 90
    image[2, 3] = 60
    column = image.T.copy()  # two pixels, one position along the u axis
    np.testing.assert_allclose(
        split(column, 40, [[0, 0, 5, 5]], [[2, 2]], [0.0]), [[np.nan, np.nan, 0], [2, 11 / 7, 2]]
    )
    halves = split(image, 40, [[0, 0, 5, 5], [1, 1, 1, 4], [0, 0, 1, 1]], [[2, 2]] * 3, [0.0] * 3)
    np.testing.assert_allclose(
        halves,
        [[3, 2, 1], [np.nan, np.nan, 0], [np.nan, np.nan, 0], [1, 2, 1], [np.nan, np.nan, 0], [np.nan, np.nan, 0]],
    )
    single = split(image, 40, [[2, 1, 4, 4]], [[3, 2]], [0.3])
    np.testing.assert_allclose(single, [[np.nan, np.nan, 0], [3, 2, 1]])
    assert _blobscan.split(image, 40, np.zeros((0, 4)), np.zeros((0, 2)), np.zeros(0)) == b""


def test_the_mask_cuts_a_blob_and_its_pixels_weigh_nothing():
    image = merged_pairs(3, pairs=1, size=(120, 100))
    records = scan(image, 40)
    (blob,) = records[records[:, 2] >= 12]
    x0, y0, x1, y1 = blob[6:10].astype(int)
    keep = np.ones(image.shape, bool)
    keep[:, (x0 + x1) // 2 - 1 : (x0 + x1) // 2 + 1] = False  # a masked stripe across the box
    keep[y0 + 1, x0:x1] = False  # and along it
    args = blob[None, 6:10], blob[None, :2], long_axes(blob[None])
    masked = split(image, 40, *args, keep)
    np.testing.assert_allclose(masked, reference_split(image, 40, *args, keep), rtol=0, atol=1e-9)
    assert masked[:, 2].sum() == np.count_nonzero((image > 40) & keep & box_mask(image.shape, blob[6:10]))
    dark = np.where(keep, image, 255).astype(np.uint8)  # masked pixels as bright as can be: still nothing
    np.testing.assert_array_equal(split(dark, 40, *args, keep.view(np.uint8)), masked)
    np.testing.assert_array_equal(split(np.where(keep, image, 0).astype(np.uint8), 40, *args), masked)
    none = split(image, 40, *args, np.zeros(image.shape, bool))
    np.testing.assert_array_equal(none[:, 2], [0, 0])


def box_mask(shape, box) -> np.ndarray:
    inside = np.zeros(shape, bool)
    x0, y0, x1, y1 = np.asarray(box, int)
    inside[y0:y1, x0:x1] = True
    return inside


@pytest.mark.parametrize("where", [(0.8, 30.0), (59.2, 30.0), (40.0, 0.5), (40.0, 47.3), (1.0, 1.0), (58.5, 46.6)])
def test_boxes_at_the_image_border(where):
    renderer = SpotRenderer((60, 48), read_noise_dn=2.0, seed=1)
    u, v = where
    image = renderer.render(
        np.array([[u, v], [u + 5 * np.sign(30 - u), v + 4 * np.sign(24 - v)]]),
        np.array([8.0, 7.0]),
        np.array([220.0, 160.0]),
    )
    records = scan(image, 40)
    blob = records[np.argmax(records[:, 2])]
    assert blob[10] == 1  # it touches the border
    x0, y0, x1, y1 = blob[6:10]
    assert x0 == 0 or y0 == 0 or x1 == 60 or y1 == 48
    for boxes in (blob[None, 6:10], np.array([[0, 0, 60, 48]])):  # its box, and the whole image
        args = boxes, blob[None, :2], long_axes(blob[None])
        np.testing.assert_allclose(split(image, 40, *args), reference_split(image, 40, *args), rtol=0, atol=1e-9)


def test_views_with_any_strides_split_as_their_copies():
    image = merged_pairs(5)
    records = scan(image, 40)
    blobs = records[records[:, 2] >= 12]
    angles = long_axes(blobs)
    expected = split(image, 40, blobs[:, 6:10], blobs[:, :2], angles)
    seen = np.ascontiguousarray(image.T).T  # the same pixels, column by column
    keep = np.ones(image.shape[::-1], bool).T
    halves = _blobscan.split(seen, 40, blobs[:, 6:10], blobs[:, :2], angles[::-1].copy()[::-1], keep)
    np.testing.assert_array_equal(np.frombuffer(halves, np.float64).reshape(-1, 3), expected)


def test_bad_split_arguments_are_refused_clearly():
    image = np.zeros((10, 20), np.uint8)
    boxes, centres, angles = np.array([[2.0, 3, 8, 7]]), np.array([[5.0, 5]]), np.array([0.1])
    with pytest.raises(ValueError, match="split: threshold must be within 0-254, not 255"):
        _blobscan.split(image, 255, boxes, centres, angles)
    with pytest.raises(TypeError, match="split: pixels must be a 2-D array of uint8"):
        _blobscan.split(image.astype(np.int16), 40, boxes, centres, angles)
    with pytest.raises(ValueError, match="split: keep is 20x9 px, pixels 20x10"):
        _blobscan.split(image, 40, boxes, centres, angles, np.ones((9, 20), bool))
    with pytest.raises(TypeError, match=r"split: boxes must be a \(K, 4\) array of float64, not 2-D of format '[lq]'"):
        _blobscan.split(image, 40, boxes.astype(np.int64), centres, angles)
    with pytest.raises(TypeError, match=r"split: boxes must be a \(K, 4\) array of float64, not 2-D"):
        _blobscan.split(image, 40, boxes[:, :3], centres, angles)
    with pytest.raises(TypeError, match=r"split: centres must be a \(K, 2\) array of float64, not 1-D"):
        _blobscan.split(image, 40, boxes, centres[0], angles)
    with pytest.raises(TypeError, match=r"split: angles must be a \(K,\) array of float64, not 2-D"):
        _blobscan.split(image, 40, boxes, centres, angles[:, None])
    with pytest.raises(ValueError, match="split: 1 boxes, 2 centres and 1 angles"):
        _blobscan.split(image, 40, boxes, np.tile(centres, (2, 1)), angles)
    for box in ([2, 3, 21, 7], [-1, 3, 8, 7], [2, 3, 8, 11], [8, 3, 2, 7], [2, 3.5, 8, 7], [2, 3, 8, np.nan]):
        with pytest.raises(ValueError, match=r"split: box 0 is \(.*\), not whole pixels within the 20x10 image"):
            _blobscan.split(image, 40, np.array([box], np.float64), centres, angles)
    for centre, angle in (([np.nan, 5.0], 0.1), ([5.0, 5.0], np.inf)):
        with pytest.raises(ValueError, match="split: the centre or the angle of blob 0 is not finite"):
            _blobscan.split(image, 40, boxes, np.array([centre]), np.array([angle]))
    with pytest.raises(ValueError, match="split: an image of 20000x20000 px is too large for exact moments"):
        _blobscan.split(
            np.lib.stride_tricks.as_strided(np.zeros(1, np.uint8), (20000, 20000), (0, 0)), 40, boxes, centres, angles
        )


def test_the_split_lets_other_threads_run():
    """While one thread splits a very large blob, another runs Python: the split holds no interpreter lock."""
    rng = np.random.default_rng(2)
    image = rng.integers(41, 256, (700, 700), dtype=np.uint8)  # 490,000 pixels to sort: some 30 ms a split
    args = np.array([[0.0, 0, 700, 700]]), np.array([[350.0, 350]]), np.array([0.3])
    assert_runs_without_the_lock(lambda: _blobscan.split(image, 40, *args), 4)


# ---- detect ----------------------------------------------------------------------------------------------------------


def test_detect_gives_its_centroids_field_after_field():
    image = np.zeros((30, 40), np.uint8)
    image[5:9, 5:9] = 140  # a marker
    image[20:24, 10:22] = 90  # two merged
    image[0:3, 30:33] = 200  # one at the border
    image[14, 30] = 200  # a single pixel: too small
    found = _blobscan.detect(image, 40, 2.0, 40.0, 0.7, 0.3)
    n = len(found) // 41
    assert n * 41 == len(found) and n == 4
    uv = np.frombuffer(found, np.float64, 2 * n).reshape(n, 2)
    area, diameter, roundness = np.frombuffer(found, np.float64, 3 * n, 16 * n).reshape(3, n)
    flags = np.frombuffer(found, np.uint8, n, 40 * n)
    # The markers in the order of their first pixel, then the halves: the bar's axis is u, its positive side right.
    np.testing.assert_allclose(uv, [[31, 1], [6.5, 6.5], [18.5, 21.5], [12.5, 21.5]], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(area, [9, 16, 24, 24])
    np.testing.assert_allclose(diameter, np.sqrt(area * 4 / np.pi), rtol=1e-15)
    bar = np.sqrt((4**2 - 1) / (12**2 - 1))  # √(λ₂/λ₁) of a uniform 12 × 4 px bar
    np.testing.assert_allclose(roundness, [1, 1, bar, bar], rtol=1e-12)
    assert flags.tolist() == [1, 0, 2, 2]
    assert _blobscan.detect(np.zeros((3, 3), np.uint8), 40, 2.0, 40.0, 0.7, 0.3) == b""


def test_bad_detect_arguments_are_refused_clearly():
    image = np.zeros((10, 20), np.uint8)
    limits = {"min_diameter": 2.0, "max_diameter": 40.0, "min_roundness": 0.7, "min_split_roundness": 0.3}
    with pytest.raises(ValueError, match="detect: threshold must be within 0-254, not -1"):
        _blobscan.detect(image, -1, **limits)
    with pytest.raises(TypeError, match="detect: pixels must be a 2-D array of uint8"):
        _blobscan.detect(image.astype(np.float32), 40, **limits)
    with pytest.raises(ValueError, match="detect: keep is 20x9 px, pixels 20x10"):
        _blobscan.detect(image, 40, **limits, keep=np.ones((9, 20), bool))
    for name, value, expected in (
        ("min_diameter", -1.0, "a number >= 0, not -1.0"),
        ("max_diameter", np.nan, "a number >= 0, not nan"),
        ("min_roundness", 1.5, "within 0-1, not 1.5"),
        ("min_split_roundness", -0.1, "within 0-1, not -0.1"),
    ):
        with pytest.raises(ValueError, match=f"detect: {name} must be {expected}"):
            _blobscan.detect(image, 40, **{**limits, name: value})
    with pytest.raises(TypeError, match="must be real number"):
        _blobscan.detect(image, 40, **{**limits, "min_roundness": "0.7"})
    with pytest.raises(ValueError, match="detect: an image of 20000x20000 px is too large for exact moments"):
        _blobscan.detect(np.lib.stride_tricks.as_strided(np.zeros(1, np.uint8), (20000, 20000), (0, 0)), 40, **limits)


def test_detect_lets_other_threads_run():
    """While one thread detects in a large frame (its spots all merged pairs, to be split), another runs Python."""
    image = np.zeros((8192, 4096), np.uint8)
    image[::64, ::64] = image[::64, 1::64] = 200
    assert_runs_without_the_lock(lambda: _blobscan.detect(image, 40, 1.0, 40.0, 0.7, 0.0), 8)
