"""mocapd kinematics: a static calibration and a trial in, segment poses and joint angles out (CSV), offline.

mocapd kinematics --markerset NAME|FILE --static STATIC|FIRST-LAST --trial TRIAL --csv OUT.csv
(or --subject SUBJECT.toml instead of --static, to reuse an earlier static calibration)

The CSV has one row per frame. Columns (docs/kinematics.md): frame, time_s (s since the trial's first frame); per
segment SEG_ox SEG_oy SEG_oz (origin, mm, GCS), SEG_ix … SEG_kz (the rows i', j', k' of R), SEG_qw SEG_qx SEG_qy
SEG_qz (quaternion of Rᵀ, LCS → GCS), SEG_residual_mm and SEG_tracked (0/1); per joint JOINT_flexion
JOINT_adduction JOINT_rotation (degrees), then the same three relative to the static pose, JOINT_flexion_neutral and
so on. Untracked values are empty.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import logging
import re
from pathlib import Path

import numpy as np

from mocapd.daemon.core.errors import ConfigError, TrialError
from mocapd.daemon.io.trials import Trial
from mocapd.daemon.stages.model.angles import COMPONENTS
from mocapd.daemon.stages.model.markerset import MarkerSet, axis_map, load_markerset
from mocapd.daemon.stages.model.pose import Kinematics, SegmentModel
from mocapd.daemon.stages.model.subject import Subject, calibrate, load_subject, save_subject
from mocapd.sim.bundled import open_trial

from .options import renamed

log = logging.getLogger(__name__)

AXES = ("ix", "iy", "iz", "jx", "jy", "jz", "kx", "ky", "kz")


def check_handedness(markerset: MarkerSet, positions: np.ndarray, source: str) -> bool:
    """Warn when the data, mapped to the GCS, look mirrored or upside down; returns True when they look right.

    Right-handed data have the right ASIS on the side ``anterior × up`` points to, whichever way the subject
    walks, and the pelvis above the feet. The test uses the pelvis's landmarks and the mean over frames."""
    pelvis = next((s for s in markerset.segments.values() if s.builder == "pelvis"), None)
    if pelvis is None:
        return True
    lm = {role: positions[:, markerset.index(m)] for role, m in pelvis.landmarks.items()}
    right = lm["right_asis"] - lm["left_asis"]
    anterior = 0.5 * (lm["right_asis"] + lm["left_asis"] - lm["right_psis"] - lm["left_psis"])
    chirality = np.nanmean(np.einsum("fi,fi->f", right, np.cross(anterior, [0.0, 0.0, 1.0])))
    feet = [
        markerset.index(m) for s in markerset.segments.values() if s.builder == "foot" for m in s.landmarks.values()
    ]
    height = np.nanmean(lm["right_asis"][:, 2]) - (np.nanmean(positions[:, feet, 2]) if feet else -np.inf)
    ok = True
    if not chirality > 0:
        log.warning(
            "%s: the right ASIS is on the subject's left in the GCS: the data look mirrored "
            "(a left-handed lab frame, or R/L labels swapped). Hip angles will be near ±180°. "
            "Check the marker set's lab_axes %s.",
            source,
            markerset.lab_axes,
        )
        ok = False
    if not height > 0:
        log.warning(
            "%s: the pelvis is below the feet in the GCS (Z up): check the marker set's lab_axes %s.",
            source,
            markerset.lab_axes,
        )
        ok = False
    return ok


def static_frames(spec: str, trial: Trial) -> tuple[Trial, str]:
    """The static trial: a file, or ``FIRST-LAST`` frame numbers of ``trial`` (the file's own, as
    :attr:`Trial.frame_numbers`). Returns it and a description."""
    m = re.fullmatch(r"(\d+)-(\d+)", spec.strip())
    if m and not Path(spec).exists():
        first, last = int(m.group(1)), int(m.group(2))
        return trial.frames(first, last), f"{Path(trial.source).name}, frames {first}-{last}"
    static = open_trial(spec)
    return static, Path(static.source).name


def csv_columns(markerset: MarkerSet) -> list[str]:
    """The CSV header for ``markerset``'s segments and joints."""
    cols = ["frame", "time_s"]
    for seg in markerset.segments:
        cols += [f"{seg}_o{a}" for a in "xyz"] + [f"{seg}_{a}" for a in AXES]
        cols += [f"{seg}_q{a}" for a in "wxyz"] + [f"{seg}_residual_mm", f"{seg}_tracked"]
    for joint in markerset.joints:
        cols += [f"{joint}_{c}" for c in COMPONENTS] + [f"{joint}_{c}_neutral" for c in COMPONENTS]
    return cols


def table(trial: Trial, kin: Kinematics, subject: Subject) -> np.ndarray:
    """``(F, C)`` float rows in :func:`csv_columns` order; NaN where untracked."""
    blocks = [trial.frame_numbers[:, None].astype(float), trial.times_s[:, None]]
    for fit in kin.segments.values():
        blocks += [
            fit.pose.O,
            fit.pose.R.reshape(-1, 9),
            fit.pose.quaternion_wxyz(),
            fit.residual_mm[:, None],
            fit.tracked[:, None].astype(float),
        ]
    for joint, angles in kin.angles_deg.items():
        blocks += [angles, angles - np.asarray(subject.neutral_deg[joint])]
    return np.hstack(blocks)


