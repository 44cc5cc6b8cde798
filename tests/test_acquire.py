"""Identification in any posture from the subject's own geometry (issue 22, :mod:`mocapd.daemon.identify.acquire`):
walking frames at any heading labelled from nothing, with 0 swaps; a cluster that fits either way left unlabelled;
a calibrated subject who walks in from outside the volume, with no standing start, labelled within 0.25 s of being
in view (rendered frames, 8 cameras), for the 40-marker set and a CAST-style set of other names."""

from __future__ import annotations

import numpy as np
import pytest
import reconstruct_support as support

from mocapd.daemon.assemble import FrameSet
from mocapd.daemon.detect import Centroids
from mocapd.daemon.identify.acquire import SubjectIdentifier
from mocapd.daemon.identify.pipeline import MarkerPipeline
from mocapd.daemon.model.subject import calibrate
from mocapd.daemon.process import Processor
from mocapd.sim.world import SimSpec, SimWorld

CAST = support.TEST_DATA / "markersets" / "cast-clusters.toml"
CAST_MEDIAL = ("Femur.Ep.Med.R", "Femur.Ep.Med.L", "Tibia.Mall.R", "Tibia.Mall.L")
SETS = {"40": (support.MARKERSET_40, None), "cast": (CAST, CAST_MEDIAL)}
IN_VIEW = 0.9
"""The subject is in view once this fraction of its worn markers is seen by 3 or more cameras ..."""
IDENTIFIED = 0.95
"""... and identified once this fraction of the markers seen by 2 or more is labelled, every label right."""


def world_of(key: str, **spec) -> SimWorld:
    path, medial = SETS[key]
    return SimWorld(SimSpec(markerset=str(path), **({} if medial is None else {"remove_after_static": medial}),
                            **spec))


@pytest.fixture(scope="module", params=sorted(SETS))
def walking(request):
    world = world_of(request.param)
    subject = calibrate(world.markerset, world.standing[None])
    return world, subject


def turned(points: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The points with NaN rows dropped, shuffled, turned to a random heading, moved and given 0.3 mm of noise; and
    each marker's point (−1: not seen)."""
    seen = np.flatnonzero(np.isfinite(points).all(axis=1))
    h = rng.uniform(-np.pi, np.pi)
    turn = np.array([[np.cos(h), -np.sin(h), 0.0], [np.sin(h), np.cos(h), 0.0], [0.0, 0.0, 1.0]])
    order = rng.permutation(seen)
    moved = points[order] @ turn.T + np.append(rng.uniform(-1500, 1500, 2), 0.0) + rng.normal(0, 0.3, (len(order), 3))
    truth = np.full(len(points), -1)
    truth[order] = np.arange(len(order))
    return moved, truth


def test_walking_frames_at_any_heading_are_labelled_from_nothing_without_a_swap(walking):
    world, subject = walking
    identifier = SubjectIdentifier(world.markerset, subject)
    rng = np.random.default_rng(5)
    labelled = seen = 0
    for t in np.linspace(3.0, 9.0, 30):
        truth = world.truth(t)
        markers = np.where((truth.visible.sum(axis=0) >= 2)[:, None], truth.markers_mm, np.nan)
        points, where = turned(markers, rng)
        found = identifier.process(points)
        ok = found.point >= 0
        np.testing.assert_array_equal(found.point[ok], where[ok])                     # 0 swaps
        labelled, seen = labelled + ok.sum(), seen + (where >= 0).sum()
    assert labelled / seen >= 0.9


def test_a_cluster_that_fits_either_way_with_nothing_to_tell_is_left_unlabelled():
    """The CAST thigh plate is a rhombus: seen alone, it fits its four points four ways, none better."""
    world = world_of("cast")
    identifier = SubjectIdentifier(world.markerset, calibrate(world.markerset, world.standing[None]))
    plate = [world.markerset.index(n) for n in world.markerset.segments["r_thigh"].tracking]
    points, _ = turned(world.markers_at(4.0)[plate], np.random.default_rng(1))
    found = identifier.process(points)
    assert (found.point < 0).all()


def walk_in(key: str, seconds: float = 4.0) -> dict:
    """A subject calibrated from a rendered static trial walks in from 3 m behind the middle of the volume, with no
    standing start, through a pipeline given the subject file's geometry (rendered frames, 8 cameras, 100 Hz).
    Returns the scenario's figures (docs/reconstruction.md)."""
    path, medial = SETS[key]
    extra = {} if medial is None else {"remove_after_static": medial}
    static = support.Session(markerset=path, **extra)
    subject = MarkerPipeline(static.calibration, static.markerset).calibrate_static(
        [f.centroids for f in static.static()])
    session = support.Session(markerset=path, walk_in_mm=3000.0, dropouts_per_s=0.3, **extra)
    pipeline = MarkerPipeline(session.calibration, session.markerset, subject=subject)
    worn = np.array([n not in session.world.spec.remove_after_static for n in session.markerset.names])
    in_view = first = None
    score = support.LabelScore()
    early_labels = 0
    for k, frame in enumerate(session.walk(seconds, start_s=0.0)):
        result = pipeline.process(frame.centroids)
        if in_view is None and (frame.visible.sum(axis=0) >= 3)[worn].mean() >= IN_VIEW:
            in_view = k
        if first is None:
            one = support.LabelScore()
            one.add(result, frame)
            early_labels += one.wrong
            if one.wrong == 0 and one.visible and one.labelled_rate >= IDENTIFIED:
                first = k
        if first is not None and in_view is not None:
            score.add(result, frame)
    return {"in_view": in_view, "first": first, "score": score, "early_wrong": early_labels,
            "acquisitions": pipeline.acquisitions}


@pytest.mark.parametrize("key", sorted(SETS))
def test_a_calibrated_subject_walking_in_is_labelled_within_a_quarter_second_of_being_in_view(key):
    figures = walk_in(key)
    score = figures["score"]
    assert figures["in_view"] is not None and figures["first"] is not None
    assert figures["first"] - figures["in_view"] <= 0.25 * support.RATE_HZ, figures
    assert figures["early_wrong"] == 0 and score.wrong == 0, score.swaps[:5]
    assert score.labelled_rate >= 0.99, score.line()


def test_a_processor_with_a_subject_labels_without_a_static_capture():
    """A processor given a subject file labels a walking subject from its first frame sets, with no static capture
    (:meth:`~mocapd.daemon.process.Processor.start` never called), and gives poses."""
    world = world_of("40", walk_in_mm=0.0)
    subject = calibrate(world.markerset, world.standing[None])
    cal = world.calibration()
    processor = Processor(cal, world.markerset, subject=subject)
    assert not processor.labelled
    for k in range(5):
        truth = world.truth(5.0 + k / 100)
        members = []
        for c, cam in enumerate(cal.cameras):
            raw = truth.projections_px[c, truth.visible[c]]
            ones = np.ones(len(raw))
            members.append(Centroids(cam.id, k, k, k * 10**7, k * 10**7, cam.undistort(raw), raw, ones * 50,
                                     ones * 8, ones, np.zeros(len(raw), np.uint8)))
        result = processor.process(FrameSet(k, 1, k, k * 10_000, k * 10**7, k * 10**7 + 1, cal.ids, tuple(members)))
    assert processor.labelled and processor.pipeline.acquisitions == 1
    assert (result.labelled.point >= 0).sum() >= 30 and result.kinematics is not None
