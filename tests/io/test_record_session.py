"""The session directory: every record round-trips exactly, frame sets are rebuilt with their Centroids (also from a
simulated capture, and when centroids come after their set), raw frames are lossless, and a damaged, cut or
incomplete session gives a clear report or a clear error."""

from __future__ import annotations

import dataclasses
import json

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
    sim_capture,
)

from mocapd.daemon.cli import main as cli
from mocapd.daemon.core.errors import SessionError
from mocapd.daemon.io.record.container import FILE_HEADER_BYTES, SYNC
from mocapd.daemon.io.record.records import CentroidsRecord, End, FrameSetRecord
from mocapd.daemon.io.record.session import DATA, MANIFEST, SessionReader, SessionWriter
from mocapd.daemon.wire import messages
from mocapd.drivers.camera import FrameStatus
from mocapd.drivers.trigger import Pulse


def record(directory, n: int = 6):
    """A session of ``n`` pulses with every case: a camera missing from set 2, no trigger index, a lost pulse
    report, an incomplete frame, software-sync skew. Returns the frame sets and what was written in order."""
    w = SessionWriter(directory, manifest())
    written, sets = [], []
    for k in range(n):
        p = pulse(k, exposed=None if k == 3 else 0b111)
        w.write_pulse(p)
        written.append(p)
        members = []
        for cid in CAMERAS:
            if k == 2 and cid == "cam1":
                members.append(None)
                continue
            c = centroids(cid, 10 + k, trigger_index=None if cid == "cam2" else k)
            status = FrameStatus.INCOMPLETE if (k, cid) == (4, "cam0") else FrameStatus.OK
            w.write_centroids(c, status)
            written.append(CentroidsRecord(c, status))
            members.append(c)
        fs = frame_set(k, tuple(members), skew_ns=1234 if k == 5 else None)
        w.write_frame_set(fs, published(fs, seed=k))
        written.append(fs)
        sets.append(fs)
        if k in (1, 4):  # event markers among the frame sets, as the control thread records them
            e = messages.Event(f"R.Heel strike #{k} ✓", fs.t_trigger_ns + 17, None if k == 1 else "EMG, box 2")
            w.write_event(e)
            written.append(e)
    w.close({"note": "done"})
    return sets, written


def test_every_record_round_trips_in_order(tmp_path):
    sets, written = record(tmp_path / "s")
    r = SessionReader(tmp_path / "s")
    got = list(r.records())
    assert isinstance(got[-1], End) and got[-1].summary == {"note": "done"} and r.end is got[-1]
    assert len(got) == len(written) + 1
    for want, have in zip(written, got):
        if isinstance(want, (Pulse, messages.Event)):
            assert have == want
        elif isinstance(want, CentroidsRecord):
            assert have.status is want.status
            assert_same_centroids(have.centroids, want.centroids)
        else:
            assert isinstance(have, FrameSetRecord)
            assert_same_frame_set(have.frame_set, dataclasses.replace(want, centroids=(None,) * len(CAMERAS)))
            assert have.members == {
                cid: None if c is None else c.frame_id for cid, c in zip(want.camera_ids, want.centroids)
            }
    assert "stopped cleanly" in r.report() and "intact" in r.report()
    assert r.events() == [w for w in written if isinstance(w, messages.Event)] and len(r.events()) == 2
    assert [fs.frame for fs, _ in r.frame_sets()] == [fs.frame for fs in sets]  # the events are not frame sets


def test_frame_sets_are_rebuilt_with_their_centroids_and_published_messages(tmp_path):
    sets, _ = record(tmp_path / "s")
    r = SessionReader(tmp_path / "s")
    rebuilt = list(r.frame_sets())
    assert len(rebuilt) == len(sets)
    for (fs, rec), want in zip(rebuilt, sets):
        assert_same_frame_set(fs, want)
        assert rec.published == published(want, seed=want.frame)
        topic, pose = messages.parse(rec.published[0])
        assert topic == messages.POSE and pose["frame"] == want.frame
    assert rebuilt[2][0].centroids[1] is None and not rebuilt[2][0].complete
    m = r.manifest
    assert m.cameras == CAMERAS and m.schema_version == messages.SCHEMA_VERSION and m.mocapd_version
    assert m.start_host_ns > 0 and m.start_utc.endswith("+00:00") and m.config.startswith("[sync]")


