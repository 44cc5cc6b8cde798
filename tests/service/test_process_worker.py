"""The processing stage in a worker process: the same messages as the stage in process, its errors raised again in
the daemon, and a worker that has gone reported as such."""

from __future__ import annotations

import dataclasses
import json
import signal
import threading
import time

import numpy as np
import pytest
import zmq
from reconstruct_support import true_frame_set
from zmq_support import probed, subscriber

from mocapd.daemon.core import link, worker
from mocapd.daemon.core.config import CorrespondConfig, LabellingConfig, PublishConfig, TrackingConfig
from mocapd.daemon.core.errors import CalibrationError, ConfigError
from mocapd.daemon.core.worker import WorkerLost
from mocapd.daemon.service.process_worker import (
    PROCESSING,
    ProcessFrameSet,
    ProcessWorker,
    decode_frame_set,
    encode_frame_set,
)
from mocapd.daemon.stages.assemble import CameraSyncStats, FrameSet
from mocapd.daemon.stages.detect import Centroids
from mocapd.daemon.stages.model.markerset import load_markerset
from mocapd.daemon.stages.process import IdentificationStatus, Processor
from mocapd.daemon.wire import messages
from mocapd.sim import rig
from mocapd.sim.world import SimSpec, SimWorld

ANY_PORT = PublishConfig(endpoint="tcp://127.0.0.1:*")


@pytest.fixture(scope="module")
def world():
    return SimWorld(SimSpec(rig=rig.RigSpec(cameras=4), occlusion=False))


def frame_set(world: SimWorld, k: int) -> FrameSet:
    """The true projections of the markers the cameras see at 1.0 + k/100 s, as the cameras' centroids."""
    return true_frame_set(world, k, 1.0 + k / 100)


def test_the_worker_publishes_and_returns_the_messages_the_stage_makes(world):
    cal, markerset = world.calibration(), load_markerset(world.spec.markerset)
    sets = [frame_set(world, k) for k in range(12)]
    counters = {cid: CameraSyncStats() for cid in cal.ids}
    local = Processor(cal, markerset)
    remote = ProcessWorker(cal, markerset, publish=ANY_PORT)
    ctx = zmq.Context()
    sub = probed(ctx, remote.endpoint, remote.publish, messages.POSE, messages.MARKERS, RCVHWM=0)
    try:
        assert remote.subject is None and not remote.labelled
        assert remote.identification == IdentificationStatus()  # (the endpoint's answer)
        run = remote.capture_static(10, calibrate=True, retry=False)
        for fs in sets[:10]:
            assert remote.submit(fs, counters, mode="live", recording=False)
        processed = [remote.collect() for _ in sets[:10]]
        assert all(p.messages == [] for p in processed)  # not recording: not sent back
        outcomes = [p.static for p in processed]
        assert outcomes[:9] == [None] * 9  # the capture ends with its last set
        assert outcomes[9][:4] == (run, 0, 9, 10)
        subject, missing = outcomes[9].labelled
        assert local.start(sets[:10], calibrate=True).segments.keys() == subject.segments.keys()
        assert remote.subject is subject and remote.labelled and remote.static_missing == missing == ()
        assert remote.identification.source == "static" and remote.identification.acquisitions == 0
        for _ in sets[:10]:  # not labelled yet: no pose
            assert sub.poll(5000) and sub.recv_multipart()[0] == b"markers"
        for fs in sets[10:]:  # all sent before any is collected
            assert remote.submit(fs, counters, mode="live", recording=True)
        sources = []
        for fs in sets[10:]:
            processed = remote.collect()
            got = processed.messages
            sources.append({m["source"] for m in json.loads(got[1][1])["labelled"]} - {None})
            want = list(messages.of_result(local.process(fs), counters, mode="live", recording=True))
            assert fs.t_complete_ns < processed.t_published_ns <= time.monotonic_ns()
            assert [m[0] for m in got] == [b"pose", b"markers"] == [m[0] for m in want]
            for a, b in zip(got, want):
                assert sub.poll(5000) and sub.recv_multipart() == a  # published as returned
                a, b = json.loads(a[1]), json.loads(b[1])
                a.pop("t_publish_ns"), b.pop("t_publish_ns")
                assert a == b
        assert sources[0] == {"static"} and sources[1] == {"tracked"}  # new in the first set after it
        identification = remote.identification
        assert identification.identified and identification.source == "static"
        assert identification == local.identification()
        assert remote.cpu_us > 0
        assert remote.published.dropped == 0 and remote.published.sent >= 4
    finally:
        sub.close()
        ctx.term()
        remote.close()


def _bodies(made: list[list[bytes]]) -> list[dict]:
    """The messages ``made`` as JSON, without the time each was made."""
    bodies = [json.loads(body) for _, body in made]
    for body in bodies:
        body.pop("t_publish_ns")
    return bodies


