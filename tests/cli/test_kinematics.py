"""The model end to end on a real trial (walk1.trc), the subject file, and the `mocapd kinematics` command."""

import csv
import dataclasses
import logging
import struct

import numpy as np
import pytest

from mocapd.daemon.cli import main as cli
from mocapd.daemon.cli.kinematics import check_handedness, csv_columns, static_frames
from mocapd.daemon.core.errors import CalibrationError, ConfigError, TrialError
from mocapd.daemon.io.trials import read_trial, write_trial
from mocapd.daemon.stages.model.markerset import load_markerset
from mocapd.daemon.stages.model.pose import SegmentModel
from mocapd.daemon.stages.model.subject import calibrate, load_subject, save_subject
from mocapd.sim.bundled import bundled_trial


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
    assert np.median(pelvis) < 1.0  # the pelvis is tracked by its own landmarks


def test_knee_flexion_has_the_shape_of_normal_gait(fitted):
    _, kin = fitted
    for knee in ("r_knee", "l_knee"):
        flexion = kin.angles_deg[knee][:, 0]
        assert 48 < flexion.max() < 60  # swing peak, about 53° in this trial
        assert flexion.min() < 10  # near-extension at heel strike
        peak = int(np.argmax(flexion))
        assert 0 < peak < len(flexion) - 1
    hip = kin.angles_deg["r_hip"][:, 0]
    assert 20 < hip.max() < 35 and -15 < hip.min() < 0  # flexed at heel strike, extended at push-off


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
        assert not check_handedness(cortex, walk1 * [1, -1, -1], "walk1.trc")  # upside down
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
    path.write_text(path.read_text().replace("RGTR = [", "RXYZ = ["))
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
    dropped[100:110, cortex.index("RMK")] = np.nan  # medial knee gone: thigh keeps 2 of 3
    dropped[200:205, cortex.index("RHF")] = np.nan  # shank keeps 3 of 4: still tracked
    kin = SegmentModel(cortex, subject).process(dropped)
    thigh, shank = kin.segments["r_thigh"], kin.segments["r_shank"]
    assert not thigh.tracked[100:110].any() and thigh.tracked[:100].all()
    assert np.isnan(kin.angles_deg["r_knee"][100:110]).all() and np.isnan(kin.angles_deg["r_hip"][100:110]).all()
    assert shank.tracked[200:205].all() and (shank.markers_used[200:205] == 3).all()
    assert (thigh.markers_used[100:110] == 0).all()


def test_kinematics_command_writes_the_documented_csv(tmp_path, capsys):
    out = tmp_path / "walk1.csv"
    code = cli.main(
        [
            "kinematics",
            "--markerset",
            "bmc-cortex",
            "--static",
            "1-30",
            "--trial",
            "walk1",
            "--csv",
            str(out),
            "--subject-out",
            str(tmp_path / "s.toml"),
        ]
    )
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
    assert (
        cli.main(
            [
                "kinematics",
                "--markerset",
                "bmc-cortex",
                "--subject",
                str(tmp_path / "s.toml"),
                "--trial",
                "walk1",
                "--csv",
                str(again),
            ]
        )
        == 0
    )
    with open(again, newline="") as f:
        reused = list(csv.reader(f))
    np.testing.assert_allclose(np.array(reused[1:], dtype=float), np.array(rows[1:], dtype=float), atol=2e-3)


def test_kinematics_command_reports_bad_input_without_a_traceback(tmp_path, capsys):
    code = cli.main(
        ["kinematics", "--markerset", "nope", "--static", "1-3", "--trial", "walk1", "--csv", str(tmp_path / "x.csv")]
    )
    assert code == 1
    assert "mocapd kinematics: error: no marker set 'nope'" in capsys.readouterr().err
    code = cli.main(
        [
            "kinematics",
            "--markerset",
            "bmc-cortex",
            "--static",
            "300-400",
            "--trial",
            "walk1",
            "--csv",
            str(tmp_path / "x.csv"),
        ]
    )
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
    command = ["kinematics", "--markerset", "bmc-cortex", "--static", "1-30", "--trial", trial, "--csv", str(out)]
    assert cli.main(command + ["--lab-axes", "Z", "X", "Y"]) == 0
    assert "look mirrored" not in capsys.readouterr().err  # the entry point logs to stderr
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    knee = np.array([float(r["r_knee_flexion"]) for r in rows])
    assert 45 < knee.max() < 70 and knee.min() < 15
    assert cli.main(command) == 0
    assert "look mirrored" in capsys.readouterr().err
    assert cli.main(command + ["--lab-axes", "X", "X", "Y"]) == 1
    assert "--lab-axes: axis map" in capsys.readouterr().err


