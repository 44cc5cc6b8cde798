"""The daemon's live wand calibrations: the ``calibrate-wand`` command's jobs (docs/calibration.md, "Live wand
calibration"), on :class:`~.wand_capture.WandRun`'s state machine.

The control thread starts a job (:meth:`WandJobs.start`) and is answered at once. The processing thread captures
(:meth:`WandJobs.add` with each frame set processed) and moves the run on (:meth:`WandJobs.tick`): once the capture
is over, a thread of its own solves, writes the calibration and its report and reads it back; the processing thread
then loads it, as ``load-calibration`` does, and ends the job. The progress and the outcome are published on the
``calibration`` topic. A job that is cancelled or times out drops its run: its capture, or the solve's result, which
is then not loaded.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mocapd.daemon.core import realtime
from mocapd.daemon.core.errors import MocapError
from mocapd.daemon.rig.calfile import Calibration
from mocapd.daemon.stages.assemble import FrameSet
from mocapd.daemon.wire import messages

from . import wand_capture
from .jobs import Jobs
from .process_worker import Processed

log = logging.getLogger(__name__)

SOLVE_TIMEOUT_S = 600.0
"""A ``calibrate-wand`` job's default time for its solve, beyond its capture (``mocapctl calibrate wand``'s
``--outcome-timeout-s`` too)."""


class WandJobs:
    """The ``calibrate-wand`` jobs of a daemon, in the job table ``jobs``.

    ``later`` runs a callable in the processing thread; ``calibration()`` is the running calibration (its cameras
    are the frame sets'); ``read(path)`` reads a calibration written by a solve (reduced to the running cameras;
    a MocapError when it cannot); ``load(path, calibration)`` goes on with it (processing thread) and gives its
    summary; ``publish`` publishes a progress or an outcome. Calibrations and reports are written in ``folder``.
    A capture waits ``grace_s`` after its end for its last frame sets (:class:`~.wand_capture.WandRun`)."""

    def __init__(
        self,
        *,
        jobs: Jobs,
        later: Callable[[Callable[[], None]], None],
        calibration: Callable[[], Calibration],
        read: Callable[[str], Calibration],
        load: Callable[[str, Calibration], dict[str, Any]],
        publish: Callable[[messages.CalibrationProgress], None],
        folder: Path,
        grace_s: float,
    ):
        self._jobs, self._later, self._calibration = jobs, later, calibration
        self._read, self._load, self._publish = read, load, publish
        self._folder, self._grace_s = folder, grace_s
        self._runs = 0
        """Runs started (control thread)."""
        self.run: wand_capture.WandRun | None = None
        """The run under way (processing thread)."""
        self.progress: messages.CalibrationProgress | None = None
        """The latest progress (or outcome) of a run that was published, for ``status``."""

    def start(self, args: dict[str, Any], *, job_timeout_s: float | None = None) -> dict[str, Any]:
        """Start the job of a live wand calibration of ``args`` (``seconds``, ``output``, ...: the command's;
        a RequestError naming a bad one), timing out after ``job_timeout_s`` (default: the capture, its grace and
        :data:`SOLVE_TIMEOUT_S`); the reply: the job, the run number, the cameras and the request (control thread)."""
        request = wand_capture.request(args, directory=self._folder)
        timeout_s = job_timeout_s or request.seconds + self._grace_s + SOLVE_TIMEOUT_S
        job = self._jobs.start(
            "calibrate-wand",
            request.describe(),
            timeout_s=timeout_s,
            release=lambda ended: self._later(lambda: self._end(ended)),
            exclusive=True,
        )
        self._runs += 1
        run = self._runs
        self._later(lambda: self._begin(job.id, run, request))
        log.info("calibrate-wand: run %d (job %d): capturing for %g s", run, job.id, request.seconds)
        cameras = list(self._calibration().ids)
        return {"job": messages.job_body(job), "run": run, "cameras": cameras, **request.describe()}

    def seen(self, frame_set: FrameSet, processed: Processed | None) -> None:
        """A frame set through the processing worker (processing thread): the run under way takes its centroids."""
        if self.run is not None:
            self.run.add(frame_set)

    def tick(self) -> None:
        """Move the run on, if there is one: start the solving thread when its capture is over, publish its progress
        when due, and once the solve has ended, end the job, loading the calibration, and publish the outcome
        (processing thread)."""
        wand = self.run
        if wand is None:
            return
        now_ns = time.monotonic_ns()
        if wand.solved:
            self.run = None
            error = wand.outcome.exception()
            if error is None:
                result, calibration = wand.outcome.result()

                def loaded() -> dict[str, Any]:
                    self._load(result["path"], calibration)
                    return {**result, "loaded": True}

                job = self._jobs.settle(wand.job, loaded)
            else:
                job = self._jobs.fail(wand.job, error)
            self._report(wand.ended(job, now_ns))
            return
        solve, progress = wand.tick(now_ns)
        if solve:
            capture = wand.capture
            log.info(
                "calibrate-wand: run %d captured %d frame sets in %g s; solving",
                capture.run,
                len(capture.frames),
                capture.request.seconds,
            )
            threading.Thread(
                target=self._solve, args=(wand,), name=f"calibrate-wand-{capture.run}", daemon=True
            ).start()
        if progress is not None:
            self._report(progress)

    def _report(self, progress: messages.CalibrationProgress) -> None:
        self.progress = progress
        self._publish(progress)

    def _begin(self, job_id: int, run: int, request: wand_capture.WandRequest) -> None:
        """Start capturing run ``run`` of job ``job_id``, unless the job has ended already (processing thread)."""
        if self._jobs.running(job_id):
            calibration = self._calibration()
            capture = wand_capture.WandCapture(request, calibration.cameras, run=run, start_ns=time.monotonic_ns())
            self.run = wand_capture.WandRun(capture, calibration, job_id, round(self._grace_s * 1e9))

    def _end(self, job: messages.Job) -> None:
        """Drop the run of job ``job`` (cancelled, timed out), and publish its outcome as ``failed`` (processing
        thread)."""
        wand = self.run
        if wand is not None and wand.job == job.id:
            self.run = None
            progress = wand.dropped(job, time.monotonic_ns())
            self._report(progress)
            log.info("calibrate-wand: run %d dropped: %s", wand.capture.run, progress.error)

    def _solve(self, wand: wand_capture.WandRun) -> None:
        """The solving thread: solve, write the files and read the calibration back; the outcome goes to
        ``wand.outcome``, for the processing thread to load it. The running calibration stays until then, and on
        any failure."""
        capture = wand.capture
        realtime.normal()  # seconds of work, off the frame path
        try:
            result = wand_capture.solve(
                capture.request, capture.cameras, capture.frames, capture.centroids, earlier=wand.earlier
            )
            wand.outcome.set_result((result, self._read(result["path"])))
            log.info(
                "calibrate-wand: run %d: calibration solved in %.1f s, written to %s",
                capture.run,
                result["solve_s"],
                result["path"],
            )
        except Exception as e:  # reported to the client; the daemon goes on either way
            if isinstance(e, MocapError):
                log.warning("calibrate-wand: run %d failed: %s; the running calibration stays", capture.run, e)
            else:
                log.exception("calibrate-wand: run %d failed", capture.run)
            wand.outcome.set_exception(e)
