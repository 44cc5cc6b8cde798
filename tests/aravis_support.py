"""Aravis's GigE Vision fake camera, served over 127.0.0.1 by the test process (tests/drivers/test_cam_aravis.py and the
lab-rig tests). Import only after ``pytest.importorskip`` of ``mocapd.drivers.aravis``."""

from __future__ import annotations

import fcntl
import tempfile
from pathlib import Path

import pytest
from gi.repository import Aravis

GV_LOCK = Path(tempfile.gettempdir()) / "mocapd-test-aravis-gv-fake.lock"
GV_URL = "aravis://127.0.0.1"


class GvFake:
    """Aravis's GigE Vision fake camera on 127.0.0.1, in this process, started and stopped by the test."""

    def __init__(self) -> None:
        self.camera: Aravis.GvFakeCamera | None = None

    def start(self) -> None:
        self.camera = Aravis.GvFakeCamera.new("127.0.0.1", "GV01")
        assert self.camera.is_running(), "the GigE Vision fake camera could not bind 127.0.0.1"
        self.camera.get_fake_camera().set_trigger_frequency(1000.0)  # it polls for software triggers this often

    def stop(self) -> None:
        self.camera = None  # the last reference: Aravis stops its threads


@pytest.fixture
def gv_fake():
    """A running GigE Vision fake. Its GVCP port (3956) is one per address, so test runs on this machine take
    turns through a lock file."""
    with open(GV_LOCK, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        fake = GvFake()
        fake.start()
        try:
            yield fake
        finally:
            fake.stop()
