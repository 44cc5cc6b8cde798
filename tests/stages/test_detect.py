"""Marker detection: sub-pixel centroids on simulated frames, merged and edge blobs, masks, undistortion, views,
threads; the one call in C against the former numpy classification of the pass's records."""

from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from mocapd.daemon.core import config
from mocapd.daemon.core.config import DaemonConfig
from mocapd.daemon.core.errors import ConfigError, MocapError
from mocapd.daemon.rig.cameras import look_at
from mocapd.daemon.stages import _blobscan
from mocapd.daemon.stages.detect import Detector, DetectorConfig, Flag, reflection_mask
from mocapd.drivers.camera import Frame, FrameStatus
from mocapd.sim import rig
from mocapd.sim.render import SpotRenderer
from mocapd.sim.world import SimSpec, SimWorld, StraySpec


def grid(rng, n_rows=5, n_cols=8, jitter=10.0):
    """40 well-separated marker positions over a 1280×1024 image."""
    points = np.stack(np.meshgrid(np.linspace(60, 1220, n_cols), np.linspace(80, 940, n_rows)), -1).reshape(-1, 2)
    return points + rng.uniform(-jitter, jitter, points.shape)


def centroid_rms(diameter, read_noise_dn, frames=5):
    renderer = SpotRenderer((1280, 1024), read_noise_dn=read_noise_dn, shot_noise=0.3, seed=int(diameter))
    detector, errors = Detector(), []
    for k in range(frames):
        rng = np.random.default_rng(k)
        truth = grid(rng)
        found = detector.blobs(renderer.render(truth, np.full(len(truth), diameter), rng.uniform(120, 230, 40)))[0]
        assert len(found) == len(truth)
        errors.append(cKDTree(found).query(truth)[0])
    return float(np.sqrt(np.mean(np.concatenate(errors) ** 2)))


@pytest.mark.parametrize("read_noise_dn", [1.5, 3.0])  # the sim's default, and twice it
@pytest.mark.parametrize("diameter", [4.0, 6.0, 10.0, 15.0])
def test_centroids_are_within_a_twentieth_of_a_pixel(diameter, read_noise_dn):
    assert centroid_rms(diameter, read_noise_dn) <= 0.05


def test_two_merged_markers_are_split_and_flagged():
    renderer = SpotRenderer((200, 200))
    truth = np.array([[95.3, 100.2], [104.1, 101.0]])  # 8.8 px apart, 8 px wide: they touch
    image = renderer.render(truth, np.array([8.0, 8.0]), np.array([200.0, 200.0]), noise=False)
    uv, _, _, roundness, flags = Detector().blobs(image)
    assert len(uv) == 2 and np.all(flags & Flag.SPLIT) and roundness[0] < 0.7
    np.testing.assert_allclose(uv[np.argsort(uv[:, 0])], truth, atol=0.3)
    alone = renderer.render(truth[:1], np.array([8.0]), np.array([200.0]), noise=False)
    assert not Detector().blobs(alone)[4].any()


def test_a_blob_cut_by_the_image_edge_is_flagged():
    renderer = SpotRenderer((200, 200))
    image = renderer.render(
        np.array([[1.0, 100.0], [100.0, 100.0]]), np.array([10.0, 10.0]), np.array([200.0, 200.0]), noise=False
    )
    uv, _, _, _, flags = Detector().blobs(image)
    order = np.argsort(uv[:, 0])
    assert flags[order].tolist() == [Flag.EDGE, 0]
    assert uv[order[0], 0] > 1.0  # pulled inwards, as the flag warns


def test_streaks_and_floods_are_not_markers():
    image = np.zeros((300, 300), np.uint8)
    image[50:53, 20:200] = 200  # a cable's glint: a streak
    image[150:260, 150:260] = 200  # a window: far too big
    image[100:106, 100:106] = 200  # a marker-sized square
    uv = Detector().blobs(image)[0]
    np.testing.assert_allclose(uv, [[102.5, 102.5]])
    assert len(Detector(DetectorConfig(max_diameter_px=200.0)).blobs(image)[0]) == 2


def test_empty_frame_gives_no_centroids():
    found = Detector().blobs(np.full((100, 120), 6, np.uint8))
    assert all(len(a) == 0 for a in found)


