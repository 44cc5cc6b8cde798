"""Identification off the frame path (:mod:`mocapd.daemon.stages.identify.background`): the worker process gives the
same labels as the identifier called in process, for a walking frame of the CAST-style set (names with dots), answers
one question at a time without making the asker wait, and a worker that has gone is reported, not waited for."""

from __future__ import annotations

import time

import numpy as np
import pytest
import reconstruct_support as support
from test_acquire import CAST, CAST_MEDIAL, turned, world_of

from mocapd.daemon.core.worker import WorkerLost
from mocapd.daemon.stages.identify.background import Ask, InProcess, InWorker
from mocapd.daemon.stages.identify.pipeline import MarkerPipeline
from mocapd.daemon.stages.model.subject import calibrate


@pytest.fixture(scope="module")
def cast():
    world = world_of("cast")
    return world, calibrate(world.markerset, world.standing[None])


@pytest.fixture
def there(cast):
    """The worker for the CAST-style subject, started."""
    world, subject = cast
    worker = InWorker(world.markerset, subject)
    try:
        assert worker.ready()
        yield worker
    finally:
        worker.close()


def _walking_points(world) -> tuple[np.ndarray, np.ndarray]:
    truth = world.truth(5.0)
    markers = np.where((truth.visible.sum(axis=0) >= 2)[:, None], truth.markers_mm, np.nan)
    return turned(markers, np.random.default_rng(22))


def _answered(identifier, timeout_s: float = 30.0):
    deadline = time.monotonic() + timeout_s
    while (answer := identifier.answer()) is None:
        assert time.monotonic() < deadline, "no answer"
        time.sleep(0.005)
    return answer


def test_the_worker_labels_a_walking_frame_as_the_identifier_in_process_does(cast, there):
    world, subject = cast
    points, where = _walking_points(world)
    here = InProcess(world.markerset, subject)
    here.ask(Ask("k", points))
    expected = here.answer()
    assert not here.busy and (expected.found.point >= 0).sum() >= 0.9 * (where >= 0).sum()
    there.ask(Ask(("frame", 7), points))
    assert there.busy
    with pytest.raises(ValueError, match="a question is out already"):
        there.ask(Ask(("frame", 8), points))
    answer = _answered(there)
    assert answer.tag == ("frame", 7) and not there.busy and answer.seconds > 0
    np.testing.assert_array_equal(answer.found.point, expected.found.point)
    assert answer.found.names == expected.found.names and "Femur.Ep.Lat.R" in answer.found.names
    assert there.answer() is None  # nothing asked since


def test_asking_returns_before_the_answer_is_made(cast, there):
    """The worker is busy for the identification's whole time; :meth:`ask` only sends."""
    points, _ = _walking_points(cast[0])
    start = time.perf_counter()
    there.ask(Ask(1, points))
    asked_s = time.perf_counter() - start
    answer = _answered(there)
    assert asked_s < answer.seconds, (asked_s, answer.seconds)


def test_a_worker_that_has_gone_is_reported(cast, there):
    points, _ = _walking_points(cast[0])
    there.process.kill()
    there.process.wait()
    with pytest.raises(WorkerLost, match="the identification worker"):
        there.ask(Ask(1, points))
        _answered(there, timeout_s=5.0)


class _Later(InProcess):
    """The identifier in process, its answers taken ``frames`` frame sets after their questions (a worker's delay,
    with the answer there in time)."""

    def __init__(self, markerset, subject, frames: int):
        super().__init__(markerset, subject)
        self.delay_frames = frames


@pytest.fixture(scope="module")
def walk_in():
    """A CAST-style subject calibrated from its static trial, then 2.5 s of a walk into the volume from 2.5 m
    outside, projected (8 cameras, 100 Hz)."""
    extra = {"markerset": CAST, "render": False, "remove_after_static": CAST_MEDIAL}
    static = support.Session(**extra)
    subject = MarkerPipeline(static.calibration, static.markerset).calibrate_static(
        [f.centroids for f in static.static()]
    )
    session = support.Session(walk_in_mm=2500.0, **extra)
    return session, subject, list(session.walk(2.5, start_s=0.0))


