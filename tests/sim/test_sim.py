"""The simulator: rig, subject motion, rendering, occlusion, trigger, faults and ground truth."""

import dataclasses
import time

import cv2
import numpy as np
import pytest

from mocapd.daemon.core import link
from mocapd.daemon.core.errors import ConfigError, DeviceError, DeviceLost, DeviceTimeout
from mocapd.daemon.stages.detect import Detector
from mocapd.daemon.stages.model.angles import all_joint_angles_deg
from mocapd.daemon.stages.model.markerset import load_markerset
from mocapd.drivers.camera import FrameStatus, TriggerMode
from mocapd.drivers.registry import camera_for_url
from mocapd.sim import _boxes, occlusion, rig, world
from mocapd.sim.render import FramePool, SpotRenderer
from mocapd.sim.render_workers import MAX_MESSAGE, RENDER, RenderAsk, Rendered, RenderFailed, failed
from mocapd.sim.render_workers_child import _answer
from mocapd.sim.world import FaultSpec, SimSpec, SimWorld, StrayMarkerSpec, StraySpec

RATE_HZ = 200


@pytest.fixture(scope="module")
def quiet_world():
    """The default rig and subject, without noise, for geometry checks."""
    return SimWorld(SimSpec(noise=False))


def centroid(image, u, v, half=10):
    x0, y0 = int(round(u)) - half, int(round(v)) - half
    patch = image[y0 : y0 + 2 * half + 1, x0 : x0 + 2 * half + 1].astype(float)
    ys, xs = np.mgrid[y0 : y0 + 2 * half + 1, x0 : x0 + 2 * half + 1]
    return np.array([(patch * xs).sum(), (patch * ys).sum()]) / patch.sum()


def triggered(w, camera_ids):
    cams = [w.camera(i) for i in camera_ids]
    for c in cams:
        c.configure(trigger_mode=TriggerMode.EXTERNAL)
        c.open()
    return cams


def fire(w, k):
    w.line.fire(k, k * 1_000_000 // RATE_HZ)


def pixels_of(stream):
    """A copy of the pixels of the stream's next frame, which is released."""
    with next(stream) as frame:
        return np.array(frame.pixels)


# --- rig ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [2, 8, 16])
def test_rigs_of_2_8_and_16_cameras_all_look_into_the_volume(n):
    cams = rig.build(rig.RigSpec(cameras=n))
    assert [c.id for c in cams] == [f"cam{i}" for i in range(n)]
    corners = np.array([[x, y, z] for x in (-2000, 2000) for y in (-1500, 1500) for z in (0, 2000)], float)
    for c in cams:
        uv = c.project(np.array([[0.0, 0.0, 900.0]]))[0]
        assert np.allclose(uv, (np.array(c.resolution) - 1) / 2, atol=1e-6)  # the target is at the centre
        assert np.all(c.depth_mm(corners) > 500)  # the volume is in front
        assert np.any(np.abs(c.center_mm[:2]) > [2000, 1500])  # from outside it
        assert abs(c.R[0, 2]) < 1e-12  # level: image rows horizontal
        assert min(abs(c.center_mm[2] - h) for h in (2200.0, 2800.0)) < 1e-9


def test_rig_toml_with_explicit_cameras_and_errors(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text(
        'resolution = [640, 480]\n[[camera]]\nid = "front"\nposition_mm = [0.0, 3000.0, 1000.0]\n'
        "look_at_mm = [0.0, 0.0, 1000.0]\nfocal_px = 500.0\n"
    )
    (cam,) = rig.load_rig(path)
    assert cam.id == "front" and cam.resolution == (640, 480) and cam.K[0, 0] == 500.0
    np.testing.assert_allclose(cam.center_mm, [0, 3000, 1000], atol=1e-9)
    path.write_text("cameras = 0\n")
    with pytest.raises(ConfigError, match=r"rig.toml: cameras: expected an integer >= 1 and <= 64, got 0"):
        rig.load_rig(path)


def test_the_rig_writes_its_calibration_as_a_real_rig_would(tmp_path):
    from mocapd.daemon.rig import calfile

    cams = rig.build(rig.RigSpec(cameras=3, distortion=(-0.1, 0.02, 0.0, 0.0, 0.0)))
    path = tmp_path / "calibration.toml"
    calfile.save(rig.calibration(cams), path)
    text = path.read_text()
    assert text.count("[[camera]]") == 3 and "dlt = [" in text and "K = [" in text and 'method = "simulated"' in text
    back = calfile.load(path)
    points = np.random.default_rng(0).uniform([-2000, -1500, 0], [2000, 1500, 2000], size=(50, 3))
    for ours, theirs in zip(cams, back.cameras):
        np.testing.assert_allclose(theirs.project(points), ours.project(points), atol=1e-9)
        assert back.gcs.up == "+Z" and back.gcs.anterior == "+Y"


# --- rendering ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("diameter", [4.0, 6.0, 10.0, 15.0])
def test_rendered_spot_centroid_is_the_projected_point(diameter):
    renderer = SpotRenderer((200, 200))
    rng = np.random.default_rng(int(diameter))
    for u, v in rng.uniform(60, 140, size=(20, 2)):
        image = renderer.render(np.array([[u, v]]), np.array([diameter]), np.array([180.0]), noise=False)
        np.testing.assert_allclose(centroid(image, u, v, half=int(diameter)), [u, v], atol=0.01)


def test_spots_grow_with_diameter_clip_at_the_edge_and_merge():
    renderer = SpotRenderer((100, 80))
    small, large = (
        renderer.render(np.array([[50.0, 40.0]]), np.array([d]), np.array([150.0]), noise=False) for d in (4.0, 12.0)
    )
    assert (large > 75).sum() > 4 * (small > 75).sum()
    cut = renderer.render(
        np.array([[1.0, 40.0], [200.0, 40.0]]), np.array([8.0, 8.0]), np.array([150.0] * 2), noise=False
    )
    assert cut[:, :6].max() > 100 and cut[:, 10:].max() == 0  # drawn in part; off-image skipped
    pair = renderer.render(
        np.array([[45.0, 40.0], [52.0, 40.0]]), np.array([8.0, 8.0]), np.array([150.0] * 2), noise=False
    )
    assert pair[40, 45:53].min() > 100  # two touching markers merge
    assert pair.max() <= 255


def test_noise_has_the_stated_level():
    renderer = SpotRenderer((640, 480), dark_dn=6.0, read_noise_dn=1.5)
    image = renderer.render(np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    assert 5.5 < image.mean() < 6.5 and 1.2 < image.std() < 1.8


def test_overlapping_spots_add_as_light_does_and_saturate():
    renderer = SpotRenderer((120, 100))
    rng = np.random.default_rng(3)
    centres = np.vstack([rng.uniform(45, 60, size=(12, 2)), [[1.0, 3.0], [-2.0, 5.0], [4.0, -1.0]]])
    peaks = rng.uniform(40, 120, len(centres))  # a cluster where most spots overlap, and three at a corner
    alone = sum(
        renderer.render(c[None], np.array([6.0]), p[None], noise=False).astype(int) for c, p in zip(centres, peaks)
    )
    together = renderer.render(centres, np.full(len(centres), 6.0), peaks, noise=False)
    assert alone.max() > 255 and together[:8, :8].max() > 100
    np.testing.assert_array_equal(together, np.minimum(alone, 255))


def test_many_large_spots_are_drawn_with_their_shot_noise_deterministically():
    centres = np.stack(np.meshgrid(np.arange(40, 1280, 100), np.arange(40, 1024, 100)), -1).reshape(-1, 2)
    frames = [
        SpotRenderer((1280, 1024), seed=5).render(centres, np.full(len(centres), 30.0), np.full(len(centres), 150.0))
        for _ in range(2)
    ]  # more patch pixels than the shared shot noise buffer holds
    np.testing.assert_array_equal(frames[0], frames[1])
    top = frames[0][30:50, 30:50]
    assert (top > 120).all() and top.std() > 2.0  # shot noise 0.3·√150 ≈ 3.7 DN (0.9 without noise)


def test_a_frame_pool_gives_back_the_background_its_spots_covered():
    pool = FramePool(SpotRenderer((200, 150)), 1)
    empty = pool.render(np.zeros((0, 2)), np.zeros(0), np.zeros(0)).copy()
    spots = pool.render(np.array([[50.0, 60.0], [55.0, 62.0], [1.0, 148.0]]), np.full(3, 8.0), np.full(3, 250.0))
    assert (spots != empty).sum() > 100
    np.testing.assert_array_equal(pool.render(np.zeros((0, 2)), np.zeros(0), np.zeros(0)), empty)


def test_projection_matches_the_calibration_and_spots_land_there(quiet_world):
    t = 4.0
    truth = quiet_world.truth(t)
    for c, cam in enumerate(quiet_world.cameras):
        # The world projects every camera in one product: the same model, rounded in another order.
        np.testing.assert_allclose(truth.projections_px[c], cam.project(truth.markers_mm), rtol=0, atol=1e-9)
    image = quiet_world.render(0, t, exposure_us=500.0, gain_db=0.0)
    uv = truth.projections_px[0, truth.visible[0]]
    # Isolated markers only (the nearest other visible marker further than 12 px).
    gaps = np.linalg.norm(uv[:, None] - uv[None], axis=2) + np.eye(len(uv)) * 1e9
    isolated = uv[gaps.min(axis=1) > 12]
    assert len(isolated) >= 5
    for u, v in isolated:
        np.testing.assert_allclose(centroid(image, u, v, half=5), [u, v], atol=0.02)


# --- subject --------------------------------------------------------------------------------------------------


def test_the_walk_loops_without_a_jump(quiet_world):
    motion = quiet_world.motion
    t = np.arange(0, 3 * motion.period_s, 1 / RATE_HZ)
    steps = np.linalg.norm(np.diff(motion.at(t), axis=0), axis=2).max(axis=1)  # fastest marker, mm per frame
    wrap = np.searchsorted(t, motion.period_s)
    assert steps[wrap - 2 : wrap + 2].max() < 1.5 * np.percentile(steps, 99)
    # A treadmill walk: the pelvis stays within a stride of where it starts.
    pelvis = motion.at(t)[:, quiet_world.markerset.index("RASIS")]
    assert np.ptp(pelvis[:, 1]) < 300


def test_a_walk_in_any_direction_is_turned_to_face_plus_y(quiet_world):
    from mocapd.daemon.io.trials import Trial
    from mocapd.sim import motion
    from mocapd.sim.bundled import open_trial

    walk1 = open_trial("walk1")
    # Turn the lab 150° about its vertical (file Y) axis: the subject now walks the other way.
    c, s = np.cos(np.radians(150)), np.sin(np.radians(150))
    turned = Trial(walk1.labels, walk1.markers @ np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]]).T, walk1.rate_hz)
    ms, source = quiet_world.markerset, load_markerset("bmc-cortex")
    walk = motion.from_trial(turned, source, ms)
    pelvis = ms.build(walk.positions[walk.loop[0] : walk.loop[1]])["pelvis"]
    heading = np.nanmean(pelvis.R[:, 1, :2], axis=0)  # the pelvis's anterior axis, level
    assert abs(np.degrees(np.arctan2(heading[0], heading[1]))) < 1e-6  # faces +Y
    np.testing.assert_allclose(walk.positions, quiet_world.motion.positions, atol=1e-6)


