"""Marker set files: the bundled sets load, and bad ones are rejected with the key and the reason."""

import re
from pathlib import Path

import numpy as np
import pytest

from mocapd.daemon.core.config import LabellingConfig, TrackingConfig
from mocapd.daemon.core.errors import ConfigError
from mocapd.daemon.io.trials import Trial
from mocapd.daemon.stages.identify import acquire
from mocapd.daemon.stages.model.markerset import CONFUSABLE_MM, bundled_markersets, load_markerset, loads_markerset

SEGMENTS = ("pelvis", "r_thigh", "l_thigh", "r_shank", "l_shank", "r_foot", "l_foot")
JOINTS = ("r_hip", "l_hip", "r_knee", "l_knee", "r_ankle", "l_ankle")


def test_bundled_sets_have_the_documented_segments_and_joints():
    assert bundled_markersets() == ["bmc-cortex", "lower-extremity"]
    for name in bundled_markersets():
        ms = load_markerset(name)
        assert ms.name == name
        assert tuple(ms.segments) == SEGMENTS and tuple(ms.joints) == JOINTS


def test_seed_set_has_table_2_1_the_medial_malleoli_and_clusters():
    ms = load_markerset("lower-extremity")
    for side in "RL":
        for m in ("ASIS", "PSIS", "LK", "MK", "LA", "MA", "MT1", "MT5", "HEEL", "TOE"):
            assert side + m in ms.markers
        assert ms.segments[f"{side.lower()}_thigh"].tracking == tuple(f"{side}TH{i}" for i in range(1, 5))
        assert ms.segments[f"{side.lower()}_shank"].tracking == tuple(f"{side}SK{i}" for i in range(1, 5))
    assert ms.lab_axes == ("X", "Y", "Z")


def test_cortex_set_tracks_as_the_issue_says_and_carries_the_reflection():
    ms = load_markerset("bmc-cortex")
    assert ms.segments["r_thigh"].tracking == ("RGTR", "RLK", "RMK")
    assert ms.segments["l_shank"].tracking == ("LHF", "LTT", "LLA", "LMA")
    assert ms.segments["r_foot"].tracking == ("RHEEL", "RMT1", "RMT5")
    assert np.linalg.det(ms.axes) == pytest.approx(-1.0)


def test_match_uses_aliases_and_ignores_vicon_subject_prefixes():
    ms = load_markerset("lower-extremity")
    where = ms.match(["A22:RASI", "A22:LASI", "junk", "RTH1", "LKNE"])
    assert where == {"RASIS": 0, "LASIS": 1, "RTH1": 3, "LLK": 4}
    trial = Trial(("RASI", "LKNE"), np.arange(12.0).reshape(2, 2, 3), 100.0)
    pos = ms.positions(trial)
    assert pos.shape == (2, len(ms.names), 3)
    np.testing.assert_array_equal(pos[1, ms.index("LLK")], [9.0, 10.0, 11.0])
    assert np.isnan(pos[:, ms.index("RMK")]).all()
    with pytest.raises(ConfigError, match="matches none of the markers"):
        ms.positions(Trial(("foo",), np.zeros((1, 1, 3)), 100.0))


GOOD = """
name = "mini"
[markers]
A = {}
B = {}
C = { aliases = ["CC"] }
D = {}
[segments.pelvis]
builder = "pelvis"
landmarks = { right_asis = "A", left_asis = "B", right_psis = "C", left_psis = "D" }
tracking = ["A", "B", "C", "D"]
[joints]
"""


def bad(old, new):
    assert old in GOOD
    return GOOD.replace(old, new)


def test_a_minimal_set_loads():
    assert loads_markerset(GOOD, source="mini.toml").names == ("A", "B", "C", "D")