def test_a_masked_reflection_is_ignored_and_a_marker_next_to_it_still_found():
    stray = StraySpec("cam0", 500.0, 400.0, diameter_px=8.0)
    w = SimWorld(SimSpec(rig=rig.RigSpec(cameras=1), strays=(stray,), static_s=100.0))
    empty = [
        w.renderers[0].render(np.array([[stray.u_px, stray.v_px]]), np.array([8.0]), np.array([220.0]))
        for _ in range(5)
    ]  # the empty volume: only the reflection
    mask = reflection_mask(empty)
    assert mask[400, 500] and mask.sum() < 400
    marker = np.array([[500.0, 400.0], [511.0, 400.0]])  # the reflection, and a marker 11 px from it
    image = w.renderers[0].render(marker, np.array([8.0, 6.0]), np.array([220.0, 200.0]))
    unmasked = Detector().blobs(image)[0]
    masked = Detector(mask=mask).blobs(image)[0]
    assert len(unmasked) == 2 and len(masked) == 1
    assert np.linalg.norm(masked[0] - marker[1]) < 1.0


def two_cameras(detect: str) -> tuple[DaemonConfig, list]:
    """A config of cameras ``left`` and ``right`` with ``detect`` (TOML text, from ``[detect]`` on), and the two
    cameras' calibrations (320×240 px)."""
    cfg = config.loads(
        DaemonConfig,
        '[[capture.cameras]]\nid = "left"\nurl = "sim://cam0"\n'
        '[[capture.cameras]]\nid = "right"\nurl = "sim://cam1"\n' + detect,
        source="t.toml",
    )
    return cfg, [
        look_at(cid, (320, 240), np.array([0.0, -3000.0, 1000.0]), np.array([0.0, 0.0, 1000.0]), f_px=300.0)
        for cid in ("left", "right")
    ]


SPOTS = np.array([[60.5, 120.5], [160.5, 120.5], [260.5, 120.5]])
"""A dim marker (peak 120 DN), then two bright ones (220 DN), 100 px apart in a 320×240 image."""


def test_each_camera_detects_with_the_detect_section_and_its_own_table_and_mask(tmp_path):
    mask = np.zeros((240, 320), np.uint8)
    mask[100:141, 140:181] = 255  # over the middle marker
    cv2.imwrite(str(tmp_path / "left.png"), mask)
    cfg, (left, right) = two_cameras(
        f"[detect]\nthreshold_dn = 50\nmax_diameter_px = 30.0\n"
        f'[detect.cameras.left]\nthreshold_dn = 150\nmask = "{tmp_path / "left.png"}"\n'
    )
    image = SpotRenderer((320, 240)).render(SPOTS, np.full(3, 8.0), np.array([120.0, 220.0, 220.0]), noise=False)
    found = {}
    for camera in (left, right):
        detector = Detector.configured(cfg.detect, camera)
        found[camera.id] = detector.process(Frame(camera.id, 0, 0, 0, 0, FrameStatus.OK, image)).raw_px
        assert detector.camera is camera
    assert Detector.configured(cfg.detect, right).settings == DetectorConfig(threshold_dn=50, max_diameter_px=30.0)
    assert Detector.configured(cfg.detect, right).mask is None
    assert Detector.configured(cfg.detect, left).settings == DetectorConfig(threshold_dn=150, max_diameter_px=30.0)
    np.testing.assert_allclose(found["right"], SPOTS, atol=0.1)  # all three
    np.testing.assert_allclose(found["left"], SPOTS[2:], atol=0.1)  # not the dim one, nor the masked one


@pytest.mark.parametrize(
    "write, message",
    [
        (
            lambda path: cv2.imwrite(str(path), np.zeros((100, 100), np.uint8)),
            "is 100×100 px, expected the camera's 320×240",
        ),
        (lambda path: path.write_text("not an image"), "is not an image (expected a PNG file"),
        (lambda path: None, ": No such file or directory"),
    ],
)
def test_a_mask_file_that_is_unreadable_or_of_another_size_is_a_config_error_naming_key_and_file(
    tmp_path, write, message
):
    path = tmp_path / "right.png"
    write(path)
    cfg, (_, right) = two_cameras(f'[detect.cameras.right]\nmask = "{path}"\n')
    with pytest.raises(ConfigError, match="^detect.cameras.right.mask: ") as e:
        Detector.configured(cfg.detect, right)
    assert str(path) in str(e.value) and message in str(e.value) and isinstance(e.value, MocapError)


