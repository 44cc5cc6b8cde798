"""Names are data (issue 22): any marker name a TOML string can hold — OpenSim-style ``R.ASIS``, ``V.Sacral``,
``R.Thigh.Front``, names with spaces and hyphens, Vicon-style ``LASI`` — round-trips through the marker set file,
the subject file the daemon writes, a recording and its exports."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from record_support import centroids, frame_set, manifest, published

from mocapd.daemon.cli import main as cli
from mocapd.daemon.core import config
from mocapd.daemon.io.record.session import SessionWriter
from mocapd.daemon.io.trials import read_trial, write_trial
from mocapd.daemon.stages.identify.tracking import LabelledMarkers, sources
from mocapd.daemon.stages.model.markerset import MarkerDef, MarkerSet, load_markerset, loads_markerset
from mocapd.daemon.stages.model.subject import calibrate, dumps_subject, loads_subject
from mocapd.daemon.stages.reconstruct.correspond import Markers3D
from mocapd.daemon.wire import messages
from mocapd.sim.bundled import bundled_trial

ODD = {"RIC": "R Iliac-Crest", "LIC": "L.Iliac crest #2", "RMT2": "R.Toe'2\"", "LMT2": "Zeh.links.Ä"}
"""Beyond the OpenSim names: spaces, hyphens, quotes and a non-ASCII letter."""


def _renamed(ms: MarkerSet, rename: dict[str, str], name: str) -> MarkerSet:
    """``ms`` with its markers renamed (the old name kept as an alias, so that the trial's labels still match)."""
    new = lambda n: rename.get(n, n)  # noqa: E731
    markers = {
        new(n): MarkerDef(d.description, (n, *d.aliases) if new(n) != n else d.aliases, d.position_mm)
        for n, d in ms.markers.items()
    }
    segments = {
        s: dataclasses.replace(
            d,
            landmarks={r: new(m) for r, m in d.landmarks.items()},
            tracking=tuple(map(new, d.tracking)),
            markers=tuple(map(new, d.markers)),
        )
        for s, d in ms.segments.items()
    }
    return dataclasses.replace(ms, name=name, markers=markers, segments=segments)


def _opensim() -> MarkerSet:
    cortex = load_markerset("bmc-cortex")
    rename = {n: d.aliases[0] for n, d in cortex.markers.items()} | ODD  # R.ASIS, R.Knee.Medial...
    return _renamed(cortex, rename, "opensim-names")


def _vicon() -> MarkerSet:
    cortex = load_markerset("bmc-cortex")
    rename = {
        "RASIS": "RASI",
        "LASIS": "LASI",
        "RPSIS": "RPSI",
        "LPSIS": "LPSI",
        "RLK": "RKNE",
        "LLK": "LKNE",
        "RLA": "RANK",
        "LLA": "LANK",
        "RHEEL": "RHEE",
        "LHEEL": "LHEE",
        "RMT2": "RTOE",
        "LMT2": "LTOE",
    }
    return _renamed(cortex, rename, "vicon-names")


SETS = pytest.mark.parametrize("make", [_opensim, _vicon], ids=["opensim", "vicon"])


@SETS
def test_a_marker_set_written_as_toml_reads_back_with_the_same_names(make):
    ms = make()
    back = loads_markerset(config.dumps(ms), source="renamed.toml")
    assert back.names == ms.names
    assert back.segments == ms.segments and back.markers == ms.markers


def test_unquoted_dotted_marker_names_in_a_marker_set_file_are_one_name_each():
    """``[markers.R.ASIS]`` is a table in a table to TOML; a marker set reads it as the marker ``R.ASIS``, the same
    as ``[markers."R.ASIS"]``, and a marker may have markers below it (``R.Thigh`` and ``R.Thigh.Front``)."""
    text = """name = "dotted"
[markers.R.ASIS]
description = "right ASIS"
[markers.L.ASIS]
[markers."V.Sacral"]
[markers.R.Thigh]
description = "a thigh marker"
[markers.R.Thigh.Front]
position_mm = [10.0, 40.0, 0.0]
[markers.R.Thigh.Rear]
position_mm = [10.0, -40.0, 0.0]
[markers.R.Knee.Lat]
[markers.R.Knee.Med]
[segments.pelvis]
builder = "pelvis"
landmarks = { right_asis = "R.ASIS", left_asis = "L.ASIS", right_psis = "V.Sacral", left_psis = "V.Sacral" }
tracking = ["R.ASIS", "L.ASIS", "V.Sacral"]
[segments.r_thigh]
builder = "thigh"
side = "right"
landmarks = { lateral_epicondyle = "R.Knee.Lat", medial_epicondyle = "R.Knee.Med" }
tracking = ["R.Thigh", "R.Thigh.Front", "R.Thigh.Rear", "R.Knee.Lat"]
[joints]
r_hip = { proximal = "pelvis", distal = "r_thigh" }
"""
    ms = loads_markerset(text, source="dotted.toml")
    assert sorted(ms.names) == sorted(
        ("R.ASIS", "L.ASIS", "V.Sacral", "R.Thigh", "R.Thigh.Front", "R.Thigh.Rear", "R.Knee.Lat", "R.Knee.Med")
    )  # (grouped by TOML: R.* first)
    assert ms.markers["R.ASIS"].description == "right ASIS"
    assert ms.markers["R.Thigh"].description == "a thigh marker"
    assert ms.markers["R.Thigh.Front"].position_mm == (10.0, 40.0, 0.0)


@SETS
def test_the_subject_file_the_daemon_writes_reads_back(make):
    ms = make()
    trial = read_trial(bundled_trial("walk1"))
    subject = calibrate(ms, ms.positions(trial)[:10], static="walk1.trc, frames 1-10")
    text = dumps_subject(subject)
    back = loads_subject(text, ms, source="subject.toml")
    assert back.segments.keys() == subject.segments.keys()
    for seg, cal in subject.segments.items():
        assert back.segments[seg].tracking == cal.tracking
        assert back.segments[seg].markers_mm.keys() == cal.markers_mm.keys()
        np.testing.assert_allclose(
            [back.segments[seg].markers_mm[m] for m in cal.markers_mm],
            [cal.markers_mm[m] for m in cal.markers_mm],
            atol=6e-4,
        )
    if make is _opensim:
        assert '"R.ASIS" = [' in text and "V.Sacral" not in text
        assert "R.Knee.Medial" in back.segments["r_thigh"].markers_mm


def test_a_subject_file_with_bare_dotted_names_as_written_before_is_still_read():
    ms = _opensim()
    subject = calibrate(ms, ms.positions(read_trial(bundled_trial("walk1")))[:5])
    old = dumps_subject(subject).replace('"R.ASIS" =', "R.ASIS =").replace('"L.Knee.Medial" =', "L.Knee.Medial =")
    assert "\nR.ASIS = [" in old
    back = loads_subject(old, ms, source="old-subject.toml")
    assert back.segments["pelvis"].markers_mm.keys() == subject.segments["pelvis"].markers_mm.keys()


@SETS
@pytest.mark.parametrize("suffix", [".trc", ".c3d"])
def test_trial_files_keep_the_names(make, suffix, tmp_path):
    ms = make()
    trial = read_trial(bundled_trial("walk1")).frames(1, 5)
    renamed = dataclasses.replace(trial, labels=ms.names, markers=ms.positions(trial) @ ms.axes)
    write_trial(renamed, tmp_path / f"out{suffix}")
    assert read_trial(tmp_path / f"out{suffix}").labels == ms.names


@SETS
def test_a_recording_exports_the_names(make, tmp_path):
    ms = make()
    xyz = np.random.default_rng(22).uniform(-2000, 2000, (3, len(ms.names), 3))
    w = SessionWriter(tmp_path / "s", manifest(("cam0",)))
    n = len(ms.names)
    for k, frame in enumerate(xyz, start=10):
        fs = frame_set(k, (centroids("cam0", k),), ("cam0",))
        pose, _ = published(fs, seed=k)
        m3 = Markers3D(
            ("cam0",), frame, np.zeros((n, 1), int), np.full(n, 2), np.full(n, 0.1), np.full(n, 0.5), np.full(n, -1)
        )
        labelled = LabelledMarkers(
            ms.names, frame, np.arange(n), np.zeros(n, bool), np.arange(0), m3, sources(np.arange(n))
        )
        w.write_frame_set(fs, [pose, messages.markers(fs, labelled, t_publish_ns=fs.t_complete_ns)])
    w.close()
    for suffix in (".trc", ".c3d"):
        out = tmp_path / f"out{suffix}"
        assert cli.main(["export", str(tmp_path / "s"), f"--{suffix[1:]}", str(out)]) == 0
        assert read_trial(out).labels[:n] == ms.names
