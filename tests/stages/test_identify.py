"""Static auto-labelling from the marker set's geometry: standing subjects of the simulator in any heading and
place, with markers missing, for the bundled marker sets; markers in doubt reported; the atlas's names."""

from __future__ import annotations

import numpy as np
import pytest
import reconstruct_support as support

from mocapd.daemon.core.errors import CalibrationError
from mocapd.daemon.stages.identify import atlas
from mocapd.daemon.stages.identify.labelling import StaticLabeller
from mocapd.daemon.stages.model.markerset import load_markerset, loads_markerset
from mocapd.sim.world import SimSpec, SimWorld


def standing(markerset: str, trial: str = "walk1", trial_markerset: str = "bmc-cortex"):
    world = SimWorld(SimSpec(markerset=str(markerset), trial=trial, trial_markerset=trial_markerset))
    return world.markerset, world.markers_at(0.0)


def moved(points: np.ndarray, rng: np.random.Generator, heading: float) -> np.ndarray:
    """The standing pose turned by ``heading`` (rad) about the vertical, shifted in the volume, with 0.2 mm of
    noise."""
    c, s = np.cos(heading), np.sin(heading)
    turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    shift = np.append(rng.uniform(-800, 800, 2), 0.0)
    return points @ turn.T + shift + rng.normal(0.0, 0.2, points.shape)


@pytest.fixture(scope="module")
def forty():
    return standing(support.MARKERSET_40)


@pytest.mark.parametrize("seed", range(8))
def test_standing_subject_is_labelled_in_any_heading_with_markers_missing(forty, seed):
    """Every label is right, or in doubt (a marker missing can leave its neighbour ambiguous: with a first
    metatarsal marker gone, the second's could be either); with none missing, there is no doubt."""
    markerset, pose = forty
    rng = np.random.default_rng(seed)
    heading = rng.uniform(-np.pi, np.pi)
    keep = np.sort(rng.choice(len(pose), len(pose) - seed, replace=False))  # seed markers missing
    order = rng.permutation(keep)
    points = moved(pose[order], rng, heading)
    labels = StaticLabeller(markerset).process(points)
    truth = np.full(len(pose), -1)
    truth[order] = np.arange(len(order))
    doubt = np.isin(markerset.names, labels.in_doubt)
    np.testing.assert_array_equal(labels.point[~doubt], truth[~doubt])
    assert doubt.sum() <= 2 * seed and (seed > 0 or labels.unambiguous)
    assert set(labels.missing) <= {n for i, n in enumerate(markerset.names) if i not in keep or doubt[i]}
    assert abs((labels.heading_deg - np.degrees(heading) + 180) % 360 - 180) < 10
    found = labels.point >= 0
    np.testing.assert_array_equal(labels.positions(points)[found], points[labels.point[found]])
    assert np.isnan(labels.positions(points)[~found]).all()
    assert np.isfinite(labels.expected_mm).all()  # a prediction for the missing ones too


@pytest.mark.parametrize(
    "markerset, trial, read_with",
    [
        ("bmc-cortex", "walk1", "bmc-cortex"),
        ("lower-extremity", "walk1", "bmc-cortex"),
        (str(support.TEST_DATA / "reconstruct" / "bmc-cortex-20.toml"), "walk1", "bmc-cortex"),
    ],
)
def test_other_marker_sets_are_labelled(markerset, trial, read_with):
    ms, pose = standing(markerset, trial, read_with)
    rng = np.random.default_rng(1)
    order = rng.permutation(len(pose))
    labels = StaticLabeller(ms).process(moved(pose[order], rng, 0.3))
    np.testing.assert_array_equal(order[labels.point], np.arange(len(pose)))
    assert labels.unambiguous


