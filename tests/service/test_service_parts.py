"""The runtime's parts that run without a daemon: the capture thread on a real recorded camera (images written
here, read by the file:// backend) with the callables it is given, the intake's assembler thread and the processing
thread's requests, and the static and wand captures as state machines driven by outcomes and host times chosen
here (camera ids and marker names not the simulator's)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from mocapd.daemon.core.config import CaptureConfig, DetectConfig, RecordConfig, SyncConfig
from mocapd.daemon.core.errors import CalibrationError, MocapError
from mocapd.daemon.rig.cameras import look_at
from mocapd.daemon.service.capture import CameraEvent, CameraThread
from mocapd.daemon.service.intake import Intake
from mocapd.daemon.service.process_worker import StaticOutcome
from mocapd.daemon.service.processing import Requests
from mocapd.daemon.service.recorder import Recording
from mocapd.daemon.service.static_capture import StaticCapture, StaticCaptures, Verdict, summary
from mocapd.daemon.service.wand_capture import (
    PROGRESS_INTERVAL_S,
    SOLVING_PROGRESS_S,
    WandCapture,
    WandRequest,
    WandRun,
)
from mocapd.daemon.stages.assemble import FrameSet
from mocapd.daemon.stages.detect import Centroids, Detector
from mocapd.daemon.wire.messages import Job
from mocapd.drivers.registry import camera_for_url


def _images(folder: Path, spots: list[list[tuple[int, int]]]) -> None:
    """One 8-bit image per frame, 160×120 px, with a bright disc of 4 px radius at each (u, v)."""
    folder.mkdir()
    for k, frame in enumerate(spots):
        image = np.zeros((120, 160), np.uint8)
        for u, v in frame:
            cv2.circle(image, (u, v), 4, 255, -1)
        cv2.imwrite(str(folder / f"f{k:03d}.png"), image)


def _thread(tmp_path: Path, spots, *, emit, keep=None) -> tuple[CameraThread, list[CameraEvent]]:
    _images(tmp_path / "lab-left", spots)
    camera = camera_for_url(f"file://{tmp_path / 'lab-left'}?rate_hz=100", camera_id="lab-left")
    model = look_at("lab-left", (160, 120), np.array([0.0, -3000.0, 1000.0]), np.zeros(3), f_px=150.0)
    camera.configure(exposure_us=500, gain_db=0, rate_hz=100)
    camera.open()
    events: list[CameraEvent] = []
    thread = CameraThread(
        camera,
        "lab-left",
        Detector.configured(DetectConfig(), model),
        settings=CaptureConfig(),
        stopping=threading.Event(),
        emit=emit,
        event=events.append,
        keep=keep,
    )
    return thread, events


def test_the_capture_thread_hands_on_each_frames_centroids_and_ends_with_its_recording(tmp_path):
    spots = [[(40, 30)], [(40, 30), (120, 90)], [], [(80, 60)]]
    got, kept = [], []
    thread, events = _thread(
        tmp_path,
        spots,
        emit=lambda c: got.append(c) or True,
        keep=lambda frame, c: kept.append((frame.frame_id, frame.pixels.max(), len(c))),
    )
    thread.start()
    thread.join(10)
    assert not thread.is_alive()
    assert [len(c) for c in got] == [1, 2, 0, 1] and {c.camera_id for c in got} == {"lab-left"}
    assert [c.frame_id for c in got] == [0, 1, 2, 3]
    np.testing.assert_allclose(got[1].raw_px[np.argsort(got[1].raw_px[:, 0])], [[40, 30], [120, 90]], atol=0.05)
    assert kept == [(0, 255, 1), (1, 255, 2), (2, 0, 0), (3, 255, 1)]  # the pixels, before they went back
    assert events == [CameraEvent("lab-left", opened=False, ended=True)]
    assert thread.counters.frames == 4 and thread.counters.dropped == 0


def test_centroids_without_room_are_counted_dropped_not_waited_for(tmp_path):
    thread, _ = _thread(tmp_path, [[(40, 30)]] * 5, emit=lambda c: c.frame_id % 2 == 0)
    thread.start()
    thread.join(10)
    assert thread.counters.frames == 5 and thread.counters.dropped == 2


def _outcome(run: int, labelled) -> StaticOutcome:
    return StaticOutcome(run, first_frame=40, last_frame=49, frames=10, labelled=labelled)


def test_an_automatic_static_capture_is_retried_until_it_labels_the_pose():
    captures = StaticCaptures()
    captures.begin(StaticCapture(run=3, frames=10, calibrate=True, path="lab/subject.toml", job=None))
    error = CalibrationError("in doubt: L.Thigh.Front")
    assert captures.judge(_outcome(2, error)) == (Verdict.STALE, None)  # a run given up earlier
    for failures in (1, 2):
        verdict, capture = captures.judge(_outcome(3, error))
        assert verdict is Verdict.RETRY and capture.failures == failures and captures.current is capture
    verdict, capture = captures.judge(_outcome(3, (object(), ("R.Heel",))))
    assert verdict is Verdict.LABELLED and captures.current is None
    assert summary(capture, _outcome(3, (object(), ("R.Heel",))), markers=35) == {
        "frames": 10,
        "first_frame": 40,
        "markers": 34,
        "missing": ["R.Heel"],
        "calibrated": True,
        "path": "lab/subject.toml",
    }


def test_a_jobs_static_capture_fails_once_and_can_be_given_up_for_its_job_only():
    captures = StaticCaptures()
    captures.begin(StaticCapture(run=7, frames=20, calibrate=False, path=None, job=12))
    assert captures.end(11) is None and captures.current is not None
    verdict, capture = captures.judge(_outcome(7, CalibrationError("no pose")))
    assert verdict is Verdict.FAILED and capture.job == 12 and captures.current is None
    captures.begin(StaticCapture(run=8, frames=20, calibrate=False, path=None, job=13))
    assert captures.end(13).run == 8 and captures.current is None
    assert captures.judge(_outcome(8, (object(), ()))) == (Verdict.STALE, None)
    summary_uncalibrated = summary(StaticCapture(9, 20, False, "x.toml", 14), _outcome(9, (object(), ())), markers=8)
    assert summary_uncalibrated["path"] is None and summary_uncalibrated["markers"] == 8


MS = 1_000_000


def _wand_run(tmp_path: Path, *, seconds: float = 2.0, grace_ms: int = 300) -> WandRun:
    cameras = [
        look_at(cid, (320, 240), np.array([x, -3000.0, 1000.0]), np.zeros(3), f_px=300.0)
        for cid, x in (("north", -500.0), ("south", 500.0))
    ]
    request = WandRequest(seconds, tmp_path / "cal.toml", tmp_path / "report")
    capture = WandCapture(request, cameras, run=4, start_ns=1000 * MS)
    return WandRun(capture, earlier=None, job=21, grace_ns=grace_ms * MS)


def _frame_set(frame: int, t_ns: int) -> FrameSet:
    return FrameSet(frame, 0, frame, None, t_ns, t_ns, ("north", "south"), (None, None))


def test_a_wand_run_captures_then_solves_when_a_set_after_its_end_comes(tmp_path):
    run = _wand_run(tmp_path)
    over, progress = run.tick(1000 * MS)
    assert not over and progress.phase == "capturing" and progress.frames == 0
    assert run.tick(1000 * MS + 1) == (False, None)  # not due yet
    for k, t in enumerate(range(1000, 3000, 500)):
        run.add(_frame_set(k, t * MS))
    over, progress = run.tick(round(1000 * MS + PROGRESS_INTERVAL_S * 1e9))
    assert not over and progress.frames == 4
    run.add(_frame_set(4, 3000 * MS))  # triggered at the end: not captured, but the capture is over
    over, progress = run.tick(3001 * MS)
    assert over and run.phase == "solving" and progress.phase == "solving" and progress.frames == 4
    run.add(_frame_set(5, 3100 * MS))
    assert len(run.capture.frames) == 4 and not run.solved
    assert run.tick(3001 * MS + round(SOLVING_PROGRESS_S * 1e9) - 1) == (False, None)
    run.outcome.set_result(({"path": "cal.toml"}, None))
    assert run.solved


def test_a_wand_run_whose_last_sets_never_come_is_over_after_its_grace(tmp_path):
    run = _wand_run(tmp_path, seconds=1.0, grace_ms=250)
    run.add(_frame_set(0, 1500 * MS))
    assert run.tick(2249 * MS)[0] is False
    assert run.tick(2250 * MS)[0] is True and run.tick(2251 * MS)[0] is False  # over once


def test_a_wand_runs_outcome_says_how_its_job_ended(tmp_path):
    run = _wand_run(tmp_path)
    done = Job(21, "calibrate-wand", {}, 0, 1, state="done", result={"rms_px": 0.2})
    assert run.ended(done, 5000 * MS).phase == "done" and run.ended(done, 5000 * MS).result == {"rms_px": 0.2}
    failed = Job(21, "calibrate-wand", {}, 0, 1, state="failed", error=("failed", "the wand was not seen"))
    assert run.ended(failed, 5000 * MS).error == "the wand was not seen"
    assert "had ended before the solve" in run.ended(None, 5000 * MS).error
    cancelled = Job(21, "calibrate-wand", {}, 0, 1, state="cancelled")
    assert run.dropped(cancelled, 5000 * MS).error == "job 21 was cancelled"
    run.phase = "solving"
    timed_out = Job(21, "calibrate-wand", {}, 0, 1, state="failed")
    assert run.dropped(timed_out, 5000 * MS).error == "job 21 timed out: the solve's result is not loaded"


@pytest.mark.parametrize("seconds", [0.5, 3.0])
def test_a_wand_run_publishes_progress_at_its_intervals(tmp_path, seconds):
    run = _wand_run(tmp_path, seconds=seconds)
    times = [1000 * MS + k * 50 * MS for k in range(round(seconds * 20))]
    published = [t for t in times if run.tick(t)[1] is not None]
    step = round(PROGRESS_INTERVAL_S * 1e9)
    assert published == [t for t in times if (t - 1000 * MS) % step == 0]


class _Submitted:
    """What the intake's assembler thread hands on, kept: the frame sets it submits, and whether it ended."""

    def __init__(self):
        self.frame_sets: list[FrameSet] = []
        self.ended = threading.Event()

    def submit(self, frame_set: FrameSet, counters) -> bool:
        self.frame_sets.append(frame_set)
        return True

    def end(self) -> None:
        self.ended.set()


