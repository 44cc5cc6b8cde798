"""Record ``mocapd run --sim`` from its start, replay the session through the pipeline, and get the same poses and
markers, bit for bit."""

from __future__ import annotations

import json
import time

import pytest
import zmq
from daemon_support import SMALL, SYNC, DaemonProcess
from replay_support import content, replayed

from mocapd.daemon.io.record.session import SessionReader
from mocapd.daemon.wire import messages

pytestmark = pytest.mark.slow


def _record(tmp, *, seconds: float) -> SessionReader:
    """A session recorded from the start of a run of the simulator, with the raw frames of two cameras, every
    third, detected at a threshold of the lab's (which a re-detection must use too)."""
    extra = (
        SYNC
        + f'[record]\ndirectory = "{tmp / "sessions"}"\nraw_cameras = ["cam1", "cam6"]\nraw_every = 3\n'
        + "[detect]\nthreshold_dn = 55\n"
    )
    daemon = DaemonProcess(tmp, scenario=SMALL, extra=extra)
    daemon.args += ["--record", "walk"]
    with daemon:
        time.sleep(seconds)
        assert daemon.stop() == 0, daemon.log()
    return SessionReader(tmp / "sessions" / "walk")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("replay")
    reader = _record(tmp, seconds=8.0)
    return tmp, reader


def test_a_replay_gives_what_was_published_live_bit_for_bit(recorded):
    tmp, reader = recorded
    live = [m for _, r in reader.frame_sets() for m in r.published]
    assert sum(m[0] == messages.POSE for m in live) > 100, reader.report()
    ages = [json.loads(m[1])["identification_age"] for m in live if m[0] == messages.MARKERS]
    assert any(age is not None and age > 0 for age in ages)  # the identification worker's answers, as they came
    got, elapsed = replayed(reader.directory, tmp / "mocapd.toml")
    assert [content(m) for m in got] == [content(m) for m in live]
    replayed_pose = [json.loads(m[1]) for m in got if m[0] == messages.POSE]
    assert all(p["mode"] == "replay" for p in replayed_pose)
    live_pose = [json.loads(m[1]) for m in live if m[0] == messages.POSE]
    assert [p["cameras"] for p in replayed_pose] == [p["cameras"] for p in live_pose]
    print(
        f"\nreplayed {len(live)} messages of {len(live_pose)} frame sets in {elapsed:.2f} s "
        f"({len(live_pose) / elapsed:.0f} frame sets/s)"
    )


def test_a_replay_from_the_raw_frames_detects_them_again_to_the_same_results(recorded):
    tmp, reader = recorded
    raw = {cid: [f.frame_id for f in reader.raw_frames(cid)] for cid in reader.raw_cameras()}
    assert sorted(raw) == ["cam1", "cam6"] and all(len(ids) > 30 for ids in raw.values())
    live = [m for _, r in reader.frame_sets() for m in r.published]
    got, _ = replayed(reader.directory, tmp / "mocapd.toml", frames=True)
    assert [content(m) for m in got] == [content(m) for m in live]


def test_a_daemon_killed_while_recording_leaves_a_session_that_opens_and_replays(tmp_path, caplog):
    """SIGKILL in the middle of a recording: every chunk the recorder had made durable before (its status said
    how many) is read back intact, the reader says the recording was cut, and the session replays, with a
    warning that it was cut."""
    extra = SYNC + f'[record]\ndirectory = "{tmp_path / "sessions"}"\nfsync_interval_ms = 200.0\n'
    daemon = DaemonProcess(tmp_path, scenario=SMALL, extra=extra)
    daemon.args += ["--record", "cut"]
    ctx = zmq.Context()
    with daemon:
        time.sleep(5.0)
        durable = daemon.request(ctx, "status").result["stages"]["recorder"]["durable_chunks"]
        daemon.process.kill()
        daemon.process.wait(10)
    ctx.destroy(linger=0)
    reader = SessionReader(tmp_path / "sessions" / "cut")
    records = list(reader.records())
    assert durable > 100 and len(records) >= durable
    assert reader.end is None and "the recording was cut" in reader.report()
    caplog.clear()
    with caplog.at_level("WARNING", logger="mocapd.daemon.io.record.session"):
        got, _ = replayed(reader.directory, tmp_path / "mocapd.toml")
    assert sum(m[0] == messages.POSE for m in got) > 0
    assert any("no end record: the recording was cut" in r.getMessage() for r in caplog.records)
