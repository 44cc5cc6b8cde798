"""Tracking: rigid clusters predict hidden members, markers and whole clusters re-identified in the frame they
come back, unlabelled points never forced onto labels, walking with dropouts; the rigid-geometry helpers. The
identification targets of issue 6 per real trial are the slow tests at the end."""

from __future__ import annotations

import copy
import dataclasses
import functools

import numpy as np
import pytest
import reconstruct_support as support

from mocapd.daemon.stages.identify import tracking
from mocapd.daemon.stages.identify.tracking import SwapCounts, Tracker
from mocapd.daemon.stages.model.geometry import GroupFit, match_rigid, rigid_matches
from mocapd.daemon.stages.model.pose import SegmentModel
from mocapd.daemon.stages.model.subject import calibrate
from mocapd.daemon.stages.reconstruct.correspond import Markers3D
from mocapd.sim.world import SimSpec, SimWorld


@pytest.fixture(scope="module")
def walk():
    """The simulated subject (40-marker set): its markers standing (20 frames), then 2 s of walking at 100 Hz."""
    world = support.SimWorld(support.SimSpec(markerset=str(support.MARKERSET_40)))
    names = world.markerset.names
    worn = ~np.isin(names, world.spec.remove_after_static)
    standing = np.stack([world.markers_at(t) for t in np.linspace(0.0, 1.9, 20)])
    walking = np.stack([np.where(worn[:, None], world.markers_at(2.0 + k / 100), np.nan) for k in range(200)])
    return world.markerset, standing, walking


def points(
    positions: np.ndarray, rng: np.random.Generator, extra: np.ndarray = np.zeros((0, 3))
) -> tuple[Markers3D, np.ndarray]:
    """The seen markers of ``positions`` (M, 3) (NaN: unseen) plus ``extra`` points, shuffled, with 0.1 mm noise,
    as a frame's unlabelled points, each seen by three cameras; and the marker of each point (−1: extra)."""
    seen = np.flatnonzero(np.isfinite(positions).all(axis=1))
    xyz = np.concatenate([positions[seen], extra])
    who = np.concatenate([seen, np.full(len(extra), -1)])
    order = rng.permutation(len(xyz))
    n = len(xyz)
    markers = Markers3D(
        (),
        xyz[order] + rng.normal(0.0, 0.1, (n, 3)),
        np.zeros((n, 0), int),
        np.full(n, 3),
        np.zeros(n),
        np.zeros(n),
        np.full(n, -1),
    )
    return markers, who[order]


def tracker(markerset, standing):
    t = Tracker(markerset, calibrate(markerset, standing))
    t.start(standing[-1])
    return t


def test_a_cluster_predicts_its_hidden_member_and_it_is_labelled_when_it_returns(walk):
    markerset, standing, walking = walk
    rng = np.random.default_rng(0)
    t = tracker(markerset, standing)
    k = markerset.index("RTH1")
    errors = []
    for frame in range(120):
        positions = walking[frame].copy()
        hidden = 20 <= frame < 60
        if hidden:
            positions[k] = np.nan
            errors.append(np.linalg.norm(t.prediction[k] - walking[frame, k]))
        markers, who = points(positions, rng)
        result = t.process(markers)
        labelled = result.point >= 0
        np.testing.assert_array_equal(who[result.point[labelled]], np.flatnonzero(labelled))  # no wrong label
        if frame == 60:
            assert result.point[k] >= 0 and result.reidentified[k]
    assert max(errors) < 3.0  # mm: the plate's other three place it


def test_a_whole_cluster_is_found_again_in_the_frame_it_returns(walk):
    markerset, standing, walking = walk
    rng = np.random.default_rng(1)
    t = tracker(markerset, standing)
    plate = [markerset.index(n) for n in ("LSK1", "LSK2", "LSK3", "LSK4")]
    for frame in range(100):
        positions = walking[frame].copy()
        if 10 <= frame < 50:
            positions[plate] = np.nan  # the whole shank plate behind the other leg
        markers, who = points(positions, rng)
        result = t.process(markers)
        labelled = result.point >= 0
        np.testing.assert_array_equal(who[result.point[labelled]], np.flatnonzero(labelled))
        if frame == 50:
            assert (result.point[plate] >= 0).all() and result.reidentified[plate].all()


