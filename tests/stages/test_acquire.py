"""Identification in any posture from the subject's own geometry (issue 22,
:mod:`mocapd.daemon.stages.identify.acquire`): walking frames at any heading labelled from nothing, with 0 swaps; a
cluster that fits either way left unlabelled; a calibrated subject who walks in from outside the volume, with no
standing start, labelled within 0.25 s of being in view, and kept labelled while a person crosses between it and three
cameras and beside two stray markers near its feet, which take no label (rendered frames, 8 cameras), for the 40-marker
set and a CAST-style set of other names; and the walk-in and the mid-stride start driven by the real trials of
../shared/data (BMC walk2, the c3d.org Plug-in Gait gaits, cadop's Plug-in Gait step descent), each with the set it is
replayed with, where the goals the pipeline does not meet yet are expected failures that name what it got. ``pytest -s
-m slow tests/stages/test_acquire.py -k "crossing or stray or real_trial"`` prints the rows of docs/reconstruction.md of
those."""

from __future__ import annotations

import dataclasses
import functools
import tempfile
from pathlib import Path

import numpy as np
import pytest
import reconstruct_support as support

from mocapd.daemon.stages.identify.acquire import SubjectIdentifier
from mocapd.daemon.stages.identify.pipeline import MarkerPipeline
from mocapd.daemon.stages.model.pose import SegmentModel
from mocapd.daemon.stages.model.subject import calibrate
from mocapd.daemon.stages.process import Processor
from mocapd.sim.occlusion import OccluderSpec
from mocapd.sim.world import SimSpec, SimWorld, StrayMarkerSpec

CAST = support.TEST_DATA / "markersets" / "cast-clusters.toml"
CAST_MEDIAL = ("Femur.Ep.Med.R", "Femur.Ep.Med.L", "Tibia.Mall.R", "Tibia.Mall.L")
SETS = {"40": (support.MARKERSET_40, None), "cast": (CAST, CAST_MEDIAL)}
WORN = {**SETS, "lower-extremity": ("lower-extremity", None)}
"""The sets a scenario's subject may wear: :data:`SETS`, and the one reconstruct_support.SCENARIO_TRIALS gives the
c3d.org and cadop trials."""
IN_VIEW = 0.9
"""The subject is in view once this fraction of its worn markers is seen by 3 or more cameras ..."""
IDENTIFIED = 0.95
"""... and identified once this fraction of the markers seen by 2 or more is labelled, every label right."""


def world_of(key: str, **spec) -> SimWorld:
    path, medial = SETS[key]
    return SimWorld(SimSpec(markerset=str(path), **({} if medial is None else {"remove_after_static": medial}), **spec))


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
        np.testing.assert_array_equal(found.point[ok], where[ok])  # 0 swaps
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


@pytest.mark.parametrize("points", [np.empty((0, 3)), np.full((3, 3), np.nan)], ids=["none", "all NaN"])
def test_a_frame_without_points_labels_nothing(walking, points):
    """(As a frame set in which no camera pair sees a marker: the identification worker raised IndexError.)"""
    world, subject = walking
    found = SubjectIdentifier(world.markerset, subject).process(points)
    assert len(found.point) == len(world.markerset.names) and (found.point < 0).all()


