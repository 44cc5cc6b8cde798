"""The simulated world's wand scene: an L-frame on the floor, then the wand of ``sim/wand.py`` waved along the same
path as the offline capture, rendered by the cameras and found again by the detector."""

import numpy as np
import pytest

from mocapd.daemon.core.errors import ConfigError
from mocapd.daemon.stages.detect import Detector
from mocapd.drivers.camera import Frame, FrameStatus
from mocapd.sim import wand as simwand
from mocapd.sim.world import SimSpec, SimWorld, load_spec


@pytest.fixture(scope="module")
def wand_world():
    """The default rig (8 cameras, 1280×1024) in the wand scene, the L-frame there for 2 s."""
    return SimWorld(SimSpec(scene="wand", wand=simwand.WandScene(lframe_s=2.0), seed=4))


def test_the_lframe_lies_on_the_floor_and_then_the_wand_is_waved_along_the_offline_path(wand_world):
    lframe, wand = slice(0, 4), slice(4, 7)
    early, late = wand_world.truth(1.0), wand_world.truth(12.0)
    assert early.labels == ("lframe0", "lframe1", "lframe2", "lframe3", "wand0", "wand1", "wand2")
    assert early.poses == {}
    np.testing.assert_array_equal(early.markers_mm[lframe], simwand.DEFAULT_LFRAME_MM)
    assert early.visible[:, lframe].all() and not early.visible[:, wand].any()  # the default rig sees the floor
    assert not late.visible[:, lframe].any() and late.visible[:, wand].sum() >= 3 * 6
    # The same wand along the same path as sim/wand.py's offline capture, from when the L-frame was taken away.
    offline = simwand.wand_path(simwand.WandSpec(frames=1001, rate_hz=100.0, seed=4))
    np.testing.assert_allclose(late.markers_mm[wand], offline[1000], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(late.markers_mm[6] - late.markers_mm[4]), 500.0)


def test_no_body_hides_the_wand(wand_world):
    """Seen by every camera whose image it is in: the only cut is the image's edge (nobody is simulated)."""
    for t in np.arange(2.0, 30.0, 0.5):
        truth = wand_world.truth(float(t))
        w, h = wand_world.spec.rig.resolution
        uv = truth.projections_px
        inside = (uv[..., 0] >= -0.5) & (uv[..., 0] <= w - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] <= h - 0.5)
        np.testing.assert_array_equal(truth.visible[:, 4:], inside[:, 4:])


def test_the_cameras_render_the_wand_where_it_projects(wand_world):
    """Detected in the rendered image, the wand's 3 markers are within 0.3 px of their projections (noise
    included) whenever the camera sees them apart."""
    errors = []
    for t in (3.0, 7.5, 15.25):
        truth = wand_world.truth(t)
        for c, camera in enumerate(wand_world.cameras):
            seen = truth.visible[c]
            uv = truth.projections_px[c, seen]
            if (
                seen.sum() != 3
                or np.min(np.linalg.norm(uv[:, None] - uv[None] + 100 * np.eye(3)[..., None], axis=2)) < 8
            ):
                continue
            image = wand_world.render(c, t, exposure_us=500.0, gain_db=0.0)
            found = Detector(camera=camera).process(Frame(camera.id, 0, None, 0, 0, FrameStatus.OK, image)).raw_px
            assert len(found) == 3, (t, camera.id, found, uv)
            errors += list(np.min(np.linalg.norm(found[:, None] - uv[None], axis=2), axis=1))
    assert len(errors) >= 30 and max(errors) < 0.3, errors


def test_the_scenario_file_names_the_wand_scene_and_its_errors(tmp_path):
    path = tmp_path / "wand.toml"
    path.write_text(
        'scene = "wand"\n[wand]\nlframe_s = 1.5\noffsets_mm = [0.0, 500.0]\n'
        "lframe_mm = [[0.0, 0.0, 7.0], [400.0, 0.0, 7.0], [0.0, 750.0, 7.0]]\n"
    )
    world = SimWorld(load_spec(path))
    assert world.truth(0.0).labels == ("lframe0", "lframe1", "lframe2", "wand0", "wand1")
    path.write_text('scene = "wand"\n[wand]\noffsets_mm = [0.0, 500.0, 150.0]\n')
    with pytest.raises(ConfigError, match="wand.offsets_mm: wand: expected 2 or 3 increasing"):
        SimWorld(load_spec(path))
    path.write_text('scene = "wands"\n')
    with pytest.raises(ConfigError, match="wand.toml: scene: expected one of 'walk', 'wand'"):
        load_spec(path)
    path.write_text('scene = "wand"\n[wand]\nlframe_s = -1.0\n')
    with pytest.raises(ConfigError, match="wand.lframe_s"):
        load_spec(path)