def test_lab_axes_take_negative_axes_as_values(tmp_path):
    """``--lab-axes -Z X Y`` is bmc-cortex's own map spelled out: the same CSV as without it (argparse alone would
    take -Z for an option and refuse the three values)."""
    command = ["kinematics", "--markerset", "bmc-cortex", "--static", "1-30", "--trial", "walk1"]
    assert cli.main(command + ["--csv", str(tmp_path / "set.csv")]) == 0
    assert cli.main(command + ["--csv", str(tmp_path / "given.csv"), "--lab-axes", "-Z", "X", "Y"]) == 0
    assert (tmp_path / "given.csv").read_text() == (tmp_path / "set.csv").read_text()
    assert cli.parser().parse_args(command + ["--csv", "x.csv", "--lab-axes", "-x", "-Y", "-z"]).lab_axes == [
        "-x",
        "-Y",
        "-z",
    ]
    with pytest.raises(SystemExit):
        cli.parser().parse_args(command + ["--csv", "x.csv", "--lab-axes", "-Z", "X"])


def ezc3d_file(trial, path, first_frame):
    """``trial``'s markers written by ezc3d itself (not by mocapd), the file's first frame numbered ``first_frame``;
    its POINT:UNITS left empty, as ezc3d leaves it (mm)."""
    import ezc3d

    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [trial.rate_hz]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = list(trial.labels)
    xyz = trial.markers.transpose(2, 1, 0)
    c3d["data"]["points"] = np.concatenate([xyz, np.ones((1, *xyz.shape[1:]))])
    c3d["header"]["points"]["first_frame"] = first_frame - 1  # ezc3d counts from 0; the file, from 1
    c3d.write(str(path))


@pytest.mark.parametrize("suffix", [".c3d", ".trc"])
def test_static_frames_are_the_files_own_frame_numbers(tmp_path, suffix):
    """``--static 101-130`` of a file whose frames are numbered from 101 (a C3D's header word 4, as Mokka and Nexus
    number them; a TRC's Frame# column) are its first 30 frames: the CSV is walk1's with ``--static 1-30``."""
    walk1 = read_trial(bundled_trial("walk1")).frames(1, 60)
    path = tmp_path / f"walk1{suffix}"
    if suffix == ".c3d":
        ezc3d_file(walk1, path, 101)
        assert struct.unpack_from("<H", path.read_bytes(), 6) == (101,)  # the header's first frame, 1-based
    else:
        write_trial(dataclasses.replace(walk1, first_frame=101), path)
    write_trial(walk1, tmp_path / "reference.trc")
    rows = {}
    for name, trial, static in (("file", path, "101-130"), ("reference", tmp_path / "reference.trc", "1-30")):
        out = tmp_path / f"{name}.csv"
        assert (
            cli.main(
                [
                    "kinematics",
                    "--markerset",
                    "bmc-cortex",
                    "--static",
                    static,
                    "--trial",
                    str(trial),
                    "--csv",
                    str(out),
                    "--subject-out",
                    str(tmp_path / f"{name}.toml"),
                ]
            )
            == 0
        )
        with open(out, newline="") as f:
            rows[name] = np.array(list(csv.reader(f))[1:], dtype=float)
    assert load_subject(tmp_path / "file.toml", load_markerset("bmc-cortex")).static == f"walk1{suffix}, frames 101-130"
    np.testing.assert_array_equal(rows["file"][:, 0], np.arange(101, 161))
    # The C3D's float32 moves a position by up to 6e-8 of 1.6 m, 1e-4 mm (the TRC's 5 decimals, 5e-6 mm): 1e-4 mm
    # in an origin or a residual, and over the markers' lever arms (50 mm and more) 2e-6 rad, 1.2e-4°, in an angle;
    # then the CSV rounds both sides to 1e-4 (5e-5 each).
    np.testing.assert_allclose(rows["file"][:, 1:], rows["reference"][:, 1:], rtol=0, atol=1.2e-4 + 1e-4)


def test_static_frames_of_a_real_c3d_are_numbered_as_nexus_numbers_them():
    """Movement_trial.c3d (Vicon Nexus) starts at frame 695, its TRIAL:ACTUAL_START_FIELD: 695-700 are its first six."""
    import ezc3d
    from conftest import shared_file

    path = shared_file("pycgm_cadop_vicon_pig/Movement_trial.c3d")
    nexus_first = int(ezc3d.c3d(str(path))["parameters"]["TRIAL"]["ACTUAL_START_FIELD"]["value"][0])
    trial = read_trial(path)
    static, described = static_frames(f"{nexus_first}-{nexus_first + 5}", trial)
    assert nexus_first == 695 and described == "Movement_trial.c3d, frames 695-700"
    np.testing.assert_array_equal(static.markers, trial.markers[:6])
    with pytest.raises(TrialError, match="outside the trial's 695-1017"):
        static_frames("694-700", trial)