def _centroids(camera_id: str, k: int) -> Centroids:
    uv = np.array([[10.0 + k, 20.0]])
    one = np.ones(1)
    return Centroids(camera_id, 100 + k, k, 1000 * k, 1000 * k, uv, uv, one, one, one, np.zeros(1, np.uint8))


def _intake(cameras: tuple[str, ...], *, size: int, recorded: bool, stopping: threading.Event) -> Intake:
    """An intake of ``cameras`` in index sync, with a recording that never starts."""
    recording = Recording(RecordConfig(), cameras, None)
    return Intake(cameras, SyncConfig(mode="index"), recording, size=size, recorded=recorded, stopping=stopping)


def test_the_intake_assembles_a_rig_of_recordings_and_ends_after_their_last_frame_sets():
    cameras = ("wall-left", "ceiling-2")
    stopping = threading.Event()
    intake = _intake(cameras, size=4, recorded=True, stopping=stopping)
    submitted = _Submitted()
    thread = threading.Thread(target=intake.run, args=(submitted,), daemon=True)
    thread.start()
    for k in range(12):  # three times the inbox: a recording's frames wait for room, never dropped
        for cid in cameras:
            assert intake.offer(_centroids(cid, k))
    for cid in cameras:
        intake.event(CameraEvent(cid, opened=False, ended=True))
    assert submitted.ended.wait(10.0)
    thread.join(5.0)
    stopping.set()
    assert [fs.index for fs in submitted.frame_sets] == list(range(12))
    assert all(fs.complete and [c.camera_id for c in fs.centroids if c] == list(cameras) for fs in submitted.frame_sets)
    assert intake.stages(0)["inbox"] == {"dropped": 0, "queued": 0}


def test_a_live_intake_drops_what_finds_the_inbox_full():
    intake = _intake(("north",), size=2, recorded=False, stopping=threading.Event())
    assert [intake.offer(_centroids("north", k)) for k in range(3)] == [True, True, False]
    assert intake.stages(cameras_dropped=1)["inbox"] == {"dropped": 1, "queued": 2}


def test_work_handed_to_the_processing_thread_runs_there_and_its_errors_come_back():
    requests = Requests()
    ran_in: list[str] = []
    worker = threading.Thread(
        target=lambda: [requests.run() or time.sleep(0.01) for _ in range(100)], name="processing", daemon=True
    )
    worker.start()
    assert requests.call(lambda: ran_in.append(threading.current_thread().name) or 7) == 7
    with pytest.raises(CalibrationError, match="not this one"):
        requests.call(lambda: (_ for _ in ()).throw(CalibrationError("not this one")))
    requests.later(lambda: ran_in.append("later"))
    worker.join(5.0)
    assert ran_in == ["processing", "later"]
    with pytest.raises(MocapError, match="no answer from the processing thread"):
        requests.call(lambda: None, timeout_s=0.05)  # nothing runs the queue any more