def test_a_marker_and_a_whole_cluster_coming_back_in_one_frame_are_both_labelled(walk):
    # The marker is re-identified by its tracked segment and the cluster found again among the points left free,
    # in the same frame: no point may go to two labels.
    markerset, standing, walking = walk
    rng = np.random.default_rng(3)
    t = tracker(markerset, standing)
    k = markerset.index("RTH1")
    plate = [markerset.index(n) for n in ("LSK1", "LSK2", "LSK3", "LSK4")]
    for frame in range(70):
        positions = walking[frame].copy()
        if 10 <= frame < 50:
            positions[[k, *plate]] = np.nan
        markers, who = points(positions, rng)
        result = t.process(markers)
        labelled = result.point >= 0
        assert len(set(result.point[labelled].tolist())) == labelled.sum()
        np.testing.assert_array_equal(who[result.point[labelled]], np.flatnonzero(labelled))
        if frame == 50:
            assert result.point[k] >= 0 and (result.point[plate] >= 0).all()
            assert result.reidentified[[k, *plate]].all()


def test_lost_segments_are_searched_for_a_few_at_a_time_in_turn(walk, monkeypatch):
    # Three whole segments hidden for longer than their markers coast, then back in one frame: REACQUIRE_SEGMENTS
    # of them are searched for (and found) in that frame, the third in the next, so that a frame's cost stays bounded
    # when much is lost (a daemon that falls behind drops frame sets, then labels).
    markerset, standing, walking = walk
    rng = np.random.default_rng(4)
    t = tracker(markerset, standing)
    lost = [
        markerset.index(n)
        for n in (
            "RLK",
            "RTH1",
            "RTH2",
            "RTH3",
            "RTH4",
            "RGTR",
            "LLK",
            "LTH1",
            "LTH2",
            "LTH3",
            "LTH4",
            "LGTR",
            "RASIS",
            "LASIS",
            "RPSIS",
            "LPSIS",
            "RIC",
            "LIC",
        )
    ]
    searches: list[int] = []
    monkeypatch.setattr(tracking, "rigid_matches", lambda *a: searches.append(frame) or rigid_matches(*a))
    monkeypatch.setattr(tracking, "SWAP_SEGMENTS", 0)  # the swap check's searches are not counted here
    found = {}
    for frame in range(53):
        positions = walking[frame].copy()
        if 35 <= frame < 50:
            positions[lost] = np.nan  # both thighs and the pelvis
        markers, who = points(positions, rng)
        result = t.process(markers)
        labelled = result.point >= 0
        np.testing.assert_array_equal(who[result.point[labelled]], np.flatnonzero(labelled))  # no wrong label
        found[frame] = int(labelled[lost].sum())
    assert np.bincount(searches).tolist()[50:] == [tracking.REACQUIRE_SEGMENTS, 1] and tracking.REACQUIRE_SEGMENTS == 2
    assert found[49] == 0 and 0 < found[50] < len(lost) and found[51] == found[52] == len(lost)


