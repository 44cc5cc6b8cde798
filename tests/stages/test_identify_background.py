"""Identification off the frame path (:mod:`mocapd.daemon.stages.identify.background`): the worker process gives the
same labels as the identifier called in process, for a walking frame of the CAST-style set (names with dots), answers
one question at a time without making the asker wait, and a worker that has gone is reported, not waited for."""

from __future__ import annotations

import re
import time

import numpy as np
import pytest
import reconstruct_support as support
from test_acquire import CAST, CAST_MEDIAL, turned, world_of

from mocapd.daemon.core.worker import WorkerLost
from mocapd.daemon.stages.identify import pipeline as pipeline_module
from mocapd.daemon.stages.identify.background import Ask, InProcess, InWorker
from mocapd.daemon.stages.identify.pipeline import CATCH_UP_FRAMES, MarkerPipeline
from mocapd.daemon.stages.identify.tracking import Tracker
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


def _run(
    session, subject, frames, identifiers=None, rate_hz: float | None = None
) -> tuple[MarkerPipeline, int | None, support.LabelScore]:
    """The pipeline over ``frames`` (with ``identifiers``, default in process; given at ``rate_hz`` as the daemon
    receives them, or as fast as it goes): the first frame with labels, and the labels' score from then on."""
    pipeline = MarkerPipeline(
        session.calibration,
        session.markerset,
        subject=subject,
        **({} if identifiers is None else {"identifiers": lambda markerset, subject: identifiers}),
    )
    first, score = None, support.LabelScore()
    start = time.monotonic()
    for k, frame in enumerate(frames):
        if rate_hz is not None:
            time.sleep(max(0.0, start + k / rate_hz - time.monotonic()))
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


class _Late(_Later):
    """:class:`_Later`, each answer there only ``late`` frame sets after its own (a worker slower than its delay:
    looked for once a frame set, never waited for)."""

    def __init__(self, markerset, subject, frames: int, late: int):
        super().__init__(markerset, subject, frames)
        self.late, self._looked = late, 0

    def answer(self, wait_s: float = 0.0):
        self._looked += 1
        if self._looked <= self.late:
            return None
        self._looked = 0
        return super().answer()


def test_a_late_answer_is_not_waited_for_and_its_backlog_is_caught_up_a_few_frame_sets_at_a_time(walk_in, monkeypatch):
    """Every answer 9 frame sets after its due one: the frame sets go on meanwhile, the answer is taken in its frame
    when it comes, and the 12 frame sets since are tracked again over the next ones, at most CATCH_UP_FRAMES in one;
    counted late, and the labels as good as in time."""
    session, subject, frames = walk_in
    _, in_time, now = _run(session, subject, frames, _Later(session.markerset, subject, 4))
    calls: list[int] = [0]
    process = Tracker.process

    def counted(self, markers):
        calls[-1] += 1
        return process(self, markers)

    monkeypatch.setattr(Tracker, "process", counted)
    pipeline = MarkerPipeline(
        session.calibration,
        session.markerset,
        subject=subject,
        identifiers=lambda markerset, subject: _Late(markerset, subject, 4, 9),
    )
    first, score = None, support.LabelScore()
    for k, frame in enumerate(frames):
        calls.append(0)
        labelled = pipeline.process(frame.centroids)
        if first is None and (labelled.point >= 0).any():
            first = k
        if first is not None:
            score.add(labelled, frame)
    assert in_time is not None and first is not None and first >= in_time + 9
    assert pipeline.late_answers >= pipeline.acquisitions >= 1 and pipeline.longest_late == 9
    assert max(calls) <= 1 + CATCH_UP_FRAMES < 12  # (the backlog of 12 in more than one frame set)
    assert score.wrong == 0, score.swaps[:5]
    assert score.labelled_rate >= now.labelled_rate - 0.005, (score.labelled_rate, now.labelled_rate)


