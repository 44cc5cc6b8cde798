"""End to end: the live wand calibration. ``mocapd run --sim`` in its own process on the simulator's wand scene
(an L-frame on the floor, then the wand waved through the volume), ``mocapctl calibrate wand`` as a subprocess, real
sockets; the calibration it solves against the simulated rig's truth, the daemon's publishing while it solves, the
calibration the daemon then reconstructs with, a calibration that fails while the old one stays, and one cancelled
while it solves, which is not loaded.

The daemon starts on the truth's calibration moved by :data:`OFFSET_MM` (as if calibrated with another origin), so
that which calibration it reconstructs with shows in the published markers: with the old one the wand is more than
450 mm below the floor, with the new one it is in the volume it is waved through."""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zmq
from daemon_support import RATE_HZ, SMALL, SYNC, DaemonProcess
from message_support import validate
from wand_support import pose_errors
from zmq_support import subscriber

from mocapd.daemon.calibration.ground import transform
from mocapd.daemon.rig import calfile
from mocapd.daemon.rig.calfile import GCS, Calibration, Provenance
from mocapd.daemon.wire import messages
from mocapd.sim.wand import WandScene

pytestmark = pytest.mark.slow

LFRAME_S = 5.0
"""The L-frame lies on the floor for this long after the daemon starts; the capture starts about 2 s in."""
SECONDS = 12.0
"""The capture: about 3 s of the L-frame (60 frame sets at 20 Hz), then about 9 s of the wand (180)."""
WAND_SCENE = 'scene = "wand"\n' + SMALL + f"[wand]\nlframe_s = {LFRAME_S}\n"
"""The wand scene at half resolution (640×512, 600 px focal length), the wand's 14 mm markers exposed for 1 ms:
at 500 µs the furthest of them (5–6 m away) are too faint to be detected in about 20 % of the camera-frames."""
CONFIG = "exposure_us = 1000.0\n" + SYNC
OFFSET_MM = np.array([2000.0, 1000.0, 2500.0])
"""The old calibration's origin, in the truth's GCS."""
CENTRE_MM, ANGLE_DEG = 3.0, 0.05
"""How close the live calibration's camera centres and orientations come to the truth's (see the test)."""
_CAMERA_LINE = re.compile(r"^(cam\d+)\s+(\d+)\s+([\d.]+)\s+(\d+)%$", re.M)


@pytest.fixture
def ctx():
    context = zmq.Context()
    yield context
    context.destroy(linger=0)


class Collector(threading.Thread):
    """Every ``markers`` and ``calibration`` message (checked against its schema) with its arrival time, from a
    thread of its own, until :meth:`stop`."""

    def __init__(self, ctx: zmq.Context, endpoint: str):
        super().__init__(daemon=True)
        self.sub = subscriber(ctx, endpoint, messages.MARKERS, messages.CALIBRATION, RCVHWM=0)
        self.got: list[tuple[bytes, dict, int]] = []
        self._done = threading.Event()
        self.start()

    def run(self) -> None:
        while not self._done.is_set():
            if self.sub.poll(100):
                topic, message = messages.parse(self.sub.recv_multipart())
                validate(topic.decode(), message)
                self.got.append((topic, message, time.monotonic_ns()))

    def stop(self) -> None:
        self._done.set()
        self.join(5)
        self.sub.close()

    def wait_for(self, predicate, *, timeout_s: float, after: int = -1) -> int:
        """The index in :attr:`got` of the first message after message ``after`` for which ``predicate(topic,
        message)``, once it came."""
        deadline = time.monotonic() + timeout_s
        while True:
            got = list(self.got)
            found = next((i for i in range(after + 1, len(got)) if predicate(*got[i][:2])), None)
            if found is not None:
                return found
            if time.monotonic() > deadline:
                raise TimeoutError(f"no such message within {timeout_s} s ({len(got)} messages)")
            time.sleep(0.05)

    def markers_after(self, index: int, *, seconds: float) -> list[dict]:
        """The ``markers`` messages after message ``index``, once ``seconds`` of frame sets have come after it."""
        first = self.got[self.wait_for(lambda t, m: t == messages.MARKERS, timeout_s=10, after=index)][1]["frame"]
        self.wait_for(
            lambda t, m: t == messages.MARKERS and m["frame"] >= first + seconds * RATE_HZ,
            timeout_s=seconds + 20,
            after=index,
        )
        return [m for t, m, _ in self.got[index + 1 :] if t == messages.MARKERS]

    def markers(self) -> list[dict]:
        return [m for t, m, _ in self.got if t == messages.MARKERS]

    def progress(self) -> list[dict]:
        return [m for t, m, _ in self.got if t == messages.CALIBRATION]