def scenario(
    key: str,
    *,
    trial: str = "walk1",
    walk_in_mm: float = 3000.0,
    start_s: float = 0.0,
    seconds: float | None = None,
    blackout_s: tuple[float, float] | None = None,
    occluders: tuple[OccluderSpec, ...] = (),
    stray_markers: tuple[StrayMarkerSpec, ...] = (),
) -> dict:
    """A subject wearing the set ``key`` of :data:`WORN`, calibrated from a rendered static trial, then a session with
    no standing start given to a pipeline with the subject file's geometry (rendered frames, 8 cameras, 100 Hz, 0.3/s
    hand-over-marker dropouts), both driven by ``trial`` (a key of reconstruct_support.SCENARIO_TRIALS; skipped when it
    is in an absent ../shared/data): the subject walks in from ``walk_in_mm`` behind the middle of the volume (0: walks
    on the spot from ``start_s``, mid-stride), for ``seconds`` (walking in, by default: until it reaches the far side of
    the volume, half its depth past the middle, at the trial's own pace), in ``blackout_s`` (from, to; s after the
    start) every camera sees nothing, and the walk has the simulator's ``occluders`` and ``stray_markers``. The figures
    of docs/reconstruction.md: frames from in view to identified, from the blackout's end to identified again, and the
    labels of the frames after that (blackout and frames before identification left out; ``swaps_before``: the wrong
    labels given before identification, as LabelScore's ``swaps``); ``crossed``: the labels of the frames from
    identification on while an occluder crosses (and 0.25 s after), whose ``worst_delay`` is the most frames a marker
    took to be labelled after it was visible again; ``on_strays``: labels given to a point within 10 mm of a stray
    marker, and ``stray_points``: of the stray markers in all the frames, how many the pipeline had a 3-D point for; per
    frame the sources its labels give (``sources``: (frame, the set of them)), and the pipeline."""
    path, medial = WORN[key]
    extra = {} if medial is None else {"remove_after_static": medial}
    if trial != "walk1":
        support.shared_file(support.SCENARIO_TRIALS[trial][0])
    with tempfile.TemporaryDirectory() as folder:  # (the sessions read a derived trial file here)
        static = support.session_for(trial, Path(folder), markerset=path, **extra)
        session = support.session_for(
            trial,
            Path(folder),
            markerset=path,
            walk_in_mm=walk_in_mm,
            dropouts_per_s=0.3,
            occluders=occluders,
            stray_markers=stray_markers,
            **extra,
        )
    if seconds is None:
        world = session.world
        seconds = (walk_in_mm + world.spec.rig.volume_mm[1] / 2) / (
            world.motion.progression_mm_s * world.spec.walk_speed
        )
    subject = MarkerPipeline(static.calibration, static.markerset).calibrate_static(
        [f.centroids for f in static.static()]
    )
    pipeline = MarkerPipeline(session.calibration, session.markerset, subject=subject)
    model = SegmentModel(session.markerset, subject)
    worn = np.array([n not in session.world.spec.remove_after_static for n in session.markerset.names])
    in_view = first = back = again = None
    origin_mm, angle_deg = [], []
    score, crossed = support.LabelScore(), support.LabelScore()
    crossings = [o.window_s for o in occluders]
    on_strays = stray_points = 0
    before = []
    sources = []
    for k, frame in enumerate(session.walk(seconds, start_s=start_s)):
        dark = blackout_s is not None and blackout_s[0] <= k / support.RATE_HZ < blackout_s[1]
        if dark:
            frame = dataclasses.replace(
                frame,
                centroids=tuple(np.zeros((0, 2)) for _ in frame.centroids),
                marker_of=tuple(np.zeros(0, int) for _ in frame.marker_of),
                visible=np.zeros_like(frame.visible),
            )
        result = pipeline.process(frame.centroids)
        if stray_markers:
            near = support.match(result.markers.points_mm, session.world.truth(frame.t_s).strays.positions_mm)
            labelled = result.point[result.point >= 0]
            on_strays += int((near[labelled] >= 0).sum())
            stray_points += len(np.unique(near[near >= 0]))
        sources.append((k, set(result.source[result.point >= 0].tolist())))
        if in_view is None and (frame.visible.sum(axis=0) >= 3)[worn].mean() >= IN_VIEW:
            in_view = k
        one = support.LabelScore()
        one.add(result, frame)
        good = one.wrong == 0 and one.visible and one.labelled_rate >= IDENTIFIED
        if blackout_s is not None and back is None and not dark and k / support.RATE_HZ >= blackout_s[1]:
            back = k
        if first is None:
            before += one.swaps
            first = k if good else None
        elif back is not None and again is None:
            again = k if good else None
            before += one.swaps if again is None else []
            if again is not None:
                score.add(result, frame)
        elif not dark and in_view is not None:
            score.add(result, frame)
            fits = model.process(result.positions_mm[None]).segments
            truth = session.world.truth(frame.t_s).poses
            for name, fit in fits.items():
                if fit.tracked[0] and truth[name].valid[0]:
                    origin_mm.append(float(np.linalg.norm(fit.pose.O[0] - truth[name].O[0])))
                    turn = fit.pose.R[0] @ truth[name].R[0].T
                    angle_deg.append(float(np.degrees(np.arccos(np.clip((np.trace(turn) - 1) / 2, -1, 1)))))
        if first is not None and any(a <= frame.t_s <= b + 0.25 for a, b in crossings):
            crossed.add(result, frame)
    return {
        "in_view": in_view,
        "first": first,
        "back": back,
        "again": again,
        "score": score,
        "wrong_before": len(before),
        "swaps_before": before,
        "acquisitions": pipeline.acquisitions,
        "crossed": crossed,
        "on_strays": on_strays,
        "stray_points": stray_points,
        "sources": sources,
        "pipeline": pipeline,
        "pose_error": (float(np.median(origin_mm)), float(np.median(angle_deg))) if origin_mm else None,
    }