def test_standing_pose_is_upright_with_feet_on_the_floor(quiet_world):
    ms, pose = quiet_world.markerset, quiet_world.standing
    angles = all_joint_angles_deg(ms, ms.build(pose[None]))
    for joint in ("r_hip", "l_hip", "r_knee", "l_knee"):
        np.testing.assert_allclose(angles[joint][0], 0.0, atol=1e-6)
    feet = [ms.index(m) for m in ("RHEEL", "RMT1", "RMT5", "LHEEL", "LMT1", "LMT5")]
    assert pose[feet, 2].min() == pytest.approx(7.0) and pose[feet, 2].max() < 60
    assert pose[ms.index("RASIS"), 0] > pose[ms.index("LASIS"), 0]  # right is +X
    assert pose[ms.index("RASIS"), 1] > pose[ms.index("RPSIS"), 1]  # facing +Y


def test_clusters_ride_rigidly_on_their_segments(quiet_world):
    ms = quiet_world.markerset
    idx = [ms.index(f"RTH{i}") for i in range(1, 5)]
    frames = quiet_world.motion.positions[:, idx]
    dists = np.linalg.norm(frames[:, :, None] - frames[:, None, :], axis=3)
    assert np.ptp(dists, axis=0).max() < 1e-9


def test_medial_markers_are_removed_after_the_static_trial(quiet_world):
    ms = quiet_world.markerset
    medial = [ms.index(m) for m in ("RMK", "LMK", "RMA", "LMA")]
    assert quiet_world.truth(1.0).visible[:, medial].any()
    assert not quiet_world.truth(5.0).visible[:, medial].any()


# --- occlusion ------------------------------------------------------------------------------------------------


def test_a_marker_behind_the_pelvis_is_hidden_from_a_camera_behind_the_subject():
    behind = rig.CameraPlacement("behind", (0.0, -3000.0, 1000.0), (0.0, 0.0, 1000.0))
    front = rig.CameraPlacement("front", (0.0, 3000.0, 1000.0), (0.0, 0.0, 1000.0))
    w = SimWorld(SimSpec(noise=False, rig=rig.RigSpec(camera=(behind, front))))
    ms, truth = w.markerset, w.truth(0.5)
    asis, psis = ms.index("RASIS"), ms.index("RPSIS")
    assert truth.visible[0, psis] and not truth.visible[0, asis]
    assert truth.visible[1, asis] and not truth.visible[1, psis]
    unoccluded = SimWorld(SimSpec(noise=False, occlusion=False, rig=rig.RigSpec(camera=(behind, front))))
    assert unoccluded.truth(0.5).visible[0, asis]


def test_closest_approach_of_two_segments_is_the_least_distance_between_their_points():
    rng = np.random.default_rng(4)
    p0, p1, q0, q1 = rng.normal(0, 100, size=(4, 200, 3))
    q1[:50] = q0[:50] + 0.5 * (p1[:50] - p0[:50])  # parallel pairs too
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    got = np.sqrt(
        occlusion.closest_approach_sq(
            a=np.sum(d1 * d1, -1),
            b=np.sum(d1 * d2, -1),
            c=np.sum(d1 * r, -1),
            e=np.sum(d2 * d2, -1),
            f=np.sum(d2 * r, -1),
            rr=np.sum(r * r, -1),
        )
    )
    s = np.linspace(0, 1, 401)
    points_p, points_q = p0[:, None] + s[:, None] * d1[:, None], q0[:, None] + s[:, None] * d2[:, None]
    brute = np.linalg.norm(points_p[:, :, None] - points_q[:, None], axis=-1).min(axis=(1, 2))
    assert np.all(got <= brute + 1e-9) and np.all(brute - got < 1.0)  # the grid's step is under 2 mm


def test_occlusion_hides_some_markers_while_walking(quiet_world):
    ts = np.arange(4.0, 5.0, 0.05)
    hidden = [((t.visible.sum(axis=0) < len(quiet_world.cameras)).sum()) for t in map(quiet_world.truth, ts)]
    assert np.mean(hidden) > 3