def test_sets_recorded_before_their_centroids_wait_for_them_and_lost_centroids_are_counted(tmp_path):
    w = SessionWriter(tmp_path / "s", manifest(("a", "b")))
    sets = []
    for k in range(4):
        members = (centroids("a", k), centroids("b", k))
        fs = frame_set(k, members, ("a", "b"))
        sets.append(fs)
        w.write_frame_set(fs, [])  # the set first, as racing threads may give them
        w.write_centroids(members[0])
        if k != 2:
            w.write_centroids(members[1])  # b's frame 2 was never recorded
    w.close()
    r = SessionReader(tmp_path / "s")
    rebuilt = [fs for fs, _ in r.frame_sets(window=10)]
    assert [fs.frame for fs in rebuilt] == [0, 1, 2, 3]
    for k in (0, 1, 3):
        assert_same_frame_set(rebuilt[k], sets[k])
    assert rebuilt[2].centroids[1] is None and r.unmatched_members == 1
    assert "1 frame-set members have no recorded centroids" in r.report()


def test_raw_frames_are_lossless_8_and_16_bit(tmp_path):
    w = SessionWriter(tmp_path / "s", manifest())
    rng = np.random.default_rng(5)
    frames = {
        "cam0": [rng.integers(0, 256, (48, 64), dtype=np.uint8) for _ in range(3)],
        "cam2": [rng.integers(0, 4096, (48, 64), dtype=np.uint16) for _ in range(2)],
    }
    for cid, pixels in frames.items():
        for i, p in enumerate(pixels):
            w.write_raw(cid, 100 + 10 * i, p)
    with pytest.raises(ValueError, match="camera 'cam9' is not in the session"):
        w.write_raw("cam9", 0, frames["cam0"][0])
    w.close()
    r = SessionReader(tmp_path / "s")
    assert r.raw_cameras() == ["cam0", "cam2"]
    for cid, pixels in frames.items():
        got = list(r.raw_frames(cid))
        assert [g.frame_id for g in got] == [100 + 10 * i for i in range(len(pixels))]
        for g, want in zip(got, pixels):
            have = g.pixels()
            assert have.dtype == want.dtype and np.array_equal(have, want)
    with pytest.raises(SessionError, match="frames/cam1.mcr: no raw frames of camera 'cam1'.*cam0, cam2"):
        r.raw_frames("cam1")


def test_a_capture_of_the_simulator_is_rebuilt_exactly(tmp_path):
    events, sets, frames = sim_capture(12)
    assert len(sets) >= 10 and all(fs.complete for fs in sets)
    assert sum(len(c) for fs in sets for c in fs.centroids) > 10 * 3 * 5  # markers were seen
    w = SessionWriter(tmp_path / "s", manifest())
    for e in events:
        (w.write_pulse if isinstance(e, Pulse) else w.write_centroids)(e)
    for fs in sets:
        w.write_frame_set(fs, published(fs))
    w.close()
    rebuilt = [fs for fs, _ in SessionReader(tmp_path / "s").frame_sets()]
    assert len(rebuilt) == len(sets)
    for a, b in zip(rebuilt, sets):
        assert_same_frame_set(a, b)


def test_a_session_cut_short_keeps_what_was_written(tmp_path):
    sets, written = record(tmp_path / "s")
    path = tmp_path / "s" / DATA
    size = path.stat().st_size
    with open(path, "r+b") as f:
        f.truncate(size - 40)  # the end record and a little of the last frame set
    r = SessionReader(tmp_path / "s")
    got = list(r.records())
    assert len(got) == len(written) - 1 and r.end is None
    report = r.report()
    assert "unfinished chunk" in report and "no end record: the recording was cut" in report
    assert len(list(SessionReader(tmp_path / "s").frame_sets())) == len(sets) - 1


def test_a_session_cut_at_a_chunk_boundary_is_read_with_a_warning_that_it_was_cut(tmp_path, caplog):
    """kill -9 after an fsync leaves whole chunks and no end record: nothing is damaged, but the reader (and so a
    replay) says the recording was cut."""
    sets, written = record(tmp_path / "s")
    path = tmp_path / "s" / DATA
    data = path.read_bytes()
    path.write_bytes(data[: data.rindex(SYNC)])  # the end record, whole, taken away
    with caplog.at_level("WARNING", logger="mocapd.daemon.io.record.session"):
        rebuilt = list(SessionReader(tmp_path / "s").frame_sets())
    assert len(rebuilt) == len(sets)
    assert any("session.mcr: no end record: the recording was cut" in r.getMessage() for r in caplog.records)
    caplog.clear()
    with caplog.at_level("WARNING"):
        list(SessionReader(tmp_path / "s").records())
        record(tmp_path / "clean")
        list(SessionReader(tmp_path / "clean").records())
    assert ["cut" in r.getMessage() for r in caplog.records] == [True]