def test_centroids_are_undistorted_with_the_calibration():
    cam = look_at(
        "c",
        (1280, 1024),
        np.array([0.0, -3000.0, 1000.0]),
        np.array([0.0, 0.0, 1000.0]),
        f_px=1200.0,
        dist=np.array([-0.2, 0.05, 0.0, 0.0, 0.0]),
    )
    truth = np.array([[100.0, 100.0], [640.0, 512.0], [1100.0, 900.0]])
    image = SpotRenderer((1280, 1024)).render(truth, np.full(3, 8.0), np.full(3, 200.0), noise=False)
    frame = Frame("c", 7, 3, 123, 456, FrameStatus.OK, image)
    c = Detector(camera=cam).process(frame)
    assert (c.camera_id, c.frame_id, c.trigger_index, c.t_device_ns, c.t_host_ns, len(c)) == ("c", 7, 3, 123, 456, 3)
    np.testing.assert_allclose(c.uv_px, cam.undistort(c.raw_px))
    corner = np.argmin(c.raw_px[:, 0])
    assert np.linalg.norm(c.uv_px[corner] - c.raw_px[corner]) > 5  # the corner moves a lot
    np.testing.assert_allclose(cam.project(np.zeros((0, 3))).shape, (0, 2))


def test_the_blobs_a_camera_found_itself_are_passed_on_undistorted_without_reading_its_image():
    """A frame whose camera detected on board (``Frame.blobs``): its detector's settings and mask change nothing,
    its image (bright all over, which would be one flood) is not read, and its centroids are undistorted as found
    ones are."""
    cam = look_at(
        "c", (640, 480), np.array([0.0, -3000.0, 1000.0]), np.array([0.0, 0.0, 1000.0]), f_px=600.0,
        dist=np.array([-0.2, 0.05, 0.0, 0.0, 0.0]),
    )  # fmt: skip
    raw = np.array([[20.0, 30.0], [320.5, 240.25], [600.0, 450.0]])
    blobs = (
        raw,
        np.array([12.0, 20.0, 9.0]),
        np.array([4.0, 5.0, 3.4]),
        np.array([1.0, 0.9, 0.8]),
        np.uint8([0, 2, 1]),
    )
    frame = Frame("c", 7, None, 123, 456, FrameStatus.OK, np.full((480, 640), 255, np.uint8), blobs=blobs)
    detector = Detector(
        DetectorConfig(threshold_dn=250, min_diameter_px=10.0), camera=cam, mask=np.ones((480, 640), bool)
    )
    got = detector.process(frame)
    assert (got.camera_id, got.frame_id, got.trigger_index, got.t_host_ns, len(got)) == ("c", 7, None, 456, 3)
    assert all(a is b for a, b in zip((got.raw_px, got.area_px, got.diameter_px, got.roundness, got.flags), blobs))
    np.testing.assert_array_equal(got.uv_px, cam.undistort(raw))
    assert not np.allclose(got.uv_px, raw)


def test_a_blob_near_the_far_edges_is_measured_in_full():
    renderer = SpotRenderer((200, 150))
    truth = np.array([[100.3, 70.6], [190.2, 141.4]])  # the large spot widens every patch past the small one's
    image = renderer.render(truth, np.array([15.0, 6.0]), np.array([200.0, 200.0]), noise=False)
    uv, _, _, _, flags = Detector().blobs(image)
    np.testing.assert_allclose(uv[np.argsort(uv[:, 0])], truth, atol=0.02)
    assert not flags.any()


def test_a_ring_is_one_blob():
    v, u = np.mgrid[:100, :100]
    r = np.hypot(u - 50.0, v - 40.0)
    image = np.where((r < 9) & (r > 4), 200, 6).astype(np.uint8)  # a dark hole inside: its rim is no blob of its own
    uv = Detector().blobs(image)[0]
    np.testing.assert_allclose(uv, [[50.0, 40.0]], atol=1e-9)


