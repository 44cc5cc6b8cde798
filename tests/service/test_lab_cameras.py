"""A lab's rig, not the simulator's: real backends under the ids the lab's config and calibration give them
(``left``, ``right``, ``overhead``), never their device names (``Fake_1``, ``127.0.0.1``, ``video0``). The runtime
runs in this process, so that Aravis's in-process fake, the GigE Vision fake this process serves on 127.0.0.1 and
the V4L2 kernel stand-in all take part; every frame set it submits is kept and checked."""

from __future__ import annotations

import dataclasses
import fcntl
import threading
import time
from collections.abc import Sequence

import cv2
import numpy as np
import pytest
from daemon_support import SMALL, keep_frame_sets
from zmq_support import LOOPBACK_ANY

from mocapd.daemon.cli import run
from mocapd.daemon.core import config
from mocapd.daemon.core.config import DaemonConfig
from mocapd.daemon.core.errors import DeviceError
from mocapd.daemon.rig.calfile import Calibration, dumps
from mocapd.daemon.rig.cameras import Camera as CalibratedCamera
from mocapd.daemon.service.runtime import Runtime
from mocapd.drivers.registry import camera_for_url
from mocapd.sim import world as sim_world
from mocapd.sim.world import SimWorld, load_spec

pytestmark = pytest.mark.slow

RATE_HZ = 20.0


def lab_calibration(ids: Sequence[str], resolution: tuple[int, int]) -> Calibration:
    """Pinhole cameras ``ids`` in a row 500 mm apart, 3 m from the origin, looking at it."""
    width, height = resolution
    K = np.array([[400.0, 0, (width - 1) / 2], [0, 400.0, (height - 1) / 2], [0, 0, 1]])
    return Calibration(
        tuple(
            CalibratedCamera(cid, resolution, K, np.eye(3), np.array([-500.0 * i, 0, 3000]))
            for i, cid in enumerate(ids)
        )
    )


def lab_config(tmp_path, cameras: dict[str, str], resolution: tuple[int, int]) -> DaemonConfig:
    """A config as a lab writes it: its own camera ids and device URLs, software sync, its calibration file."""
    calibration = tmp_path / "lab-calibration.toml"
    calibration.write_text(dumps(lab_calibration(list(cameras), resolution)))
    rows = "".join(f'[[capture.cameras]]\nid = "{cid}"\nurl = "{url}"\n' for cid, url in cameras.items())
    text = (
        f'[publish]\nendpoint = "{LOOPBACK_ANY}"\n[control]\nendpoint = "{LOOPBACK_ANY}"\n'
        f'[sync]\nmode = "software"\nsoftware_tolerance_ms = {0.5e3 / RATE_HZ}\ndeadline_ms = 500.0\n'
        f'[capture]\ncalibration = "{calibration}"\nrate_hz = {RATE_HZ}\nexposure_us = 1000.0\n' + rows
    )
    return config.loads(DaemonConfig, text, source="lab.toml")


def run_for(runtime: Runtime, *, sets: int, timeout_s: float = 30.0):
    """Start ``runtime``, keep the frame sets it submits until there are ``sets`` of them, stop it; the frame sets
    and its last status."""
    kept = keep_frame_sets(runtime)
    with runtime:
        runtime.start()
        deadline = time.monotonic() + timeout_s
        while len(kept) < sets and time.monotonic() < deadline and not runtime.stopping.is_set():
            time.sleep(0.05)
        status = runtime.status()
    assert not runtime.failed
    return kept, status


def check_named(frame_sets, status, ids: Sequence[str]) -> None:
    """Every frame set, its centroids and the status are named by the configured ids, and every camera took
    part."""
    assert frame_sets, "no frame set came"
    assert set(status.cameras) == set(ids) and not status.lost
    seen = dict.fromkeys(ids, 0)
    for fs in frame_sets:
        assert fs.camera_ids == tuple(ids)
        for cid, c in zip(fs.camera_ids, fs.centroids):
            if c is not None:
                assert c.camera_id == cid
                seen[cid] += 1
    assert all(n > 0 for n in seen.values()), seen
    assert all(status.cameras[cid].frames > 0 for cid in ids), status.cameras