@pytest.mark.parametrize("segments", [("r_thigh", "pelvis", "l_shank"), ("l_thigh", "l_shank"), ("r_foot",)])
def test_segments_hidden_among_stray_points_get_no_wrong_label_and_are_found_again(walk, segments):
    # Whole segments hidden for 15 frames (beyond their markers' coasting) while ten stray points show, each 250 mm
    # from one of the hidden markers: no marker takes a stray or a neighbour's point (coasting alone labels
    # nothing, a lost segment needs four of its cluster's markers to match), and once back, every marker is
    # labelled again. The feet, shanks and thighs are found by their tracking clusters: their medial knee and ankle
    # markers are off after the static trial.
    markerset, standing, walking = walk
    rng = np.random.default_rng(0)
    t = tracker(markerset, standing)
    subject = calibrate(markerset, standing)
    hidden = sorted(
        {markerset.index(m) for seg in segments for m in subject.segments[seg].markers_mm}
        & set(np.flatnonzero(np.isfinite(walking[0, :, 0])).tolist())
    )
    for frame in range(60):
        positions, strays = walking[frame].copy(), np.zeros((0, 3))
        if 20 <= frame < 35:
            positions[hidden] = np.nan
            near = walking[frame, hidden][rng.choice(len(hidden), 10)]
            away = rng.normal(size=(10, 3))
            strays = near + 250.0 * away / np.linalg.norm(away, axis=1, keepdims=True)
        markers, who = points(positions, rng, strays)
        result = t.process(markers)
        labelled = result.point >= 0
        np.testing.assert_array_equal(who[result.point[labelled]], np.flatnonzero(labelled))  # no wrong label
    assert labelled[np.isfinite(walking[59, :, 0])].all()


def test_the_next_prediction_made_between_frames_is_the_one_made_when_needed(walk):
    # The worker makes it once a frame's messages are out; a tracker left alone makes it when it is asked for.
    markerset, standing, walking = walk
    rng = np.random.default_rng(4)
    between, when_needed = tracker(markerset, standing), tracker(markerset, standing)
    for frame in range(0, 120, 2):  # every other frame: larger steps to predict
        positions = walking[frame].copy()
        positions[rng.random(len(positions)) < 0.1] = np.nan
        markers, _ = points(positions, rng, extra=rng.uniform(-500, 500, (3, 3)) + walking[frame, 0])
        a, b = between.process(markers), when_needed.process(markers)  # b's is made here, when needed
        np.testing.assert_array_equal(a.point, b.point)
        assert (a.point >= 0).sum() >= 30
        between.predict()
    np.testing.assert_array_equal(between.prediction, when_needed.prediction)
    np.testing.assert_array_equal(between.prediction_gate_mm, when_needed.prediction_gate_mm)


def test_a_copy_goes_on_on_its_own_as_the_tracker_would_have(walk):
    """The pipeline takes a late identification on a copy of the tracker as it was (MarkerPipeline): the copy must
    go on from that state whatever the tracker does meanwhile, and as the tracker itself would have."""
    markerset, standing, walking = walk
    rng = np.random.default_rng(8)
    frames = []
    for frame in range(100):
        positions = walking[frame].copy()
        positions[rng.random(len(positions)) < 0.15] = np.nan  # dropouts: the deviations and tracks move
        frames.append(points(positions, rng, extra=rng.uniform(-300, 300, (2, 3)) + walking[frame, 0])[0])
    t = tracker(markerset, standing)
    for markers in frames[:40]:
        t.process(markers)
    kept, twin = t.copy(), copy.deepcopy(t)
    for markers in frames[40:70]:  # the tracker goes on meanwhile
        t.process(markers)
    for markers in frames[40:]:
        a, b = kept.process(markers), twin.process(markers)
        np.testing.assert_array_equal(a.point, b.point)
        np.testing.assert_array_equal(a.positions_mm, b.positions_mm)
    np.testing.assert_array_equal(kept.prediction, twin.prediction)
    np.testing.assert_array_equal(kept.prediction_gate_mm, twin.prediction_gate_mm)  # (the markers' spread)
    assert kept.swaps == twin.swaps


def test_unlabelled_points_are_kept_unlabelled(walk):
    markerset, standing, walking = walk
    rng = np.random.default_rng(2)
    t = tracker(markerset, standing)
    k = markerset.index("RSK2")
    for frame in range(60):
        positions = walking[frame].copy()
        positions[k] = np.nan
        stray = np.array([walking[frame, k] + [0.0, 0.0, 45.0], [2000.0, 0.0, 500.0]])  # near a lost marker; far
        markers, who = points(positions, rng, stray)
        result = t.process(markers)
        assert set(result.unlabelled) == set(np.flatnonzero(who < 0))
        assert result.point[k] == -1


