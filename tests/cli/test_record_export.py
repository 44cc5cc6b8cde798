"""``mocapd export``: the recorded pose and markers messages to C3D (read back by ezc3d and by the ``c3d``
package to the same numbers), TRC (read back by OpenSim and by ``read_trial``, gaps and all) and CSV, with the
frame rate and the first frame; a session with no labelled marker is an error."""

from __future__ import annotations

import csv

import c3d
import ezc3d
import numpy as np
import opensim
import pytest
from message_support import MARKERSET
from record_support import centroids, frame_set, manifest, published

from mocapd.daemon.cli import main as cli
from mocapd.daemon.cli.export import AXIS_MM, csv_columns, read_results
from mocapd.daemon.io.record.session import SessionReader, SessionWriter
from mocapd.daemon.io.trials import read_trial
from mocapd.daemon.stages.identify.tracking import LabelledMarkers, sources
from mocapd.daemon.stages.reconstruct.correspond import Markers3D
from mocapd.daemon.wire import messages

FIRST, LAST, SKIPPED = 40, 49, 44
"""The recorded frame sets are 40 to 49 but for 44, whose record was dropped."""


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    path = tmp_path_factory.mktemp("export") / "s"
    w = SessionWriter(path, manifest(("cam0",)))
    for k in range(FIRST, LAST + 1):
        fs = frame_set(k, (centroids("cam0", k),), ("cam0",))
        if k != SKIPPED:
            w.write_frame_set(fs, published(fs, seed=k))
    w.close()
    return path


def _labelled(positions_mm: np.ndarray, unlabelled_mm: np.ndarray) -> LabelledMarkers:
    """The marker set's markers at ``positions_mm`` (M, 3), NaN where unseen, and unlabelled points (U, 3) mm."""
    seen = ~np.isnan(positions_mm).any(axis=1)
    points = np.concatenate([positions_mm[seen], unlabelled_mm])
    n = len(points)
    point = np.full(len(seen), -1)
    point[seen] = np.arange(seen.sum())
    m3 = Markers3D(
        ("cam0",), points, np.zeros((n, 1), int), np.full(n, 2), np.full(n, 0.1), np.full(n, 0.5), np.full(n, -1)
    )
    return LabelledMarkers(
        MARKERSET.names, positions_mm, point, np.zeros(len(seen), bool), np.arange(seen.sum(), n), m3, sources(point)
    )


def _record(path, positions_mm: np.ndarray, unlabelled_mm: np.ndarray = np.empty((0, 3))):
    """A session of frame sets FIRST, FIRST + 1, ... whose markers messages label ``positions_mm`` (F, M, 3) mm."""
    w = SessionWriter(path, manifest(("cam0",)))
    for k, xyz in enumerate(positions_mm, start=FIRST):
        fs = frame_set(k, (centroids("cam0", k),), ("cam0",))
        pose, _ = published(fs, seed=k)
        markers = messages.markers(fs, _labelled(xyz, unlabelled_mm), t_publish_ns=fs.t_complete_ns)
        w.write_frame_set(fs, [pose, markers])
    w.close()
    return path