def test_aravis_fakes_under_the_labs_ids_in_software_sync(tmp_path):
    pytest.importorskip("gi", reason="PyGObject is not installed (pip install 'mocapd[aravis]')")
    pytest.importorskip("mocapd.drivers.aravis", reason="Aravis 0.8 is not installed (gir1.2-aravis-0.8)")
    from aravis_support import GV_LOCK, GvFake

    roi = "roi=0,0,256,192"
    cameras = {"left": f"aravis://127.0.0.1?{roi}&packet_socket=0", "right": f"aravis://Fake_1?{roi}"}
    with open(GV_LOCK, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        fake = GvFake()
        fake.start()
        try:
            frame_sets, status = run_for(run.build(lab_config(tmp_path, cameras, (256, 192))), sets=int(2 * RATE_HZ))
        finally:
            fake.stop()
    check_named(frame_sets, status, list(cameras))
    assert sum(fs.complete for fs in frame_sets) >= len(frame_sets) // 2  # both fakes run at the same rate


def test_a_v4l2_webcam_beside_a_genicam_camera_under_the_labs_ids(tmp_path, monkeypatch):
    pytest.importorskip("linuxpy", reason="linuxpy is not installed (pip install 'mocapd[v4l2]')")
    pytest.importorskip("mocapd.drivers.aravis", reason="Aravis 0.8 is not installed (gir1.2-aravis-0.8)")
    from fake_v4l2 import FakeKernel

    size = (64, 48)
    kernel = FakeKernel(tmp_path / "video0", size=size)
    kernel.install(monkeypatch)
    done = threading.Event()

    def feed() -> None:  # the webcam's own clock
        n = 0
        while not done.wait(1 / RATE_HZ):
            if kernel.streaming:
                kernel.capture(bytes(size[0] * size[1]), sequence=n, timestamp_ns=time.monotonic_ns())
                n += 1

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    cameras = {"overhead": f"v4l2://{kernel.path}", "side": f"aravis://Fake_1?roi=0,0,{size[0]},{size[1]}"}
    try:
        frame_sets, status = run_for(run.build(lab_config(tmp_path, cameras, size)), sets=int(2 * RATE_HZ))
    finally:
        done.set()
        feeder.join()
    check_named(frame_sets, status, list(cameras))


def test_a_camera_whose_frames_carry_another_name_is_refused_at_start(tmp_path):
    """A backend that named its frames by the device (the bug this guards) is a clear error at start, not an
    assembler that stops the daemon at the first frame."""
    for name in ("side", "back"):
        (tmp_path / name).mkdir()
        cv2.imwrite(str(tmp_path / name / "0000.png"), np.zeros((48, 64), np.uint8))
    cfg = lab_config(
        tmp_path, {"front": f"file://{tmp_path / 'side'}", "back": f"file://{tmp_path / 'back'}"}, (64, 48)
    )
    unnamed = [camera_for_url(c.url) for c in cfg.capture.cameras]  # the device's own names
    runtime = Runtime(
        cfg, lab_calibration(["front", "back"], (64, 48)), unnamed, run.load_markerset(cfg.model.markerset)
    )
    with runtime, pytest.raises(DeviceError, match="its frames are named 'side', not 'front'"):
        runtime.start()


def test_a_simulated_and_a_genicam_camera_under_the_labs_ids_in_hardware_sync_on_the_trigger_emulator(tmp_path):
    """Hardware sync: the trigger board is the emulator on a pseudo-terminal, driven through the real host driver,
    and wired to the simulated camera (named ``left`` here, not ``cam2``); Aravis's fake (``right``) exposes on its
    trigger line, which the fake fires itself at the trigger's rate (no wire reaches it from the emulator, and
    Aravis's GigE Vision fake takes no line trigger at all), so the pulse its frames are placed on is the
    assembler's estimate."""
    pytest.importorskip("gi", reason="PyGObject is not installed (pip install 'mocapd[aravis]')")
    pytest.importorskip("mocapd.drivers.aravis", reason="Aravis 0.8 is not installed (gir1.2-aravis-0.8)")
    size = (640, 512)
    (tmp_path / "scenario.toml").write_text(SMALL)
    world = SimWorld(dataclasses.replace(load_spec(tmp_path / "scenario.toml"), render_processes=0), realtime=True)
    sim_world.install(world)
    cameras = {"left": "sim://cam2", "right": f"aravis://Fake_1?roi=0,0,{size[0]},{size[1]}"}
    cfg = lab_config(tmp_path, cameras, size)
    cfg = dataclasses.replace(
        cfg,
        sync=dataclasses.replace(cfg.sync, mode="hardware", tolerance_us=0.5e6 / RATE_HZ),
        capture=dataclasses.replace(cfg.capture, trigger="sim-trigger://"),
    )
    try:
        runtime = run.build(cfg)
        kept = keep_frame_sets(runtime)
        with runtime:
            runtime.start()
            runtime.cameras[1].camera.aravis_camera.get_device().get_fake_camera().set_trigger_frequency(RATE_HZ)
            deadline = time.monotonic() + 30
            while sum(fs.complete for fs in kept) < 2 * RATE_HZ and time.monotonic() < deadline:
                time.sleep(0.05)
            status = runtime.status()
    finally:
        world.close()
        sim_world.install(None)
    assert not runtime.failed and status.trigger is not None
    check_named(kept, status, list(cameras))
    assert sum(fs.complete for fs in kept) >= 2 * RATE_HZ and all(fs.index is not None for fs in kept)