def turned(positions: np.ndarray, heading_deg: float, offset_mm: np.ndarray) -> np.ndarray:
    """``positions`` (..., 3) mm turned by ``heading_deg`` about the vertical and moved by ``offset_mm`` (3,)."""
    c, s = np.cos(np.radians(heading_deg)), np.sin(np.radians(heading_deg))
    return positions @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]) + offset_mm


def test_a_pelvis_seen_by_its_two_asis_alone_is_posed_by_the_hip_centres_of_its_tracked_thighs(walk):
    """Walking at a heading of 130°, 1.2 m off the middle, the pelvis seen by its two ASIS alone (its PSIS and iliac
    crests hidden) is posed by them and both thighs' hip centres: its hidden markers are predicted, its confidence
    is lower than with its own four and no more than the thighs', and its PSIS are labelled in the frame they come
    back; with a thigh unposed too (three points), it is not tracked, never guessed."""
    markerset, standing, walking = walk
    rng = np.random.default_rng(7)
    offset = np.array([1200.0, -400.0, 0.0])
    standing, walking = turned(standing, 130.0, offset), turned(walking, 130.0, offset)
    t = tracker(markerset, standing)
    hidden = [markerset.index(n) for n in ("RPSIS", "LPSIS", "RIC", "LIC")]
    thigh = [markerset.index(n) for n in ("LTH1", "LTH2", "LTH3", "LTH4", "LLK", "LGTR")]
    pelvis, l_thigh = t.segments.index("pelvis"), t.segments.index("l_thigh")
    errors = []
    for frame in range(110):
        positions = walking[frame].copy()
        if 20 <= frame < 90:
            positions[hidden] = np.nan
            errors.append(np.linalg.norm(t.prediction[hidden[:2]] - walking[frame, hidden[:2]], axis=1).max())
        if 60 <= frame < 70:
            positions[thigh] = np.nan
        markers, who = points(positions, rng)
        result = t.process(markers)
        labelled = result.point >= 0
        np.testing.assert_array_equal(who[result.point[labelled]], np.flatnonzero(labelled))  # no wrong label
        confidence = result.confidence
        if frame == 19:
            whole = confidence[pelvis]
        elif 30 <= frame < 60 or 75 <= frame < 90:
            assert t.tracked[pelvis], frame
            assert 0.0 < confidence[pelvis] < 0.6 * whole and confidence[pelvis] <= confidence[l_thigh], frame
        elif 60 <= frame < 70:
            assert not t.tracked[pelvis] and confidence[pelvis] == 0.0, frame
        if frame == 90:
            assert labelled[hidden].all() and result.reidentified[hidden].all()
    during = np.array(errors)
    assert np.nanmax(np.r_[during[10:40], during[55:]]) < 25.0, during  # mm: placed by the pelvis's pose


def test_walking_with_dropouts_through_the_whole_pipeline():
    points_, labels, _ = support.run(support.Session(render=False, dropouts_per_s=0.5), 3.0)
    assert labels.reappeared > 30
    assert labels.wrong == 0 and labels.late == 0
    assert labels.labelled_rate >= 0.995
    assert points_.ghosts == 0


def test_without_a_subject_labels_follow_their_own_motion(walk):
    markerset, standing, _ = walk
    rng = np.random.default_rng(3)
    t = Tracker(markerset)
    t.start(standing[0])
    for frame in standing[1:]:
        markers, who = points(frame, rng)
        result = t.process(markers)
        np.testing.assert_array_equal(who[result.point], np.arange(len(frame)))


def test_group_fit_leaves_groups_without_three_points_unposed():
    rng = np.random.default_rng(4)
    reference = rng.normal(0.0, 100.0, (7, 3))
    fit = GroupFit([np.arange(4), np.arange(4, 7)], reference)
    measured = reference + 5.0
    measured[4:] = np.nan  # the second group sees nothing
    pose, rms = fit.fit(measured)
    assert pose.valid.tolist() == [True, False] and np.isnan(rms[1])
    np.testing.assert_allclose(fit.place(pose)[:4], measured[:4], atol=1e-9)
    assert np.isnan(fit.place(pose)[4:]).all()