@pytest.mark.parametrize(
    "text, message",
    [
        (
            bad('tracking = ["A", "B", "C", "D"]', 'tracking = ["A", "B", "X"]'),
            "mini.toml: segments.pelvis.tracking: unknown marker 'X'",
        ),
        (bad('right_psis = "C"', 'right_psis = "Q"'), "mini.toml: segments.pelvis.landmarks: unknown marker 'Q'"),
        (
            bad('tracking = ["A", "B", "C", "D"]', 'tracking = ["A", "B", "B"]'),
            "mini.toml: segments.pelvis.tracking: a segment needs at least three distinct tracking markers, got 2",
        ),
        (bad(', left_psis = "D" }', " }"), "segments.pelvis.landmarks: the pelvis builder needs exactly the roles"),
        (bad('builder = "pelvis"', 'builder = "pelvis"\nside = "left"'), "segments.pelvis.side: a pelvis has no side"),
        (bad('builder = "pelvis"', 'builder = "arm"'), "segments.pelvis.builder: expected one of 'pelvis'"),
        (bad("D = {}", 'D = { aliases = ["CC"] }'), "markers.D: name or alias 'CC' is also used by marker 'C'"),
        (
            bad("[joints]", '[joints]\nhip = { proximal = "pelvis", distal = "thigh" }'),
            "joints.hip.distal: unknown segment 'thigh'",
        ),
        (
            bad("[joints]", '[joints]\nhip = { proximal = "pelvis", distal = "pelvis" }'),
            "joints.hip.distal: a pelvis cannot be the distal segment of a joint",
        ),
        (bad('name = "mini"', 'name = "mini"\nlab_axes = ["X", "X", "Z"]'), "lab_axes: axis map"),
        (bad("A = {}", "A = { position_mm = [0.0, 0.0, 0.0] }\nE = 1"), "markers.E: expected a table"),
    ],
)
def test_bad_sets_are_rejected_with_the_key_and_reason(text, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        loads_markerset(text, source="mini.toml")


def test_collinear_nominal_cluster_is_rejected():
    text = GOOD.replace("A = {}", "A = { position_mm = [0.0, 0.0, 0.0] }")
    text = text.replace("B = {}", "B = { position_mm = [10.0, 10.0, 0.5] }")
    text = text.replace('C = { aliases = ["CC"] }', "C = { position_mm = [20.0, 20.0, 0.0] }")
    text = text.replace("D = {}", "D = { position_mm = [30.0, 30.0, 0.5] }")
    with pytest.raises(ConfigError, match=r"segments.pelvis.tracking: the tracking markers A, B, C, D are collinear"):
        loads_markerset(text, source="mini.toml")
    spread = text.replace("D = { position_mm = [30.0, 30.0, 0.5] }", "D = { position_mm = [30.0, 0.0, 0.0] }")
    assert loads_markerset(spread, source="mini.toml").markers["D"].position_mm == (30.0, 0.0, 0.0)


def test_unknown_bundled_name_lists_the_bundled_ones():
    with pytest.raises(ConfigError, match="bundled ones are bmc-cortex, lower-extremity"):
        load_markerset("nonexistent")


CAST = Path(__file__).parents[1] / "data" / "markersets" / "cast-clusters.toml"
THIGH_LIKE_SHANK = {  # the right thigh's rhombic plate, moved: the same geometry in another order
    f'"R.Shank.{m}" = {{ position_mm = [{old}] }}': f'"R.Shank.{m}" = {{ position_mm = [{new}] }}'
    for m, old, new in (
        ("Upper", "65.0, 30.0, -110.0", "70.0, 0.0, -100.0"),
        ("Rear", "72.0, -38.0, -150.0", "70.0, 45.0, -160.0"),
        ("Front", "62.0, 22.0, -205.0", "70.0, -45.0, -160.0"),
        ("Lower", "68.0, -25.0, -240.0", "70.0, 0.0, -220.0"),
    )
}


def cast_with(changes: dict[str, str]) -> str:
    text = CAST.read_text(encoding="utf-8")
    for old, new in changes.items():
        assert old in text
        text = text.replace(old, new)
    return text


@pytest.mark.parametrize(
    "name",
    [
        *bundled_markersets(),
        *(
            str(p)
            for p in sorted((Path(__file__).parents[1] / "data").glob("*/*.toml"))
            if "[segments." in p.read_text(encoding="utf-8")
        ),
    ],
)
def test_every_bundled_and_test_set_loads(name):
    """Their left and right plates are mirror images (cast-clusters: the same rhombus), told apart by the pelvis;
    lower-extremity's thigh and shank plates differ by 10.7 mm in a distance, beyond the tolerance."""
    assert load_markerset(name).segments


def test_the_tolerance_is_the_tightest_the_identification_holds_a_cluster_to():
    assert CONFUSABLE_MM == min(LabellingConfig().cluster_mm, TrackingConfig().rigid_mm) == 8.0
    assert CONFUSABLE_MM <= acquire.TOL_MM


def test_two_segments_of_the_same_geometry_are_refused_naming_them_and_their_markers():
    with pytest.raises(ConfigError) as err:
        loads_markerset(cast_with(THIGH_LIKE_SHANK), source="lab.toml")
    message = str(err.value)
    assert message.startswith(
        "lab.toml: segments.r_thigh.tracking: the r_thigh and r_shank segments cannot be told apart"
    )
    assert "within 8 mm" in message and "move or add a marker" in message
    pairs = re.findall(r"(R\.Thigh\.\w+) ~ (R\.Shank\.\w+)", message)
    assert sorted(a for a, _ in pairs) == ["R.Thigh.Front", "R.Thigh.Lower", "R.Thigh.Rear", "R.Thigh.Upper"]
    assert sorted(b for _, b in pairs) == ["R.Shank.Front", "R.Shank.Lower", "R.Shank.Rear", "R.Shank.Upper"]


def test_a_distance_beyond_the_tolerance_tells_two_segments_apart():
    apart = dict(THIGH_LIKE_SHANK)
    key = '"R.Shank.Lower" = { position_mm = [68.0, -25.0, -240.0] }'
    apart[key] = apart[key].replace("-220.0", "-232.0")  # its diagonal 12 mm longer than the thigh's
    assert loads_markerset(cast_with(apart), source="lab.toml").segments["r_shank"]


def test_a_segment_with_fewer_than_three_tracking_markers_is_refused_naming_them():
    with pytest.raises(
        ConfigError,
        match=re.escape(
            "mini.toml: segments.pelvis.tracking: a segment needs at least three distinct tracking markers, got 2 "
            "(A, B): a rigid fit of fewer cannot fix the pelvis segment's pose; list three or more"
        ),
    ):
        loads_markerset(bad('tracking = ["A", "B", "C", "D"]', 'tracking = ["A", "B", "A"]'), source="mini.toml")
