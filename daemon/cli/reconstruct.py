"""mocapd reconstruct: a calibration and recorded centroids in, labelled 3-D markers out (C3D, TRC), offline.

mocapd reconstruct --calibration CAL.toml --centroids CENTROIDS.csv --markerset NAME|FILE --static FIRST-LAST
--c3d OUT.c3d [--trc OUT.trc]

It runs the live pipeline frame by frame: the static frames FIRST-LAST (the subject standing in the standard pose)
are labelled without help and calibrate the subject, then every frame from FIRST to the end is reconstructed and
labelled. The output has one trajectory per marker of the marker set (gaps where a marker is not seen), from frame
FIRST.

Centroid file (CSV, docs/reconstruction.md): a header camera,frame,u_px,v_px (in any order), then one row per
centroid: the camera's id in the calibration, the frame number (an integer, the trigger index: rows of one frame
set share it), and the centroid as observed, in px (OpenCV's convention, (0, 0) the centre of the top-left pixel;
the command undistorts it with the calibration). A frame number with no rows is a frame set in which no camera saw
anything.
"""

from __future__ import annotations

import argparse
import csv
import logging
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mocapd.daemon.core.errors import ConfigError
from mocapd.daemon.io.trials import Trial, write_trial
from mocapd.daemon.rig import calfile
from mocapd.daemon.rig.calfile import Calibration
from mocapd.daemon.stages.identify.pipeline import MarkerPipeline
from mocapd.daemon.stages.model.markerset import load_markerset
from mocapd.daemon.stages.model.subject import save_subject

from .options import renamed

log = logging.getLogger(__name__)

COLUMNS = ("camera", "frame", "u_px", "v_px")


def read_centroids(path: str | Path, calibration: Calibration) -> tuple[np.ndarray, list[list[np.ndarray]]]:
    """The centroid file at ``path``: the frame numbers (F,) from the first to the last, and per frame, per
    camera of ``calibration`` (in its order), the undistorted centroids (n, 2) px. ConfigError naming the file and
    line for a bad header, camera, frame number or coordinate."""
    path = Path(path)
    ids = {cid: c for c, cid in enumerate(calibration.ids)}
    frames, cameras, uv = [], [], []
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            header = tuple(reader.fieldnames or ())
            if sorted(header) != sorted(COLUMNS):
                raise ConfigError(
                    f"{path}: header: expected the columns {', '.join(COLUMNS)}, got {', '.join(header) or 'none'}"
                )
            for row in reader:
                line = reader.line_num
                if row["camera"] not in ids:
                    raise ConfigError(
                        f"{path}: line {line}: camera {row['camera']!r} is not in the calibration "
                        f"(cameras: {', '.join(calibration.ids)})"
                    )
                try:
                    frames.append(int(row["frame"]))
                    uv.append((float(row["u_px"]), float(row["v_px"])))
                except (TypeError, ValueError) as e:
                    raise ConfigError(
                        f"{path}: line {line}: expected an integer frame and two numbers (px): {e}"
                    ) from e
                cameras.append(ids[row["camera"]])
    except OSError as e:
        raise ConfigError(f"{path}: cannot read the centroids: {e.strerror}") from e
    if not frames:
        raise ConfigError(f"{path}: no centroids")
    frames, cameras, uv = np.array(frames), np.array(cameras), np.array(uv)
    if not np.isfinite(uv).all():
        raise ConfigError(
            f"{path}: line {int(np.flatnonzero(~np.isfinite(uv).all(axis=1))[0]) + 2}: "
            "a coordinate is not a finite number"
        )
    numbers = np.arange(frames.min(), frames.max() + 1)
    order = np.lexsort((cameras, frames))
    frames, cameras, uv = frames[order], cameras[order], uv[order]
    undistorted = np.empty_like(uv)
    for c, camera in enumerate(calibration.cameras):
        mine = cameras == c
        undistorted[mine] = camera.undistort(uv[mine])
    key = (frames - numbers[0]) * len(ids) + cameras  # one block per frame and camera
    bounds = np.searchsorted(key, np.arange(len(numbers) * len(ids) + 1))
    blocks = [undistorted[a:b] for a, b in zip(bounds[:-1], bounds[1:])]
    return numbers, [blocks[k * len(ids) : (k + 1) * len(ids)] for k in range(len(numbers))]