@pytest.mark.parametrize("seed", range(5))
def test_a_rigid_cluster_is_found_among_other_points(seed):
    rng = np.random.default_rng(seed)
    cluster = np.array([[75.0, 35.0, -170.0], [80.0, -40.0, -185.0], [85.0, 30.0, -255.0], [80.0, -35.0, -280.0]])
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    placed = cluster @ q.T + rng.uniform(-500, 500, 3) + rng.normal(0.0, 0.5, cluster.shape)
    others = placed.mean(axis=0) + rng.uniform(-200, 200, (8, 3))
    pts = np.concatenate([others[:4], placed[[2, 0, 3]], others[4:]])  # the second marker is hidden
    found, rms = match_rigid(cluster, pts, 3.0)
    np.testing.assert_array_equal(found, [5, -1, 4, 6])
    assert rms < 1.5
    assert match_rigid(cluster, others, 3.0)[0].tolist() == [-1] * 4


@pytest.mark.slow
@pytest.mark.parametrize("trial", list(support.TRIALS))
def test_identification_targets_per_trial(trial):
    """Issue 6, per real trial replayed by the simulator (walk1 rendered and detected with 8 cameras; the others
    projected with 0.05 px noise), with the body's occlusion and dropouts: no wrong label, ≥ 99.5 % of the visible
    markers labelled, every marker that comes back labelled within one frame."""
    if trial != "walk1":
        support.shared_file(support.TRIALS[trial][0])
    _, labels = support.quality(trial=trial, render=trial == "walk1")
    assert labels.visible > 30000 and labels.reappeared > 50
    assert labels.wrong == 0, labels.swaps[:5]
    assert labels.labelled_rate >= 0.995
    assert labels.late == 0


def test_the_swap_check_costs_a_marker_beyond_rigid_mm_as_one_missing():
    """The swap check's costs (tracking._way_costs): each way fitted again without its worst marker while one is
    beyond the limit, so that one marker off its place (a malleolus back from a dropout, off by its stale deviation)
    neither tilts the others nor costs more than one missing; a forefoot of three markers in a line, shifted one place
    along it, then costs more than the labels it has."""
    foot = np.array([[0.0, 0.0, 0.0], [-30.0, 240.0, 0.0], [0.0, 240.0, 0.0], [30.0, 240.0, 0.0], [40.0, 60.0, 80.0]])
    X = foot + [100.0, 200.0, 50.0]  # heel, MT1, TOE, MT5 on their places, the malleolus 25 mm off
    X[4] += [0.0, 25.0, 0.0]
    held, shifted, without = [0, 1, 2, 3, 4], [0, -1, 1, 2, 4], [0, 1, 2, 3, -1]
    cost, rms = tracking._way_costs(foot, X, np.array([held, shifted, without]), 10.0)
    assert cost[0] == pytest.approx(100.0) and cost[2] == pytest.approx(100.0) and rms[0] < 1e-6
    assert cost[1] > cost[0] + tracking.DOUBT_SIGMAS**2


@pytest.mark.slow
def test_a_forefoot_of_three_markers_in_a_line_keeps_its_labels():
    """cadop's step descent (reconstruct_support.SCENARIO_TRIALS), in the quality run of the trials above: its
    forefoot is three markers 30 mm apart on one line, the heel about as far from each, so that the forefoot shifted
    one place along the line, or with its ends exchanged, fits nearly as well (issue 22; 2850 wrong labels from the
    frame a malleolus came back from a dropout, before). No label is wrong, and 99.5 % of the visible markers are
    labelled (a malleolus back from a dropout, off its place on the shank by more than its gate, waits up to 19
    frames: not among the trials above)."""
    support.shared_file(support.SCENARIO_TRIALS["cadop step descent"][0])
    _, labels = support.quality(trial="cadop step descent", render=False)
    assert labels.visible > 30000 and labels.reappeared > 50
    assert labels.wrong == 0, labels.swaps[:5]
    assert labels.labelled_rate >= 0.995