def _points(markers: list[dict]) -> np.ndarray:
    """(P, 3) mm: every 3-D point the ``markers`` messages carry (the wand's markers are all unlabelled)."""
    points = [p["xyz_mm"] for m in markers for p in m["unlabelled"] if p["xyz_mm"] is not None]
    return np.array(points).reshape(-1, 3)


def _old_calibration(tmp_path, world_cameras) -> Path:
    """The truth's calibration with its origin moved by :data:`OFFSET_MM`, written in ``tmp_path``."""
    old = tmp_path / "old.toml"
    calfile.save(
        Calibration(
            tuple(transform(world_cameras, np.eye(3), OFFSET_MM)),
            GCS(origin="2 m right, 1 m forward, 2.5 m up of the volume's floor centre"),
            Provenance(method="simulated", notes="the truth, its origin moved"),
        ),
        old,
    )
    return old


def _mocapctl(daemon: DaemonProcess, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "mocapd.daemon.cli.mocapctl",
            "--config",
            str(daemon.config_path),
            "--control",
            daemon.endpoints["control"],
            "--publish",
            daemon.endpoints["publish"],
            *args,
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )


def test_mocapctl_calibrates_the_rig_live_and_the_daemon_loads_it_while_it_publishes(tmp_path, ctx):
    """``mocapctl calibrate wand --seconds 12``: every camera's centres within :data:`CENTRE_MM` and orientations
    within :data:`ANGLE_DEG` of the truth. Why those: the issue's offline target is 2 mm and 0.05° from 2000 wand
    frames of 0.1 px noise at full resolution; here about 180 wand frames are captured, in half-resolution images
    (a pixel is twice the angle), and the ground frame comes from about 60 L-frame frames. The L-frame's
    orientation error is shared by every camera and grows into a centre error with the distance (4–5 m): 0.01° there
    is 0.8 mm. One run measured 0.8 mm and 0.01° (the figures are printed): the tolerances leave room for the frames
    a run happens to capture on a loaded machine, while a calibration off by a marker's radius (7 mm) or one
    camera turned by a tenth of a degree fails."""
    world_cameras = DaemonProcess(tmp_path, scenario=WAND_SCENE).world().cameras
    old = _old_calibration(tmp_path, world_cameras)
    with DaemonProcess(tmp_path, scenario=WAND_SCENE, extra=CONFIG, rate_hz=RATE_HZ) as daemon:
        assert daemon.job(ctx, "load-calibration", {"path": str(old)})["state"] == "done"
        collector = Collector(ctx, daemon.endpoints["publish"])
        try:
            run = _mocapctl(
                daemon, "calibrate", "wand", "--seconds", str(SECONDS), "--output", str(tmp_path / "live.toml")
            )
            assert run.returncode == 0, f"{run.stdout}\n{run.stderr}\n{daemon.log()}"
            done_at = collector.wait_for(lambda t, m: t == messages.CALIBRATION and m["phase"] == "done", timeout_s=10)
            after_load = collector.markers_after(done_at, seconds=2.0)

            # The error case: the old calibration again, and a capture too short for any camera to be calibrated.
            assert daemon.job(ctx, "load-calibration", {"path": str(old)})["state"] == "done"
            short = _mocapctl(daemon, "calibrate", "wand", "--seconds", "0.3", "--output", str(tmp_path / "no.toml"))
            failed_at = collector.wait_for(
                lambda t, m: t == messages.CALIBRATION and m["phase"] == "failed", timeout_s=10
            )
            after_failure = collector.markers_after(failed_at, seconds=1.0)
            status = daemon.request(ctx, "status").result
        finally:
            collector.stop()
        assert daemon.request(ctx, "shutdown").ok
        assert daemon.process.wait(30) == 0, daemon.log()

    # The summary: every camera, its samples and RMS, the wand length, and the calibration loaded.
    out = run.stdout
    cameras = {cid: (int(n), float(rms), int(cov)) for cid, n, rms, cov in _CAMERA_LINE.findall(out)}
    assert set(cameras) == {c.id for c in world_cameras}, out
    assert all(n >= 100 and rms < 0.3 for n, rms, _ in cameras.values()), out
    mean, sd = map(float, re.search(r"wand length ([\d.]+) ± ([\d.]+) mm", out).groups())
    assert abs(mean - 500.0) < 1.0 and sd < 0.5, out
    assert f"calibration written to {tmp_path / 'live.toml'} and loaded by the daemon" in out
    assert "L-frame found in" in out and "up +Z, anterior +Y" in out

    # The calibration against the truth.
    centres, angles = pose_errors(world_cameras, list(calfile.load(tmp_path / "live.toml").cameras))
    progress = collector.progress()
    result = collector.got[done_at][1]["result"]
    print(
        f"\nlive wand calibration: {result['frames']} frame sets in {SECONDS:g} s, "
        f"samples {min(n for n, _, _ in cameras.values())}–{max(n for n, _, _ in cameras.values())} per camera, "
        f"L-frame in {result['lframe_frames']} frame sets; solved in {result['solve_s']} s "
        f"(bundle adjustment {result['bundle_s']} s); centres within {centres.max():.2f} mm, orientations within "
        f"{angles.max():.4f}° of the truth; wand {mean:.3f} ± {sd:.3f} mm"
    )
    assert centres.max() <= CENTRE_MM and angles.max() <= ANGLE_DEG, (centres, angles)

    # The progress: the capture counted down a few times a second, then the solve, then the outcome.
    first = [p for p in progress if p["run"] == 1]
    phases = [p["phase"] for p in first]
    assert phases[-1] == "done" and phases.count("done") == 1
    capturing = [p for p in first if p["phase"] == "capturing"]
    assert phases == ["capturing"] * len(capturing) + ["solving"] * phases.count("solving") + ["done"]
    assert len(capturing) >= 0.7 * SECONDS / 0.25 and phases.count("solving") >= 1
    left = [p["seconds_left"] for p in capturing]
    assert left == sorted(left, reverse=True) and left[0] > SECONDS - 1 and left[-1] < 0.5
    assert all(first[-1]["cameras"][cid]["samples"] >= n for cid, (n, _, _) in cameras.items())

    # Publishing never stopped: the frame sets go on without a gap while the solve runs, at the trigger's rate.
    got = collector.got
    start = next(i for i, (t, m, _) in enumerate(got) if t == messages.CALIBRATION and m["phase"] == "solving")
    end = done_at
    during = [(m, t_ns) for t, m, t_ns in got[start:end] if t == messages.MARKERS]
    frames = [m["frame"] for m, _ in during]
    assert frames == list(range(frames[0], frames[0] + len(frames))), "frame sets missing during the solve"
    span_s = (got[end][2] - got[start][2]) / 1e9
    gaps_s = np.diff([t_ns for _, t_ns in during]) / 1e9
    assert len(during) >= 0.8 * RATE_HZ * span_s and gaps_s.max() < 0.3, (len(during), span_s, gaps_s.max())
    markers = collector.markers()
    all_frames = [m["frame"] for m in markers]
    assert all_frames == list(range(all_frames[0], all_frames[0] + len(all_frames))), "frame sets missing"

    # The daemon reconstructs with what it loaded: the wand in its volume then, below the floor before.
    scene = WandScene()
    reach = np.array(scene.volume_mm) / 2 + 250 + 30  # the middle's box, half the wand, 30 mm
    before = _points([m for t, m, _ in got[:start] if t == messages.MARKERS])
    assert len(before) and before[:, 2].max() < -400, before[:, 2].max()
    new = _points(after_load)
    assert len(new) >= 3 * RATE_HZ
    assert (np.abs(new[:, :2]) <= reach[:2]).all() and (new[:, 2] >= -130).all() and (new[:, 2] <= 1800 + 280).all()

    # The failure: it names the problem, and the daemon keeps the calibration it had.
    assert short.returncode == 1, short.stdout + short.stderr
    assert "failed: too few wand samples in" in short.stderr and "cam0 " in short.stderr
    assert short.stderr.rstrip().endswith("(the daemon keeps its calibration)")
    assert status["calibration"]["run"] == 2 and status["calibration"]["phase"] == "failed"
    kept = _points(after_failure)
    assert len(kept) and kept[:, 2].max() < -400
    assert not (tmp_path / "no.toml").exists()