@pytest.mark.parametrize("dv", [0, 1])
@pytest.mark.parametrize("du", [0, 1])
def test_a_blob_of_2_by_2_pixels_is_found_wherever_it_lies(du, dv):
    image = np.zeros((60, 60), np.uint8)
    image[30 + dv : 32 + dv, 30 + du : 32 + du] = 200  # only every second pixel of every second row is sampled
    np.testing.assert_allclose(Detector().blobs(image)[0], [[30.5 + du, 30.5 + dv]])


@pytest.mark.parametrize("centre", [(1.0, 60.0), (198.0, 60.0), (100.0, 1.0), (100.0, 118.0)])
def test_a_blob_cut_by_any_border_is_flagged_and_kept_whole(centre):
    image = SpotRenderer((200, 120)).render(
        np.array([centre, [100.0, 60.0]]), np.array([10.0, 10.0]), np.array([200.0, 200.0]), noise=False
    )
    uv, area, _, _, flags = Detector().blobs(image)
    cut = np.argmax(flags)
    assert flags.tolist().count(Flag.EDGE) == 1 and len(uv) == 2
    assert area[cut] < area[1 - cut]  # what lies beyond the border is missing


def test_a_view_into_a_frame_gives_the_centroids_of_its_copy():
    rng = np.random.default_rng(2)
    image = SpotRenderer((1280, 1024)).render(grid(rng), np.full(40, 8.0), rng.uniform(120, 230, 40))
    for view in (image[100:900, 50:1200], image[::-1], image[:, ::-1]):
        assert not view.flags.c_contiguous
        found, copied = Detector().blobs(view), Detector().blobs(view.copy())
        assert len(found[0]) >= 20
        for a, b in zip(found, copied):
            np.testing.assert_array_equal(a, b)


def test_a_threshold_of_254_keeps_only_saturated_pixels():
    image = np.full((40, 40), 254, np.uint8)
    image[10:14, 20:24] = 255
    uv, area, _, _, _ = Detector(DetectorConfig(threshold_dn=254)).blobs(image)
    np.testing.assert_allclose(uv, [[21.5, 11.5]])
    assert area.tolist() == [16.0]


def test_threads_sharing_a_detector_each_get_their_own_frame_s_centroids():
    renderer, detector = SpotRenderer((640, 480)), Detector()
    frames = [
        renderer.render(np.array([[100.0 + 30 * k, 200.0]]), np.array([8.0]), np.array([200.0]), noise=False)
        for k in range(8)
    ]
    expected = [detector.blobs(f)[0] for f in frames]
    with ThreadPoolExecutor(4) as pool:
        found = list(pool.map(lambda k: detector.blobs(frames[k % 8])[0], range(400)))
    for k, uv in enumerate(found):
        np.testing.assert_array_equal(uv, expected[k % 8])


def reference_blobs(pixels, s: DetectorConfig, keep=None) -> tuple[np.ndarray, ...]:
    """``Detector.blobs`` as it was before it became one call in C: ``_blobscan.scan``'s records, classified by numpy,
    and the merged blobs cut by ``_blobscan.split``."""
    records = np.frombuffer(_blobscan.scan(pixels, s.threshold_dn, keep), np.float64).reshape(-1, 11)
    centres, area = records[:, :2], records[:, 2]
    suu, svv, suv = records[:, 3], records[:, 4], records[:, 5]
    mean, half_gap = (suu + svv) / 2, np.hypot((suu - svv) / 2, suv)
    roundness = np.sqrt(
        np.divide(np.maximum(mean - half_gap, 0), mean + half_gap, out=np.zeros(len(records)), where=mean > 0)
    )
    diameter = np.sqrt(area * (4 / np.pi))
    edge = records[:, 10] != 0
    plausible = (diameter >= s.min_diameter_px) & (diameter <= s.max_diameter_px) & (roundness >= s.min_split_roundness)
    single = plausible & ((roundness >= s.min_roundness) | edge)
    merged = plausible & ~single
    flags = edge * np.uint8(Flag.EDGE)
    out = [centres[single], area[single], diameter[single], roundness[single], flags[single]]
    if merged.any():
        angle = 0.5 * np.arctan2(2 * suv[merged], suu[merged] - svv[merged])
        halves = np.frombuffer(
            _blobscan.split(pixels, s.threshold_dn, records[merged, 6:10], centres[merged], angle, keep), np.float64
        ).reshape(-1, 3)
        areas = halves[:, 2]
        out = [
            np.concatenate([a, b])
            for a, b in zip(
                out,
                (
                    halves[:, :2],
                    areas,
                    np.sqrt(areas * (4 / np.pi)),
                    np.tile(roundness[merged], 2),
                    np.tile(flags[merged], 2) | np.uint8(Flag.SPLIT),
                ),
            )
        ]
    return tuple(out)