def test_a_slow_worker_is_counted_late_and_a_replay_takes_its_answers_where_the_live_run_did(walk_in):
    """A real worker asked to answer in the next frame set, which takes far longer than the loop here: its answers
    are late (counted; by as many frame sets as this machine makes them), taken when they come, and label the walk
    without a wrong label. A pipeline given the same frame sets as a recording (``recorded``: each with the
    ``identification_age`` its labels had) labels every one of them as the live run did, identifying in process."""
    session, subject, frames = walk_in
    worker = InWorker(session.markerset, subject)
    try:
        assert worker.ready()
        worker.delay_frames = 1
        pipeline = MarkerPipeline(
            session.calibration, session.markerset, subject=subject, identifiers=lambda markerset, subject: worker
        )
        live = [pipeline.process(frame.centroids) for frame in frames]
    finally:
        worker.close()
    score = support.LabelScore()
    for labelled, frame in zip(live, frames):
        score.add(labelled, frame)
    ages = [labelled.identification_age for labelled in live if labelled.identification_age is not None]
    assert pipeline.acquisitions >= 1 and pipeline.late_answers >= 1 and max(ages) > 1, ages
    assert score.wrong == 0, score.swaps[:5]
    replay = MarkerPipeline(session.calibration, session.markerset, subject=subject, recorded=True)
    for k, (labelled, frame) in enumerate(zip(live, frames)):
        again = replay.process(frame.centroids, labelled.identification_age)
        assert again.identification_age == labelled.identification_age, k
        np.testing.assert_array_equal(again.point, labelled.point, err_msg=f"frame set {k}")
        np.testing.assert_array_equal(again.source, labelled.source, err_msg=f"frame set {k}")
        np.testing.assert_array_equal(again.positions_mm, labelled.positions_mm, err_msg=f"frame set {k}")
    assert replay.acquisitions == pipeline.acquisitions and isinstance(replay.identifiers, InProcess)


@pytest.mark.parametrize("shift", [3, -2])
def test_a_replay_out_of_step_with_its_recording_identifies_at_once(walk_in, caplog, shift):
    """The recorded ages of a run whose answers came 6 frame sets after their questions, given ``shift`` frame sets
    off (a recording started in the middle of a run is not in step with a replay, which starts afresh): the first
    recorded answer that meets no question of its age puts the replay out of step, said in the log, and it then
    labels the walk as the identifier in process does, at once."""
    session, subject, frames = walk_in
    live = MarkerPipeline(
        session.calibration,
        session.markerset,
        subject=subject,
        identifiers=lambda markerset, subject: _Later(markerset, subject, 6),
    )
    ages = [live.process(frame.centroids).identification_age for frame in frames]
    assert set(ages) == {None, 6}
    ages = ages[-shift:] + ages[:-shift]
    _, at_once, now = _run(session, subject, frames)
    replay = MarkerPipeline(session.calibration, session.markerset, subject=subject, recorded=True)
    first, score = None, support.LabelScore()
    for k, (frame, age) in enumerate(zip(frames, ages)):
        labelled = replay.process(frame.centroids, age)
        if first is None and (labelled.point >= 0).any():
            first = k
        if first is not None:
            score.add(labelled, frame)
    assert not replay.recorded and "not in step with the recording" in caplog.text
    assert first is not None and score.wrong == 0, score.swaps[:5]
    assert score.labelled_rate >= now.labelled_rate - 0.005, (score.labelled_rate, now.labelled_rate)


def test_a_replay_whose_recording_never_answers_identifies_at_once_after_a_wait(walk_in, monkeypatch, caplog):
    """No answer recorded at all (a recording started in the middle of a run, while its subject was tracked): the
    replay's first question waits RECORDED_WAIT_FRAMES frame sets, then its answers are taken at once, and it labels
    the walk-in (no earlier than the identifier in process, which answers at once from the first question)."""
    session, subject, frames = walk_in
    monkeypatch.setattr(pipeline_module, "RECORDED_WAIT_FRAMES", 20)
    _, at_once, _ = _run(session, subject, frames)
    replay = MarkerPipeline(session.calibration, session.markerset, subject=subject, recorded=True)
    first = next(k for k, frame in enumerate(frames) if (replay.process(frame.centroids, None).point >= 0).any())
    waited = re.search(r"frame set (\d+): no answer was recorded 20 frame sets after its question", caplog.text)
    assert waited is not None and not replay.recorded, caplog.text
    assert at_once is not None and first >= max(at_once, int(waited.group(1)) - 1)


def test_the_identification_worker_labels_the_walk_in_without_a_wrong_label(walk_in):
    """The worker is not asked while it starts (the frame sets go on unlabelled), and labels the walk once it has,
    the frame sets given at the walk's rate as the daemon receives them (as fast as the loop goes, every answer comes
    late by as many frame sets as the loop is quicker than the worker: 96.5 % labelled, once)."""
    session, subject, frames = walk_in
    worker = InWorker(session.markerset, subject)
    try:
        pipeline = MarkerPipeline(
            session.calibration, session.markerset, subject=subject, identifiers=lambda markerset, subject: worker
        )
        for frame in frames[:3]:
            assert worker.busy and (pipeline.process(frame.centroids).point < 0).all()
        assert worker.ready() and not worker.busy
        pipeline, first, score = _run(session, subject, frames, worker, rate_hz=session.rate_hz)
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