KINDS = {"walks in": {}, "mid-stride": {"walk_in_mm": 0.0, "start_s": 4.0, "seconds": 2.0}}
"""The scenarios run on every trial: walking in from 3 m outside the volume, and starting mid-stride."""


@functools.lru_cache(maxsize=None)
def on_trial(trial: str, kind: str, key: str | None = None) -> dict:
    """The scenario ``kind`` driven by ``trial``, its subject wearing the set ``key`` (default: the trial's)."""
    if key is None:
        worn = support.SCENARIO_TRIALS[trial][2]
        key = next(k for k, (path, _) in WORN.items() if path == worn)
    figures = scenario(key, trial=trial, **KINDS[kind])
    print("\n" + row(kind, trial, key, figures))
    return figures


def whole(figures: dict, source: str) -> list[int]:
    """The frames whose every label has ``source``."""
    return [k for k, given in figures["sources"] if given == {source}]


@pytest.mark.parametrize("key", sorted(SETS))
def test_a_calibrated_subject_walking_in_is_labelled_within_a_quarter_second_of_being_in_view(key):
    figures = on_trial("walk1", "walks in", key)
    score = figures["score"]
    assert figures["in_view"] is not None and figures["first"] is not None
    assert figures["first"] - figures["in_view"] <= 0.25 * support.RATE_HZ, figures
    assert figures["wrong_before"] == 0 and score.wrong == 0, score.swaps[:5]
    assert score.labelled_rate >= 0.99, score.line()
    assert figures["pose_error"][0] <= 2.0 and figures["pose_error"][1] <= 1.0, figures["pose_error"]
    subject = [k for k, given in figures["sources"] if "subject" in given]  # the labels say how they came
    assert whole(figures, "subject") == subject and len(subject) == 1 and subject[0] <= figures["first"]
    assert figures["pipeline"].source == "subject" and figures["pipeline"].reacquisitions == 0


def test_a_trial_that_starts_mid_stride_is_labelled_at_once():
    figures = on_trial("walk1", "mid-stride", "40")
    assert figures["first"] is not None and figures["first"] <= 0.25 * support.RATE_HZ, figures
    assert figures["wrong_before"] == 0 and figures["score"].wrong == 0
    assert figures["score"].labelled_rate >= 0.99, figures["score"].line()