def test_a_header_only_session_file_is_the_same_error_for_the_reader_replay_and_export(tmp_path, capsys):
    """The daemon killed before the first write reached the disk leaves session.mcr with its 16-byte header only."""
    record(tmp_path / "s")
    path = tmp_path / "s" / DATA
    path.write_bytes(path.read_bytes()[:FILE_HEADER_BYTES])
    problem = "session.mcr: holds no record, only its file header"
    with pytest.raises(SessionError, match=problem):
        SessionReader(tmp_path / "s")
    assert cli.main(["replay", str(tmp_path / "s")]) == 1
    assert problem in capsys.readouterr().err
    assert cli.main(["export", str(tmp_path / "s"), "--csv", str(tmp_path / "x.csv")]) == 1
    assert problem in capsys.readouterr().err
    assert not (tmp_path / "x.csv").exists()


def test_a_session_with_no_frame_set_is_refused_by_replay_as_by_export(tmp_path, capsys):
    SessionWriter(tmp_path / "empty", manifest()).close()
    assert cli.main(["replay", str(tmp_path / "empty")]) == 1
    assert "empty/session.mcr: no frame set was recorded (nothing to replay)" in capsys.readouterr().err
    assert cli.main(["export", str(tmp_path / "empty"), "--csv", str(tmp_path / "x.csv")]) == 1
    assert "empty: no published results were recorded" in capsys.readouterr().err


def test_a_flipped_byte_in_a_centroid_record_is_reported_and_that_record_skipped(tmp_path):
    sets, written = record(tmp_path / "s")
    path = tmp_path / "s" / DATA
    data = bytearray(path.read_bytes())
    at = data.index(np.float64(written[2].centroids.uv_px[0, 0]).tobytes())  # inside cam1's frame 0
    data[at] ^= 0xFF
    path.write_bytes(bytes(data))
    r = SessionReader(tmp_path / "s")
    got = list(r.records())
    assert len(got) == len(written)  # one fewer (+ the end record)
    assert all(
        not (isinstance(g, CentroidsRecord) and g.centroids.camera_id == "cam1" and g.centroids.frame_id == 10)
        for g in got
    )
    assert "corrupt (CRC mismatch)" in r.report() and "1 chunks lost" in r.report()
    rebuilt = [fs for fs, _ in SessionReader(tmp_path / "s").frame_sets(window=8)]
    assert rebuilt[0].centroids[1] is None and rebuilt[0].centroids[0] is not None


def test_missing_or_bad_manifests_and_files_are_named(tmp_path):
    with pytest.raises(SessionError, match="nowhere: no such session directory"):
        SessionReader(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SessionError, match=f"empty/{MANIFEST}: no manifest"):
        SessionReader(tmp_path / "empty")
    record(tmp_path / "s", 1)
    manifest_path = tmp_path / "s" / MANIFEST
    good = manifest_path.read_text()
    manifest_path.write_text(good[:40])
    with pytest.raises(SessionError, match=f"{MANIFEST}: not valid JSON"):
        SessionReader(tmp_path / "s")
    manifest_path.write_text(json.dumps({**json.loads(good), "format_version": 99}))
    with pytest.raises(SessionError, match="session format 99; this mocapd reads up to 1"):
        SessionReader(tmp_path / "s")
    manifest_path.write_text(json.dumps({k: v for k, v in json.loads(good).items() if k != "cameras"}))
    with pytest.raises(SessionError, match=f"{MANIFEST}: lacks cameras"):
        SessionReader(tmp_path / "s")
    manifest_path.write_text(good)
    (tmp_path / "s" / DATA).unlink()
    with pytest.raises(SessionError, match=f"{DATA}: cannot read"):
        SessionReader(tmp_path / "s")
    with pytest.raises(SessionError, match="s: already exists"):
        SessionWriter(tmp_path / "s", manifest())
    with pytest.raises(ValueError, match="cameras must be unique ids"):
        manifest(("cam0", "../etc"))
