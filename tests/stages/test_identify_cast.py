"""No silent swaps (issue 22): a lab's own CAST-style marker set (tests/data/markersets/cast-clusters.toml: ISB
landmarks and 4-marker thigh and shank clusters, names unrelated to Plug-in Gait), worn by the simulator's subject.
Its thigh plates are rhombi that fit their points either way round; the static labeller must tell their markers
apart by the body around them, or report them in doubt and leave them unlabelled — never swap them silently."""

from __future__ import annotations

import dataclasses
import tomllib

import numpy as np
import pytest
import reconstruct_support as support

from mocapd.daemon.core.errors import CalibrationError
from mocapd.daemon.stages.identify.labelling import StaticLabeller
from mocapd.daemon.stages.identify.pipeline import MarkerPipeline
from mocapd.daemon.stages.model.geometry import rigid_matches
from mocapd.daemon.stages.model.markerset import MarkerSet, load_markerset, loads_markerset
from mocapd.sim.world import SimSpec, SimWorld

CAST = support.TEST_DATA / "markersets" / "cast-clusters.toml"
MEDIAL = ("Femur.Ep.Med.R", "Femur.Ep.Med.L", "Tibia.Mall.R", "Tibia.Mall.L")
"""Taken off after the static trial, as labs do."""


def without_aliases(ms: MarkerSet) -> MarkerSet:
    """The set as the labeller sees it with no help from names: the aliases (the Cortex names the simulator copies
    the landmarks from) taken away."""
    return dataclasses.replace(ms, markers={n: dataclasses.replace(d, aliases=()) for n, d in ms.markers.items()})


def standing(path=CAST) -> tuple[MarkerSet, np.ndarray]:
    world = SimWorld(SimSpec(markerset=str(path), remove_after_static=MEDIAL))
    return world.markerset, world.markers_at(0.0)


def turned(points: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The points shuffled, turned to a random heading, moved and given 0.2 mm of noise; and where each marker went."""
    h = rng.uniform(-np.pi, np.pi)
    turn = np.array([[np.cos(h), -np.sin(h), 0.0], [np.sin(h), np.cos(h), 0.0], [0.0, 0.0, 1.0]])
    order = rng.permutation(len(points))
    moved = points[order] @ turn.T + np.append(rng.uniform(-800, 800, 2), 0.0) + rng.normal(0, 0.2, points.shape)
    return moved, np.argsort(order)


def test_a_rhombic_plate_fits_its_points_four_ways_and_an_irregular_one_way():
    ms = load_markerset(CAST)
    plate = lambda names: np.array([ms.markers[n].position_mm for n in names])  # noqa: E731
    thigh, shank = plate(ms.segments["r_thigh"].tracking), plate(ms.segments["r_shank"].tracking)
    rng = np.random.default_rng(3)
    assert len(rigid_matches(thigh, rng.permutation(thigh) + rng.normal(0, 0.3, thigh.shape), 8.0)) == 4
    matches = rigid_matches(shank, shank[::-1] + rng.normal(0, 0.3, shank.shape), 8.0)
    assert len(matches) == 1 and list(matches[0][0]) == [3, 2, 1, 0]


@pytest.mark.parametrize("seed", range(12))
def test_the_cast_set_is_labelled_in_any_heading_without_a_swap(seed):
    ms, pose = standing()
    points, truth = turned(pose, np.random.default_rng(seed))
    labels = StaticLabeller(without_aliases(ms)).process(points)
    found = labels.point >= 0
    np.testing.assert_array_equal(labels.point[found], truth[found])  # 0 swaps
    assert labels.unambiguous and found.all()  # the body tells the rhombi's markers apart: none in doubt


def test_a_plate_the_body_cannot_orient_is_in_doubt_and_left_unlabelled(tmp_path):
    """Front and rear only 24 mm apart on a rhombus: the plate fits either way and the body cannot tell, so they are
    in doubt and unlabelled, and the static calibration refuses the pose naming them; every other label is right."""
    text = CAST.read_text(encoding="utf-8").replace(
        '"R.Thigh.Front" = { position_mm = [85.0, 45.0,', '"R.Thigh.Front" = { position_mm = [85.0, 12.0,'
    )
    text = text.replace(
        '"R.Thigh.Rear" = { position_mm = [85.0, -45.0,', '"R.Thigh.Rear" = { position_mm = [85.0, -12.0,'
    )
    path = tmp_path / "narrow.toml"
    path.write_text(text, encoding="utf-8")
    ms, pose = standing(path)
    for seed in range(6):
        points, truth = turned(pose, np.random.default_rng(seed))
        labels = StaticLabeller(without_aliases(loads_markerset(text, source="narrow.toml"))).process(points)
        found = labels.point >= 0
        np.testing.assert_array_equal(labels.point[found], truth[found])
        assert {"R.Thigh.Front", "R.Thigh.Rear"} <= set(labels.in_doubt)
        assert not found[[ms.index("R.Thigh.Front"), ms.index("R.Thigh.Rear")]].any()
        assert "R.Thigh.Front" not in labels.missing  # in doubt, not "not found"
        with pytest.raises(CalibrationError, match="in doubt are .*R.Thigh.Front"):
            labels.check()


def test_a_rendered_static_trial_and_walk_with_the_cast_set_has_no_swap():
    """The simulator renders the subject in the CAST set to 8 cameras; the static trial is labelled from the set's
    geometry alone (no aliases), then 2 s of walking are tracked: every visible marker labelled right, none wrong."""
    session = support.Session(markerset=CAST, render=True, dropouts_per_s=0.3, remove_after_static=MEDIAL)
    pipeline = MarkerPipeline(session.calibration, without_aliases(session.markerset))
    pipeline.calibrate_static([f.centroids for f in session.static()])
    assert pipeline.static_labels.unambiguous and not pipeline.static_labels.missing
    static = support.LabelScore()
    for frame in session.static():
        static.add(pipeline.process(frame.centroids), frame)
    walk = support.LabelScore()
    for frame in session.walk(2.0):
        walk.add(pipeline.process(frame.centroids), frame)
    assert static.wrong == 0 and walk.wrong == 0, walk.swaps[:5]
    assert walk.labelled_rate >= 0.99, walk.line()


def test_the_cast_example_of_docs_markersets_md_is_the_test_set():
    """docs/markersets.md shows the right leg of this set: the same markers, plates, landmarks and tracking."""
    ms = load_markerset(CAST)
    doc = (support.TEST_DATA.parent.parent / "docs" / "markersets.md").read_text(encoding="utf-8")
    example = tomllib.loads(doc.split("## A CAST/ISB-style set with clusters")[1].split("```toml")[1].split("```")[0])
    for name, marker in example["markers"].items():
        assert ms.markers[name].position_mm == (tuple(marker["position_mm"]) if "position_mm" in marker else None)
    for name, seg in example["segments"].items():
        assert tuple(seg["tracking"]) == ms.segments[name].tracking
        assert seg["landmarks"] == dict(ms.segments[name].landmarks)
