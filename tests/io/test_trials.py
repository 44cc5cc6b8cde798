"""TRC and C3D trial files: reading, writing by round trip, units, gaps, axes and clear errors."""

import numpy as np
import pytest
from conftest import shared_file

from mocapd.daemon.core.errors import TrialError
from mocapd.daemon.io.trials import Trial, read_trial, write_trial
from mocapd.daemon.stages.model.markerset import axis_map
from mocapd.sim.bundled import bundled_trial


@pytest.fixture(scope="module")
def walk1():
    return read_trial(bundled_trial("walk1"))


def test_bundled_walk1_reads_as_published(walk1):
    assert walk1.markers.shape == (364, 28, 3)
    assert walk1.rate_hz == 150.0 and walk1.first_frame == 1
    assert walk1.labels[0] == "R.ASIS" and walk1.labels[-1] == "L.MT2"
    # First row of the file: R.ASIS -148.01762 1039.82568 -479.70297
    np.testing.assert_array_equal(walk1.marker("R.ASIS")[0], [-148.01762, 1039.82568, -479.70297])
    assert not np.isnan(walk1.markers).any()
    assert walk1.times_s[1] == pytest.approx(1 / 150)


def _with_gaps(trial):
    markers = trial.markers[:50].copy()
    markers[3:7, 2] = np.nan
    markers[10, :] = np.nan
    return Trial(trial.labels, markers, trial.rate_hz, 7, "gappy")


@pytest.mark.parametrize("suffix", [".trc", ".c3d"])
def test_write_then_read_round_trips_with_gaps(walk1, tmp_path, suffix):
    original = _with_gaps(walk1)
    path = tmp_path / f"out{suffix}"
    write_trial(original, path)
    back = read_trial(path)
    assert back.labels == original.labels
    assert back.first_frame == 7 and back.rate_hz == pytest.approx(150.0)
    np.testing.assert_array_equal(np.isnan(back.markers), np.isnan(original.markers))
    tolerance = 1e-5 if suffix == ".trc" else 1e-3  # TRC keeps 5 decimals; C3D stores float32
    np.testing.assert_allclose(back.markers, original.markers, atol=tolerance, rtol=0)


@pytest.mark.filterwarnings("ignore:No analog data:UserWarning")
def test_c3d_written_by_us_is_read_by_the_c3d_package_too(walk1, tmp_path):
    c3d = pytest.importorskip("c3d")
    path = tmp_path / "w.c3d"
    write_trial(_with_gaps(walk1), path)
    with open(path, "rb") as f:
        reader = c3d.Reader(f)
        frames = [points for _, points, _ in reader.read_frames()]
    assert len(frames) == 50
    np.testing.assert_allclose(frames[0][0, :3], walk1.markers[0, 0], atol=1e-3)
    assert frames[10][0, 3] == -1  # a gap is residual -1 in C3D


def test_trc_in_metres_is_converted_to_mm(walk1, tmp_path):
    path = tmp_path / "w.trc"
    write_trial(walk1.frames(1, 5), path)
    text = path.read_text().splitlines()
    text[2] = text[2].replace("\tmm\t", "\tm\t")
    rows = [
        "\t".join(f if i < 2 or not f else repr(float(f) / 1000) for i, f in enumerate(line.split("\t")))
        for line in text[6:]
    ]
    path.write_text("\n".join(text[:6] + rows) + "\n")
    np.testing.assert_allclose(read_trial(path).markers, walk1.markers[:5], atol=1e-6)


def test_truncated_trc_is_named(walk1, tmp_path):
    path = tmp_path / "cut.trc"
    write_trial(walk1.frames(1, 20), path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 300])
    with pytest.raises(TrialError, match=r"cut.trc: .*truncated"):
        read_trial(path)


def test_corrupt_trc_line_is_named(walk1, tmp_path):
    path = tmp_path / "bad.trc"
    write_trial(walk1.frames(1, 20), path)
    lines = path.read_text().splitlines()
    fields = lines[9].split("\t")
    fields[4] = fields[4].replace(".", "x")
    lines[9] = "\t".join(fields)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(TrialError, match=r"bad.trc: line 10: not a number"):
        read_trial(path)


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty"])
def test_corrupt_c3d_is_named(walk1, tmp_path, damage):
    path = tmp_path / "bad.c3d"
    write_trial(walk1.frames(1, 40), path)
    data = path.read_bytes()
    path.write_bytes({"truncate": data[:1500], "garbage": bytes(range(256)) * 20, "empty": b""}[damage])
    with pytest.raises(TrialError, match="bad.c3d"):
        read_trial(path)