def write_csv(path: Path, columns: list[str], rows: np.ndarray) -> None:
    def cell(name: str, v: float) -> str:
        if np.isnan(v):
            return ""
        if name in ("frame",) or name.endswith("_tracked"):
            return str(int(v))
        return f"{v:.6g}" if name.endswith(AXES + tuple(f"q{a}" for a in "wxyz")) else f"{v:.4f}"

    try:
        with open(path, "w", newline="", encoding="utf-8") as f:
            writer = csv.writer(f)
            writer.writerow(columns)
            writer.writerows([cell(c, v) for c, v in zip(columns, row)] for row in rows)
    except OSError as e:
        raise TrialError(f"{path}: cannot write CSV: {e.strerror}") from e


def summary(trial: Trial, kin: Kinematics, subject: Subject) -> str:
    """A few lines for a person: frames, tracking, residuals, angle ranges."""
    lines = [
        f"{Path(trial.source).name}: {trial.n_frames} frames at {trial.rate_hz:g} Hz "
        f"(static: {subject.static}, {subject.static_frames} frames)",
        f"{'segment':10s} {'tracked':>8s} {'residual mm: median':>20s} {'max':>6s}",
    ]
    for seg, fit in kin.segments.items():
        tracked = fit.tracked.mean() * 100
        res = fit.residual_mm[fit.tracked]
        med, top = (np.median(res), res.max()) if res.size else (np.nan, np.nan)
        lines.append(f"{seg:10s} {tracked:7.1f}% {med:20.2f} {top:6.2f}")
    lines.append(f"{'joint':10s} {'flexion °':>14s} {'adduction °':>14s} {'rotation °':>14s}")
    for joint, angles in kin.angles_deg.items():
        ok = np.isfinite(angles).all(axis=1)
        cells = (
            [f"{lo:6.1f}..{hi:5.1f}" for lo, hi in zip(angles[ok].min(axis=0), angles[ok].max(axis=0))]
            if ok.any()
            else ["untracked"] * 3
        )
        lines.append(f"{joint:10s} " + " ".join(f"{c:>14s}" for c in cells))
    ankles = [j for j in kin.angles_deg if subject.neutral_deg.get(j) and "ankle" in j]
    if ankles:
        lines.append(
            "ankle flexion has a constant offset in standing; relative to the static pose: "
            + ", ".join(
                f"{j} {np.nanmin(kin.angles_deg[j][:, 0]) - subject.neutral_deg[j][0]:.1f}.."
                f"{np.nanmax(kin.angles_deg[j][:, 0]) - subject.neutral_deg[j][0]:.1f}"
                for j in ankles
            )
        )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    markerset = load_markerset(args.markerset)
    if args.lab_axes:
        try:
            axis_map(args.lab_axes)
        except ValueError as e:
            raise ConfigError(f"--lab-axes: {e}") from e
        markerset = dataclasses.replace(markerset, lab_axes=tuple(args.lab_axes))
    trial = open_trial(args.trial)
    positions = markerset.positions(trial)
    if args.subject:
        subject = load_subject(args.subject, markerset)
    else:
        static, described = static_frames(args.static, trial)
        static_positions = markerset.positions(static)
        check_handedness(markerset, static_positions, static.source)
        subject = calibrate(markerset, static_positions, static=described)
    check_handedness(markerset, positions, trial.source)
    if args.subject_out:
        save_subject(subject, args.subject_out)
    kin = SegmentModel(markerset, subject, min_markers=args.min_markers).process(positions)
    write_csv(Path(args.csv), csv_columns(markerset), table(trial, kin, subject))
    print(summary(trial, kin, subject))
    print(f"wrote {args.csv}")
    return 0


def _at_least_3(text: str) -> int:
    if not text.isdigit() or int(text) < 3:
        raise argparse.ArgumentTypeError(f"expected an integer >= 3, got {text!r}")
    return int(text)


def register(commands: argparse._SubParsersAction) -> None:
    p = commands.add_parser(
        "kinematics",
        help="segment poses and joint angles of a trial, offline, to CSV",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--markerset", required=True, help="a bundled marker set name or a marker set TOML file")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument(
        "--static",
        help="the static (standing) trial, .trc/.c3d, or FIRST-LAST frame numbers of "
        "--trial, to calibrate the subject from: the file's own numbers (TRC: its "
        "Frame# column; C3D: from its header's first frame, 1-based, as Mokka and "
        "Nexus number them)",
    )
    source.add_argument("--subject", help="a subject file from an earlier static calibration, instead of --static")
    p.add_argument("--trial", required=True, help="the trial, .trc/.c3d, or a bundled trial name (walk1)")
    renamed(p, "--csv", "--out", required=True, help="the CSV file to write")
    p.add_argument("--subject-out", help="also write the subject file (TOML) of the static calibration")
    p.add_argument(
        "--lab-axes",
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="the trial files' axes that become GCS X, Y, Z (for example -Z X Y), instead of the marker set's lab_axes",
    )
    # argparse takes a value such as -Y for an option, and has no public switch against it: it is told that -X, -Y
    # and -Z look like negative numbers, which it takes as values where the parser has no option that looks so.
    p._negative_number_matcher = re.compile(rf"{p._negative_number_matcher.pattern}|^-[XYZxyz]$")
    p.add_argument(
        "--min-markers",
        type=_at_least_3,
        default=3,
        help="tracking markers a segment needs in a frame to be tracked (default 3)",
    )
    p.set_defaults(func=run)
