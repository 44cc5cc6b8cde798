"""The recorder sink: it records what it is given in its own thread, drops and counts when its queue is full,
stops cleanly on a full disk (a real 1 MiB tmpfs) and on a disk too slow for the stream, and a recording killed
with SIGKILL keeps every chunk fsynced before the kill."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from record_support import (
    CAMERAS,
    assert_same_centroids,
    assert_same_frame_set,
    centroids,
    frame_set,
    manifest,
    published,
    pulse,
)

from mocapd.daemon.io.record.records import CentroidsRecord, FrameSetRecord
from mocapd.daemon.io.record.session import SessionReader
from mocapd.daemon.service.recorder import Recorder
from mocapd.drivers.trigger import Pulse

TESTS = Path(__file__).resolve().parents[1]


def test_what_the_runtime_gives_is_recorded_and_stop_flushes_it(tmp_path):
    rec = Recorder(tmp_path / "s", manifest(), raw_cameras=("cam1",), raw_every=2)
    assert rec.stats().state == "recording"
    sets = []
    for k in range(20):
        rec.add_pulse(pulse(k))
        members = tuple(centroids(cid, k) for cid in CAMERAS)
        for c in members:
            rec.add_centroids(c)
        pixels = np.full((24, 32), k, np.uint8)
        for cid in CAMERAS:
            assert rec.wants_raw(cid, k) == (cid == "cam1" and k % 2 == 0)
            rec.add_raw(cid, k, pixels)
        fs = frame_set(k, members)
        rec.add_frame_set(fs, published(fs))
        sets.append(fs)
    final = rec.stop()
    assert final.state == "stopped" and final.error is None and final.dropped == final.rejected == 0
    assert final.chunks == 20 * 5 + 10 + 1 and final.durable_chunks == final.chunks and final.queued == 0
    assert final.bytes_written == sum(p.stat().st_size for p in (tmp_path / "s").rglob("*.mcr"))
    assert final.last_fsync_ns is not None and rec.stop() == final  # twice is fine
    rec.add_pulse(pulse(99))  # after stop: ignored, no raise
    assert not rec.wants_raw("cam1", 100)

    r = SessionReader(tmp_path / "s")
    for (fs, record), want in zip(r.frame_sets(), sets, strict=True):
        assert_same_frame_set(fs, want)
        assert record.published == published(want)
    assert r.end.summary == {"records": 110, "dropped": 0, "dropped_raw": 0, "rejected": 0}
    assert [f.frame_id for f in r.raw_frames("cam1")] == list(range(0, 20, 2))
    assert all(np.all(f.pixels() == f.frame_id) for f in r.raw_frames("cam1"))


def test_a_full_queue_drops_and_counts_without_blocking_and_bad_records_are_rejected(tmp_path):
    rec = Recorder(tmp_path / "s", manifest(), queue_records=4, raw_cameras=("cam0",))
    rec.add_centroids(object())  # not Centroids: rejected at once
    rec.add_centroids(centroids("nobody", 1))  # an unknown camera: queued, rejected by the writer
    given = 3000
    slowest = 0.0
    for i in range(given):
        start = time.perf_counter()
        rec.add_centroids(centroids("cam0", i))
        slowest = max(slowest, time.perf_counter() - start)
    final = rec.stop()
    assert final.state == "stopped" and final.dropped > 0 and final.rejected == 2
    recorded = [r.centroids.frame_id for r in SessionReader(tmp_path / "s").records() if isinstance(r, CentroidsRecord)]
    assert len(recorded) + final.dropped == given
    assert recorded == sorted(recorded)
    assert slowest < 0.5, f"an add_centroids call took {slowest * 1e3:.0f} ms"


@contextlib.contextmanager
def tmpfs(path: Path, size: str):
    path.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True, text=True
    )
    if done.returncode:
        pytest.skip(f"cannot mount a tmpfs to fill (needs root and mount rights): {done.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=True)


def test_a_full_disk_stops_the_recorder_cleanly_and_keeps_what_was_written(tmp_path):
    rng = np.random.default_rng(0)
    noise = [rng.integers(0, 256, (128, 160), dtype=np.uint8) for _ in range(4)]  # 20 kB of PNG each
    with tmpfs(tmp_path / "small", "1m") as disk:
        rec = Recorder(disk / "s", manifest(), raw_cameras=CAMERAS, fsync_interval_ms=20)
        deadline = time.monotonic() + 20
        k = 0
        while rec.stats().state == "recording" and time.monotonic() < deadline:
            rec.add_centroids(centroids("cam0", k))
            rec.add_raw("cam1", k, noise[k % 4])
            k += 1
            time.sleep(0.001)
        s = rec.stats()
        assert s.state == "failed" and "No space left on device" in s.error and s.error.startswith("recording stopped")
        rec.add_centroids(centroids("cam0", k))  # harmless afterwards
        assert rec.stop().state == "failed"
        r = SessionReader(disk / "s")
        ids = [x.centroids.frame_id for x in r.records() if isinstance(x, CentroidsRecord)]
        assert ids == list(range(len(ids))) and len(ids) > 10
        raw = list(r.raw_frames("cam1"))
        assert len(raw) > 10
        for f in raw:
            assert np.array_equal(f.pixels(), noise[f.frame_id % 4])


def test_a_disk_too_slow_for_the_stream_stops_the_recorder(tmp_path):
    rng = np.random.default_rng(1)
    noise = rng.integers(0, 256, (480, 640), dtype=np.uint8)  # slow to compress at level 9
    rec = Recorder(tmp_path / "s", manifest(), raw_cameras=("cam0",), queue_records=2, stall_s=0.3, png_compression=9)
    deadline = time.monotonic() + 10
    k = 0
    while rec.stats().state == "recording" and time.monotonic() < deadline:
        rec.add_raw("cam0", k, noise)
        rec.add_centroids(centroids("cam1", k))
        k += 1
        time.sleep(0.0005)
    s = rec.stop()
    assert s.state == "failed" and "the disk is too slow" in s.error and s.dropped > 0 and s.dropped_raw > 0
    assert list(SessionReader(tmp_path / "s").records())  # what was written is readable


CHILD = """
import sys, time
sys.path.insert(0, {tests!r})
from record_support import centroids, manifest
from mocapd.daemon.service.recorder import Recorder
rec = Recorder({session!r}, manifest(), fsync_interval_ms=20)
last, i = -1, 0
while True:
    rec.add_centroids(centroids("cam0", i))
    i += 1
    durable = rec.stats().durable_chunks
    if durable != last:
        print("durable", durable, flush=True)
        last = durable
    time.sleep(0.0002)
"""


@pytest.mark.slow
def test_a_recording_killed_with_sigkill_keeps_every_chunk_fsynced_before_the_kill(tmp_path):
    session = tmp_path / f"s-{uuid.uuid4().hex[:6]}"
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD.format(tests=str(TESTS), session=str(session))],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    durable = 0
    try:
        for line in child.stdout:
            durable = int(line.split()[1])
            if durable >= 300:
                break
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(10)
    assert durable >= 300, "the child never reported its fsyncs"
    r = SessionReader(session)
    got = [x.centroids for x in r.records() if isinstance(x, CentroidsRecord)]
    assert len(got) >= durable and r.end is None
    for c in got:  # each record intact: what the child made of its id
        assert_same_centroids(c, centroids("cam0", c.frame_id))
    assert [c.frame_id for c in got[:durable]] == sorted(c.frame_id for c in got[:durable])
    rec = r.recovery["session.mcr"]
    assert not rec.damaged and rec.missing_seq == 0  # at most the tail was cut
    assert "no end record: the recording was cut" in r.report()
    assert not any(isinstance(x, (Pulse, FrameSetRecord)) for x in r.records())