def processed_locally(cal, markerset, sets: list[FrameSet], counters, **settings) -> tuple[object, list[dict]]:
    """What a Processor of ``settings`` makes of ``sets`` as the worker does: the first ten processed, then the
    static pose labelled from them (the subject's segments, or the text of the error), and the messages of the
    others (:func:`_bodies`)."""
    local = Processor(cal, markerset, **settings)
    for fs in sets[:10]:
        local.process(fs)
    try:
        static = tuple(local.start(sets[:10], calibrate=True).segments)
    except CalibrationError as e:
        static = str(e)
    return static, _bodies(
        [m for fs in sets[10:] for m in messages.of_result(local.process(fs), counters, mode="live", recording=True)]
    )


@pytest.mark.parametrize(
    "settings",
    [
        {"correspond": CorrespondConfig(refine_steps=0)},
        {"labelling": LabellingConfig(doubt_sigmas=50.0)},
        {"tracking": TrackingConfig(gate_mm=0.5, coast_gate_mm=0.5)},
    ],
    ids=["correspond", "labelling", "tracking"],
)
def test_the_stages_settings_reach_the_workers_processor(world, settings):
    cal, markerset = world.calibration(), load_markerset(world.spec.markerset)
    sets = [frame_set(world, k) for k in range(10)] + [frame_set(world, k) for k in range(150, 156)]  # then walking
    counters = {cid: CameraSyncStats() for cid in cal.ids}
    want = processed_locally(cal, markerset, sets, counters, **settings)
    assert want != processed_locally(cal, markerset, sets, counters)  # the setting makes a difference here
    remote = ProcessWorker(cal, markerset, publish=ANY_PORT, identify_in_worker=False, **settings)  # as local
    try:
        remote.capture_static(10, calibrate=True, retry=False)
        for fs in sets:
            assert remote.submit(fs, counters, mode="live", recording=True, wait=True)
        processed = [remote.collect() for _ in sets]
        labelled = processed[9].static.labelled
        static = str(labelled) if isinstance(labelled, Exception) else tuple(labelled[0].segments)
        assert (static, _bodies([m for p in processed[10:] for m in p.messages])) == want
    finally:
        remote.close()


def test_the_worker_resends_the_description_when_due(world):
    cal, markerset = world.calibration(), load_markerset(world.spec.markerset)
    remote = ProcessWorker(
        cal, markerset, publish=PublishConfig(endpoint="tcp://127.0.0.1:*", description_interval_s=0.2)
    )
    ctx = zmq.Context()
    sub = subscriber(ctx, remote.endpoint, messages.DESCRIPTION)
    try:
        description = messages.Description(markerset, cal.ids)
        remote.describe(description)
        want = messages.description(description)
        assert sub.poll(5000) and sub.recv_multipart() == want  # the first (or, joined late, the next)
        start = time.monotonic()
        assert sub.poll(5000) and sub.recv_multipart() == want  # ... with no call in between
        assert 0.1 < time.monotonic() - start < 1.0
    finally:
        sub.close()
        ctx.term()
        remote.close()


def test_the_stages_errors_come_back_and_a_worker_that_has_gone_is_lost(world):
    cal, markerset = world.calibration(), load_markerset(world.spec.markerset)
    remote = ProcessWorker(cal, markerset, publish=ANY_PORT)
    try:
        counters = {cid: CameraSyncStats() for cid in cal.ids}
        blank = dataclasses.replace(frame_set(world, 0), centroids=(None,) * len(cal.ids))
        run = remote.capture_static(2, calibrate=True, retry=True)
        for _ in range(4):
            remote.submit(blank, counters, mode="live", recording=False)
        outcomes = [remote.collect().static for _ in range(4)]
        assert outcomes[0] is None is outcomes[2]
        for outcome in outcomes[1::2]:  # failed, and tried again
            assert outcome[:4] == (run, 0, 0, 2) and isinstance(outcome.labelled, CalibrationError)
        assert not remote.labelled
        fs = frame_set(world, 0)
        words = dataclasses.replace(fs.centroids[0], uv_px=np.full((len(fs.centroids[0]), 2), "abc"))
        with pytest.raises(RuntimeError, match="ValueError: could not convert"):  # not one of ours: its text
            remote._call(
                ProcessFrameSet(
                    dataclasses.replace(fs, centroids=(words, *fs.centroids[1:])), counters, "live", False, None
                )
            )
        request = PROCESSING.encode(ProcessFrameSet(frame_set(world, 0), counters, "live", False, None))
        for garbled, error in [
            (request[:-3], "ProcessFrameSet of .* bytes that does not read"),  # truncated
            (request[:20] + b"\xff" * (len(request) - 20), "does not read"),  # garbled
            (request + b"\0", "1 bytes beyond its fields"),
            (request[:6] + b"\x63\x00" + request[8:], "no message of type 99"),
            (request[:4] + b"\x02\x00" + request[6:], "version 2 .* this end speaks version 1"),
            (b"GARBAGE!", "not one of its messages"),
        ]:
            remote._send(garbled, frame_set=False, wait=True)
            with pytest.raises(link.LinkError, match=error):  # the worker's: raised again here
                remote._reply(remote._replies)
        remote.submit(frame_set(world, 0), counters, mode="live", recording=True)
        assert [m[0] for m in remote.collect().messages] == [b"markers"]  # the worker went on
        remote._process.kill()
        remote._process.wait()
        with pytest.raises(WorkerLost, match="the processing worker has gone"):
            remote.submit(frame_set(world, 1), {}, mode="live", recording=False)
            remote.collect()
        with pytest.raises(WorkerLost, match="the processing worker has gone"):  # and stays gone
            remote.publish([b"status", b"{}"])
    finally:
        remote.close()


