"""Live wand calibration through the running daemon: the ``calibrate-wand`` command (docs/calibration.md, "Live wand
calibration").

:class:`WandCapture` collects, frame set by frame set, every camera's centroids as observed (``raw_px``, before
undistortion) for the seconds asked: the L-frame on the floor and the wand waved through the volume, in either
order. As it goes it counts, per camera, the wand samples (camera-frames labelled as the wand by
:func:`~.wand.label_camera`), the frames with as many centroids as the L-frame has markers, and the labelled wand
markers in each cell of a :data:`~.report.COVERAGE_GRID` grid over the image: what the progress message shows
(:class:`~mocapd.daemon.wire.messages.CalibrationProgress`).

:func:`solve` then runs the wand calibration (:func:`~.wandcal.calibrate`) on the capture, from the running cameras'
intrinsics (K, distortion, resolution; to ``refine``, their poses too), with the L-frame found among the frames in
which two or more cameras saw as many centroids as it has markers; it writes the calibration file and the report,
and returns the summary. Neither holds a thread or a socket: the runtime captures in its processing thread and solves
in a thread of its own, then loads the file as ``load-calibration`` does.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import logging
import math
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mocapd.daemon.calibration import report, wandcal
from mocapd.daemon.calibration.ground import DEFAULT_LFRAME_MM
from mocapd.daemon.calibration.wand import DEFAULT_OFFSETS_MM, Wand, label, label_camera
from mocapd.daemon.core.errors import CalibrationError, MocapError
from mocapd.daemon.rig import calfile
from mocapd.daemon.rig.calfile import Calibration
from mocapd.daemon.rig.cameras import Camera
from mocapd.daemon.stages.assemble import FrameSet
from mocapd.daemon.wire.messages import CalibrationProgress, CameraCoverage, Job, Phase, RequestError

log = logging.getLogger(__name__)

PROGRESS_INTERVAL_S = 0.25
"""A live calibration publishes its progress this often while it captures ..."""
SOLVING_PROGRESS_S = 1.0
"""... and this often while it solves."""
MAX_SECONDS = 600.0
"""The longest capture ``calibrate-wand`` takes (s): 10 minutes, 120 000 frame sets at 200 Hz."""
MIN_SAMPLES = 20
"""A camera that saw the wand in fewer frames than this fails the calibration (with 3 markers a frame, fewer than the
60 marker observations a camera pair needs to be chained; the report warns below
:data:`~.report.MIN_SAMPLES`)."""
MAX_LFRAME_FRAMES = 200
"""At most this many of the frames that may show the L-frame are triangulated to find it (evenly spread)."""
MAX_WAND_FRAMES = 4000
"""At most this many of the frames with wand samples go to the bundle adjustment (evenly spread): its time grows
with the frames (seconds for 8 cameras × 2000 frames), and more than this adds little."""


@dataclasses.dataclass(frozen=True)
class WandRequest:
    """What ``calibrate-wand`` was asked: capture ``seconds``, write the calibration to ``output`` and the report in
    ``report``, for the ``wand``, the L-frame's markers ``lframe_mm`` (N, 3) mm GCS (None: no ground frame),
    ``refine`` (start from the running calibration), ``warn_px`` (the report's RMS warning)."""

    seconds: float
    output: Path
    report: Path
    wand: Wand = Wand(DEFAULT_OFFSETS_MM)
    lframe_mm: np.ndarray | None = dataclasses.field(default_factory=lambda: np.array(DEFAULT_LFRAME_MM))
    refine: bool = False
    warn_px: float = 1.0

    def describe(self) -> dict[str, Any]:
        """The request as the command's reply gives it."""
        return {
            "seconds": self.seconds,
            "output": str(self.output),
            "report": str(self.report),
            "wand_mm": list(self.wand.offsets_mm),
            "lframe_mm": None if self.lframe_mm is None else self.lframe_mm.tolist(),
            "refine": self.refine,
            "warn_px": self.warn_px,
        }


def _bad(message: str) -> RequestError:
    return RequestError("bad-args", f"calibrate-wand: {message}")


def _numbers(text: str, what: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise _bad(f"{what}: expected numbers separated by commas, got {text[:80]!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise _bad(f"{what}: expected finite numbers, got {text[:80]!r}")
    return values


def parse_wand(text: str) -> Wand:
    """``"0,150,500"`` → the wand with markers at those positions along it (mm); RequestError ``bad-args``."""
    try:
        return Wand(tuple(_numbers(text, "wand_mm")))
    except CalibrationError as e:
        raise _bad(f"wand_mm: {e}") from e


def parse_lframe(text: str) -> np.ndarray | None:
    """``"x,y,z;x,y,z;..."`` (mm, the markers' centres in the GCS) → (N, 3), or None for ``"none"``;
    RequestError ``bad-args`` unless 3 or more markers of 3 numbers."""
    if text.strip().lower() == "none":
        return None
    points = [_numbers(p, "lframe_mm") for p in text.split(";") if p.strip()]
    if len(points) < 3 or any(len(p) != 3 for p in points):
        raise _bad(f"lframe_mm: expected 3 or more markers x,y,z (mm) separated by ';', or none; got {text[:80]!r}")
    return np.array(points)


def request(args: Mapping[str, Any], *, directory: Path) -> WandRequest:
    """The :class:`WandRequest` of the command's ``args`` (checked for their types already): ``seconds`` (> 0, at
    most :data:`MAX_SECONDS`), ``output`` (default ``directory/calibration-wand-<date>-<time>.toml``; its folder
    must exist), ``report`` (default beside it, named after it), ``wand_mm``, ``lframe_mm``, ``refine``,
    ``warn_px``. RequestError ``bad-args`` naming the argument that is wrong."""
    seconds = float(args["seconds"])
    if not 0 < seconds <= MAX_SECONDS:
        raise _bad(f"seconds: expected more than 0 and at most {MAX_SECONDS:g}, got {seconds:g}")
    output = Path(args.get("output") or directory / time.strftime("calibration-wand-%Y%m%d-%H%M%S.toml"))
    folder = output.parent if str(output.parent) else Path(".")
    if not folder.is_dir():
        raise _bad(f"output: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise _bad(f"output: the folder {folder} cannot be written")
    if output.is_dir():
        raise _bad(f"output: {output} is a folder, not a file")
    report_folder = Path(args.get("report") or output.with_name(output.stem + "-report"))
    warn_px = float(args.get("warn_px", 1.0))
    if not warn_px > 0:
        raise _bad(f"warn_px: expected more than 0, got {warn_px:g}")
    wand = parse_wand(args["wand_mm"]) if "wand_mm" in args else Wand(DEFAULT_OFFSETS_MM)
    lframe = parse_lframe(args["lframe_mm"]) if "lframe_mm" in args else np.array(DEFAULT_LFRAME_MM)
    return WandRequest(seconds, output, report_folder, wand, lframe, bool(args.get("refine", False)), warn_px)


class WandCapture:
    """The centroids of the frame sets of one live capture (module docstring), for the ``cameras`` of the frame
    sets (in their order), from host time ``start_ns`` (monotonic ns) for ``request.seconds``."""

    def __init__(self, request: WandRequest, cameras: Sequence[Camera], *, run: int, start_ns: int):
        self.request = request
        self.cameras = list(cameras)
        self.run = run
        self.start_ns = start_ns
        self.end_ns = start_ns + round(request.seconds * 1e9)
        self.frames: list[int] = []
        """The frame numbers of the frame sets captured."""
        self.centroids: list[list[np.ndarray]] = []
        """``[f][c]`` (n, 2) px, as observed; (0, 2) where the camera is missing from the frame set."""
        columns, rows = report.COVERAGE_GRID
        C = len(self.cameras)
        self._samples = np.zeros(C, int)
        self._lframe = np.zeros(C, int)
        self._cells = np.zeros((C, rows, columns), int)
        self._counted = 0

    def add(self, frame_set: FrameSet) -> None:
        """Keep ``frame_set``'s centroids if it was triggered during the capture."""
        if not self.start_ns <= frame_set.t_trigger_ns < self.end_ns:
            return
        none = np.zeros((0, 2))
        self.frames.append(frame_set.frame)
        self.centroids.append([none if c is None else c.raw_px for c in frame_set.centroids])

    def over(self, now_ns: int) -> bool:
        """Whether the capture's time is up at host time ``now_ns``."""
        return now_ns >= self.end_ns

    def elapsed_s(self, now_ns: int) -> float:
        return min(max(0.0, (now_ns - self.start_ns) / 1e9), self.request.seconds)

    def _count(self) -> None:
        """Label the frames captured since the last count, and add them to the per-camera figures."""
        new = self.centroids[self._counted :]
        self._counted = len(self.centroids)
        if not new:
            return
        columns, rows = report.COVERAGE_GRID
        n_lframe = None if self.request.lframe_mm is None else len(self.request.lframe_mm)
        for c, camera in enumerate(self.cameras):
            views = [frame[c] for frame in new]
            uv = label_camera(self.request.wand, camera, views)  # (K, M, 2)
            seen = np.isfinite(uv).all(axis=2).any(axis=1)
            self._samples[c] += int(seen.sum())
            if n_lframe is not None:
                self._lframe[c] += sum(len(v) == n_lframe for v in views)
            points = uv[seen].reshape(-1, 2)
            w, h = camera.resolution
            counts, _, _ = np.histogram2d(
                points[:, 1], points[:, 0], bins=(rows, columns), range=((-0.5, h - 0.5), (-0.5, w - 0.5))
            )
            self._cells[c] += counts.astype(int)

    def progress(
        self, phase: Phase, now_ns: int, *, result: Mapping[str, Any] | None = None, error: str | None = None
    ) -> CalibrationProgress:
        """The capture's progress at host time ``now_ns`` (labelling what came since the last call)."""
        self._count()
        cameras = {
            cam.id: CameraCoverage(int(self._samples[c]), int(self._lframe[c]), self._cells[c].copy())
            for c, cam in enumerate(self.cameras)
        }
        return CalibrationProgress(
            self.run, phase, self.request.seconds, self.elapsed_s(now_ns), len(self.frames), cameras, result, error
        )


@dataclasses.dataclass
class WandRun:
    """A live wand calibration for the ``calibrate-wand`` job ``job``, as a state machine of no threads or clocks
    (the processing thread drives it with its frame sets and the host time): its capture, then its solve, whose
    ``outcome`` the solving thread sets (the summary and the calibration solved, written but not loaded yet).
    ``earlier`` is the calibration running when it began. The capture is over at its end time once a frame set
    triggered after it has come, or ``grace_ns`` later (its last frame sets may still be in the pipeline)."""

    capture: WandCapture
    earlier: Calibration
    job: int
    grace_ns: int
    phase: Phase = "capturing"
    outcome: concurrent.futures.Future = dataclasses.field(default_factory=concurrent.futures.Future)
    due_ns: int = 0
    """When the progress is next due (host ns)."""
    last_trigger_ns: int = 0

    def add(self, frame_set: FrameSet) -> None:
        """A frame set processed: captured while the capture lasts."""
        if self.phase == "capturing":
            self.capture.add(frame_set)
            self.last_trigger_ns = max(self.last_trigger_ns, frame_set.t_trigger_ns)

    @property
    def solved(self) -> bool:
        """Whether the solve has ended (its ``outcome`` is set)."""
        return self.phase == "solving" and self.outcome.done()

    def tick(self, now_ns: int) -> tuple[bool, CalibrationProgress | None]:
        """At host time ``now_ns``: whether the capture is over now (the solve is to start), and the progress to
        publish when it is due (every :data:`PROGRESS_INTERVAL_S` while capturing, :data:`SOLVING_PROGRESS_S` while
        solving, and at once when the solve starts), else None."""
        over = self.phase == "capturing" and (
            self.last_trigger_ns >= self.capture.end_ns or now_ns >= self.capture.end_ns + self.grace_ns
        )
        if over:
            self.phase, self.due_ns = "solving", 0
        if now_ns < self.due_ns:
            return over, None
        interval_s = PROGRESS_INTERVAL_S if self.phase == "capturing" else SOLVING_PROGRESS_S
        self.due_ns = now_ns + round(interval_s * 1e9)
        return over, self.capture.progress(self.phase, now_ns)

    def ended(self, job: Job | None, now_ns: int) -> CalibrationProgress:
        """The outcome to publish once the solve's result was given to the job ``job`` (as it ended; None: it had
        ended before the solve, and the calibration is not loaded)."""
        if job is None:
            error = f"job {self.job} had ended before the solve: its calibration is not loaded"
            return self.capture.progress("failed", now_ns, error=error)
        if job.state == "done":
            return self.capture.progress("done", now_ns, result=job.result)
        return self.capture.progress("failed", now_ns, error=job.error[1])

    def dropped(self, job: Job, now_ns: int) -> CalibrationProgress:
        """The outcome to publish when the job ``job`` was cancelled or timed out under it."""
        error = f"job {job.id} {'was cancelled' if job.state == 'cancelled' else 'timed out'}" + (
            ": the solve's result is not loaded" if self.phase == "solving" else ""
        )
        return self.capture.progress("failed", now_ns, error=error)


def _finite(x: float | None, digits: int = 4) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), digits)


def _spread(rows: Sequence[int], most: int) -> list[int]:
    """At most ``most`` of ``rows``, evenly spread over them."""
    if len(rows) <= most:
        return list(rows)
    return [rows[i] for i in np.linspace(0, len(rows) - 1, most).round().astype(int)]


def solve(
    request: WandRequest,
    cameras: Sequence[Camera],
    frames: Sequence[int],
    centroids: list[list[np.ndarray]],
    *,
    earlier: Calibration | None = None,
) -> dict[str, Any]:
    """Calibrate ``cameras`` (their intrinsics; their poses too when ``request.refine``, from ``earlier``) from a
    capture's ``frames`` (F,) and observed ``centroids[f][c]`` (n, 2) px; write the calibration file and the report.
    The summary (the ``result`` of the outcome, JSON values). CalibrationError naming the problem: no frame, a
    camera with too few wand samples (named, with its count), an L-frame not seen or not found, a solve that
    fails."""
    started = time.perf_counter()
    F, ids = len(frames), [c.id for c in cameras]
    if F == 0:
        raise CalibrationError("no frame set came during the capture (are the cameras running?)")
    samples = label(request.wand, list(cameras), np.asarray(frames), centroids)
    counts = samples.seen.sum(axis=0)
    few = [f"{cid} {n}" for cid, n in zip(ids, counts) if n < MIN_SAMPLES]
    if few:
        raise CalibrationError(
            f"too few wand samples in {F} frame sets: {', '.join(few)} (each camera needs "
            f"{MIN_SAMPLES} or more frames in which it sees the wand's {request.wand.n_markers} "
            "markers and nothing else: wave it longer, or where those cameras see it)"
        )
    rows = np.flatnonzero(samples.seen.any(axis=1))
    if len(rows) > MAX_WAND_FRAMES:
        keep = np.array(_spread(list(rows), MAX_WAND_FRAMES))
        samples = dataclasses.replace(samples, frames=samples.frames[keep], uv=samples.uv[keep])
    lframe = None
    if request.lframe_mm is not None:
        n = len(request.lframe_mm)
        candidates = [f for f in range(F) if sum(len(c) == n for c in centroids[f]) >= 2]
        if not candidates:
            raise CalibrationError(
                f"L-frame: no frame set in which two or more cameras saw {n} markers (lay the "
                f"L-frame on the floor during the capture, or calibrate without it: lframe_mm "
                f"none)"
            )
        lframe = ([centroids[f] for f in _spread(candidates, MAX_LFRAME_FRAMES)], request.lframe_mm)
    if request.refine and earlier is None:
        raise CalibrationError("refine: there is no running calibration to start from")
    seconds = request.seconds
    result = wandcal.calibrate(
        list(cameras),
        samples,
        lframe=lframe,
        refine_from=earlier if request.refine else None,
        sources=(f"live capture of {seconds:g} s: {F} frame sets, from frame {frames[0]}",),
    )
    summary = report.build(result, warn_px=request.warn_px)
    written = report.write(result, request.report, summary)
    calfile.save(result.calibration, request.output)
    for warning in summary.warnings:
        log.warning("calibrate-wand: %s", warning)
    return {
        "path": str(request.output),
        "report": str(request.report),
        "files": [p.name for p in written],
        "frames": F,
        "cameras": {
            c.id: {"samples": c.samples, "rms_px": _finite(c.rms_px), "coverage": _finite(c.coverage, 3)}
            for c in summary.cameras
        },
        "wand_length_mm": summary.wand_length_mm,
        "wand_mean_mm": _finite(summary.wand_mean_mm),
        "wand_sd_mm": _finite(summary.wand_sd_mm),
        "wand_frames": summary.wand_frames,
        "sigma_px": _finite(summary.sigma_px),
        "outliers": summary.outliers,
        "lframe_rms_mm": _finite(summary.lframe_rms_mm),
        "lframe_frames": None if result.grounding is None else result.grounding.frames,
        "gcs": {
            "origin": result.calibration.gcs.origin,
            "up": result.calibration.gcs.up,
            "anterior": result.calibration.gcs.anterior,
        },
        "moved": {cid: {"mm": _finite(mm, 2), "deg": _finite(deg, 3)} for cid, (mm, deg) in result.moved.items()},
        "init_s": _finite(summary.init_s, 2),
        "bundle_s": _finite(summary.bundle_s, 2),
        "solve_s": _finite(time.perf_counter() - started, 2),
        "warnings": list(summary.warnings),
    }


def failure(error: BaseException) -> str:
    """The outcome's message for ``error``: a MocapError's own message, or, for a bug, its type and message."""
    return str(error) if isinstance(error, MocapError) else f"internal error: {type(error).__name__}: {error}"
