"""ChArUco intrinsics: OpenCV's own board image, warped into the views of a known camera, calibrated back.

The board image is blurred before it is warped (σ ≈ 0.8 px in the views, as a lens blurs): without it the warp, a
3× reduction, aliases the edges and the corners come out biased (RMS 0.3 px and fx 0.5 % off instead of 0.05 px and
0.05 %)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mocapd.daemon.calibration import charuco
from mocapd.daemon.cli import main as cli
from mocapd.daemon.core.errors import CalibrationError
from mocapd.daemon.rig import calfile

SPEC = charuco.BoardSpec((7, 5), 40.0, 30.0, "DICT_4X4_50")
PX_PER_MM = 4
RESOLUTION = (1280, 1024)
K = np.array([[1000.0, 0.0, 652.0], [0.0, 1004.0, 498.0], [0.0, 0.0, 1.0]])


def view(board_image: np.ndarray, rvec, t_mm) -> np.ndarray:
    """The board seen by the camera K at pose (rvec, t_mm) (board → camera), on a white background."""
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=float))
    pixel_to_mm = np.array([[1 / PX_PER_MM, 0, 0.5 / PX_PER_MM], [0, 1 / PX_PER_MM, 0.5 / PX_PER_MM], [0, 0, 1]])
    H = K @ np.column_stack([R[:, 0], R[:, 1], t_mm]) @ pixel_to_mm
    return cv2.warpPerspective(board_image, H, RESOLUTION, flags=cv2.INTER_LINEAR, borderValue=255)


def board_image() -> np.ndarray:
    image = SPEC.board().generateImage((7 * 40 * PX_PER_MM, 5 * 40 * PX_PER_MM))
    return cv2.GaussianBlur(image, (0, 0), 0.8 * PX_PER_MM / 1.3)  # 1.3 view px per board mm


def poses(rng: np.random.Generator, n: int, spread: float):
    """Board poses facing the camera, tilted by up to 35°, its centre spread over ``spread`` of the image."""
    for _ in range(n):
        depth = rng.uniform(700, 1000)
        u, v = rng.uniform(-spread, spread, 2) * np.array([640, 512])
        centre = depth * np.array([u / K[0, 0], v / K[1, 1], 1.0])
        rvec = np.radians(rng.uniform(-35, 35, 3) * [1, 1, 0.3])
        R, _ = cv2.Rodrigues(rvec)
        yield rvec, centre - R @ np.array([140.0, 100.0, 0.0])  # the board's middle at ``centre``


def test_intrinsics_from_charuco_views():
    board, image = SPEC.board(), board_image()
    rng = np.random.default_rng(4)
    views = [charuco.detect(view(image, r, t), board) for r, t in poses(rng, 14, 0.55)]
    views.append(charuco.detect(np.full((1024, 1280), 255, np.uint8), board))  # no board: left out
    assert views[-1] is None and sum(v is not None for v in views) >= 12
    camera = charuco.calibrate("cam0", RESOLUTION, views)
    assert camera.rms_px < 0.1
    assert np.abs(camera.K[[0, 1], [0, 1]] / K[[0, 1], [0, 1]] - 1).max() < 0.001
    assert np.abs(camera.K[:2, 2] - K[:2, 2]).max() < 1.0
    # an ideal lens is found ideal where the views saw corners (k3 is free beyond them: coverage matters)
    seen = np.concatenate([v.image_px for v in views if v is not None])
    assert np.linalg.norm(camera.undistort(seen) - seen, axis=1).max() < 0.2
    with pytest.raises(CalibrationError, match="found in 1 of 2 images; at least 4"):
        charuco.calibrate("cam0", RESOLUTION, views[:1] + views[-1:])


def test_coverage_feedback_names_the_regions_lacking():
    board, image = SPEC.board(), board_image()
    rng = np.random.default_rng(5)
    centre_only = [charuco.detect(view(image, r, t), board) for r, t in poses(rng, 4, 0.05)]
    feedback = charuco.coverage_feedback(charuco.coverage([v for v in centre_only if v], RESOLUTION))
    assert "still lacking: top left, top, top right, left, right, bottom left, bottom, bottom right" in feedback
    assert "centre," not in feedback


def test_board_errors():
    with pytest.raises(CalibrationError, match="unknown ArUco dictionary 'DICT_9X9'"):
        charuco.BoardSpec((7, 5), 40.0, 30.0, "DICT_9X9").board()
    with pytest.raises(CalibrationError, match="0 < marker < square"):
        charuco.BoardSpec((7, 5), 40.0, 45.0).board()


def test_the_command(tmp_path, capsys):
    """``mocapd calibrate charuco`` on image files adds the camera to an intrinsics file, keeping the others."""
    image = board_image()
    paths = []
    for i, (r, t) in enumerate(poses(np.random.default_rng(4), 8, 0.55)):
        paths.append(str(tmp_path / f"view{i}.png"))
        cv2.imwrite(paths[-1], view(image, r, t))
    out = tmp_path / "intrinsics.toml"
    argv = [
        "calibrate",
        "charuco",
        *paths,
        "--squares",
        "7x5",
        "--square-mm",
        "40",
        "--marker-mm",
        "30",
        "--out",
        str(out),
    ]
    assert cli.main([*argv, "--camera", "a"]) == 0 and cli.main([*argv, "--camera", "b"]) == 0
    printed = capsys.readouterr().out
    assert "a: 8 of 8 images used, RMS 0.0" in printed and "corners cover" in printed
    calibration = calfile.load(out)
    assert calibration.ids == ("a", "b") and calibration.provenance.method == "charuco-intrinsics"
    assert abs(calibration.camera("b").K[0, 0] / K[0, 0] - 1) < 0.002
    (tmp_path / "not.png").write_text("no image")
    assert cli.main([*argv[:2], str(tmp_path / "not.png"), *argv[-8:], "--camera", "a"]) == 1
    assert "not.png: not an image OpenCV can read" in capsys.readouterr().err
