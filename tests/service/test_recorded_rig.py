"""A lab's recorded images as a rig: eight PNG directories (rendered by the simulator, but named, calibrated and
paced as a lab's own: its camera ids, its directory names, a rate only the URLs give), through ``mocapd process``
and ``mocapd run``. The frames are grouped by their index in the recordings whichever camera is read first or
fastest, nothing is dropped, the run ends by itself, and two runs give the same files."""

from __future__ import annotations

import dataclasses
import threading
import time

import cv2
import ezc3d
import numpy as np
import pytest
from daemon_support import SMALL, keep_frame_sets

from mocapd.daemon.cli import run
from mocapd.daemon.cli.process import process
from mocapd.daemon.core import config
from mocapd.daemon.core.config import DaemonConfig
from mocapd.daemon.core.errors import ConfigError, DeviceError
from mocapd.daemon.io import files as file_camera
from mocapd.daemon.rig.calfile import Calibration, dumps
from mocapd.sim.world import SimWorld, load_spec

pytestmark = pytest.mark.slow

RATE_HZ = 50.0
FRAMES = 80
"""1.6 s of the simulated subject's standing start: the first 25 frame sets calibrate it, the rest are tracked."""
LAB_IDS = ("NW-low", "N-high", "NE-low", "E-high", "SE-low", "S-high", "SW-low", "W-high")


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """The eight recordings (``(lab id, directory)``) and the calibration file that names them by the lab's ids."""
    tmp = tmp_path_factory.mktemp("lab")
    (tmp / "scenario.toml").write_text(SMALL)
    world = SimWorld(dataclasses.replace(load_spec(tmp / "scenario.toml"), render_processes=0))
    dirs = []
    for i, lab_id in enumerate(LAB_IDS):
        d = tmp / f"serial-2213{i:02d}"
        d.mkdir()
        for k in range(FRAMES):
            image = world.render(i, k / RATE_HZ, exposure_us=500.0, gain_db=0.0)
            assert cv2.imwrite(str(d / f"frame_{k:05d}.png"), image)
        dirs.append((lab_id, d))
    sim = world.calibration()
    calibration = Calibration(tuple(dataclasses.replace(c, id=lab_id) for c, lab_id in zip(sim.cameras, LAB_IDS)))
    (tmp / "lab.toml").write_text(dumps(calibration))
    world.close()
    return dirs, tmp / "lab.toml"


def lab_config(tmp_path, recordings, **url_params: str) -> DaemonConfig:
    dirs, calibration = recordings
    query = "?" + "&".join(f"{k}={v}" for k, v in {"rate_hz": f"{RATE_HZ:g}", **url_params}.items())
    rows = "".join(f'[[capture.cameras]]\nid = "{cid}"\nurl = "file://{d}{query}"\n' for cid, d in dirs)
    return config.loads(
        DaemonConfig,
        f'[record]\ndirectory = "{tmp_path / "sessions"}"\n'
        "[pipeline]\ncalibrate_subject = true\nstatic_frames = 25\n"
        f'[capture]\ncalibration = "{calibration}"\n' + rows,
        source="lab.toml",
    )


def test_process_groups_by_index_drops_nothing_and_gives_the_same_files_however_the_cameras_are_read(
    tmp_path, recordings, monkeypatch
):
    cfg = lab_config(tmp_path, recordings)
    outputs = []
    for lagging in (None, LAB_IDS[0]):
        if lagging is not None:  # one camera far behind the others: 5 ms a frame
            read_next = file_camera.FileCamera._next

            def late(self, _next=read_next):
                if self.camera_id == lagging:
                    time.sleep(0.005)
                return _next(self)

            monkeypatch.setattr(file_camera.FileCamera, "_next", late)
        name = f"run-{len(outputs)}"
        files = {kind: tmp_path / f"{name}.{kind}" for kind in ("c3d", "trc", "csv")}
        assert process(cfg, name, **files) == 0
        outputs.append(files)
    first, second = outputs
    trc = [o["trc"].read_text().splitlines() for o in outputs]
    assert trc[0][1:] == trc[1][1:]  # all but the first line, which names the file
    assert first["csv"].read_text() == second["csv"].read_text()
    points = [ezc3d.c3d(str(o["c3d"]))["data"]["points"] for o in outputs]
    assert np.array_equal(points[0], points[1], equal_nan=True)
    header = first["trc"].read_text().splitlines()
    assert header[1].split("\t")[:3] == ["DataRate", "CameraRate", "NumFrames"]
    rate, _, frames = header[2].split("\t")[:3]
    assert float(rate) == RATE_HZ and int(frames) == FRAMES  # the images' rate, every frame
    c3d = ezc3d.c3d(str(first["c3d"]))
    assert c3d["parameters"]["POINT"]["RATE"]["value"][0] == RATE_HZ
    seen = np.isfinite(points[0][:3]).all(axis=0)  # (points, frames): markers, segment axes, angles
    assert not seen[:, :25].any() and seen[:, 25:].all()  # the static capture, then every point of every frame