def test_an_occluder_hides_markers_from_the_cameras_behind_it_and_only_while_it_crosses(quiet_world):
    """A person crossing 1 m in front of the subject (+Y), from +X to −X, at a pace of its own: between the subject
    and cam3, cam4, cam5 of the default ring in turn, never between it and the others."""
    walker = occlusion.OccluderSpec(
        start_s=4.0,
        from_mm=(2400.0, 1000.0),
        to_mm=(-2400.0, 1000.0),
        speed_mm_s=1600.0,
        radius_mm=230.0,
        height_mm=1750.0,
    )
    w = SimWorld(SimSpec(noise=False, occluders=(walker,)))
    first, last = walker.window_s
    assert (first, last) == (4.0, pytest.approx(7.0))
    for t in (first - 0.01, last + 0.01, last + 1.0):  # not in the volume before and after
        np.testing.assert_array_equal(w.truth(t).visible, quiet_world.truth(t).visible)
    lost = []
    for t in np.arange(first, last, 0.05):
        clear, seen = quiet_world.truth(t).visible, w.truth(t).visible
        assert not (seen & ~clear).any()  # it never shows a hidden marker
        lost.append((clear & ~seen).sum(axis=1) / clear.sum(axis=1))
    most = np.max(lost, axis=0)
    assert (most[[3, 4, 5]] > 0.8).all() and (most[[0, 1, 2, 6, 7]] == 0).all(), most
    middle = first + 0.5 * (last - first)  # in front of cam4, which sees little
    truth = w.truth(middle)
    assert truth.visible[4].sum() < 0.2 * quiet_world.truth(middle).visible[4].sum()
    for c in (3, 4, 5, 0):  # what it hides is not drawn, and it
        lit = np.argwhere(w.render(c, middle, exposure_us=500.0, gain_db=0.0) > 20)[:, ::-1]  # reflects nothing
        spots = truth.projections_px[c, truth.visible[c]]
        assert (
            len(lit) == 0
            if not len(spots)
            else (np.linalg.norm(lit[:, None] - spots[None], axis=2).min(axis=1) < 6).all()
        )
    assert truth.visible[0].sum() > 20  # (cam0 drew its markers)


def test_an_occluder_must_be_taller_than_it_is_wide_and_walk_where_a_subject_is():
    with pytest.raises(ConfigError, match=r"occluders\[1\]: height_mm 400 is less than twice its radius_mm 250"):
        SimWorld(SimSpec(occluders=(occlusion.OccluderSpec(), occlusion.OccluderSpec(height_mm=400.0))))
    with pytest.raises(ConfigError, match="for the walk scene"):
        SimWorld(SimSpec(scene="wand", occluders=(occlusion.OccluderSpec(),)))


def test_stray_markers_are_drawn_where_they_are_seen_and_are_not_markers_of_the_set(quiet_world):
    """A marker on the left shoe that the set does not have, and a small reflection on the floor."""
    shoe = StrayMarkerSpec((-50.0, -30.0, -70.0), segment="l_foot")  # the left foot's i is medial: lateral
    floor = StrayMarkerSpec((300.0, 200.0, 5.0), diameter_mm=10.0)
    w = SimWorld(SimSpec(noise=False, stray_markers=(floor, shoe)))
    assert w.markerset.names == quiet_world.markerset.names
    path = []
    for t in (0.5, 2.5, 3.0, 3.37, 4.0):  # standing, blending, walking
        truth = w.truth(t)
        np.testing.assert_array_equal(truth.markers_mm, quiet_world.truth(t).markers_mm)
        np.testing.assert_array_equal(truth.visible, quiet_world.truth(t).visible)  # the set's arrays as before
        assert truth.strays.positions_mm.shape == (2, 3) and truth.strays.visible.shape == (8, 2)
        np.testing.assert_array_equal(truth.strays.positions_mm[0], floor.position_mm)
        on_foot = truth.poses["l_foot"].to_lcs(truth.strays.positions_mm[None, 1])[0]
        np.testing.assert_allclose(on_foot, shoe.position_mm, atol=1.0)  # it moves with the foot ...
        path.append(truth.strays.positions_mm[1])
    assert np.ptp(np.array(path)[:, 1]) > 300  # ... which walks
    truth = w.truth(4.0)
    for c, camera in enumerate(w.cameras):
        found = Detector(camera=camera).blobs(w.render(c, 4.0, exposure_us=500.0, gain_db=0.0))[0]
        gap = np.linalg.norm(found[:, None] - truth.strays.projections_px[c][None], axis=2).min(axis=0)
        seen = truth.strays.visible[c]
        assert (gap[seen] < 0.25).all() and (gap[~seen] > 2.0).all(), (camera.id, gap, seen)
    assert truth.strays.visible.any(axis=1).all() and not truth.strays.visible.all()  # some hidden by the body
    dot = w.cameras[0].K[0, 0] * np.array([10.0, 14.0]) / truth.strays.depth_mm[0]
    np.testing.assert_allclose(truth.strays.diameters_px[0], dot)


def test_a_stray_marker_on_a_segment_the_set_does_not_have_is_an_error():
    with pytest.raises(
        ConfigError,
        match=r"stray_markers: no segment 'r_shoe' in the marker set 'lower-extremity' "
        r"\(its segments: pelvis, ",
    ):
        SimWorld(SimSpec(stray_markers=(StrayMarkerSpec((0.0, 0.0, 0.0), segment="r_shoe"),)))


# --- cameras, trigger, determinism ----------------------------------------------------------------------------


def test_triggered_cameras_expose_on_every_pulse_with_their_own_clocks():
    w = SimWorld(SimSpec(rig=rig.RigSpec(cameras=3)))
    cams = triggered(w, ["cam0", "cam1", "cam2"])
    streams = [c.frames(timeout_s=1.0) for c in cams]
    frames = []
    for k in range(10):
        fire(w, k)
        frames.append([next(s) for s in streams])
    for c, cam in enumerate(cams):
        ids = [f[c].frame_id for f in frames]
        assert ids == list(range(1, 11))
        dev = np.array([f[c].t_device_ns for f in frames])
        expected = cam.clock_offset_ns + ((np.arange(10) / RATE_HZ + 250e-6) * (1 + cam.clock_drift) * 1e9)
        np.testing.assert_allclose(dev, np.round(expected), atol=1)
        assert all(f[c].trigger_index is None for f in frames)  # like a GigE camera: the assembler maps k
        assert [cam.exposures[i].pulse for i in ids] == list(range(10))
    assert len({c.clock_offset_ns for c in cams}) == 3 and len({c.clock_drift for c in cams}) == 3
    with pytest.raises(DeviceTimeout):
        next(streams[0])


def test_free_run_camera_runs_on_its_own_drifting_clock():
    w = SimWorld(SimSpec(rig=rig.RigSpec(cameras=1)))
    cam = w.camera("cam0")
    cam.configure(rate_hz=100.0)
    with cam:
        frames = [f for _, f in zip(range(5), cam.frames(timeout_s=1.0))]
    np.testing.assert_allclose(np.diff([f.t_device_ns for f in frames]), 1e7, atol=1)
    times = [cam.exposures[f.frame_id].t_s for f in frames]
    np.testing.assert_allclose(np.diff(times), 0.01 / (1 + cam.clock_drift), rtol=1e-12)


def test_same_seed_same_frames_bit_for_bit():
    def capture(seed):
        w = SimWorld(SimSpec(seed=seed, rig=rig.RigSpec(cameras=2), faults=(FaultSpec("cam1", drop=0.3),)))
        cams = triggered(w, ["cam0", "cam1"])
        streams = [c.frames(timeout_s=0.2) for c in cams]
        out = []
        for k in range(12):
            fire(w, k)
            out.append(next(streams[0]).pixels)
        return out, [cams[1].exposures[i].pulse for i in cams[1].exposures]

    a, b, c = capture(3), capture(3), capture(4)
    assert all(np.array_equal(x, y) for x, y in zip(a[0], b[0])) and a[1] == b[1]
    assert not all(np.array_equal(x, y) for x, y in zip(a[0], c[0]))


def test_frames_own_read_only_pixels():
    w = SimWorld(SimSpec(rig=rig.RigSpec(cameras=1)))
    with w.camera("cam0") as cam:
        frame = next(cam.frames(timeout_s=1.0))
    with pytest.raises(ValueError):
        frame.pixels[0, 0] = 1


def test_sim_urls_resolve_through_the_registry():
    w = SimWorld(SimSpec(rig=rig.RigSpec(cameras=4)))
    world.install(w)
    cam = camera_for_url("sim://cam3")
    assert cam is w.camera("cam3") and cam.info.url == "sim://cam3"
    assert cam.info.resolution == (1280, 1024) and TriggerMode.EXTERNAL in cam.info.trigger_modes
    with pytest.raises(DeviceError, match="no camera 'cam9'"):
        camera_for_url("sim://cam9")
    with pytest.raises(DeviceError, match="unknown camera scheme 'nope'"):
        camera_for_url("nope://x")


