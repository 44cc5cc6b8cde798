"""The model end to end on a real trial (walk1.trc), the subject file, and the `mocapd kinematics` command."""

import csv
import dataclasses
import logging

import numpy as np
import pytest

from mocapd.daemon import cli
from mocapd.daemon.errors import CalibrationError, ConfigError
from mocapd.daemon.kinematics import check_handedness, csv_columns
from mocapd.sim.bundled import bundled_trial
from mocapd.daemon.model.markerset import load_markerset
from mocapd.daemon.model.pose import SegmentModel
from mocapd.daemon.model.subject import calibrate, load_subject, save_subject
from mocapd.daemon.trials import read_trial


@pytest.fixture(scope="module")
def cortex():
    return load_markerset("bmc-cortex")


@pytest.fixture(scope="module")
def walk1(cortex):
    return cortex.positions(read_trial(bundled_trial("walk1")))


@pytest.fixture(scope="module")
def fitted(cortex, walk1):
    subject = calibrate(cortex, walk1[:30], static="walk1 1-30")
    return subject, SegmentModel(cortex, subject).process(walk1)


def angle_between_deg(a, b):
    rel = a @ np.swapaxes(b, 1, 2)
    return np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))


def test_tracking_fits_agree_with_anatomical_frames_within_soft_tissue_motion(cortex, walk1, fitted):
    _, kin = fitted
    anatomical = cortex.build(walk1)
    for name, fit in kin.segments.items():
        assert fit.tracked.all()
        angle = angle_between_deg(anatomical[name].R, fit.pose.R)
        offset = np.linalg.norm(anatomical[name].O - fit.pose.O, axis=1)
        # Skin markers move on the bones by a few degrees and up to ~2 cm (largest at the thigh, tracked by the
        # trochanter); a wrong fit or a wrong LCS would be tens of degrees off.
        assert np.median(angle) < 3.0, name
        assert np.median(offset) < 20.0, name
        assert np.median(fit.residual_mm) < 5.0, name
    pelvis = angle_between_deg(anatomical["pelvis"].R, kin.segments["pelvis"].pose.R)
    assert np.median(pelvis) < 1.0   # the pelvis is tracked by its own landmarks


def test_knee_flexion_has_the_shape_of_normal_gait(fitted):
    _, kin = fitted
    for knee in ("r_knee", "l_knee"):
        flexion = kin.angles_deg[knee][:, 0]
        assert 48 < flexion.max() < 60            # swing peak, about 53° in this trial
        assert flexion.min() < 10                 # near-extension at heel strike
        peak = int(np.argmax(flexion))
        assert 0 < peak < len(flexion) - 1
    hip = kin.angles_deg["r_hip"][:, 0]
    assert 20 < hip.max() < 35 and -15 < hip.min() < 0   # flexed at heel strike, extended at push-off


def test_mirrored_data_are_detected(cortex, walk1, caplog):
    raw = read_trial(bundled_trial("walk1"))
    # Z up and Y anterior, but without the reflection the file needs: still mirrored.
    rotated_only = dataclasses.replace(cortex, lab_axes=("Z", "X", "Y"))
    as_is = rotated_only.positions(raw)
    with caplog.at_level(logging.WARNING):
        assert not check_handedness(rotated_only, as_is, "walk1.trc")
    assert "look mirrored" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        assert not check_handedness(cortex, walk1 * [1, -1, -1], "walk1.trc")   # upside down
    assert "below the feet" in caplog.text
    caplog.clear()
    assert check_handedness(cortex, walk1, "walk1.trc") and not caplog.text
    # Mirrored, the pelvis is upside down: hip flexion comes out near ±180° and the knee bends backwards.
    kin = SegmentModel(rotated_only, calibrate(rotated_only, as_is[:30])).process(as_is)
    assert np.median(np.abs(kin.angles_deg["r_hip"][:, 0])) > 150
    assert kin.angles_deg["r_knee"][:, 0].max() < 20


def test_subject_file_round_trips(cortex, fitted, tmp_path):
    subject, _ = fitted
    path = tmp_path / "subject.toml"
    save_subject(subject, path)
    back = load_subject(path, cortex)
    assert back.static == "walk1 1-30" and back.static_frames == 30
    for seg, cal in subject.segments.items():
        assert back.segments[seg].tracking == cal.tracking
        np.testing.assert_allclose(back.segments[seg].reference(), cal.reference(), atol=5e-4)
    np.testing.assert_allclose(back.neutral_deg["r_ankle"], subject.neutral_deg["r_ankle"], atol=1e-4)


def test_subject_file_errors_name_the_problem(cortex, fitted, tmp_path):
    subject, _ = fitted
    path = tmp_path / "subject.toml"
    save_subject(subject, path)
    with pytest.raises(ConfigError, match="calibrated with 'bmc-cortex', not 'lower-extremity'"):
        load_subject(path, load_markerset("lower-extremity"))
    path.write_text(path.read_text().replace('RGTR = [', 'RXYZ = ['))
    with pytest.raises(ConfigError, match=r"subject.toml: segments.r_thigh: marker 'RXYZ' is not in marker set"):
        load_subject(path, cortex)


def test_static_calibration_refuses_what_it_cannot_calibrate(cortex, walk1):
    no_medial_knee = walk1[:10].copy()
    no_medial_knee[:, cortex.index("RMK")] = np.nan
    with pytest.raises(CalibrationError, match=r"segment r_thigh: its landmarks are never all seen .*RMK"):
        calibrate(cortex, no_medial_knee)
    lost_markers = walk1[:10].copy()
    lost_markers[:, [cortex.index("RHF"), cortex.index("RTT")]] = np.nan
    with pytest.raises(CalibrationError, match=r"segment r_shank: only 2 of its tracking markers"):
        calibrate(cortex, lost_markers)