def test_results_hold_every_frame_with_gaps_as_nan(session):
    r = read_results(SessionReader(session))
    assert list(r.frames) == list(range(FIRST, LAST + 1)) and r.first_frame == FIRST + 1 and r.recorded == 9
    assert r.rate_hz == 100.0 and r.marker_names == MARKERSET.names and set(r.segments) == set(MARKERSET.segments)
    row = SKIPPED - FIRST
    assert np.isnan(r.markers_mm[row]).all() and np.isnan(r.angles_deg[row]).all() and not r.tracked[row].any()
    assert np.array_equal(r.markers_mm[0, :2], [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    assert np.isnan(r.markers_mm[:, 2:]).all()  # never seen
    foot = r.segments.index("l_foot")  # untracked in every message
    assert not r.tracked[:, foot].any() and r.tracked[0, r.segments.index("pelvis")]
    np.testing.assert_allclose(np.einsum("fsij,fskj->fsik", r.R[0:1], r.R[0:1])[0, 0], np.eye(3), atol=1e-12)


@pytest.mark.filterwarnings("ignore:No analog data found:UserWarning")
def test_the_c3d_reads_back_the_same_in_ezc3d_and_the_c3d_package(session, tmp_path):
    out = tmp_path / "out.c3d"
    assert cli.main(["export", str(session), "--c3d", str(out)]) == 0
    r = read_results(SessionReader(session))
    seg_labels = [f"{s}_{p}" for s in r.segments for p in "OXYZ"]
    angle_labels = [f"{j}_angles" for j in r.joints]
    labels = [*r.marker_names, *seg_labels, *angle_labels]
    O = r.origin_mm
    expected = np.concatenate(
        [
            r.markers_mm,
            np.concatenate([O[:, :, None], O[:, :, None] + AXIS_MM * r.R], 2).reshape(10, -1, 3),
            r.angles_deg,
        ],
        axis=1,
    )  # (F, P, 3)

    e = ezc3d.c3d(str(out))
    point = e["parameters"]["POINT"]
    assert [s.strip() for s in point["LABELS"]["value"]] == labels
    assert [s.strip() for s in point["ANGLES"]["value"]] == angle_labels
    assert float(point["RATE"]["value"][0]) == 100.0
    assert e["header"]["points"]["first_frame"] + 1 == FIRST + 1
    xyz = e["data"]["points"][:3].transpose(2, 1, 0)
    gaps = e["data"]["meta_points"]["residuals"][0].T < 0
    assert np.array_equal(gaps, np.isnan(expected).any(axis=2))
    np.testing.assert_allclose(xyz[~gaps], expected[~gaps], rtol=1e-6, atol=1e-4)  # float32 in the file

    with open(out, "rb") as f:
        reader = c3d.Reader(f)
        assert [s.strip() for s in reader.point_labels] == labels
        assert reader.point_rate == 100.0 and reader.first_frame == FIRST + 1
        frames = list(reader.read_frames())
    assert [n for n, _, _ in frames] == list(range(FIRST + 1, LAST + 2))
    points = np.stack([p for _, p, _ in frames])  # (F, P, 5)
    assert np.array_equal(points[:, :, 3] < 0, gaps)
    assert np.array_equal(points[:, :, :3][~gaps], xyz[~gaps])  # the same numbers


def test_the_trc_reads_back_the_same_in_opensim_and_read_trial_gaps_and_all(tmp_path):
    xyz = np.random.default_rng(21).uniform(-2000, 2000, (6, len(MARKERSET.names), 3))
    xyz[1, -1] = np.nan  # a row ending in a gap: OpenSim refused it when gaps were empty fields
    xyz[2, 0] = np.nan  # one starting with a gap
    xyz[3, [0, 5, -1]] = np.nan
    xyz[4] = np.nan  # recorded, nothing seen
    out = tmp_path / "out.trc"
    assert cli.main(["export", str(_record(tmp_path / "s", xyz)), "--trc", str(out)]) == 0
    table = opensim.TimeSeriesTableVec3(str(out))
    flat = table.flatten()  # held: the matrix below is a view into it
    fields = [f for line in out.read_text().splitlines()[6:] for f in line.split("\t")[2:]]
    assert len(fields) == xyz.size
    decimals = {len(f.partition(".")[2]) for f in fields if f.lower() != "nan"}
    assert len(decimals) == 1
    atol = 0.5 * 10.0 ** -decimals.pop() + 1e-9  # half the last digit written, and parsing's rounding
    assert list(table.getColumnLabels()) == list(MARKERSET.names) and table.getTableMetaDataString("Units") == "mm"
    np.testing.assert_allclose(list(table.getIndependentColumn()), np.arange(len(xyz)) / 100.0, rtol=0, atol=5e-7)
    trial = read_trial(out)
    assert trial.labels == MARKERSET.names and trial.first_frame == FIRST + 1 and trial.rate_hz == 100.0
    for back in (flat.getMatrix().to_numpy().reshape(xyz.shape), trial.markers):
        np.testing.assert_allclose(back, xyz, rtol=0, atol=atol)  # NaN exactly where xyz is


def test_the_csv_has_one_row_of_poses_per_frame(session, tmp_path):
    out = tmp_path / "out.csv"
    assert cli.main(["export", str(session), "--csv", str(out)]) == 0
    r = read_results(SessionReader(session))
    with open(out, newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == csv_columns(r) and len(rows) == 11
    col = {name: i for i, name in enumerate(rows[0])}
    pelvis = r.segments.index("pelvis")
    first = rows[1]
    assert first[col["frame"]] == str(FIRST) and first[col["pelvis_tracked"]] == "1"
    assert [float(first[col[f"pelvis_{a}_mm"]]) for a in "xyz"] == list(r.origin_mm[0, pelvis])
    assert [float(first[col[f"pelvis_q{a}"]]) for a in "wxyz"] == list(r.quaternion_wxyz[0, pelvis])
    assert rows[1 + SKIPPED - FIRST][col["pelvis_x_mm"]] == "" and first[col["l_foot_x_mm"]] == ""
    joint = r.joints[0]
    assert float(first[col[f"{joint}_flexion_deg"]]) == r.angles_deg[0, 0, 0]
    assert rows[2][col["time_s"]] == "0.010000"


def test_bad_sessions_and_usage_are_errors_naming_the_problem(tmp_path, capsys, session):
    assert cli.main(["export", str(tmp_path / "nowhere"), "--csv", str(tmp_path / "x.csv")]) == 1
    assert "nowhere: no such session directory" in capsys.readouterr().err
    assert cli.main(["export", str(session)]) == 1
    assert "name at least one output" in capsys.readouterr().err
    SessionWriter(tmp_path / "empty", manifest()).close()
    assert cli.main(["export", str(tmp_path / "empty"), "--trc", str(tmp_path / "x.trc")]) == 1
    assert "empty: no published results were recorded" in capsys.readouterr().err


def test_a_session_with_no_labelled_marker_is_an_error_and_writes_nothing(tmp_path, capsys):
    session = _record(
        tmp_path / "unlabelled",
        np.full((3, len(MARKERSET.names), 3), np.nan),
        unlabelled_mm=np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]),
    )
    outs = [tmp_path / f"out.{kind}" for kind in ("c3d", "trc", "csv")]
    assert cli.main(["export", str(session), *(f"--{p.suffix[1:]}={p}" for p in outs)]) == 1
    assert (
        "unlabelled: no marker was labelled in its 3 frame sets with results (6 unlabelled points): nothing to export"
    ) in capsys.readouterr().err
    assert not any(p.exists() for p in outs)