CAST = support.TEST_DATA / "markersets" / "cast-clusters.toml"
CAST_MEDIAL = ("Femur.Ep.Med.R", "Femur.Ep.Med.L", "Tibia.Mall.R", "Tibia.Mall.L")


@pytest.fixture(scope="module")
def cast_walk():
    """The simulated subject wearing the CAST-style set (OpenSim-style names, rhombic thigh plates; the medial
    markers off after the static trial): its subject calibrated standing, then 1.2 s of walking at 100 Hz."""
    world = SimWorld(SimSpec(markerset=str(CAST), remove_after_static=CAST_MEDIAL))
    ms = world.markerset
    worn = ~np.isin(ms.names, CAST_MEDIAL)
    standing = np.stack([world.markers_at(t) for t in np.linspace(0.0, 1.9, 20)])
    times = 2.0 + np.arange(120) / 100
    walking = np.stack([np.where(worn[:, None], world.markers_at(t), np.nan) for t in times])
    return world, calibrate(ms, standing), standing, times, walking


class FaultyTracker(Tracker):
    """A tracker whose assignment is made wrong in one frame, as a swap would make it: :attr:`fault`, when set, is
    given the assignment's labels (M,) to change in place, then cleared."""

    fault = None

    def _assign(self, markers):
        point = super()._assign(markers)
        if self.fault is not None:
            self.fault(point)
            self.fault = None
        return point


def track_with_faults(cast_walk, faults: dict, stray_mm: float) -> tuple[list, SwapCounts]:
    """Track the CAST walk (Calc.L hidden in frame 90) with ``faults`` {frame: (fault (``FaultyTracker.fault``), how
    it ends)} and a stray reflection ``stray_mm`` in front of R.Shank.Front in frame 70 and of Calc.L in frame 90
    (each frame's points shuffled and given their noise alike whatever the faults and strays). After each frame
    it checks that every label is right; that the swap counters changed as ``faults`` says (how it ends:
    "corrected" or "dropped"; a fault of None: the strays alone make the swap), and not in the other frames; that
    only a correction's labels are ``corrected``; and that every marker seen is labelled unless a label was dropped.
    Returns per frame the segment poses' errors against the truth ((S,) mm, (S,) degrees), and the counters."""
    world, subject, standing, times, walking = cast_walk
    ms = world.markerset
    t = FaultyTracker(ms, subject)
    t.start(standing[-1])
    model = SegmentModel(ms, subject)
    errors = []
    for frame, positions in enumerate(walking):
        rng = np.random.default_rng((7, frame))
        positions = positions.copy()
        positions[ms.index("Calc.L")] = np.nan if frame == 90 else positions[ms.index("Calc.L")]
        near = {70: "R.Shank.Front", 90: "Calc.L"}.get(frame)
        extra = (
            np.zeros((0, 3))
            if near is None
            else world.markers_at(times[frame])[[ms.index(near)]] + [0.0, stray_mm, 0.0]
        )
        markers, who = points(positions, rng, extra)
        before = dataclasses.replace(t.swaps)
        fault, outcome = faults.get(frame, (None, None))
        t.fault = None if fault is None else functools.partial(fault, ms, who)
        result = t.process(markers)
        labelled = result.point >= 0
        np.testing.assert_array_equal(who[result.point[labelled]], np.flatnonzero(labelled))  # no wrong label
        counted = dataclasses.astuple(t.swaps)
        counted = tuple(a - b for a, b in zip(counted, dataclasses.astuple(before)))
        assert counted == ((0, 0, 0) if outcome is None else (1, outcome == "corrected", outcome == "dropped")), frame
        if outcome != "dropped":
            assert labelled.sum() == np.isfinite(positions[:, 0]).sum(), frame
        assert (result.source == "corrected").any() == (outcome == "corrected"), frame
        truth = ms.build(world.markers_at(times[frame])[None])
        fits = model.process(result.positions_mm[None]).segments
        errors.append(
            (
                np.array([np.linalg.norm(fit.pose.O[0] - truth[name].O[0]) for name, fit in fits.items()]),
                np.array(
                    [
                        np.degrees(np.arccos(np.clip((np.trace(fit.pose.R[0] @ truth[name].R[0].T) - 1) / 2, -1, 1)))
                        for name, fit in fits.items()
                    ]
                ),
            )
        )
    return errors, t.swaps


