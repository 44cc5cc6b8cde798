"""The conformance check of the camera interface on the simulated camera, the reference backend (the real
backends run the same check in their own test modules)."""

from camera_conformance import check_camera, external_trigger
from mocapd.sim.rig import RigSpec
from mocapd.sim.world import SimSpec, SimWorld


def test_simulated_camera_passes_the_conformance_check():
    world = SimWorld(SimSpec(rig=RigSpec(cameras=1, resolution=(320, 240)), noise=False))
    check_camera(world.camera("cam0"), quiet=external_trigger)


def test_recorded_file_cameras_pass_the_conformance_check(tmp_path):
    """A session's raw frames, an FFV1 video and an image sequence (``file://``), quiet in software-trigger mode
    with no trigger."""
    import contextlib

    from test_cam_file import images, session, video
    from mocapd.drivers.camera import TriggerMode
    from mocapd.drivers.registry import camera_for_url

    @contextlib.contextmanager
    def untriggered(camera):
        camera.configure(trigger_mode=TriggerMode.SOFTWARE)
        yield

    for url in (f"file://{session(tmp_path / 's')}/cam1", f"file://{video(tmp_path / 'clip.avi')}",
                f"file://{images(tmp_path / 'seq')}"):
        check_camera(camera_for_url(url), quiet=untriggered)
