"""The conformance check of the camera interface on the simulated camera, the reference backend (the real
backends run the same check in their own test modules)."""

import pytest
from camera_conformance import check_camera, external_trigger

from mocapd.sim.rig import RigSpec
from mocapd.sim.world import SimSpec, SimWorld


@pytest.mark.parametrize(
    "frame_buffers, render_processes, centroids_only",
    [(0, 0, False), (3, 0, False), (2, 1, False), (4, 0, True), (4, 1, True)],
    ids=[
        "new arrays",
        "a pool of 3",
        "a pool of 2 in a render worker",
        "centroids only",
        "centroids only from a render worker",
    ],
)
def test_simulated_camera_passes_the_conformance_check(frame_buffers, render_processes, centroids_only):
    """Each frame a new array, or lent from a pool of buffers, which the check runs dry (then frames come as
    copies); or, detecting on board, a blank image and its centroids."""
    world = SimWorld(
        SimSpec(
            rig=RigSpec(cameras=1, resolution=(320, 240)),
            frame_buffers=frame_buffers,
            render_processes=render_processes,
            centroids_only=centroids_only,
        )
    )
    try:
        camera = world.camera("cam0")
        check_camera(camera, quiet=external_trigger)
        assert (camera.stats.dry_copies > 0) == (frame_buffers > 0 and not centroids_only)
    finally:
        world.close()


def test_recorded_file_cameras_pass_the_conformance_check(tmp_path):
    """A session's raw frames, an FFV1 video and an image sequence (``file://``), quiet in software-trigger mode
    with no trigger."""
    import contextlib

    from file_camera_support import images, session, video

    from mocapd.drivers.camera import TriggerMode
    from mocapd.drivers.registry import camera_for_url

    @contextlib.contextmanager
    def untriggered(camera):
        camera.configure(trigger_mode=TriggerMode.SOFTWARE)
        yield

    for url in (
        f"file://{session(tmp_path / 's')}/cam1",
        f"file://{video(tmp_path / 'clip.avi')}",
        f"file://{images(tmp_path / 'seq')}",
    ):
        check_camera(camera_for_url(url), quiet=untriggered)
