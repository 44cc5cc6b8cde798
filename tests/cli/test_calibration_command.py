"""``mocapd calibrate``: DLT from control point CSVs, and imports, through the command's own argument parser."""

from __future__ import annotations

import argparse
import logging

import numpy as np
import pytest
from calibration_support import FIXTURES, fixture_json, random_points, random_rig

from mocapd.daemon.cli import calibrate
from mocapd.daemon.cli import main as cli
from mocapd.daemon.core.errors import CalibrationError
from mocapd.daemon.rig import calfile


def run(*argv: str) -> int:
    parser = argparse.ArgumentParser(prog="mocapd")
    calibrate.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def write_csv(path, header: str, rows) -> str:
    path.write_text(header + "\n" + "".join(",".join(str(v) for v in row) + "\n" for row in rows))
    return str(path)


@pytest.fixture
def cube(tmp_path):
    """BMC's cube in mm: the control points and the four views' image points, as CSV files."""
    data = fixture_json("bmc_dlt_cube_4views.json")
    control = write_csv(
        tmp_path / "control.csv", "id,x,y,z", [(f"p{i + 1}", *np.array(p) * 10) for i, p in enumerate(data["xyz"])]
    )
    images = [
        write_csv(tmp_path / f"view{v + 1}.csv", "id,u,v", [(f"p{i + 1}", *p) for i, p in enumerate(uv)])
        for v, uv in enumerate(data["uv"])
    ]
    return control, images, data["published"]


def test_dlt_on_the_cube(cube, tmp_path, capsys, caplog):
    control, images, published = cube
    out = tmp_path / "calibration.toml"
    argv = ["calibrate", "dlt", "--control", control, "--resolution", "2048x1536", "--out", str(out)]
    for v, path in enumerate(images):
        argv += ["--image", f"view{v + 1}={path}"]
    with caplog.at_level(logging.WARNING):
        assert run(*argv) == 0
    text = capsys.readouterr().out
    for v, rms in enumerate(published["rms_residual_px_per_view"]):
        assert f"view{v + 1}" in text and f"{rms:8.3f}" in text
    assert "3-D error mean" in text and f"wrote {out}" in text
    warned = {r.getMessage().split(":")[0] for r in caplog.records}
    assert warned == {"camera view1", "camera view2", "camera view3", "camera view4"}
    assert any("2.1 times the median" in r.getMessage() for r in caplog.records)  # view 3 stands out
    calibration = calfile.load(out)
    assert calibration.ids == ("view1", "view2", "view3", "view4")
    assert calibration.provenance.method == "dlt-normalized"
    assert set(calibration.provenance.residuals_px["view3"]) == {f"p{i}" for i in range(1, 9)}
    assert calibration.cameras[2].rms_px == pytest.approx(published["rms_residual_px_per_view"][2], rel=1e-8)
    L = np.array(published["L_per_view_12_incl_L12eq1"][0][:11])
    L[[0, 1, 2, 4, 5, 6, 8, 9, 10]] /= 10  # cm → mm
    np.testing.assert_allclose(calibration.cameras[0].dlt, L, rtol=1e-7)


def test_dlt_with_unseen_points_and_lens_terms(tmp_path, capsys):
    rng = np.random.default_rng(0)
    cameras = random_rig(rng, 3)
    xyz = random_points(rng, 30)
    control = write_csv(tmp_path / "control.csv", "id,x,y,z", [(f"m{i}", *p) for i, p in enumerate(xyz)])
    argv = [
        "calibrate",
        "dlt",
        "--control",
        control,
        "--out",
        str(tmp_path / "c.toml"),
        "--method",
        "classic",
        "--lens",
        "14",
    ]
    for camera in cameras:
        uv = camera.project(xyz) + rng.normal(0, 0.2, (30, 2))
        rows = [(f"m{i}", *p) for i, p in enumerate(uv) if i % 5 or camera.id == "cam0"]  # cam1, cam2: 24 points
        if camera.id != "cam0":
            rows.append(("m0", "", ""))  # empty coordinates: unseen, as a missing row is
        argv += [
            "--image",
            f"{camera.id}={write_csv(tmp_path / f'{camera.id}.csv', 'id,u,v', rows)}",
            "--resolution",
            f"{camera.id}=1920x1080",
        ]
    assert run(*argv) == 0
    text = capsys.readouterr().out
    assert "cam0: 14-parameter DLT" in text and "do not help" in text
    calibration = calfile.load(tmp_path / "c.toml")
    assert calibration.provenance.method == "dlt-classic+extended-14"
    assert len(calibration.provenance.residuals_px["cam1"]) == 24
    assert all(c.lens is not None for c in calibration.cameras)


def cube_argv(cube, tmp_path, *extra: str) -> list[str]:
    control, images, _ = cube
    return [
        "calibrate",
        "dlt",
        "--control",
        control,
        "--image",
        f"a={images[0]}",
        "--image",
        f"b={images[1]}",
        "--resolution",
        "2048x1536",
        "--out",
        str(tmp_path / "x.toml"),
        *extra,
    ]


