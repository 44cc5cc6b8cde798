"""Helpers for the wire tests: example stage outputs for every message, and JSON Schema validation against
docs/schema/."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
from jsonschema import Draft202012Validator
from referencing import Registry, Resource
from scipy.spatial.transform import Rotation

from mocapd.daemon import messages
from mocapd.daemon.assemble import CameraSyncStats, FrameSet
from mocapd.daemon.errors import CalibrationError, SessionError
from mocapd.daemon.identify.tracking import LabelledMarkers
from mocapd.daemon.model import rigid
from mocapd.daemon.model.markerset import load_markerset
from mocapd.daemon.model.pose import Kinematics, SegmentFit
from mocapd.daemon.reconstruct.correspond import Markers3D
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
SCHEMAS = {p.stem: Draft202012Validator(json.loads(p.read_text()), registry=_REGISTRY)
           for p in SCHEMA_DIR.glob("*.json") if p.stem != "common"}


def validate(name: str, message: dict) -> None:
    """Raise jsonschema.ValidationError unless ``message`` fits ``docs/schema/<name>.json``."""
    SCHEMAS[name].validate(message)


def frame_set(frame: int = 7, *, missing: str | None = "cam2") -> FrameSet:
    return FrameSet(frame, 1, 100 + frame, 5_000 * frame, 10**12 + frame * 5_000_000, 10**12 + frame * 5_000_000 +
                    3_000_000, CAMERAS, tuple(None if cid == missing else object() for cid in CAMERAS))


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
        fits[name] = SegmentFit(rigid.Pose(R[None], O[None]), np.array([0.4 if name != untracked else np.nan]),
                                np.array([4 if name != untracked else 1]))
    angles = {j: np.array([[10.0, -2.5, np.nan if untracked in (d.proximal, d.distal) else 3.0]])
              for j, d in MARKERSET.joints.items()}
    return Kinematics(fits, angles), Rs


def labelled_markers() -> LabelledMarkers:
    """An identifier output: 3 points, the first two labelled (the second found from a prediction), the third
    unlabelled; every other marker unseen."""
    names = MARKERSET.names
    m3 = Markers3D(CAMERAS, np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]]),
                   np.array([[0, 3, -1], [1, -1, 2], [-1, 0, 1]]), np.array([2, 2, 2]), np.array([0.1, 0.2, 0.3]),
                   np.array([0.5, 0.6, 0.7]), np.array([-1, 4, -1]))
    point = np.full(len(names), -1)
    point[:2] = [0, 1]
    reid = np.zeros(len(names), bool)
    reid[1] = True
    positions = np.full((len(names), 3), np.nan)
    positions[:2] = m3.points_mm[:2]
    return LabelledMarkers(names, positions, point, reid, np.array([2]), m3)


def status(**changes) -> messages.Status:
    base = dict(mode="live", recording=False, rate_hz=199.5, frames=1234, cameras=stats(),
                stages={"assembler": {"dropped": 0}, "publish": {"dropped": 3, "sent": 99}},
                latency_ms=messages.Latency(0.8, 2.5, 3.1), lost=frozenset({"cam2"}),
                trigger=TriggerStats(pulses=1234, garbled=2, missed_exposures=(0, 1, 0, 0), connected=True))
    base.update(changes)
    return messages.Status(**base)


class FakeDaemon:
    """What the control server's :func:`~mocapd.daemon.control.attach` needs, with fixed answers."""

    def __init__(self):
        self.stopping = threading.Event()
        self.recording: str | None = None

    def status(self) -> messages.Status:
        return status()

    def description(self) -> messages.Description:
        return messages.Description(MARKERSET, CAMERAS)

    def calibrate_subject(self, frames: int | None = None, path: str | None = None) -> dict:
        return {"frames": frames or 200}

    def load_subject(self, path: str) -> dict:
        if path == "/bad":
            raise CalibrationError("/bad: no such subject")
        if path == "/bug":
            raise RuntimeError("a bug")
        return {"loaded": path}

    def load_calibration(self, path: str) -> dict:
        return {"loaded": path}

    def record_start(self, name: str | None = None) -> dict:
        self.recording = name or "now"
        return {"directory": f"/sessions/{self.recording}"}

    def record_stop(self) -> dict:
        if self.recording is None:
            raise SessionError("record-stop: not recording")
        self.recording = None
        return {"state": "stopped"}

    def shutdown(self) -> None:
        self.stopping.set()
