"""Without a subject file (issue 22, "two sources of geometry", the second;
:mod:`mocapd.daemon.stages.identify.template`): walking frames at any heading labelled from the marker set's template
with no wrong label, for the 40-marker set, a CAST-style set of dotted names and a c3d.org Plug-in Gait subject of other
proportions; a subject walking in with no subject file labelled from the template, calibrated from its own walking, then
labelled as with a subject file, with the calibrated geometry within skin motion of the static trial's; a marker set the
template cannot place refused with the markers named.

``.venv/bin/python -m pytest -s tests/stages/test_identify_template.py`` prints the figures of
docs/reconstruction.md ("Without a subject file: the template")."""

from __future__ import annotations

import functools
import logging
import tempfile
from pathlib import Path

import numpy as np
import pytest
import reconstruct_support as support
from test_acquire import IN_VIEW, turned

from mocapd.daemon.core.errors import ConfigError
from mocapd.daemon.stages.identify.background import Ask
from mocapd.daemon.stages.identify.pipeline import MarkerPipeline
from mocapd.daemon.stages.identify.template import TemplateIdentifiers, needed
from mocapd.daemon.stages.model.markerset import load_markerset, loads_markerset, markerset_text
from mocapd.daemon.stages.model.subject import calibrate
from mocapd.sim.world import SimSpec, SimWorld

CAST = support.TEST_DATA / "markersets" / "cast-clusters.toml"
MEDIAL = {
    "40": ("RMK", "LMK", "RMA", "LMA"),
    "cast": ("Femur.Ep.Med.R", "Femur.Ep.Med.L", "Tibia.Mall.R", "Tibia.Mall.L"),
}
SETS = {"40": support.MARKERSET_40, "cast": CAST}
LABELLED = 0.9
"""Template identification of one walking frame labels at least this fraction of the markers seen by 2+ cameras:
measured 0.99 for the 40-marker set and 0.95 for the CAST set (its rhombic thigh plates fit either way round, and a
plate whose body does not decide stays unlabelled) over these frames, 0.91 for the c3d.org sample03 subject; below
that, the subject's markers would be found in doubt often enough that walking in would wait for a lucky frame."""
NOISE_MM = 2.0
"""How far two calibrations of the same rigid geometry may differ by reconstruction noise alone (0.05 px of noise
per centroid, averaged over 20 and 50 frames, on lever arms of up to 0.4 m)."""
GOAL = 0.995
"""Issue 22's goal: visible markers labelled after acquisition."""


def identify_walking(world: SimWorld, seed: int = 5) -> tuple[int, int, int]:
    """Template identification of 30 walking frames, each turned to a random heading and moved (test_acquire's
    ``turned``): (markers labelled, markers seen by 2+ cameras, wrong labels)."""
    identifiers = TemplateIdentifiers(world.markerset)
    rng = np.random.default_rng(seed)
    labelled = seen = wrong = 0
    for t in np.linspace(world.spec.static_s + 1.0, world.spec.static_s + 7.0, 30):
        truth = world.truth(t)
        points, where = turned(np.where((truth.visible.sum(axis=0) >= 2)[:, None], truth.markers_mm, np.nan), rng)
        identifiers.ask(Ask(t, points))
        found = identifiers.answer().found
        ok = found.point >= 0
        labelled, seen = labelled + int(ok.sum()), seen + int((where >= 0).sum())
        wrong += int((found.point[ok] != where[ok]).sum())
    return labelled, seen, wrong


@pytest.mark.parametrize("key", sorted(SETS))
def test_walking_frames_at_any_heading_are_labelled_from_the_template_without_a_wrong_label(key):
    world = SimWorld(SimSpec(markerset=str(SETS[key]), remove_after_static=MEDIAL[key]))
    labelled, seen, wrong = identify_walking(world)
    print(
        f"\n{key}: template identification labelled {labelled} of {seen} ({100 * labelled / seen:.1f} %), wrong {wrong}"
    )
    assert wrong == 0
    assert labelled / seen >= LABELLED