def test_dlt_errors(cube, tmp_path):
    control, images, _ = cube
    with pytest.raises(CalibrationError, match="camera a: needs at least 9 control points"):
        run(*cube_argv(cube, tmp_path, "--lens", "16"))
    with pytest.raises(CalibrationError, match="camera 'a' is given twice"):
        run(*cube_argv(cube, tmp_path, "--image", f"a={images[2]}"))
    bad = write_csv(tmp_path / "bad.csv", "id,x,y", [("p1", 1, 2)])
    with pytest.raises(CalibrationError, match=r"bad.csv: expected the header id,u,v, got id,x,y"):
        run(*cube_argv(cube, tmp_path, "--image", f"c={bad}"))
    extra = write_csv(tmp_path / "extra.csv", "id,u,v", [("p1", 1, 2), ("q9", 3, 4)])
    with pytest.raises(CalibrationError, match="points q9 are not in"):
        run(*cube_argv(cube, tmp_path, "--image", f"c={extra}"))
    twice = write_csv(tmp_path / "twice.csv", "id,u,v", [("p1", 1, 2), ("p1", 3, 4)])
    with pytest.raises(CalibrationError, match="line 3: point 'p1' is listed twice"):
        run(*cube_argv(cube, tmp_path, "--image", f"c={twice}"))
    word = write_csv(tmp_path / "word.csv", "id,u,v", [("p1", "one", 2)])
    with pytest.raises(CalibrationError, match="line 2: expected numbers for u,v"):
        run(*cube_argv(cube, tmp_path, "--image", f"c={word}"))
    holes = write_csv(tmp_path / "holes.csv", "id,x,y,z", [("p1", 1, 2, "")])
    with pytest.raises(CalibrationError, match="point 'p1' has missing or infinite coordinates"):
        run("calibrate", "dlt", "--control", holes, "--image", f"a={images[0]}", "--resolution", "1x1", "--out", "x")
    with pytest.raises(CalibrationError, match="camera b: no --resolution b=WxH"):
        run(*cube_argv(cube, tmp_path)[:-4], "--resolution", "a=2048x1536", "--out", str(tmp_path / "x.toml"))
    with pytest.raises(CalibrationError, match="--resolution: expected a resolution WxH"):
        run(*cube_argv(cube, tmp_path)[:-4], "--resolution", "wide", "--out", str(tmp_path / "x.toml"))


def test_image_coordinates_with_v_up_are_refused(cube, tmp_path):
    control, _, _ = cube
    data = fixture_json("bmc_dlt_cube_4views.json")
    flipped = write_csv(
        tmp_path / "up.csv", "id,u,v", [(f"p{i + 1}", u, 1535 - v) for i, (u, v) in enumerate(data["uv"][0])]
    )
    with pytest.raises(CalibrationError, match="behind the camera: image coordinates must have v pointing down"):
        run(
            "calibrate",
            "dlt",
            "--control",
            control,
            "--image",
            f"up={flipped}",
            "--resolution",
            "2048x1536",
            "--out",
            str(tmp_path / "x.toml"),
        )


def test_import(tmp_path, capsys):
    out = tmp_path / "qtm.toml"
    assert run("calibrate", "import", "qtm", str(FIXTURES / "pose2sim_Calib.qca.txt"), "--out", str(out)) == 0
    assert "cam01: 1088x1920 px" in capsys.readouterr().out
    assert calfile.load(out).provenance.method == "import-qtm"
    assert (
        run("calibrate", "import", "caliscope", str(FIXTURES / "caliscope_camera_array.toml"), "--out", str(out)) == 0
    )
    assert calfile.load(out).ids == ("0", "1", "2", "3")
    coefficients = tmp_path / "two_DLTcoefs.csv"
    np.savetxt(coefficients, np.stack([c.dlt for c in calfile.load(out).cameras[:2]]).T, delimiter=",", fmt="%.17g")
    assert (
        run(
            "calibrate",
            "import",
            "dlt",
            str(coefficients),
            "--resolution",
            "1280x720",
            "--id",
            "x",
            "--id",
            "y",
            "--out",
            str(out),
        )
        == 0
    )
    assert calfile.load(out).ids == ("x", "y")
    with pytest.raises(CalibrationError, match="--resolution is required"):
        run("calibrate", "import", "dlt", str(coefficients), "--out", str(out))
    with pytest.raises(CalibrationError, match="expected one file, got 2"):
        run("calibrate", "import", "qtm", "a", "b", "--out", str(out))


def test_calibrate_has_a_subcommand_per_method(capsys):
    with pytest.raises(SystemExit) as exit:
        run("calibrate", "--help")
    assert exit.value.code == 0
    lines = [line.split() for line in capsys.readouterr().out.splitlines()]
    assert ["dlt", "the", "DLT"] in [line[:3] for line in lines] and ["import"] in [line[:1] for line in lines]
    with pytest.raises(SystemExit) as exit:
        run("calibrate")
    assert exit.value.code == 2


def test_through_the_mocapd_entry_point(cube, tmp_path, capsys):
    assert cli.main(cube_argv(cube, tmp_path, "--lens", "16")) == 1
    assert "mocapd calibrate: error: camera a: needs at least 9 control points" in capsys.readouterr().err
    assert cli.main(cube_argv(cube, tmp_path)) == 0
    assert calfile.load(tmp_path / "x.toml").ids == ("a", "b")