CENTROIDS_ONLY = """
seed = 7
centroids_only = true
centroid_noise_px = 0.2
[rig]
resolution = [800, 600]
focal_px = 700.0
[[rig.camera]]
id = "north"
position_mm = [0.0, 5000.0, 2200.0]
[[rig.camera]]
id = "south-east"
position_mm = [3500.0, -3500.0, 2800.0]
[[rig.camera]]
id = "west"
position_mm = [-5000.0, 0.0, 2200.0]
[[stray_markers]]
position_mm = [400.0, 300.0, 5.0]
[[strays]]
camera = "west"
u_px = 100.0
v_px = 80.0
diameter_px = 5.0
"""


def test_centroids_only_cameras_render_nothing_and_deliver_the_centroids_their_scenario_projects(tmp_path):
    """A scenario file of its own (three cameras with ids and places of their own, 800×600, a stray marker on the
    floor, a static reflection in camera ``west``, 0.2 px of noise): nothing is rendered; each frame is a blank
    image without memory of its own and carries, row by row, the markers and strays its camera sees, each within
    5σ of its projection, which the camera's detector passes on as they are (its mask, which covers the whole
    image, reads no pixels). The noise is the instant's: another world of the scenario whose camera is fired on
    the third pulse only gives that frame the same centroids, and the standing subject's next frame moves them."""
    path = tmp_path / "centroids.toml"
    path.write_text(CENTROIDS_ONLY)
    spec = world.load_spec(path)
    w, again = SimWorld(spec), SimWorld(spec)
    for each in (w, again):
        each.render_many = lambda *_: pytest.fail("a centroids_only world rendered")
    cams = triggered(w, ["north", "south-east", "west"])
    streams = [c.frames(timeout_s=1.0) for c in cams]
    detector = Detector(mask=np.ones((600, 800), bool))
    got = []
    for k in range(3):
        fire(w, k)
        got.append([next(s) for s in streams])
    for k, frames in enumerate(got):
        mid_s = k / RATE_HZ + 500.0 / 2e6
        truth = w.truth(mid_s)
        assert truth.visible.sum(axis=1).min() >= 10 and truth.strays.visible.any()
        for c, frame in enumerate(frames):
            assert frame.pixels.shape == (600, 800) and frame.pixels.strides == (0, 0) and not frame.pixels.any()
            expected = np.concatenate(
                [truth.projections_px[c, truth.visible[c]], truth.strays.projections_px[c, truth.strays.visible[c]]]
                + ([[(100.0, 80.0)]] if frame.camera_id == "west" else [])
            )
            centroids = detector.process(frame)
            raw = centroids.raw_px
            assert raw is frame.blobs[0] and centroids.camera_id == frame.camera_id and len(raw) == len(expected)
            assert np.all(np.diff(raw[:, 1]) >= 0)  # row by row
            apart = np.linalg.norm(raw[:, None] - expected[None], axis=2)
            assert apart.min(axis=0).max() < 1.0 and apart.min(axis=1).max() < 1.0, frame.camera_id
            assert np.array_equal(centroids.diameter_px**2 * np.pi / 4, centroids.area_px)
            frame.release()
    north = [frames[0].blobs[0] for frames in got]
    assert north[0].shape == north[1].shape and not np.array_equal(north[0], north[1])  # (standing: only the noise)
    (west,) = triggered(again, ["west"])
    fire(again, 2)
    with next(west.frames(timeout_s=1.0)) as frame:
        assert frame.frame_id == 1 and all(np.array_equal(a, b) for a, b in zip(frame.blobs, got[2][2].blobs))
    for c in (*cams, west):
        c.close()
    for processes in (1, 2):  # computed by render workers (the west camera alone on the second of two): the same
        workers = SimWorld(dataclasses.replace(spec, render_processes=processes))
        try:
            assert workers.in_workers and workers.renders == ()
            for c in range(3):  # (a world whose workers make them computes them in process all the same)
                assert all(np.array_equal(a, b) for a, b in zip(workers.centroids(c, 0.01), w.centroids(c, 0.01)))
            streams = [c.frames(timeout_s=5.0) for c in triggered(workers, ["north", "south-east", "west"])]
            for k, frames in enumerate(got):  # (the third pulse's asked for ahead, once the period is known)
                fire(workers, k)
                for frame, stream in zip(frames, streams):
                    with next(stream) as sensed:
                        assert sensed.frame_id == frame.frame_id and not sensed.pixels.any()
                        for a, b in zip(sensed.blobs, frame.blobs):
                            assert a.dtype == b.dtype and np.array_equal(a, b) and not a.flags.writeable
        finally:
            workers.close()


def test_a_camera_that_reads_none_of_its_centroids_asked_ahead_holds_up_no_other_camera_of_its_worker():
    """The answers asked ahead wait in the link's socket: 40 asked of a camera with 400 static reflections (18 KB
    each, more than its socket holds) and not read leave the worker serving the other camera, and come, in order,
    once read."""
    glare = tuple(StraySpec("cam0", float(10 + 3 * (i % 400)), 10.0, 2.0) for i in range(400))
    spec = SimSpec(rig=rig.RigSpec(cameras=2), centroids_only=True, render_processes=1, strays=glare)
    w, here = SimWorld(spec), SimWorld(dataclasses.replace(spec, render_processes=0))
    try:
        w._workers._links[1].settimeout(10.0)  # (a worker held up: a DeviceError, not a test that hangs)
        asked = [w.sense(0, 2.0 + k / RATE_HZ) for k in range(40)]
        time.sleep(1.0)  # (the worker answers them meanwhile, as far as the socket takes them)
        for a, b in zip(w.sense(1, 2.5)(), here.centroids(1, 2.5)):
            assert np.array_equal(a, b)
        for k, develop in enumerate(asked):
            got, expected = develop(), here.centroids(0, 2.0 + k / RATE_HZ)
            assert len(got[0]) > 400 and all(np.array_equal(a, b) for a, b in zip(got, expected)), k
    finally:
        w.close()


