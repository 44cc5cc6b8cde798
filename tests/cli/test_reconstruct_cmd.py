"""``mocapd reconstruct``: the centroid file (round trip, errors naming the line), and the command end to end on a
simulated session with lens distortion, to C3D and TRC."""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import pytest
import reconstruct_support as support

from mocapd.daemon.cli import reconstruct as reconstruct_cmd
from mocapd.daemon.core.errors import ConfigError
from mocapd.daemon.io.trials import read_trial
from mocapd.daemon.rig import calfile
from mocapd.daemon.rig.calfile import Calibration
from mocapd.daemon.rig.cameras import look_at
from mocapd.daemon.stages.model.markerset import load_markerset
from mocapd.daemon.stages.model.subject import load_subject


def two_cameras(dist=()) -> Calibration:
    return Calibration(
        tuple(
            look_at(
                f"cam{i}",
                (1280, 1024),
                np.array([x, -3000.0, 2000.0]),
                np.array([0.0, 0.0, 900.0]),
                f_px=1200.0,
                dist=np.array(dist),
            )
            for i, x in enumerate((-1500.0, 1500.0))
        )
    )


def command(*argv: str) -> int:
    parser = argparse.ArgumentParser()
    reconstruct_cmd.register(parser.add_subparsers())
    args = parser.parse_args(["reconstruct", *argv])
    return args.func(args)


def test_centroid_file_round_trip(tmp_path):
    cal = two_cameras((-0.1, 0.02, 0.0, 0.0, 0.0))
    rng = np.random.default_rng(0)
    a, b, empty = rng.uniform(100, 900, (3, 2)), rng.uniform(100, 900, (2, 2)), np.zeros((0, 2))
    path = tmp_path / "c.csv"
    reconstruct_cmd.write_centroids(path, cal.ids, [7, 8, 10], [[a, empty], [empty, empty], [empty, b]])
    numbers, read = reconstruct_cmd.read_centroids(path, cal)
    np.testing.assert_array_equal(numbers, [7, 8, 9, 10])  # frame 9: nobody saw anything
    assert [[len(c) for c in fs] for fs in read] == [[3, 0], [0, 0], [0, 0], [0, 2]]
    np.testing.assert_allclose(read[0][0], cal.cameras[0].undistort(a), atol=1e-9)  # undistorted, in order
    np.testing.assert_allclose(read[3][1], cal.cameras[1].undistort(b), atol=1e-9)


@pytest.mark.parametrize(
    "text, message",
    [
        ("camera,frame,u_px\ncam0,1,2\n", "header: expected the columns"),
        ("camera,frame,u_px,v_px\ncam9,1,2,3\n", "line 2: camera 'cam9' is not in the calibration"),
        ("camera,frame,u_px,v_px\ncam0,1,2,3\ncam1,x,2,3\n", "line 3: expected an integer frame"),
        ("camera,frame,u_px,v_px\ncam0,1,2,inf\n", "line 2: a coordinate is not a finite number"),
        ("camera,frame,u_px,v_px\n", "no centroids"),
    ],
)
def test_bad_centroid_files_name_the_line(tmp_path, text, message):
    path = tmp_path / "c.csv"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError, match=message):
        reconstruct_cmd.read_centroids(path, two_cameras())


def test_static_range_must_be_within_the_frames():
    numbers = np.arange(5, 50)
    assert reconstruct_cmd.static_range("5-20", numbers) == (5, 20)
    for bad in ("1-20", "20-5", "5-60", "five"):
        with pytest.raises(ConfigError, match="--static"):
            reconstruct_cmd.static_range(bad, numbers)


@pytest.fixture(scope="module")
def session():
    """A simulated session whose cameras have lens distortion: 20 standing frames, then 0.6 s of walking."""
    s = support.Session(render=False)
    frames = s.static() + list(s.walk(0.6))
    return s, frames


@pytest.mark.parametrize(("option", "suffix"), [("--c3d", ".c3d"), ("--trc", ".trc"), ("--out", ".trc")])
def test_command_writes_labelled_markers(tmp_path, session, capsys, option, suffix):
    """Into a C3D or a TRC file; ``--out``, the former spelling of ``--c3d``, writes the format of its suffix."""
    s, frames = session
    distorted = Calibration(tuple(with_distortion(c) for c in s.calibration.cameras))
    calfile.save(distorted, tmp_path / "cal.toml")
    observed = [[cam.project(on_rays(cam, uv)) for cam, uv in zip(distorted.cameras, f.centroids)] for f in frames]
    reconstruct_cmd.write_centroids(tmp_path / "c.csv", distorted.ids, range(101, 101 + len(frames)), observed)
    out = tmp_path / f"markers{suffix}"
    assert (
        command(
            "--calibration",
            str(tmp_path / "cal.toml"),
            "--centroids",
            str(tmp_path / "c.csv"),
            "--markerset",
            str(support.MARKERSET_40),
            "--static",
            "101-120",
            option,
            str(out),
            "--subject-out",
            str(tmp_path / "subject.toml"),
        )
        == 0
    )
    trial = read_trial(out)
    markerset = load_markerset(support.MARKERSET_40)
    assert trial.labels == markerset.names and trial.first_frame == 101 and trial.n_frames == len(frames)
    truth = np.stack([f.truth_mm for f in frames])
    seen = np.stack([f.visible.sum(axis=0) >= 2 for f in frames])
    error = np.linalg.norm(trial.markers - truth, axis=2)
    assert np.isfinite(trial.markers[seen]).all() and np.nanmax(error) < 1.0
    assert np.isnan(trial.markers[~seen]).all()
    load_subject(tmp_path / "subject.toml", markerset)
    printed = capsys.readouterr().out
    assert "44 of 44 markers labelled in the static pose" in printed and f"wrote {out}" in printed


def with_distortion(camera):
    """The camera with some barrel distortion."""
    return dataclasses.replace(camera, dist=np.array([-0.08, 0.01, 0.0, 0.0, 0.0]))


def on_rays(camera, uv: np.ndarray) -> np.ndarray:
    """Points (n, 3) mm on the rays of the ideal image points ``uv`` (n, 2) px, 3 m in front of ``camera``."""
    rays = np.column_stack([camera.normalize(uv), np.ones(len(uv))]) * 3000.0
    return (rays - camera.t_mm) @ camera.R