def test_trc_cut_after_its_third_line_is_reported_as_cut(walk1, tmp_path):
    path = tmp_path / "cut3.trc"
    write_trial(walk1.frames(1, 20), path)
    path.write_text("\n".join(path.read_text().splitlines()[:3]) + "\n")
    with pytest.raises(TrialError, match=r"cut3.trc: the file is cut after line 3.*truncated"):
        read_trial(path)


@pytest.mark.parametrize(
    "name",
    [
        "pycgm_cadop_vicon_pig/Movement_trial.c3d",  # Intel, float
        "c3dorg_samples/sample03/gait-raw.c3d",
    ],
)  # DEC, 16-bit integers
@pytest.mark.parametrize("cut", ["half", "5 KB"])
def test_real_c3d_cut_is_an_error_naming_the_file_and_what_is_missing(tmp_path, name, cut):
    """ezc3d reads a cut C3D as fewer frames (and rewrites its header to match): the reader checks the size its
    own header needs."""
    data = shared_file(name).read_bytes()
    assert read_trial(shared_file(name)).n_frames > 100
    path = tmp_path / "cut.c3d"
    path.write_bytes(data[: len(data) // 2 if cut == "half" else 5120])
    missing = r"only \d+ whole frames are there" if cut == "half" else r"ends before its frame data"
    with pytest.raises(TrialError, match=rf"cut.c3d: the file is cut: it is {path.stat().st_size} bytes.*{missing}"):
        read_trial(path)


def test_c3d_written_by_ezc3d_and_cut_is_an_error(walk1, tmp_path):
    path = tmp_path / "ours.c3d"
    write_trial(walk1.frames(1, 200), path)
    assert read_trial(path).n_frames == 200
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 1000])
    with pytest.raises(TrialError, match=r"ours.c3d: the file is cut: .*200 frames \(1-200\).*whole frames"):
        read_trial(path)


def test_unknown_format_and_missing_file(tmp_path):
    with pytest.raises(TrialError, match=r"x.csv: unknown trial format"):
        read_trial(tmp_path / "x.csv")
    with pytest.raises(TrialError, match=r"none.c3d: no such file"):
        read_trial(tmp_path / "none.c3d")
    with pytest.raises(TrialError, match=r"none.trc: cannot read"):
        read_trial(tmp_path / "none.trc")


def test_frames_selects_by_file_frame_number(walk1):
    part = walk1.frames(10, 19)
    assert part.first_frame == 10 and part.n_frames == 10
    np.testing.assert_array_equal(part.markers[0], walk1.markers[9])
    with pytest.raises(TrialError, match="outside"):
        walk1.frames(360, 400)


def test_axis_map_is_a_signed_permutation():
    a = axis_map(["-Z", "X", "Y"])
    np.testing.assert_array_equal(a @ [1.0, 2.0, 3.0], [-3.0, 1.0, 2.0])
    assert np.linalg.det(a) == pytest.approx(-1.0)
    assert np.linalg.det(axis_map(["X", "Y", "Z"])) == 1.0
    for bad in (["X", "X", "Z"], ["X", "Y"], ["X", "Y", "W"]):
        with pytest.raises(ValueError):
            axis_map(bad)


def test_trc_whose_header_miscounts_its_markers_reads_the_named_columns(caplog):
    trial = read_trial(shared_file("bmc_duarte/walk2.trc"))
    assert trial.markers.shape == (251, 28, 3) and not np.isnan(trial.markers).any()
    assert "header says 28 markers, line 4 names 55: the extra columns are empty" in caplog.text
    assert not any(n.startswith("V_") for n in trial.labels)


def test_c3d_reader_keeps_positions_and_drops_model_angles():
    trial = read_trial(shared_file("pycgm_cadop_vicon_pig/Movement_trial.c3d"))
    assert trial.first_frame == 695 and trial.rate_hz == 120.0 and trial.n_frames == 323
    assert "LASI" in trial.labels and "PELO" in trial.labels
    assert "LHipAngles" not in trial.labels and "LKneeForce" not in trial.labels


def test_integer_c3d_is_scaled_to_mm():
    trial = read_trial(shared_file("c3dorg_samples/sample09/PlugInC3D.c3d"))
    sacr = trial.marker("SACR")
    ok = np.isfinite(sacr).all(axis=1)
    assert ok.sum() > 200
    assert 700 < np.median(sacr[ok, 2]) < 1200  # a sacrum about a metre up: the integer scale was applied