def _run(session, subject, frames, identifiers=None) -> tuple[MarkerPipeline, int | None, support.LabelScore]:
    """The pipeline over ``frames`` (with ``identifiers``, default in process): the first frame with labels, and the
    labels' score from then on."""
    pipeline = MarkerPipeline(
        session.calibration,
        session.markerset,
        subject=subject,
        **({} if identifiers is None else {"identifiers": lambda markerset, subject: identifiers}),
    )
    first, score = None, support.LabelScore()
    for k, frame in enumerate(frames):
        labelled = pipeline.process(frame.centroids)
        if first is None and (labelled.point >= 0).any():
            first = k
        if first is not None:
            score.add(labelled, frame)
    return pipeline, first, score


def test_a_late_identification_is_taken_in_its_frame_and_tracked_on_to_the_present(walk_in):
    session, subject, frames = walk_in
    _, at_once, now = _run(session, subject, frames)
    pipeline, later, score = _run(session, subject, frames, _Later(session.markerset, subject, 6))
    assert at_once is not None and later is not None
    assert later >= at_once + 6  # the answer came 6 frame sets after it was asked ...
    assert score.wrong == 0 and now.wrong == 0, score.swaps[:5]
    assert score.labelled_rate >= now.labelled_rate - 0.005, (score.labelled_rate, now.labelled_rate)
    assert pipeline.acquisitions >= 1


def test_a_worker_slower_than_its_delay_is_waited_for_and_labels_as_one_in_time(walk_in):
    """The answer is taken in the frame set its delay says, however long the worker took: the labels depend on the
    frame sets alone (a replay gives the live run's). A worker asked to answer in the next frame set, which takes
    far longer than the loop here, labels every frame set as an identifier in process taken a frame set later."""
    session, subject, frames = walk_in
    worker = InWorker(session.markerset, subject)
    try:
        assert worker.ready()
        worker.delay_frames = 1
        live = MarkerPipeline(
            session.calibration, session.markerset, subject=subject, identifiers=lambda markerset, subject: worker
        )
        here = MarkerPipeline(
            session.calibration,
            session.markerset,
            subject=subject,
            identifiers=lambda markerset, subject: _Later(markerset, subject, 1),
        )
        for frame in frames:
            a, b = live.process(frame.centroids), here.process(frame.centroids)
            np.testing.assert_array_equal(a.point, b.point)
            np.testing.assert_array_equal(a.source, b.source)
        assert live.acquisitions == here.acquisitions >= 1
        # the waits are counted (the status's): the worker's, not the answers there in time
        assert here.waits == 0 and here.waited_s == 0.0
        assert live.waits >= 1 and 0 < live.longest_wait_s <= live.waited_s
    finally:
        worker.close()


def test_the_identification_worker_labels_the_walk_in_without_a_wrong_label(walk_in):
    """The worker is not asked while it starts (the frame sets go on unlabelled), and labels the walk once it has."""
    session, subject, frames = walk_in
    worker = InWorker(session.markerset, subject)
    try:
        pipeline = MarkerPipeline(
            session.calibration, session.markerset, subject=subject, identifiers=lambda markerset, subject: worker
        )
        for frame in frames[:3]:
            assert worker.busy and (pipeline.process(frame.centroids).point < 0).all()
        assert worker.ready() and not worker.busy
        pipeline, first, score = _run(session, subject, frames, worker)
    finally:
        worker.close()
    assert first is not None and pipeline.acquisitions >= 1
    assert score.wrong == 0, score.swaps[:5]
    assert score.labelled_rate >= 0.99, score.labelled_rate


def test_a_pipeline_whose_worker_has_gone_identifies_in_process(walk_in, caplog):
    session, subject, frames = walk_in
    worker = InWorker(session.markerset, subject)
    try:
        assert worker.ready()
        worker.process.kill()
        worker.process.wait()
        pipeline, first, score = _run(session, subject, frames, worker)
    finally:
        worker.close()
    assert isinstance(pipeline.identifiers, InProcess)
    assert "the identification worker has gone; the subject is identified in the processing stage" in caplog.text
    assert first is not None and score.wrong == 0 and score.labelled_rate >= 0.99