def test_a_wand_calibration_cancelled_while_it_solves_is_not_loaded(tmp_path, ctx):
    """The same capture as above, cancelled once its solve has begun: the job is cancelled, the ``calibration``
    topic says so, and the solve, which goes on to write its file, does not change the calibration the daemon
    reconstructs with (the wand stays below the floor)."""
    old = _old_calibration(tmp_path, DaemonProcess(tmp_path, scenario=WAND_SCENE).world().cameras)
    output = tmp_path / "cancelled.toml"
    with DaemonProcess(tmp_path, scenario=WAND_SCENE, extra=CONFIG, rate_hz=RATE_HZ) as daemon:
        assert daemon.job(ctx, "load-calibration", {"path": str(old)})["state"] == "done"
        collector = Collector(ctx, daemon.endpoints["publish"])
        try:
            reply = daemon.request(ctx, "calibrate-wand", {"seconds": SECONDS, "output": str(output)})
            assert reply.ok, reply
            job, run = reply.result["job"]["id"], reply.result["run"]
            solving = collector.wait_for(
                lambda t, m: t == messages.CALIBRATION and m["run"] == run and m["phase"] == "solving",
                timeout_s=SECONDS + 30,
            )
            cancelled = daemon.request(ctx, "cancel", {"id": job})
            assert cancelled.ok and cancelled.result["job"]["state"] == "cancelled", cancelled
            failed_at = collector.wait_for(
                lambda t, m: t == messages.CALIBRATION and m["run"] == run and m["phase"] != "solving",
                timeout_s=10,
                after=solving,
            )
            deadline = time.monotonic() + 120
            while f"written to {output}" not in "".join(daemon.log_lines):  # the solve went on to its end
                assert time.monotonic() < deadline, "the solve did not end within 120 s:\n" + daemon.log()
                time.sleep(0.2)
            after_solve = collector.markers_after(len(collector.got) - 1, seconds=2.0)
            status = daemon.request(ctx, "status").result
        finally:
            collector.stop()
        assert daemon.request(ctx, "shutdown").ok
        assert daemon.process.wait(30) == 0, daemon.log()
    outcome = collector.got[failed_at][1]
    assert (outcome["phase"], outcome["error"]) == (
        "failed",
        f"job {job} was cancelled: the solve's result is not loaded",
    )
    assert (
        status["calibration"]["phase"] == "failed"
        and next(j for j in status["jobs"] if j["id"] == job)["state"] == "cancelled"
    )
    kept = _points(after_solve)
    assert len(kept) and kept[:, 2].max() < -400, kept[:, 2].max()