def test_a_pose_that_cannot_be_told_apart_is_reported_with_the_markers_in_doubt(forty):
    markerset, pose = forty
    names = markerset.names
    points = pose.copy()
    hf, tt = names.index("RHF"), names.index("RTT")
    middle = 0.5 * (pose[hf] + pose[tt])
    points[hf], points[tt] = middle + [0.0, 0.0, 1.0], middle - [0.0, 0.0, 1.0]  # either could be either
    labels = StaticLabeller(markerset).process(points)
    assert {"RHF", "RTT"} <= set(labels.in_doubt)
    assert not {"LHF", "LTT", "RASIS", "RTH1"} & set(labels.in_doubt)
    with pytest.raises(CalibrationError, match="in doubt are .*RHF"):
        labels.check()


def test_markers_the_atlas_cannot_place_are_in_doubt_when_two_share_a_segment():
    text = (
        support.MARKERSET_40.read_text(encoding="utf-8")
        .replace(
            'RIC = { description = "Right iliac crest" }',
            'RIC = { description = "Right iliac crest" }\n'
            'RX1 = { description = "a lab marker" }\nRX2 = { description = "another" }',
        )
        .replace('markers = ["RIC", "LIC"]', 'markers = ["RIC", "LIC", "RX1", "RX2"]')
    )
    markerset = loads_markerset(text, source="test")
    places, sigma = atlas.template(markerset)
    unplaced = [n for n, p in zip(markerset.names, places) if not np.isfinite(p).all()]
    assert unplaced == ["RX1", "RX2"]
    _, pose = standing(support.MARKERSET_40)
    rx = pose[markerset.names.index("RIC")] + np.array([[0.0, -60.0, 0.0], [0.0, -90.0, 10.0]])
    pose = np.insert(pose, [markerset.names.index("RX1")] * 2, rx, axis=0)
    labels = StaticLabeller(markerset).process(pose)
    assert {"RX1", "RX2"} <= set(labels.in_doubt)


def test_the_atlas_knows_the_usual_names():
    pig = loads_markerset(
        """
name = "pig"
[markers]
RASI = {}
LASI = {}
SACR = {}
RKNE = {}
RTHI = {}
LKNE = {}
RANK = {}
RHEE = {}
RTOE = {}
RTIB = {}
[segments.pelvis]
builder = "pelvis"
landmarks = { right_asis = "RASI", left_asis = "LASI", right_psis = "SACR", left_psis = "SACR" }
tracking = ["RASI", "LASI", "SACR"]
[joints]
""",
        source="pig",
    )
    places, sigma = atlas.template(pig)
    at = dict(zip(pig.names, places))
    assert np.isfinite(places).all()
    np.testing.assert_allclose(at["RKNE"], atlas.landmark_mm("LK", "right"))
    np.testing.assert_allclose(at["LKNE"], atlas.landmark_mm("LK", "left"))
    np.testing.assert_allclose(at["RANK"], atlas.landmark_mm("LA", "right"))
    np.testing.assert_allclose(at["RTOE"], atlas.landmark_mm("MT2", "right"))
    assert at["RTHI"][0] > 0 and at["SACR"][0] == 0 and at["RTIB"][2] < at["RKNE"][2]
    assert sigma[pig.index("RTHI")] > sigma[pig.index("RASI")]


def test_too_few_points():
    with pytest.raises(CalibrationError, match="too few"):
        StaticLabeller(load_markerset("lower-extremity")).process(np.zeros((2, 3)))


def test_each_attempt_is_logged_at_debug_level_only(forty, caplog):
    """A daemon waiting for a standing pose tries every few frame sets: the runtime says once that it is trying
    (and that further attempts go to the debug log); the labeller's own line for each attempt is at debug level."""
    markerset, points = forty
    labeller = StaticLabeller(markerset)
    caplog.set_level("DEBUG", logger="mocapd.daemon.stages.identify.labelling")
    caplog.clear()
    for seed in range(3):
        labeller.process(moved(points, np.random.default_rng(seed), 0.3 * seed))
    attempts = [r for r in caplog.records if "markers found" in r.getMessage()]
    assert len(attempts) == 3 and {r.levelname for r in attempts} == {"DEBUG"}