def test_a_subject_of_other_proportions_is_labelled_from_the_template_without_a_wrong_label():
    """The c3d.org sample03 gait (another adult, Plug-in Gait markers made into the landmarks of the 40-marker set's
    segments by reconstruct_support.pig_trial), worn as the lower-extremity set."""
    support.shared_file(support.TRIALS["c3d.org sample03"][0])
    with tempfile.TemporaryDirectory() as folder:
        world = support.session_for("c3d.org sample03", Path(folder), render=False).world
        labelled, seen, wrong = identify_walking(world)
    print(
        f"\nc3d.org sample03: template identification labelled {labelled} of {seen} "
        f"({100 * labelled / seen:.1f} %), wrong {wrong}"
    )
    assert wrong == 0
    assert labelled / seen >= LABELLED


class Messages(logging.Handler):
    def __init__(self):
        super().__init__(logging.INFO)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


@functools.lru_cache(maxsize=None)
def walk_in(key: str) -> dict:
    """A subject walking in from 3 m outside the volume, no standing start, no subject file, wearing every marker of
    the set (the medial ones too, as for a static trial: the segment model needs them), to a pipeline with
    template identification (projected frames, 8 cameras, 100 Hz, 0.3/s hand-over-marker dropouts per marker); and
    the same subject's static trial calibrated as a lab would (20 frames). The labels' scores before and after the
    self-calibration, and the figures of docs/reconstruction.md."""
    path = SETS[key]
    static = support.Session(markerset=path, render=False, remove_after_static=())
    truth = MarkerPipeline(static.calibration, static.markerset).calibrate_static(
        [f.centroids for f in static.static()]
    )
    session = support.Session(
        markerset=path, render=False, walk_in_mm=3000.0, dropouts_per_s=0.3, remove_after_static=()
    )
    pipeline = MarkerPipeline(session.calibration, session.markerset, template=True)
    messages, log = Messages(), logging.getLogger("mocapd.daemon.stages.identify.template")
    level = log.level
    log.addHandler(messages)
    log.setLevel(logging.INFO)
    before, after = support.LabelScore(), support.LabelScore()
    first = in_view = None
    template_sources = set()
    try:
        for k, frame in enumerate(session.walk(4.0, start_s=0.0)):
            result = pipeline.process(frame.centroids)
            first = k if first is None and (result.point >= 0).any() else first
            if in_view is None and (frame.visible.sum(axis=0) >= 3).mean() >= IN_VIEW:
                in_view = k
            (after if pipeline.template.source == "self-calibrated" else before).add(result, frame)
            if pipeline.template.source != "self-calibrated":
                template_sources |= set(result.source[result.point >= 0].tolist())
    finally:
        log.removeHandler(messages)
        log.setLevel(level)
    figures = {
        "pipeline": pipeline,
        "truth": truth,
        "before": before,
        "after": after,
        "first": first,
        "messages": messages.lines,
        "world": session.world,
        "template_sources": template_sources,
    }
    print(
        f"\n{key}: in view (test_acquire's IN_VIEW) at frame {in_view}, first labels at frame {first}; "
        f"self-calibrated from frames {pipeline.template.frames} (counted from 1); before: {before.line()}; "
        f"after: {after.line()}"
    )
    return figures


def skin_motion_mm(world: SimWorld, subject) -> dict[str, dict[str, float]]:
    """Per segment and marker, how far the walk's true markers move in the segment's LCS from where the true
    standing pose has them (the BMC trial's landmarks move over the bone; the simulator's clusters do not): any
    average of walking frames is within that of the static calibration."""
    times = np.linspace(0.0, 4.0, 100)
    positions = np.stack([world.markers_at(t) for t in times])
    standing = calibrate(world.markerset, world.standing[None])
    poses = world.markerset.build(positions)
    out = {}
    for name, cal in subject.segments.items():
        markers = list(cal.markers_mm)
        local = poses[name].to_lcs(positions[:, [world.markerset.index(m) for m in markers]])  # (F, n, 3)
        rest = np.array([standing.segments[name].markers_mm[m] for m in markers])
        out[name] = dict(zip(markers, np.nanmax(np.linalg.norm(local - rest, axis=2), axis=0)))
    return out