def test_a_frame_set_beyond_the_links_budget_is_refused_unless_the_caller_waits(world):
    cal, markerset = world.calibration(), load_markerset(world.spec.markerset)
    counters = {cid: CameraSyncStats() for cid in cal.ids}
    remote = ProcessWorker(cal, markerset, publish=ANY_PORT)
    try:
        assert remote.budget_bytes >= 200_000  # the kernel's least, or more
        budget, remote.budget_bytes = remote.budget_bytes, len(encode_frame_set(frame_set(world, 0))) // 2
        assert not remote.submit(frame_set(world, 0), counters, mode="live", recording=True)
        assert remote.submit(frame_set(world, 1), counters, mode="live", recording=True, wait=True)
        remote.budget_bytes = budget
        assert remote.submit(frame_set(world, 2), counters, mode="live", recording=True)
        frames = [json.loads(remote.collect().messages[0][1])["frame"] for _ in range(2)]
        assert frames == [1, 2]  # the refused one was never sent
    finally:
        remote.close()


def test_closing_a_worker_that_no_longer_reads_does_not_wait_for_ever(world):
    cal, markerset = world.calibration(), load_markerset(world.spec.markerset)
    remote = ProcessWorker(cal, markerset, publish=ANY_PORT)
    remote._process.send_signal(signal.SIGSTOP)  # alive, but reading nothing
    failed = []

    def publish_more_than_the_link_holds():
        try:
            remote.publish([b"status", bytes(64 << 20)])
        except WorkerLost as e:
            failed.append(e)

    sender = threading.Thread(target=publish_more_than_the_link_holds, daemon=True)
    sender.start()
    time.sleep(0.5)  # blocked in its send, holding the link
    start = time.monotonic()
    remote.close()
    sender.join(10)
    assert time.monotonic() - start < worker.STOP_TIMEOUT_S + 5
    assert remote._process.poll() is not None and not sender.is_alive() and failed


def test_a_worker_that_cannot_set_up_says_why(world):
    cal, markerset = world.calibration(), load_markerset(world.spec.markerset)
    subject = Processor(cal, markerset).start([frame_set(world, k) for k in range(10)], calibrate=True)
    with pytest.raises(ConfigError, match="subject"):  # raised as it was in the worker
        ProcessWorker(cal, load_markerset("bmc-cortex"), subject=subject, publish=ANY_PORT)
    with zmq.Context() as ctx, ctx.socket(zmq.PUB) as taken:
        taken.bind("tcp://127.0.0.1:*")
        with pytest.raises(ConfigError, match="publish.endpoint: cannot bind"):
            ProcessWorker(cal, markerset, publish=PublishConfig(endpoint=taken.getsockopt_string(zmq.LAST_ENDPOINT)))


def test_a_frame_set_encoded_for_the_link_decodes_to_the_same_values(world):
    fs = frame_set(world, 3)
    cams = list(fs.centroids)
    cams[1] = None  # a camera missing
    cams[2] = dataclasses.replace(
        cams[2],
        **{
            name: getattr(cams[2], name)[:0]
            for name in ("uv_px", "raw_px", "area_px", "diameter_px", "roundness", "flags")  # one that saw nothing
        },
    )
    cams[3] = dataclasses.replace(cams[3], flags=np.arange(len(cams[3]), dtype=np.uint8), trigger_index=None)
    fs = dataclasses.replace(fs, centroids=tuple(cams), skew_ns=1234)
    back = decode_frame_set(encode_frame_set(fs))
    assert [getattr(back, f.name) for f in dataclasses.fields(FrameSet) if f.name != "centroids"] == [
        getattr(fs, f.name) for f in dataclasses.fields(FrameSet) if f.name != "centroids"
    ]
    assert [c is None for c in back.centroids] == [False, True, False, False]
    for got, want in zip(back.centroids, fs.centroids):
        if want is None:
            continue
        for field in dataclasses.fields(Centroids):
            a, b = getattr(got, field.name), getattr(want, field.name)
            if isinstance(b, np.ndarray):
                assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), field.name
            else:
                assert a == b, field.name
    nobody = decode_frame_set(encode_frame_set(dataclasses.replace(fs, centroids=(None,) * 4)))  # every camera missing
    assert nobody.centroids == (None,) * 4 and [len(uv) for uv in nobody.uv_px()] == [0, 0, 0, 0]