def test_segment_is_untracked_with_too_few_markers(cortex, walk1, fitted):
    subject, _ = fitted
    dropped = walk1.copy()
    dropped[100:110, cortex.index("RMK")] = np.nan        # medial knee gone: thigh keeps 2 of 3
    dropped[200:205, cortex.index("RHF")] = np.nan        # shank keeps 3 of 4: still tracked
    kin = SegmentModel(cortex, subject).process(dropped)
    thigh, shank = kin.segments["r_thigh"], kin.segments["r_shank"]
    assert not thigh.tracked[100:110].any() and thigh.tracked[:100].all()
    assert np.isnan(kin.angles_deg["r_knee"][100:110]).all() and np.isnan(kin.angles_deg["r_hip"][100:110]).all()
    assert shank.tracked[200:205].all() and (shank.markers_used[200:205] == 3).all()
    assert (thigh.markers_used[100:110] == 0).all()


def test_kinematics_command_writes_the_documented_csv(tmp_path, capsys):
    out = tmp_path / "walk1.csv"
    code = cli.main(["kinematics", "--markerset", "bmc-cortex", "--static", "1-30", "--trial", "walk1",
                     "--out", str(out), "--subject-out", str(tmp_path / "s.toml")])
    assert code == 0
    printed = capsys.readouterr().out
    assert "364 frames" in printed and "r_knee" in printed and "residual" in printed
    with open(out, newline="") as f:
        rows = list(csv.reader(f))
    header = rows[0]
    assert header == csv_columns(load_markerset("bmc-cortex"))
    assert header[:5] == ["frame", "time_s", "pelvis_ox", "pelvis_oy", "pelvis_oz"]
    for seg in ("pelvis", "r_thigh", "l_thigh", "r_shank", "l_shank", "r_foot", "l_foot"):
        for col in ("ox", "ix", "kz", "qw", "qz", "residual_mm", "tracked"):
            assert f"{seg}_{col}" in header
    for joint in ("r_hip", "l_hip", "r_knee", "l_knee", "r_ankle", "l_ankle"):
        assert {f"{joint}_flexion", f"{joint}_adduction", f"{joint}_rotation"} <= set(header)
    assert len(rows) == 1 + 364
    first = dict(zip(header, rows[1]))
    assert first["frame"] == "1" and float(first["time_s"]) == 0.0 and first["r_foot_tracked"] == "1"
    q = np.array([float(first[f"pelvis_q{a}"]) for a in "wxyz"])
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-5)
    knee = np.array([float(r[header.index("r_knee_flexion")]) for r in rows[1:]])
    assert 48 < knee.max() < 60
    again = tmp_path / "again.csv"
    assert cli.main(["kinematics", "--markerset", "bmc-cortex", "--subject", str(tmp_path / "s.toml"),
                     "--trial", "walk1", "--out", str(again)]) == 0
    with open(again, newline="") as f:
        reused = list(csv.reader(f))
    np.testing.assert_allclose(np.array(reused[1:], dtype=float), np.array(rows[1:], dtype=float), atol=2e-3)


def test_kinematics_command_reports_bad_input_without_a_traceback(tmp_path, capsys):
    code = cli.main(["kinematics", "--markerset", "nope", "--static", "1-3", "--trial", "walk1",
                     "--out", str(tmp_path / "x.csv")])
    assert code == 1
    assert "mocapd kinematics: error: no marker set 'nope'" in capsys.readouterr().err
    code = cli.main(["kinematics", "--markerset", "bmc-cortex", "--static", "300-400", "--trial", "walk1",
                     "--out", str(tmp_path / "x.csv")])
    assert code == 1 and "outside the trial's 1-364" in capsys.readouterr().err


def test_check_config_command(tmp_path, capsys):
    path = tmp_path / "m.toml"
    path.write_text("[model]\nmin_tracking_markers = 1\n")
    assert cli.main(["check-config", str(path)]) == 1
    assert "model.min_tracking_markers: expected an integer >= 3, got 1" in capsys.readouterr().err
    path.write_text("[model]\nmin_tracking_markers = 4\n")
    assert cli.main(["check-config", str(path)]) == 0
    assert "min_tracking_markers = 4" in capsys.readouterr().out


def test_lab_axes_can_be_given_for_a_file_stored_otherwise(tmp_path, capsys):
    """walk2.trc, unlike walk1.trc, is stored right-handed (right side at +Z): it needs Z X Y, not the set's -Z X Y."""
    from conftest import shared_file

    trial = str(shared_file("bmc_duarte/walk2.trc"))
    out = tmp_path / "walk2.csv"
    command = ["kinematics", "--markerset", "bmc-cortex", "--static", "1-30", "--trial", trial, "--out", str(out)]
    assert cli.main(command + ["--lab-axes", "Z", "X", "Y"]) == 0
    assert "look mirrored" not in capsys.readouterr().err      # the entry point logs to stderr
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    knee = np.array([float(r["r_knee_flexion"]) for r in rows])
    assert 45 < knee.max() < 70 and knee.min() < 15
    assert cli.main(command) == 0
    assert "look mirrored" in capsys.readouterr().err
    assert cli.main(command + ["--lab-axes", "X", "X", "Y"]) == 1
    assert "--lab-axes: axis map" in capsys.readouterr().err