@pytest.mark.parametrize("key", sorted(SETS))
def test_after_a_second_with_every_camera_blocked_the_labels_come_back_within_a_quarter_second(key):
    figures = scenario(key, walk_in_mm=0.0, start_s=4.0, seconds=3.0, blackout_s=(1.0, 2.0))
    assert figures["again"] is not None and figures["again"] - figures["back"] <= 0.25 * support.RATE_HZ, figures
    assert figures["wrong_before"] == 0 and figures["score"].wrong == 0, figures["score"].swaps[:5]
    assert figures["score"].labelled_rate >= 0.99, figures["score"].line()
    assert len(whole(figures, "subject")) == 1 and whole(figures, "subject")[0] < figures["back"]
    again = [k for k in whole(figures, "reacquired") if k >= figures["back"]]  # the whole subject, once
    assert len(again) == 1 and again[0] <= figures["again"], figures["sources"][figures["back"] :]
    assert figures["pipeline"].reacquisitions == 1 and figures["pipeline"].source == "subject"


WALKER = OccluderSpec(start_s=5.0)
"""A person walking across the volume 1 m behind the subject (the simulator's default path), from 1 s into the
walk, for 3.85 s: between the subject and cam7, cam0 and cam1 in turn (docs/simulator.md)."""
SHOE = StrayMarkerSpec((50.0, -30.0, -70.0), segment="r_foot")
"""A marker on the outside of the right shoe that the set does not have (60-70 mm from the foot's markers)."""
FLOOR = StrayMarkerSpec((250.0, 100.0, 5.0), diameter_mm=10.0)
"""A reflection on the floor beside the right foot's path."""
QUARTER_S = int(0.25 * support.RATE_HZ)
GOAL = 0.995
"""Issue 22's goal: visible markers labelled after acquisition."""


def row(label: str, trial: str, key: str, figures: dict, *, again: object = "", wrong: str = "") -> str:
    """The scenario's row of the table in docs/reconstruction.md (``again``: its frames to re-acquired; ``wrong``:
    said after its wrong labels)."""
    score, error = figures["score"], figures["pose_error"]
    return (
        f"| {label} | {trial} | {key} | {figures['first']} (in view: {figures['in_view']}) | {again} | "
        f"{100 * score.labelled_rate:.2f} % of {score.visible} | {figures['wrong_before'] + score.wrong}{wrong} | "
        f"{error[0]:.1f} mm, {error[1]:.2f}° | {figures['acquisitions']} |"
    )


@functools.lru_cache(maxsize=None)
def crossing(key: str) -> dict:
    figures = scenario(key, walk_in_mm=0.0, start_s=4.0, seconds=5.5, occluders=(WALKER,))
    print(
        "\n"
        + row(
            "a person crossing between the subject and 3 cameras, mid-walk",
            "walk1",
            key,
            figures,
            again=f"{figures['crossed'].worst_delay} (worst marker)",
        )
    )
    return figures


@functools.lru_cache(maxsize=None)
def strays(key: str) -> dict:
    figures = scenario(key, walk_in_mm=0.0, start_s=4.0, seconds=4.0, stray_markers=(SHOE, FLOOR))
    print(
        "\n"
        + row(
            "two stray markers near the feet, the whole walk",
            "walk1",
            key,
            figures,
            wrong=f" ({figures['on_strays']} on a stray)",
        )
        + f" stray points {figures['stray_points']} of {2 * 4 * int(support.RATE_HZ)}"
    )
    return figures


@pytest.mark.slow
@pytest.mark.parametrize("key", sorted(SETS))
def test_a_person_crossing_between_the_subject_and_three_cameras_makes_no_wrong_label(key):
    figures = crossing(key)
    assert figures["first"] is not None and figures["first"] <= QUARTER_S, figures
    assert figures["wrong_before"] == 0 and figures["score"].wrong == 0, figures["score"].swaps[:5]
    assert figures["crossed"].reappeared > 0  # markers did come back while it crossed


@pytest.mark.slow
@pytest.mark.parametrize("key", sorted(SETS))
def test_markers_the_crossing_person_hid_are_labelled_within_a_quarter_second_of_being_visible_again(key):
    crossed = crossing(key)["crossed"]
    assert crossed.worst_delay <= QUARTER_S, crossed.line()