def walk_frames():
    """Frames of the simulator's walk, all 8 cameras of the default rig, standing and walking."""
    w = SimWorld(SimSpec(seed=4))
    return [w.render(c, t_s, exposure_us=500, gain_db=0) for t_s in (1.0, 3.3, 4.1, 5.6) for c in range(8)]


def spot_frames():
    """Spots of 1–20 px: pairs that touch, spots cut by every border and in the corners, near and far apart."""
    frames = []
    for seed in range(12):
        rng = np.random.default_rng(seed)
        first = grid(rng, 4, 6, jitter=15)
        second = first + rng.uniform(3, 12, first.shape) * rng.choice([-1, 1], first.shape)
        border = np.array(
            [[0.5, 300], [1279.2, 600], [640, 0.3], [700, 1023.6], [1, 1], [1278, 1022], [-3, 500], [400, 1026]]
        ) + rng.uniform(-1, 1, (8, 2))
        centres = np.concatenate([first, second, border])
        frames.append(
            SpotRenderer((1280, 1024), read_noise_dn=2.0 + seed % 3, seed=seed).render(
                centres, rng.uniform(1, 20, len(centres)), rng.uniform(60, 255, len(centres)), noise=seed % 4 != 3
            )
        )
    return frames


SETTINGS = [
    DetectorConfig(),
    DetectorConfig(min_split_roundness=0.0),
    DetectorConfig(threshold_dn=1),
    DetectorConfig(threshold_dn=128, min_diameter_px=0.5, min_split_roundness=0.0),
    DetectorConfig(threshold_dn=200, min_roundness=1.0),
    DetectorConfig(min_roundness=0.0),
    DetectorConfig(min_diameter_px=1.0, max_diameter_px=1e9, min_roundness=0.9, min_split_roundness=0.05),
]


def test_one_call_gives_the_centroids_of_the_numpy_classification():
    """Every field of every centroid, and their order, as the pass's records classified by numpy and the merged
    blobs split: on the simulator's walk and on spot frames, with and without masks, for several settings."""
    frames, rng = walk_frames() + spot_frames(), np.random.default_rng(7)
    seen = dict.fromkeys(("centroids", "edge", "split", "unsplittable", "masked"), 0)
    for k, pixels in enumerate(frames):
        keep = None
        if k % 3 == 1:  # masked squares, some across blobs
            mask = np.zeros(pixels.shape, bool)
            for u, v in rng.uniform(0, 1, (60, 2)) * pixels.shape[::-1]:
                mask[int(v) : int(v) + 9, int(u) : int(u) + 5] = True
            keep = (~mask).view(np.uint8)
        for s in SETTINGS:
            found = Detector(s, mask=None if keep is None else keep == 0).blobs(pixels)
            expected = reference_blobs(pixels, s, keep)
            for a, b in zip(found, expected):  # bit for bit (NaN where a merged blob could not be cut)
                assert a.dtype == b.dtype
                np.testing.assert_array_equal(a, b, strict=True)
            flags = found[4]
            seen["centroids"] += len(flags)
            seen["edge"] += np.count_nonzero(flags & Flag.EDGE)
            seen["split"] += np.count_nonzero(flags & Flag.SPLIT)
            seen["unsplittable"] += np.count_nonzero(np.isnan(found[0][:, 0]))
            seen["masked"] += keep is not None
    assert seen["split"] > 1000 and seen["edge"] > 100 and seen["unsplittable"] > 10, seen


def test_the_centroids_are_read_only_arrays():
    rng = np.random.default_rng(3)
    image = SpotRenderer((640, 480)).render(grid(rng, 3, 4, 5) / 2, np.full(12, 8.0), np.full(12, 200.0))
    fields = Detector().blobs(image)
    assert [a.shape for a in fields] == [(12, 2)] + [(12,)] * 4
    assert [a.dtype for a in fields] == [np.float64] * 4 + [np.uint8]
    assert all(not a.flags.writeable and a.flags.c_contiguous for a in fields)