@pytest.mark.parametrize("key", sorted(SETS))
def test_a_subject_walking_in_with_no_subject_file_is_labelled_from_the_template_and_calibrated(key):
    figures = walk_in(key)
    pipeline = figures["pipeline"]
    assert pipeline.template.source == "self-calibrated" and pipeline.subject is not None
    first, last = pipeline.template.frames
    assert last - first + 1 == pipeline.template.window_frames and pipeline.template.waiting_for == ()
    assert f"subject calibrated from frames {first}-{last} of the walk, template identification" in figures["messages"]
    assert pipeline.subject.static.startswith(f"self-calibrated from frames {first}-{last}")
    assert figures["before"].wrong == 0 and figures["before"].labelled > 0, figures["before"].swaps[:5]
    assert figures["template_sources"] == {"template"}  # the labels published before say where they came from


@pytest.mark.parametrize("key", sorted(SETS))
def test_after_self_calibration_the_visible_markers_are_labelled_as_the_goal_says_with_no_swap(key):
    after = walk_in(key)["after"]
    assert after.visible > 0 and after.wrong == 0, after.swaps[:5]
    assert after.labelled_rate >= GOAL, after.line()


@pytest.mark.parametrize("key", sorted(SETS))
def test_the_self_calibrated_geometry_is_the_static_trials_within_skin_motion(key):
    figures = walk_in(key)
    subject, truth = figures["pipeline"].subject, figures["truth"]
    bound = skin_motion_mm(figures["world"], subject)
    offs = []
    for name, cal in subject.segments.items():
        assert set(cal.markers_mm) == set(truth.segments[name].markers_mm), name
        for m, p in cal.markers_mm.items():
            off = float(np.linalg.norm(np.subtract(p, truth.segments[name].markers_mm[m])))
            offs.append(off)
            assert off <= bound[name][m] + NOISE_MM, (name, m, off, bound[name][m])
    print(
        f"\n{key}: self-calibrated vs static trial's marker coordinates: median {np.median(offs):.1f} mm, "
        f"max {max(offs):.1f} mm (skin motion from standing: up to "
        f"{max(b for segment in bound.values() for b in segment.values()):.1f} mm)"
    )


def test_a_marker_set_the_template_cannot_place_is_refused_naming_the_markers():
    text = markerset_text(CAST)
    for old, new in (
        ('"R.Thigh.Front" = { position_mm = [85.0, 45.0, -220.0] }', '"R.Thigh.Front" = {}'),
        ('"Calc.L" = { description = "Left calcaneus", aliases = ["LHEEL"] }', '"Calc.L" = {}'),
    ):
        assert old in text
        text = text.replace(old, new)
    markerset = loads_markerset(text, source="unplaced.toml")
    calibration = SimWorld(SimSpec()).calibration()
    assert MarkerPipeline(calibration, markerset).template is None  # (off by default: nothing asked of it)
    with pytest.raises(ConfigError, match=r"cannot place R\.Thigh\.Front, Calc\.L, which the segment model needs"):
        MarkerPipeline(calibration, markerset, template=True)
    assert {"R.Thigh.Front", "Calc.L"} <= set(needed(markerset)) and "Calc.L" in needed(load_markerset(CAST))


def test_a_static_trial_still_calibrates_a_pipeline_with_template_identification_on():
    session = support.Session(markerset=CAST, render=False, remove_after_static=MEDIAL["cast"])
    pipeline = MarkerPipeline(session.calibration, session.markerset, template=True)
    subject = pipeline.calibrate_static([f.centroids for f in session.static()])
    assert pipeline.template is None and pipeline.subject is subject and not subject.static.startswith("self")
    score = support.LabelScore()
    for frame in session.walk(0.5):
        score.add(pipeline.process(frame.centroids), frame)
    assert score.wrong == 0 and score.labelled_rate >= GOAL, score.line()