@pytest.mark.slow
@pytest.mark.parametrize("key", sorted(SETS))
def test_with_a_person_crossing_the_visible_markers_are_labelled_as_the_goal_says(key):
    score = crossing(key)["score"]
    assert score.labelled_rate >= GOAL, score.line()


@pytest.mark.slow
@pytest.mark.parametrize("key", sorted(SETS))
def test_two_stray_markers_near_the_feet_never_take_a_label(key):
    figures = strays(key)
    assert figures["stray_points"] > 4 * support.RATE_HZ  # they are in the pipeline's 3-D points
    assert figures["first"] is not None and figures["first"] <= QUARTER_S, figures
    assert figures["on_strays"] == 0
    assert figures["wrong_before"] == 0 and figures["score"].wrong == 0, figures["score"].swaps[:5]


@pytest.mark.slow
@pytest.mark.parametrize("key", sorted(SETS))
def test_with_two_stray_markers_near_the_feet_the_visible_markers_are_labelled_as_the_goal_says(key):
    score = strays(key)["score"]
    assert score.labelled_rate >= GOAL, score.line()


REAL = [(trial, kind) for trial in support.SCENARIO_TRIALS if trial != "walk1" for kind in KINDS]
SHORT: dict[tuple[str, str, str], str] = {}
"""Where the pipeline misses a goal of issue 22 on a real trial, (trial, kind, goal): what it got."""


def real_cases(goal: str) -> list:
    """:data:`REAL`, the ones in :data:`SHORT` for ``goal`` expected to fail."""
    return [
        pytest.param(trial, kind, marks=pytest.mark.xfail(strict=True, reason=SHORT[trial, kind, goal]))
        if (trial, kind, goal) in SHORT
        else pytest.param(trial, kind)
        for trial, kind in REAL
    ]


@pytest.mark.slow
@pytest.mark.parametrize(("trial", "kind"), real_cases("wrong"))
def test_on_a_real_trial_no_label_is_wrong(trial, kind):
    figures = on_trial(trial, kind)
    assert figures["wrong_before"] == 0 and figures["score"].wrong == 0, (
        figures["swaps_before"][:5],
        figures["score"].swaps[:5],
    )


@pytest.mark.slow
@pytest.mark.parametrize(("trial", "kind"), real_cases("identified"))
def test_on_a_real_trial_the_subject_is_identified_within_a_quarter_second_of_being_in_view(trial, kind):
    figures = on_trial(trial, kind)
    assert figures["in_view"] is not None and figures["first"] is not None, figures
    assert figures["first"] - figures["in_view"] <= QUARTER_S, figures


@pytest.mark.slow
@pytest.mark.parametrize(("trial", "kind"), real_cases("labelled"))
def test_on_a_real_trial_the_visible_markers_are_labelled_as_the_goal_says(trial, kind):
    score = on_trial(trial, kind)["score"]
    assert score.labelled_rate >= GOAL, score.line()


def test_a_processor_with_a_subject_labels_without_a_static_capture():
    """A processor given a subject file labels a walking subject from its first frame sets, with no static capture
    (:meth:`~mocapd.daemon.stages.process.Processor.start` never called), and gives poses."""
    world = world_of("40", walk_in_mm=0.0)
    subject = calibrate(world.markerset, world.standing[None])
    cal = world.calibration()
    processor = Processor(cal, world.markerset, subject=subject)
    assert not processor.labelled
    for k in range(5):
        fs = support.true_frame_set(world, k, 5.0 + k / 100)
        result = processor.process(fs)
    assert processor.labelled and processor.pipeline.acquisitions == 1
    assert (result.labelled.point >= 0).sum() >= 30 and result.kinematics is not None
    pipeline = processor.pipeline  # a static capture then (the daemon's, at start) keeps it
    assert processor.start([fs] * 3, calibrate=False) is subject and processor.pipeline is pipeline
    assert set(processor.unlabelled()) == set(world.spec.remove_after_static) | {
        n for n, p in zip(world.markerset.names, result.labelled.point) if p < 0
    }