def write_centroids(
    path: str | Path, camera_ids: Sequence[str], frames: Sequence[int], centroids: Sequence[Sequence[np.ndarray]]
) -> None:
    """Write centroids in the format :func:`read_centroids` reads: per frame number of ``frames``, per camera of
    ``camera_ids``, the observed centroids (n, 2) px."""
    try:
        with open(path, "w", newline="", encoding="utf-8") as f:
            writer = csv.writer(f)
            writer.writerow(COLUMNS)
            for frame, sets in zip(frames, centroids):
                for camera, uv in zip(camera_ids, sets):
                    writer.writerows((camera, frame, repr(float(u)), repr(float(v))) for u, v in uv)
    except OSError as e:
        raise ConfigError(f"{path}: cannot write the centroids: {e.strerror}") from e


def static_range(spec: str, numbers: np.ndarray) -> tuple[int, int]:
    """``FIRST-LAST`` frame numbers (inclusive) within ``numbers``; ConfigError otherwise."""
    m = re.fullmatch(r"\s*(\d+)\s*-\s*(\d+)\s*", spec)
    if not m or not numbers[0] <= int(m.group(1)) <= int(m.group(2)) <= numbers[-1]:
        raise ConfigError(
            f"--static: expected FIRST-LAST frame numbers within {numbers[0]}-{numbers[-1]}, got {spec!r}"
        )
    return int(m.group(1)), int(m.group(2))


def run(args: argparse.Namespace) -> int:
    if not (args.rate_hz > 0 and np.isfinite(args.rate_hz)):
        raise ConfigError(f"--rate-hz: expected a positive frame rate, got {args.rate_hz}")
    outputs = [path for path in (args.c3d, args.trc) if path]
    if not outputs:
        raise ConfigError("name at least one output: --c3d or --trc")
    calibration = calfile.load(args.calibration)
    markerset = load_markerset(args.markerset)
    numbers, framesets = read_centroids(args.centroids, calibration)
    first, last = static_range(args.static, numbers)
    if first > numbers[0]:
        log.info("frames %d-%d come before the static frames and are not written", numbers[0], first - 1)
    pipeline = MarkerPipeline(calibration, markerset)
    start, stop = first - numbers[0], last - numbers[0] + 1
    subject = pipeline.calibrate_static(
        framesets[start:stop], static=f"{Path(args.centroids).name}, frames {first}-{last}"
    )
    if args.subject_out:
        save_subject(subject, args.subject_out)
    results = [pipeline.process(fs) for fs in framesets[stop:]]
    positions = np.concatenate(
        [pipeline.static_positions, np.array([r.positions_mm for r in results]).reshape(-1, len(markerset.names), 3)]
    )
    trial = Trial(markerset.names, positions, args.rate_hz, first, str(args.centroids))
    for path in outputs:
        write_trial(trial, path)
    seen = np.isfinite(positions).all(axis=2)
    unlabelled = [len(r.unlabelled) for r in results]
    print(
        f"{Path(args.centroids).name}: {len(positions)} frames ({first}-{numbers[-1]}), "
        f"{len(calibration.cameras)} cameras; static frames {first}-{last}, "
        f"{len(markerset.names) - len(pipeline.static_labels.missing)} of {len(markerset.names)} markers labelled "
        "in the static pose"
    )
    print(
        f"markers seen per frame: median {np.median(seen.sum(axis=1)):.0f} of {len(markerset.names)}; "
        f"unlabelled points per frame after the static: median "
        f"{np.median(unlabelled) if unlabelled else 0:.0f}, most {max(unlabelled, default=0)}"
    )
    for path in outputs:
        print(f"wrote {path}")
    return 0


def register(commands: argparse._SubParsersAction) -> None:
    p = commands.add_parser(
        "reconstruct",
        help="labelled 3-D markers from recorded centroids, offline, to C3D",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--calibration", required=True, help="the calibration file (TOML) of the cameras")
    p.add_argument("--centroids", required=True, help="the centroid file (CSV: camera,frame,u_px,v_px)")
    p.add_argument("--markerset", required=True, help="a bundled marker set name or a marker set TOML file")
    p.add_argument(
        "--static", required=True, help="FIRST-LAST: the frames in which the subject stands still in the standard pose"
    )
    renamed(p, "--c3d", "--out", help="write the labelled markers to this C3D file")
    p.add_argument("--trc", help="write the labelled markers to this TRC file (OpenSim); give --c3d, --trc or both")
    p.add_argument("--rate-hz", type=float, default=100.0, metavar="HZ", help="the frame rate (default 100 Hz)")
    p.add_argument("--subject-out", help="also write the subject file (TOML) of the static calibration")
    p.set_defaults(func=run)