def exchanged(a: str, b: str):
    """A fault: labels ``a`` and ``b`` exchange their points."""

    def fault(ms, who, point):
        point[[ms.index(a), ms.index(b)]] = point[[ms.index(b), ms.index(a)]]

    return fault


def onto_stray(name: str):
    """A fault: label ``name`` takes the frame's stray point."""

    def fault(ms, who, point):
        point[ms.index(name)] = np.flatnonzero(who < 0)[0]

    return fault


def test_a_swap_that_appears_is_detected_corrected_or_dropped_and_counted(cast_walk):
    # In one frame each: two thigh-plate labels exchanged (a rhombus with the epicondyle in its plane of symmetry:
    # the exchange is its mirror image, which only the rigid fit tells, by 9 mm), a thigh and a shank label
    # exchanged across the knee, and a shank label moved onto a stray reflection 40 mm from its marker (beyond its
    # gate: only a fault puts it there); and with no fault, a stray 40 mm from the hidden heel (its skin moves, and
    # its gate is wide), which the heel's label takes. The first three are corrected in that frame, the heel's label
    # dropped; every label stays right, and every segment's pose as far from the truth as without the faults and
    # strays (within 0.01 mm and 0.01°; the heel's segment untracked in both). Without them (the strays 2 m away)
    # nothing is counted.
    clean, counts = track_with_faults(cast_walk, {}, 2000.0)
    assert counts == SwapCounts()
    assert np.nanmedian([e[0] for e in clean]) <= 2.0 and np.nanmedian([e[1] for e in clean]) <= 1.0
    faults = {
        30: (exchanged("R.Thigh.Front", "R.Thigh.Rear"), "corrected"),
        50: (exchanged("L.Thigh.Lower", "L.Shank.Upper"), "corrected"),
        70: (onto_stray("R.Shank.Front"), "corrected"),
        90: (None, "dropped"),
    }
    faulty, counts = track_with_faults(cast_walk, faults, 40.0)
    assert counts == SwapCounts(detected=4, corrected=3, dropped=1)
    for (mm, deg), (clean_mm, clean_deg) in zip(faulty, clean):
        finite = np.isfinite(clean_mm)
        np.testing.assert_array_equal(np.isfinite(mm), finite)
        assert (mm[finite] <= clean_mm[finite] + 0.01).all() and (deg[finite] <= clean_deg[finite] + 0.01).all()


def test_each_segments_confidence_is_the_share_of_its_tracking_markers_labelled_times_its_fit(cast_walk):
    world, subject, standing, times, walking = cast_walk
    ms = world.markerset
    t = Tracker(ms, subject)
    t.start(standing[-1])
    rng = np.random.default_rng(3)
    plate = list(subject.segments["r_thigh"].tracking)
    shank = list(subject.segments["l_shank"].markers_mm)
    for frame, positions in enumerate(walking[:40]):
        positions = positions.copy()
        if frame >= 30:
            positions[ms.index(plate[0])] = np.nan  # one of the thigh's tracking markers hidden
            positions[[ms.index(m) for m in shank]] = np.nan  # the whole shank hidden
        result = t.process(points(positions, rng)[0])
        confidence = dict(zip(result.segments, result.confidence))
        assert result.segments == tuple(subject.segments) and all(0.0 <= c <= 1.0 for c in confidence.values())
        if frame == 29:
            seen = confidence
    f = (len(plate) - 1) / len(plate)
    assert min(seen.values()) > 0.8, seen  # every marker seen, fitting within 2 mm
    assert confidence["l_shank"] == 0.0 and 0.6 * f < confidence["r_thigh"] <= f
    assert abs(confidence["pelvis"] - seen["pelvis"]) < 0.2
