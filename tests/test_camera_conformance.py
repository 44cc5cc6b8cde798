"""The conformance check of the camera interface on the simulated camera, the reference backend (the real
backends run the same check in their own test modules)."""

from camera_conformance import check_camera, external_trigger
from mocapd.sim.rig import RigSpec
from mocapd.sim.world import SimSpec, SimWorld


def test_simulated_camera_passes_the_conformance_check():
    world = SimWorld(SimSpec(rig=RigSpec(cameras=1, resolution=(320, 240)), noise=False))
    check_camera(world.camera("cam0"), quiet=external_trigger)
