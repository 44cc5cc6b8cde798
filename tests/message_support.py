"""Helpers for the wire tests: example stage outputs for every message, and JSON Schema validation against
docs/schema/."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from jsonschema import Draft202012Validator
from referencing import Registry, Resource
from scipy.spatial.transform import Rotation

from mocapd.daemon.core.errors import CalibrationError, SessionError
from mocapd.daemon.service.jobs import Jobs
from mocapd.daemon.stages.assemble import CameraSyncStats, FrameSet
from mocapd.daemon.stages.identify.tracking import LabelledMarkers, sources
from mocapd.daemon.stages.model import rigid
from mocapd.daemon.stages.model.markerset import load_markerset
from mocapd.daemon.stages.model.pose import Kinematics, SegmentFit
from mocapd.daemon.stages.reconstruct.correspond import Markers3D
from mocapd.daemon.wire import messages
from mocapd.daemon.wire.commands import COMMANDS
from mocapd.drivers.trigger import TriggerStats

SCHEMA_DIR = Path(__file__).resolve().parents[1] / "docs" / "schema"
CAMERAS = ("cam0", "cam1", "cam2")
MARKERSET = load_markerset("lower-extremity")


def _registry() -> Registry:
    resources = []
    for path in SCHEMA_DIR.glob("*.json"):
        schema = json.loads(path.read_text())
        resources.append((schema["$id"], Resource.from_contents(schema)))
    return Registry().with_resources(resources)


_REGISTRY = _registry()
SCHEMAS = {
    p.stem: Draft202012Validator(json.loads(p.read_text()), registry=_REGISTRY)
    for p in SCHEMA_DIR.glob("*.json")
    if p.stem != "common"
}


def validate(name: str, message: dict) -> None:
    """Raise jsonschema.ValidationError unless ``message`` fits ``docs/schema/<name>.json``."""
    SCHEMAS[name].validate(message)


def frame_set(frame: int = 7, *, missing: str | None = "cam2") -> FrameSet:
    return FrameSet(
        frame,
        1,
        100 + frame,
        5_000 * frame,
        10**12 + frame * 5_000_000,
        10**12 + frame * 5_000_000 + 3_000_000,
        CAMERAS,
        tuple(None if cid == missing else object() for cid in CAMERAS),
    )


def stats() -> dict[str, CameraSyncStats]:
    return {cid: CameraSyncStats(frames=10, matched=9, dropped=i, out_of_sync=2 * i) for i, cid in enumerate(CAMERAS)}


def kinematics(*, untracked: str = "l_foot", seed: int = 0) -> tuple[Kinematics, dict[str, np.ndarray]]:
    """One frame of segment fits (every segment of the marker set, one untracked) and joint angles; with the
    rotations (3, 3) GCS → LCS used."""
    rng = np.random.default_rng(seed)
    fits, Rs = {}, {}
    for name in MARKERSET.segments:
        R = Rotation.random(random_state=rng.integers(1 << 30)).as_matrix()
        O = rng.uniform(-1000, 1000, 3)
        if name == untracked:
            R, O = np.full((3, 3), np.nan), np.full(3, np.nan)
        Rs[name] = R
        fits[name] = SegmentFit(
            rigid.Pose(R[None], O[None]),
            np.array([0.4 if name != untracked else np.nan]),
            np.array([4 if name != untracked else 1]),
        )
    angles = {
        j: np.array([[10.0, -2.5, np.nan if untracked in (d.proximal, d.distal) else 3.0]])
        for j, d in MARKERSET.joints.items()
    }
    return Kinematics(fits, angles), Rs


def labelled_markers() -> LabelledMarkers:
    """An identifier output: 3 points, the first two labelled (the first identified from the subject's geometry in
    this frame, by an identification asked 4 frame sets before, the second tracked and found from a prediction),
    the third unlabelled; every other marker unseen; two segments, the second untracked."""
    names = MARKERSET.names
    m3 = Markers3D(
        CAMERAS,
        np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]]),
        np.array([[0, 3, -1], [1, -1, 2], [-1, 0, 1]]),
        np.array([2, 2, 2]),
        np.array([0.1, 0.2, 0.3]),
        np.array([0.5, 0.6, 0.7]),
        np.array([-1, 4, -1]),
    )
    point = np.full(len(names), -1)
    point[:2] = [0, 1]
    reid = np.zeros(len(names), bool)
    reid[1] = True
    positions = np.full((len(names), 3), np.nan)
    positions[:2] = m3.points_mm[:2]
    source = sources(point)
    source[0] = "subject"
    return LabelledMarkers(
        names,
        positions,
        point,
        reid,
        np.array([2]),
        m3,
        source,
        ("pelvis", "r_thigh"),
        np.array([0.97654, 0.0]),
        identification_age=4,
    )


def calibration_progress(phase: str = "capturing", *, run: int = 1) -> messages.CalibrationProgress:
    """A live wand calibration of the three cameras, 4.5 s into a 10 s capture (``done``: with a result;
    ``failed``: with an error); cam2 has seen nothing."""
    cells = np.zeros((6, 8), int)
    cells[2:4, 1:7] = 12
    cells[0, 0] = 3
    cameras = {
        "cam0": messages.CameraCoverage(140, 30, cells),
        "cam1": messages.CameraCoverage(120, 30, cells // 2),
        "cam2": messages.CameraCoverage(0, 0, np.zeros((6, 8), int)),
    }
    result = error = None
    if phase == "done":
        result = {
            "path": "/cal/wand.toml",
            "report": "/cal/wand-report",
            "files": ["report.txt", "coverage.png"],
            "frames": 900,
            "cameras": {
                cid: {"samples": c.samples, "rms_px": 0.125 if c.samples else None, "coverage": c.coverage}
                for cid, c in cameras.items()
            },
            "wand_length_mm": 500.0,
            "wand_mean_mm": 500.012,
            "wand_sd_mm": 0.241,
            "wand_frames": 700,
            "sigma_px": 0.11,
            "outliers": 4,
            "lframe_rms_mm": 0.42,
            "lframe_frames": 60,
            "gcs": {"origin": "the L-frame's origin", "up": "+Z", "anterior": "+Y"},
            "moved": {"cam1": {"mm": 40.1, "deg": 10.01}},
            "init_s": 0.5,
            "bundle_s": 3.1,
            "solve_s": 3.9,
            "warnings": ["camera cam2: only 0 wand samples"],
            "loaded": True,
        }
    elif phase == "failed":
        error = "too few wand samples in 20 frame sets: cam2 0"
    return messages.CalibrationProgress(
        run,
        phase,
        10.0,
        10.0 if phase != "capturing" else 4.5,
        900 if phase != "capturing" else 405,
        cameras,
        result,
        error,
    )


def status(**changes) -> messages.Status:
    base = dict(
        mode="live",
        recording=False,
        rate_hz=199.5,
        frames=1234,
        cameras=stats(),
        stages={"assembler": {"dropped": 0}, "publish": {"dropped": 3, "sent": 99}},
        latency_ms=messages.Latency(0.8, 2.5, 3.1),
        lost=frozenset({"cam2"}),
        trigger=TriggerStats(pulses=1234, garbled=2, missed_exposures=(0, 1, 0, 0), connected=True),
    )
    base.update(changes)
    return messages.Status(**base)


def request(cmd: str, args: dict | None = None, *, token: str) -> bytes:
    """A control request as mocapctl sends it: with ``token`` when ``cmd`` acts on the daemon."""
    return messages.request(cmd, args, token=token if COMMANDS[cmd].act else None)


class FakeDaemon:
    """What the control server's :func:`~mocapd.daemon.service.control.attach` needs, with fixed answers; it may write
    subjects and calibrations in ``folder`` (default: the working directory). Its jobs are in a real job table
    (:attr:`jobs`): each ends as soon as it started, with a fixed outcome, except a ``calibrate-subject`` of 1000
    frames or more, which runs until it is cancelled or times out (:attr:`released` lists the jobs released so)."""

    def __init__(self, folder: Path = Path(".")):
        self.stopping = threading.Event()
        self.recording: str | None = None
        self.subjects_folder = self.calibrations_folder = folder
        self.jobs = Jobs()
        self.released: list[int] = []
        self.events = []

    def _job(self, kind: str, args: dict, outcome: Callable[[], Any] | None, timeout_s: float | None) -> dict:
        job = self.jobs.start(kind, args, timeout_s=timeout_s or 60.0, release=lambda j: self.released.append(j.id))
        if outcome is not None:
            self.jobs.settle(job.id, outcome)
        return {"job": messages.job_body(job)}

    def status(self) -> messages.Status:
        return status(calibration=self.calibration, jobs=self.jobs.jobs())

    def description(self) -> messages.Description:
        return messages.Description(MARKERSET, CAMERAS)

    subject_path: str | None = None
    """Where the latest ``calibrate-subject`` was to write."""

    def calibrate_subject(
        self, frames: int | None = None, path: str | None = None, job_timeout_s: float | None = None
    ) -> dict:
        self.subject_path = path
        frames = frames or 200
        return self._job(
            "calibrate-subject",
            {"frames": frames, "path": path},
            None if frames >= 1000 else lambda: {"frames": frames},
            job_timeout_s,
        )

    def load_subject(self, path: str, job_timeout_s: float | None = None) -> dict:
        def load() -> dict:
            if path.endswith("/bad"):
                raise CalibrationError(f"{path}: no such subject")
            if path.endswith("/bug"):
                raise RuntimeError("a bug")
            return {"loaded": path}

        return self._job("load-subject", {"path": path}, load, job_timeout_s)

    def load_calibration(self, path: str, job_timeout_s: float | None = None) -> dict:
        return self._job("load-calibration", {"path": path}, lambda: {"loaded": path}, job_timeout_s)

    calibration: messages.CalibrationProgress | None = None
    """What ``status`` gives as the live calibration's progress (the tests set it)."""
    wand_args: dict | None = None

    def calibrate_wand(self, args: dict, job_timeout_s: float | None = None) -> dict:
        if args["seconds"] <= 0:
            raise messages.RequestError("bad-args", "calibrate-wand: seconds: expected more than 0")
        self.wand_args = args
        run = 1 if self.calibration is None else self.calibration.run
        return {
            **self._job("calibrate-wand", args, lambda: {"run": run}, job_timeout_s),
            "run": run,
            "seconds": args["seconds"],
        }

    def job(self, job_id: int) -> dict:
        return {"job": messages.job_body(self.jobs.get(job_id))}

    def cancel(self, job_id: int) -> dict:
        return {"job": messages.job_body(self.jobs.cancel(job_id))}

    def record_start(self, name: str | None = None) -> dict:
        self.recording = name or "now"
        return {"directory": f"/sessions/{self.recording}"}

    def record_stop(self) -> dict:
        if self.recording is None:
            raise SessionError("record-stop: not recording")
        self.recording = None
        return {"state": "stopped"}

    events: list[tuple[str, int | None, str | None]]
    """The ``event`` commands answered, in order."""

    def event(self, label: str, t_ns: int | None = None, source: str | None = None) -> dict:
        self.events.append((label, t_ns, source))
        return {"t_ns": 7 if t_ns is None else t_ns, "recorded": self.recording is not None}

    def shutdown(self) -> None:
        self.stopping.set()


def job_outcome(
    request: Callable[[str, dict], messages.Reply], reply: messages.Reply, *, timeout_s: float = 60.0
) -> dict:
    """The job that ``reply`` (a command's ``{"job": ...}``) started, once it has ended, asked for with
    ``request(cmd, args)`` every 0.05 s; AssertionError when the reply is an error or the job runs on past
    ``timeout_s``."""
    assert reply.ok, reply
    job = reply.result["job"]
    deadline = time.monotonic() + timeout_s
    while job["state"] == "running":
        assert time.monotonic() < deadline, f"job {job['id']} still running after {timeout_s} s: {job}"
        time.sleep(0.05)
        answer = request("job", {"id": job["id"]})
        assert answer.ok, answer
        job = answer.result["job"]
    validate("job", job)
    return job