def test_run_on_recordings_ends_by_itself_with_every_frame_set_complete(tmp_path, recordings):
    cfg = lab_config(tmp_path, recordings, realtime="1")  # at the recordings' own pace
    cfg = dataclasses.replace(
        cfg,
        publish=dataclasses.replace(cfg.publish, endpoint="tcp://127.0.0.1:*"),
        control=dataclasses.replace(cfg.control, endpoint="tcp://127.0.0.1:*"),
    )
    runtime = run.build(cfg)
    assert runtime.recorded and runtime.config.sync.mode == "index" and runtime.config.capture.rate_hz == RATE_HZ
    sets = keep_frame_sets(runtime)
    started = time.monotonic()
    assert run.serve(runtime) == 0  # returns at the end of the recordings
    assert time.monotonic() - started >= (FRAMES - 1) / RATE_HZ * 0.95  # paced, not as fast as read
    assert [fs.index for fs in sets] == list(range(FRAMES)) and all(fs.complete for fs in sets)
    for fs in sets:
        assert {c.frame_id for c in fs.centroids} == {fs.index}


def test_recordings_beside_a_live_camera_or_at_other_rates_are_refused(tmp_path, recordings):
    dirs, _ = recordings
    cfg = lab_config(tmp_path, recordings)
    cameras = list(cfg.capture.cameras)
    mixed = [*cameras[:-1], dataclasses.replace(cameras[-1], url="aravis://Fake_1")]
    with pytest.raises(ConfigError, match="cannot run beside live cameras: aravis://Fake_1"):
        run.build(dataclasses.replace(cfg, capture=dataclasses.replace(cfg.capture, cameras=tuple(mixed))))
    other = [*cameras[:-1], dataclasses.replace(cameras[-1], url=f"file://{dirs[-1][1]}?rate_hz=100")]
    with pytest.raises(ConfigError, match=r"rates differ: NW-low 50 Hz, .* W-high 100 Hz"):
        run.build(dataclasses.replace(cfg, capture=dataclasses.replace(cfg.capture, cameras=tuple(other))))


def test_a_recording_that_fails_midway_leaves_the_rest_out_and_the_run_still_ends(tmp_path, recordings, monkeypatch):
    cfg = lab_config(tmp_path, recordings)
    cfg = dataclasses.replace(
        cfg,
        publish=dataclasses.replace(cfg.publish, endpoint="tcp://127.0.0.1:*"),
        control=dataclasses.replace(cfg.control, endpoint="tcp://127.0.0.1:*"),
    )
    read_next = file_camera.FileCamera._next

    def failing(self):
        if self.camera_id == LAB_IDS[3] and self._position == 10:
            raise DeviceError(f"{self.url}: the disk went away")
        return read_next(self)

    monkeypatch.setattr(file_camera.FileCamera, "_next", failing)
    runtime = run.build(cfg)
    sets = keep_frame_sets(runtime)
    watchdog = threading.Timer(60.0, runtime.shutdown)  # a run that waits for the failed camera for ever
    watchdog.start()
    assert run.serve(runtime) == 0
    assert watchdog.is_alive(), "the run did not end by itself"
    watchdog.cancel()
    assert [fs.index for fs in sets] == list(range(FRAMES))
    assert [LAB_IDS[3] in fs.present for fs in sets] == [k < 10 for k in range(FRAMES)]
    assert all(len(fs.present) == len(LAB_IDS) - (k >= 10) for k, fs in enumerate(sets))