def test_centroids_too_many_for_a_render_workers_message_are_a_device_error_naming_them():
    """A camera that sees more centroids than a render worker's answer holds (2,000 static reflections) gets a
    DeviceError that says so; the other camera of its worker is served as before."""
    glare = tuple(StraySpec("cam0", float(10 + i % 1000), float(10 + 2 * (i // 1000)), 3.0) for i in range(2000))
    spec = SimSpec(rig=rig.RigSpec(cameras=2), centroids_only=True, render_processes=1, strays=glare)
    w = SimWorld(spec)
    try:
        flooded, fine = (c.frames(timeout_s=5.0) for c in triggered(w, ["cam0", "cam1"]))
        fire(w, 0)
        with pytest.raises(DeviceError, match=r"camera 0 sees 20\d\d centroids at .* more than a message holds"):
            next(flooded)
        here = SimWorld(dataclasses.replace(spec, render_processes=0)).centroids(1, 500.0 / 2e6)
        with next(fine) as frame:
            assert len(here[0]) >= 10 and all(np.array_equal(a, b) for a, b in zip(frame.blobs, here))
    finally:
        w.close()


# --- faults ---------------------------------------------------------------------------------------------------


def run_faulty(fault, pulses=40, **spec):
    w = SimWorld(SimSpec(rig=rig.RigSpec(cameras=2), faults=(fault,), **spec))
    cams = triggered(w, ["cam0", "cam1"])
    got = [[], []]
    for k in range(pulses):
        fire(w, k)
        for i, cam in enumerate(cams):
            if cam.is_open:
                try:
                    got[i].append(next(cam.frames(timeout_s=0.05)))
                except (DeviceTimeout, DeviceLost):
                    pass
    return w, cams, got


def test_dropped_frames_leave_counter_gaps_and_are_counted():
    _, (good, bad), got = run_faulty(FaultSpec("cam1", drop=0.25))
    assert len(got[0]) == 40 and good.stats.dropped == 0
    ids = [f.frame_id for f in got[1]]
    assert 40 - len(ids) == bad.stats.dropped > 3 and max(ids) <= 40


def test_incomplete_frames_are_flagged_and_counted():
    _, (_, bad), got = run_faulty(FaultSpec("cam1", incomplete=0.3))
    broken = [f for f in got[1] if f.status is FrameStatus.INCOMPLETE]
    assert len(got[1]) == 40 and len(broken) == bad.stats.incomplete > 3
    assert all(f.pixels[-10:].max() == 0 for f in broken)
    assert all(f.pixels[-10:].max() > 0 for f in got[1] if f.status is FrameStatus.OK)


def test_missed_trigger_pulses_give_no_frame():
    _, (_, bad), got = run_faulty(FaultSpec("cam1", miss_trigger=0.2))
    pulses = [bad.exposures[f.frame_id].pulse for f in got[1]]
    assert 20 < len(pulses) < 40 and pulses == sorted(pulses)
    assert [f.frame_id for f in got[1]] == list(range(1, len(pulses) + 1))  # no exposure, no counter step
    assert bad.stats.dropped == 0


def test_late_frames_arrive_late():
    _, _, got = run_faulty(FaultSpec("cam1", late=0.3, late_ms=30.0), pulses=12)
    delays = np.array([b.t_host_ns - a.t_host_ns for a, b in zip(got[0], got[1])]) / 1e6
    assert (delays > 25).sum() >= 2 and (delays < 10).sum() >= 2


def test_a_camera_vanishes_and_comes_back():
    w, (good, bad), got = run_faulty(FaultSpec("cam1", vanish_at_s=0.05, vanish_for_s=0.05), pulses=12)
    assert len(got[0]) == 12 and len(got[1]) == 10 and bad.stats.lost == 1 and not bad.is_open
    with pytest.raises(DeviceError, match="no such camera"):
        bad.open()
    # Session time moves on with the pulses; once past the gap, the camera opens again.
    for k in range(12, 24):
        fire(w, k)
        next(good.frames(timeout_s=0.05))
    bad.open()
    fire(w, 24)
    assert bad.exposures[next(bad.frames(timeout_s=0.5)).frame_id].pulse == 24


def test_stray_reflections_are_fixed_in_the_image():
    w = SimWorld(SimSpec(noise=False, rig=rig.RigSpec(cameras=1), strays=(StraySpec("cam0", 100.0, 900.0),)))
    for t in (0.5, 3.0, 4.0):
        image = w.render(0, t, exposure_us=500.0, gain_db=0.0)
        np.testing.assert_allclose(centroid(image, 100, 900, half=6), [100, 900], atol=0.01)
    with pytest.raises(ConfigError, match="camera 'cam7' of a fault or stray is not in the rig"):
        SimWorld(SimSpec(rig=rig.RigSpec(cameras=1), strays=(StraySpec("cam7", 1.0, 1.0),)))


# --- ground truth ---------------------------------------------------------------------------------------------


def test_the_truth_of_some_cameras_is_their_rows_of_the_truth_of_all(quiet_world):
    every, some = quiet_world.truth(4.2), quiet_world.truth(4.2, (5, 2))
    assert every.cameras == tuple(range(8)) and some.cameras == (5, 2)
    for name in ("projections_px", "visible", "diameters_px", "depth_mm"):
        np.testing.assert_array_equal(getattr(some, name), getattr(every, name)[[5, 2]])
    assert (~every.visible).any()  # some markers hidden: the rows say something


def test_ground_truth_poses_are_the_model_of_the_noise_free_markers(quiet_world):
    truth = quiet_world.truth(3.3)
    built = quiet_world.markerset.build(truth.markers_mm[None])
    for seg, pose in truth.poses.items():
        np.testing.assert_array_equal(pose.R, built[seg].R)
    assert truth.labels == quiet_world.markerset.names
    assert truth.visible.shape == (8, len(truth.labels))
    assert 3.0 < np.nanmin(truth.diameters_px) and np.nanmax(truth.diameters_px) < 8.0


def test_each_frame_has_its_ground_truth():
    w = SimWorld(SimSpec(noise=False, rig=rig.RigSpec(cameras=1)))
    (cam,) = triggered(w, ["cam0"])
    fire(w, 700)
    frame = next(cam.frames(timeout_s=1.0))
    truth = cam.truth(frame)
    assert truth.t_s == pytest.approx(700 / RATE_HZ + 250e-6)
    uv = truth.projections_px[0, truth.visible[0]]
    bright = frame.pixels[np.rint(uv[:, 1]).astype(int), np.rint(uv[:, 0]).astype(int)]
    assert bright.min() > 50  # every visible marker is drawn where it projects


def test_lens_distortion_is_rendered_as_the_calibration_says():
    w = SimWorld(SimSpec(noise=False, rig=rig.RigSpec(cameras=2, distortion=(-0.2, 0.05, 0.001, -0.001, 0.0))))
    truth = w.truth(4.0)
    cam = w.cameras[1]
    assert cam.distorted
    np.testing.assert_array_equal(truth.projections_px[1], cam.project(truth.markers_mm))
    pinhole = dataclasses.replace(cam, dist=np.zeros(5))
    shift = np.linalg.norm(pinhole.project(truth.markers_mm) - truth.projections_px[1], axis=1)
    assert np.nanmax(shift) > 2.0


def test_scenario_toml_loads_and_names_its_errors(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text(
        'seed = 5\nstatic_s = 1.0\n[rig]\ncameras = 4\n[[faults]]\ncamera = "cam2"\ndrop = 0.1\n'
        '[[strays]]\ncamera = "cam0"\nu_px = 10.0\nv_px = 20.0\n'
        '[[stray_markers]]\nsegment = "r_foot"\nposition_mm = [50.0, -30.0, -70.0]\n'
        "[[occluders]]\nstart_s = 3.0\nfrom_mm = [0.0, -2000.0]\nto_mm = [0.0, 2000.0]\n"
    )
    spec = world.load_spec(path)
    assert spec.seed == 5 and spec.rig.cameras == 4 and spec.faults[0].drop == 0.1 and spec.strays[0].v_px == 20.0
    assert spec.stray_markers == (StrayMarkerSpec((50.0, -30.0, -70.0), "r_foot"),)
    assert spec.occluders == (occlusion.OccluderSpec(3.0, (0.0, -2000.0), (0.0, 2000.0)),)
    path.write_text('[[stray_markers]]\nsegment = "r_foot"\nposition_mm = [50.0, -30.0]\n')
    with pytest.raises(ConfigError, match=r"scene.toml: stray_markers\[0\].position_mm: "):
        world.load_spec(path)
    path.write_text('[[faults]]\ncamera = "cam2"\ndrop = 1.5\n')
    with pytest.raises(ConfigError, match=r"scene.toml: faults\[0\].drop: expected a number >= 0 and <= 1, got 1.5"):
        world.load_spec(path)


def test_sim_cameras_expose_on_the_trigger_emulators_pulses():
    from mocapd.drivers.trigger import TriggerBoard, TriggerSettings
    from mocapd.sim.trigger_emulator import TriggerEmulator

    w = SimWorld(SimSpec(rig=rig.RigSpec(cameras=2)))
    cams = triggered(w, ["cam0", "cam1"])
    with TriggerEmulator() as emulator:
        emulator.add_trigger_listener(w.line.fire)
        with (
            TriggerBoard(f"serial://{emulator.port_path}", TriggerSettings(rate_hz=200)) as board,
            board.subscribe() as stream,
        ):
            board.arm()
            board.start(20)
            board.wait_run_end(timeout_s=5.0)
            pulses = stream.drain()
    assert [p.index for p in pulses] == list(range(20))
    for cam in cams:
        frames = [f for _, f in zip(range(20), cam.frames(timeout_s=1.0))]
        exposures = [cam.exposures[f.frame_id] for f in frames]
        assert [e.pulse for e in exposures] == list(range(20))
        # The camera exposes at the board's pulse time (mid-exposure: half of 500 µs later).
        np.testing.assert_allclose([e.t_s for e in exposures], [p.t_board_us / 1e6 + 250e-6 for p in pulses], atol=1e-9)


def test_a_camera_with_buffers_loses_its_oldest_waiting_frames_but_not_a_runs_first():
    from mocapd.sim.pulses import RUN_GAP_US, Pulse, Tap

    def pulse(k: int, t_board_us: int) -> Pulse:
        return Pulse(k, t_board_us, 7_000_000_000 + t_board_us * 1000)  # the host clock: another origin

    tap = Tap(2)
    for k in range(5):
        tap.put(pulse(k, 1_000_000 + 5_000 * k))
    assert [tap.get(timeout=0.1)[1] for _ in range(5)] == [True, False, False, False, True]
    start = 1_000_000 + RUN_GAP_US + 20_000  # a new run after a pause
    for k in range(4):
        tap.put(pulse(k, start + 5_000 * k))
    assert [tap.get(timeout=0.1) for _ in range(4)] == [
        (pulse(0, start), True),
        (pulse(1, start + 5_000), False),
        (pulse(2, start + 10_000), False),
        (pulse(3, start + 15_000), True),
    ]
    unbounded = Tap()
    for k in range(50):
        unbounded.put(pulse(k, 5_000 * k))
    assert all(unbounded.get(timeout=0.1)[1] for _ in range(50))


def test_a_triggered_camera_delivers_at_its_timing_and_counts_a_frame_it_could_not_render_in_time_as_late():
    from mocapd.sim.timing import CameraTiming

    timing = CameraTiming(row_us=40.0, host_us=300.0, jitter_us=0.0)  # a slow sensor: 41 ms to read out
    delay_ns = round((400.0 / 2 + 1024 * 40.0 + 300.0) * 1000)
    assert timing.delay_ns((1280, 1024), 400.0, np.random.default_rng(0)) == delay_ns
    for processes in (0, 2):
        w = SimWorld(SimSpec(rig=rig.RigSpec(cameras=3), frame_buffers=4, render_processes=processes, timing=timing))
        try:
            cam = w.camera("cam2")
            cam.configure(trigger_mode=TriggerMode.EXTERNAL, exposure_us=400.0)
            cam.open()
            stream = cam.frames(timeout_s=1.0)
            edges = []
            for k in range(3):  # pulses whose edges are 20 ms ahead of the host's clock
                edges.append(time.monotonic_ns() + 20_000_000)
                w.line.fire(k, 3_000_000 + 5_000 * k, edges[-1])
                with next(stream) as frame:
                    assert frame.t_host_ns >= edges[-1] + 400 * 1000 // 2 + delay_ns  # from mid-exposure
            assert cam.stats.late == 0
            w.line.fire(3, 3_015_000, time.monotonic_ns() - 10**9)  # its frame was due nearly a second ago
            with next(stream) as frame:
                assert frame.frame_id == 4
            assert cam.stats.late == 1, processes
        finally:
            w.close()


@pytest.mark.parametrize("centroids_only", [False, True], ids=["image", "centroids"])
def test_a_triggered_camera_takes_its_frame_from_the_renderer_halfway_through_the_readout(centroids_only):
    """Not on the pulse (at 200 Hz the frame before's pose is going out then): the frame of a pulse whose edge is
    now is painted (rendered in process, or its centroids computed) no sooner than exposure + readout/2 later."""
    from mocapd.sim.timing import CameraTiming

    timing = CameraTiming(row_us=20.0, host_us=300.0, jitter_us=0.0)  # 20.5 ms to read 1024 rows out
    w = SimWorld(SimSpec(rig=rig.RigSpec(cameras=2), centroids_only=centroids_only, timing=timing))
    cam = w.camera("cam1")
    cam.configure(trigger_mode=TriggerMode.EXTERNAL, exposure_us=300.0)
    cam.open()
    stream = cam.frames(timeout_s=1.0)
    taken_ns = round(timing.taken_us((1280, 1024), 300.0) * 1000)
    assert taken_ns == round((300.0 + 1024 * 20.0 / 2) * 1000)
    for k in range(3):
        edge_ns = time.monotonic_ns()
        w.line.fire(k, 2_000_000 + 5_000 * k, edge_ns)
        with next(stream) as frame:
            painted_ns = w.painted_ns(1)
            assert edge_ns + taken_ns <= painted_ns <= frame.t_host_ns
    assert cam.stats.late == 0
    cam.close()


def test_the_camera_timing_of_a_scenario_is_read_and_says_what_a_1_gige_link_costs(tmp_path):
    from mocapd.sim.world import load_spec

    path = tmp_path / "scenario.toml"
    path.write_text("[timing]\nlink_mb_s = 124.0\njitter_us = 0\n")
    timing = load_spec(path).timing
    assert timing.readout_us((1280, 1024)) == pytest.approx(1280 * 1024 / 124.0)  # the transfer, not the rows
    assert SimSpec().timing.readout_us((1280, 1024)) == pytest.approx(1024 * 2.7)  # 10GigE: the rows
    path.write_text("[timing]\nrow_us = -1\n")
    with pytest.raises(ConfigError, match="row_us"):
        load_spec(path)


# --- render processes -----------------------------------------------------------------------------------------


def test_render_processes_give_the_frames_of_the_camera_threads_bit_for_bit():
    def capture(processes):
        w = SimWorld(
            SimSpec(
                rig=rig.RigSpec(cameras=3),
                frame_buffers=2,
                render_processes=processes,
                strays=(StraySpec("cam2", 300.0, 200.0),),
                occluders=(occlusion.OccluderSpec(2.0),),
                stray_markers=(StrayMarkerSpec((0.0, 0.0, 0.0), segment="r_foot"),),
            )
        )
        try:
            cams = triggered(w, ["cam0", "cam1", "cam2"])
            streams = [c.frames(timeout_s=1.0) for c in cams]
            out = []
            for k in range(5):
                w.line.fire(k, 3_000_000 + 10_000 * k)  # walking: the spots move
                out.append([pixels_of(s) for s in streams])
            return out
        finally:
            w.close()

    serial, workers = capture(0), capture(2)
    assert all(np.array_equal(a, b) for sa, sb in zip(serial, workers) for a, b in zip(sa, sb))
    assert not np.array_equal(serial[0][0], serial[4][0])


def test_frames_rendered_ahead_of_pulses_that_come_otherwise_are_thrown_away_and_each_frame_is_of_its_pulse():
    spec = SimSpec(rig=rig.RigSpec(cameras=2), frame_buffers=6, render_processes=1)
    w, alone = SimWorld(spec), SimWorld(dataclasses.replace(spec, render_processes=0))
    try:
        (cam,) = triggered(w, ["cam1"])
        stream = cam.frames(timeout_s=1.0)
        t_us = [3_000_000 + 10_000 * k for k in range(4)]  # a run at 100 Hz,
        t_us += [t_us[-1] + 300_000 + 5_000 * k for k in range(4)]  # a pause, then 200 Hz,
        t_us += [t_us[-1] + 7_000, t_us[-1] + 14_000]  # then 143 Hz
        for k, t in enumerate(t_us):
            w.line.fire(k, t)
            with next(stream) as frame:
                mid_s = t / 1e6 + 500.0 / 2e6
                assert cam.exposures[frame.frame_id].t_s == mid_s
                expected = alone.render(1, mid_s, exposure_us=500.0, gain_db=0.0)
                if k < 4:  # before any render ahead was thrown away: the same noise too
                    assert np.array_equal(frame.pixels, expected), k
                # after: the same spots in other noise, which moves a tenth of their pixels across 100 DN at most;
                # the instant foreseen instead (10 ms on, 300 ms early) would move twice as many as there are
                spots, there = frame.pixels > 100, expected > 100
                assert there.sum() > 50 and (spots ^ there).sum() <= 0.25 * there.sum(), k
        assert cam.stats.frames == len(t_us) and cam.stats.dropped == 0
    finally:
        w.close()


def test_render_processes_need_buffer_pools_and_a_dead_worker_is_a_device_error():
    with pytest.raises(ConfigError, match="render_processes needs frame_buffers"):
        SimWorld(SimSpec(rig=rig.RigSpec(cameras=1), render_processes=1))
    w = SimWorld(SimSpec(rig=rig.RigSpec(cameras=2), frame_buffers=2, render_processes=2))
    try:
        frame = w.render(1, 3.0, exposure_us=500, gain_db=0)
        assert frame.shape == (1024, 1280) and frame.max() > 100 and not frame.flags.writeable
        with pytest.raises(DeviceError, match="render worker 1: IndexError"):
            w.render(1, float("inf"), exposure_us=500, gain_db=0)  # the worker answers its error ...
        assert w.render(1, 3.0, exposure_us=500, gain_db=0).max() > 100  # ... and goes on
        w._workers._processes[1].kill()
        w._workers._processes[1].wait()
        assert w.render(0, 3.0, exposure_us=500, gain_db=0).max() > 100  # the other worker goes on
        with pytest.raises(DeviceError, match="render worker 1 has gone"):
            w.render(1, 3.01, exposure_us=500, gain_db=0)
    finally:
        w.close()


def test_a_camera_whose_consumer_is_behind_exposes_its_next_frame_while_the_last_is_read():
    def capture(processes, behind):
        w = SimWorld(SimSpec(rig=rig.RigSpec(cameras=2), frame_buffers=4, render_processes=processes))
        exposed, expose = [], w.expose
        w.expose = lambda camera, t_s, **kw: exposed.append(round(t_s, 4)) or expose(camera, t_s, **kw)
        try:
            (cam,) = triggered(w, ["cam1"])
            stream = cam.frames(timeout_s=1.0)
            frames, seen = [], []
            for k in range(4):
                for j in [k] if not behind else range(4) if k == 0 else []:  # behind: all four pulses first
                    w.line.fire(j, 3_000_000 + 10_000 * j)
                frames.append(pixels_of(stream))
                seen.append(len(exposed))
            return frames, seen
        finally:
            w.close()

    in_step, _ = capture(0, behind=False)
    for processes in (0, 1):
        frames, seen = capture(processes, behind=True)
        assert all(np.array_equal(a, b) for a, b in zip(in_step, frames))  # the same frames, in order
        # the next one exposed before this one is handed out, while any waits; with render workers, once none
        # waits, the frames of the pulses foreseen too, as many as the pool of 4 has room for beside the frame
        # handed out and one free
        assert seen == [2, 3, 4, 4 + 2 * processes]
    frames, seen = capture(1, behind=False)
    assert all(np.array_equal(a, b) for a, b in zip(in_step, frames))  # the renders asked ahead were used
    assert seen == [1, 4, 5, 6]  # in step: the first on its pulse, then each two pulses ahead


def test_a_camera_closed_with_a_frame_exposed_ahead_stays_in_step_with_its_render_worker():
    spec = SimSpec(rig=rig.RigSpec(cameras=1), frame_buffers=2, render_processes=1)
    w, alone = SimWorld(spec), SimWorld(dataclasses.replace(spec, render_processes=0))
    try:
        (cam,) = triggered(w, ["cam0"])
        for j in range(2):
            w.line.fire(j, 3_000_000 + 10_000 * j)
        stream = cam.frames(timeout_s=1.0)
        next(stream).release()  # pulse 1's frame is exposed meanwhile ...
        stream.close()  # ... and lost with the stream: counted, never handed out
        w.line.fire(2, 3_020_000)
        frame = next(cam.frames(timeout_s=1.0))
        rendered = [alone.render(0, cam.exposures[i].t_s, exposure_us=500.0, gain_db=0.0) for i in (1, 2, 3)]
        assert frame.frame_id == 3 and np.array_equal(frame.pixels, rendered[2])  # not pulse 1's, left behind
        assert not np.array_equal(rendered[1], rendered[2])
    finally:
        w.close()


# --- lending the buffers of a pool ----------------------------------------------------------------------------


def lent_capture(processes, keep):
    """12 frames of a camera with a pool of 3 buffers (rendered in ``processes`` render workers), two pulses fired
    at a time (so that, with a worker, the next frame is rendered while one is handed out): a copy of each one's
    pixels, the address of the pixels it was handed, and the camera's dry copies. The frames whose places are in
    ``keep`` are held to the end, the others released at once."""
    w = SimWorld(
        SimSpec(rig=rig.RigSpec(cameras=1, resolution=(320, 240)), frame_buffers=3, render_processes=processes)
    )
    try:
        (cam,) = triggered(w, ["cam0"])
        stream = cam.frames(timeout_s=1.0)
        pixels, where, held = [], [], []
        for k in range(12):
            if k % 2 == 0:
                for j in (k, k + 1):
                    w.line.fire(j, 3_000_000 + 10_000 * j)
            frame = next(stream)
            pixels.append(np.array(frame.pixels))
            where.append(frame.pixels.__array_interface__["data"][0])
            if k in keep:
                held.append(frame)
            else:
                frame.release()
        assert all(np.array_equal(f.pixels, pixels[k]) for k, f in zip(sorted(keep), held))
        return pixels, where, cam.stats.dry_copies
    finally:
        w.close()


@pytest.mark.parametrize("processes", [0, 1])
def test_a_pool_lends_its_buffers_until_the_frames_are_released_whatever_the_consumer_holds(processes):
    alone, _, _ = lent_capture(0, keep=())
    pixels, where, dry = lent_capture(processes, keep=())
    assert len(set(where)) == 3 and dry == 0  # released at once: round the pool, no copy
    assert all(np.array_equal(a, b) for a, b in zip(alone, pixels))
    pixels, where, dry = lent_capture(processes, keep={1})
    assert where[1] not in where[2:] and len(set(where)) == 3 and dry == 0  # one held: round the other two
    assert all(np.array_equal(a, b) for a, b in zip(alone, pixels))
    pixels, where, dry = lent_capture(processes, keep=set(range(12)))
    assert len(set(where)) == 12 and dry == 10  # all held: two lent, then copies
    assert all(np.array_equal(a, b) for a, b in zip(alone, pixels))
    assert not any(np.array_equal(a, b) for a, b in zip(pixels, pixels[3:]))  # each frame its own noise


def dry_warnings(caplog) -> list[str]:
    """What the simulated cameras warned (the world's own log, of the trial it loads, is left out)."""
    return [r.getMessage() for r in caplog.records if r.name == "mocapd.sim.device"]


def test_a_camera_whose_frames_hold_its_pool_warns_once_and_lends_again_once_they_are_released(caplog):
    w = SimWorld(SimSpec(rig=rig.RigSpec(cameras=1, resolution=(160, 120)), frame_buffers=2))
    with w.camera("cam0") as cam:
        stream = cam.frames(timeout_s=1.0)
        held = [next(stream) for _ in range(4)]
        assert cam.stats.dry_copies == 3
        assert dry_warnings(caplog) == [
            "sim://cam0: its frames hold 1 of its 2 buffers: the next ones come as copies until frames are released"
        ]
        held[0].release()  # the lent one: its buffer comes back ...
        for _ in range(3):
            pixels_of(stream)
        assert cam.stats.dry_copies == 3  # ... and is lent again, and again
        held.append(next(stream))
        next(stream).release()
        assert cam.stats.dry_copies == 4 and len(dry_warnings(caplog)) == 2  # dry again: warned again


def test_boxes_add_patches_one_after_another_as_cv2_add_rounds_and_saturates():
    rng = np.random.default_rng(1)
    frame = rng.integers(0, 256, (40, 50), dtype=np.uint8)
    patches = (rng.standard_normal((30, 7, 9)) * 100).astype(np.float32)
    patches.reshape(-1)[:12] = [0.5, 1.5, 2.5, -0.5, 254.5, 300, -300, 0.49999997, 1e9, -1e9, 255.5, -0.0]
    corners = np.column_stack([rng.integers(0, 50 - 9, 30), rng.integers(0, 40 - 7, 30)])  # many overlap
    expected = frame.copy()
    for (x, y), patch in zip(corners, patches):
        box = expected[y : y + 7, x : x + 9].copy()
        cv2.add(box, patch, dst=box, dtype=cv2.CV_8U)
        expected[y : y + 7, x : x + 9] = box
    _boxes.add(frame, corners, patches)
    np.testing.assert_array_equal(frame, expected)


def test_boxes_copy_and_refuse_a_box_outside_or_arrays_of_the_wrong_kind():
    source, target = np.arange(60, dtype=np.uint8).reshape(6, 10), np.zeros((4, 10), np.uint8)
    _boxes.copy(target, np.array([[0, 0], [7, 2]]), source, np.array([[1, 3], [0, 0]]), (2, 3))
    assert (target[:2, :3] == source[3:5, 1:4]).all() and (target[2:, 7:] == source[:2, :3]).all()
    assert np.count_nonzero(target) == np.count_nonzero(source[3:5, 1:4]) + np.count_nonzero(source[:2, :3])
    before = target.copy()
    with pytest.raises(ValueError, match=r"box 1 at \(8, 2\) of 3 x 2 px is not inside the target of 10 x 4"):
        _boxes.copy(target, np.array([[0, 0], [8, 2]]), source, np.array([[0, 0], [0, 0]]), (2, 3))
    with pytest.raises(ValueError, match="box 0 at .* not inside the frame"):
        _boxes.add(target, np.array([[-1, 0]]), np.ones((1, 2, 2), np.float32))
    np.testing.assert_array_equal(target, before)  # nothing written
    with pytest.raises(TypeError, match="patches must be \\(N, h, w\\) float32"):
        _boxes.add(target, np.array([[0, 0]]), np.ones((1, 2, 2)))
    with pytest.raises(TypeError, match="frame must be a 2-D uint8 image"):
        _boxes.add(target.astype(np.int16), np.array([[0, 0]]), np.ones((1, 2, 2), np.float32))
    with pytest.raises(ValueError, match="patches must be .* one per corner"):
        _boxes.add(target, np.array([[0, 0], [1, 1]]), np.ones((1, 2, 2), np.float32))


def test_a_batch_of_cameras_is_rendered_as_each_camera_alone_bit_for_bit():
    spec = SimSpec(rig=rig.RigSpec(cameras=4), frame_buffers=2, strays=(StraySpec("cam2", 300.0, 200.0),))
    alone, together = SimWorld(spec), SimWorld(spec)
    batches = [
        [(0, 3.0, 500.0, 0.0), (1, 3.0, 800.0, 6.0), (2, 3.0, 200.0, 0.0), (3, 3.005, 500.0, 3.0)],
        [(3, 3.01, 500.0, 0.0), (1, float("inf"), 500.0, 0.0), (0, 1.0, 500.0, 0.0), (2, 3.01, 500.0, 0.0)],
        [(2, 3.02, 500.0, 0.0), (2, 3.025, 500.0, 0.0), (1, 3.02, 300.0, 12.0)],
    ]  # a camera twice
    twice = batches[2]
    batches += [[(c, 3.03 + k / 100, 500.0, 0.0) for c in range(4)] for k in range(3)]  # each buffer restored
    for batch in batches:
        frames = together.render_many([world.RenderRequest(*r) for r in batch])
        for (camera, t_s, exposure_us, gain_db), frame in zip(batch, frames):
            if t_s == float("inf"):
                assert isinstance(frame, Exception)  # its error, and the others rendered
                with pytest.raises(type(frame)):
                    alone.render(camera, t_s, exposure_us=exposure_us, gain_db=gain_db)
                continue
            expected = alone.render(camera, t_s, exposure_us=exposure_us, gain_db=gain_db)
            assert np.array_equal(frame, expected), (camera, t_s)
    frames = together.render_many([world.RenderRequest(*r) for r in twice])
    assert not np.array_equal(frames[0], frames[1])  # the camera's two frames: two buffers


def test_a_render_worker_answers_a_batch_and_a_request_it_fails_leaves_the_others_alone():
    spec = SimSpec(rig=rig.RigSpec(cameras=3), frame_buffers=2)
    alone = SimWorld(spec)
    worker = SimWorld(spec, buffers=dict(zip(range(3), np.zeros((3, 2, 1024, 1280), np.uint8))))  # one block
    for k, t_bad in enumerate([float("inf"), 3.0]):
        asked_ns = time.monotonic_ns()
        replies = _answer(
            worker,
            [
                world.RenderRequest(0, 3.0 + k / 100, 500.0, 0.0),
                world.RenderRequest(1, t_bad, 700.0, 0.0),
                ValueError("not a request"),
            ],
        )
        assert isinstance(replies[0], Rendered) and replies[0].buffer == k
        assert np.array_equal(
            worker.pools[0]._frames[k], alone.render(0, 3.0 + k / 100, exposure_us=500.0, gain_db=0.0)
        )
        painted_ns = replies[0].painted_ns
        assert asked_ns < painted_ns <= time.monotonic_ns()  # when it was painted, for the camera's timing
        assert RENDER.decode(replies[2]) == RenderFailed("ValueError: not a request")
        if k == 0:  # camera 1's first frame comes at its second request
            assert isinstance(RENDER.decode(replies[1]), RenderFailed)
        else:
            assert replies[1] == Rendered(0, painted_ns)
    assert np.array_equal(worker.pools[1]._frames[0], alone.render(1, 3.0, exposure_us=700.0, gain_db=0.0))


def test_render_workers_render_the_requests_waiting_together_bit_for_bit():
    spec = SimSpec(rig=rig.RigSpec(cameras=4), frame_buffers=2, render_processes=1)
    w, alone = SimWorld(spec), SimWorld(dataclasses.replace(spec, render_processes=0))
    try:
        workers = w._workers
        for k in range(4):
            requests = [(c, 3.0 + k / 100 + c / 1000, 300.0 + 100 * c, 2.0 * c) for c in range(4)]
            held = 1 << k % 2 if k >= 2 else 0  # then the buffer of its turn is held
            for c, t_s, exposure_us, gain_db in requests:  # all four sent before any reply is read
                workers._links[c].send(RENDER.encode(RenderAsk(t_s, exposure_us, gain_db, held)))
            for c, t_s, exposure_us, gain_db in requests:
                reply = RENDER.decode(workers._links[c].recv(MAX_MESSAGE))
                assert reply.buffer == (k + (k >= 2)) % 2  # not into a held one, the same pixels
                assert np.array_equal(
                    workers._buffers[c][reply.buffer], alone.render(c, t_s, exposure_us=exposure_us, gain_db=gain_db)
                )
    finally:
        w.close()


def test_a_render_worker_answers_what_is_not_a_request_with_its_error_and_goes_on():
    spec = SimSpec(rig=rig.RigSpec(cameras=2), frame_buffers=2, render_processes=1)
    w = SimWorld(spec)
    try:
        end = w._workers._links[1]
        ask = RENDER.encode(RenderAsk(3.0, 500.0, 0.0, 0))
        for wrong, error in [
            (ask[:-2], "RenderAsk of 38 bytes that does not read"),  # truncated
            (ask + b"\0", "1 bytes beyond its fields"),
            (
                ask[:4] + b"\x07\x00" + ask[6:],
                f"version 7 of the protocol, and this end speaks version {RENDER.version}",
            ),
            (ask[:6] + b"\x63\x00" + ask[8:], "no message of type 99"),
            (RENDER.encode(Rendered(0, 0)), "a Rendered is not a request"),
            (b"\xff" * 64, "not one of its messages"),
        ]:
            end.send(wrong)
            with pytest.raises(DeviceError, match=f"render worker 0: .*{error}"):
                w._workers._frame(1)
        assert w.render(1, 3.0, exposure_us=500, gain_db=0).max() > 100  # the worker went on
        assert w._workers._processes[0].poll() is None
    finally:
        w.close()


def test_a_render_workers_error_is_cut_to_one_message():
    data = failed("é" * MAX_MESSAGE)
    reply = RENDER.decode(data)
    assert (
        isinstance(reply, RenderFailed) and set(reply.reason) == {"é"} and MAX_MESSAGE - 1 <= len(data) <= MAX_MESSAGE
    )
    with pytest.raises(link.LinkError):
        RENDER.decode(b"MRND")
