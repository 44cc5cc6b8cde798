"""Real data: caliscope's ChArUco corner detections from 4 synchronised cameras (shared/data/caliscope_4cam_charuco),
calibrated by the wand calibration from the detections alone (the board's corners as a target of identified markers,
the reference's intrinsics, no extrinsics), against caliscope's own calibration of the same recording."""

from __future__ import annotations

import csv
import dataclasses

import numpy as np
from conftest import shared_file
from wand_support import relative_errors

from mocapd.daemon.calibration import bundle, importers, wandcal
from mocapd.daemon.calibration.wand import Board, WandSamples


def read_detections(path, camera_ids: tuple[str, ...]) -> WandSamples:
    """caliscope's ``xy.csv``: one row per detected corner (sync_index, cam_id, keypoint_id, img_loc_x/y px,
    obj_loc_x/y m on the board) → samples (F sync indices, C cameras, M corners) of the board in mm."""
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    frames = sorted({int(r["sync_index"]) for r in rows})
    corners = 1 + max(int(r["keypoint_id"]) for r in rows)
    uv = np.full((len(frames), len(camera_ids), corners, 2), np.nan)
    board = np.zeros((corners, 3))
    for r in rows:
        m = int(r["keypoint_id"])
        uv[frames.index(int(r["sync_index"])), camera_ids.index(r["cam_id"]), m] = r["img_loc_x"], r["img_loc_y"]
        board[m, :2] = 1000 * float(r["obj_loc_x"]), 1000 * float(r["obj_loc_y"])
    return WandSamples(Board(board), camera_ids, np.array(frames), uv)


def reprojection_rms(cameras, samples: WandSamples) -> np.ndarray:
    """Per camera, the RMS (px) of every detection against its corner triangulated by all the cameras."""
    points, use = bundle.triangulate(cameras, samples, samples.observed)
    error = np.where(use, bundle.reprojection(cameras, samples, points), np.nan)
    return np.sqrt(np.nanmean(error**2, axis=(0, 2)))


def test_caliscope_from_the_detections_alone():
    reference = importers.read_camera_toml(shared_file("caliscope_4cam_charuco/camera_array.toml"))
    samples = read_detections(shared_file("caliscope_4cam_charuco/xy.csv"), reference.ids)
    blind = [dataclasses.replace(c, R=np.eye(3), t_mm=np.zeros(3)) for c in reference.cameras]
    result = wandcal.calibrate(blind, samples)
    found = list(result.calibration.cameras)
    # relative poses, seen from each camera in turn: measured 0.06–0.38° and 0.8–6.9 mm (camera 3 saw 24 frames)
    for root in range(4):
        centres, angles = relative_errors(list(reference.cameras), found, root)
        assert angles.max() < 0.5 and centres.max() < 10.0, (root, angles, centres)
    # the same reprojection error as caliscope's calibration: 0.797 px RMS over all detections for both
    ours, theirs = reprojection_rms(found, samples), reprojection_rms(list(reference.cameras), samples)
    assert np.all(ours <= theirs * 1.02), (ours, theirs)
    assert np.sqrt(np.mean(ours**2)) <= np.sqrt(np.mean(theirs**2)) * 1.005
    # the board's corner-to-corner diagonal (194.70 mm) triangulated by the new calibration
    assert abs(np.nanmean(result.lengths_mm) - samples.target.length_mm) < 0.2
