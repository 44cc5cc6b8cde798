"""The daemon's static captures: the ``calibrate-subject`` command's jobs, and the automatic capture at start
(``pipeline.calibrate_subject``), on :class:`~.static_capture.StaticCaptures`' state machine.

The control thread starts a job (:meth:`StaticJobs.start`) and is answered at once. The processing worker labels the
static pose from the next frame sets (and calibrates the subject); the processing thread hands each outcome it
reports to :meth:`StaticJobs.outcome`, which saves the subject and ends the job. An automatic capture is tried again
until it succeeds. A job that is cancelled or times out gives up its capture in the worker too.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from mocapd.daemon.core.errors import MocapError
from mocapd.daemon.stages.assemble import FrameSet
from mocapd.daemon.stages.model.subject import save_subject
from mocapd.daemon.wire import messages

from .control import CommandError
from .jobs import TIMEOUT_S, Jobs
from .process_worker import Processed, ProcessWorker, StaticOutcome
from .static_capture import StaticCapture, StaticCaptures, Verdict, summary

log = logging.getLogger(__name__)

STATIC_REQUEST_MAX_S = 30.0
"""``calibrate-subject`` captures at most this long (its ``frames`` at the frame-set rate): a subject stands still
for no longer."""


class StaticJobs:
    """The static captures of a daemon whose processing worker is ``worker``, in the job table ``jobs``.

    ``later`` runs a callable in the processing thread; ``markers`` is the marker set's size; ``frames`` and
    ``path`` are the default frame sets of a capture and the subject file (``pipeline.static_frames``,
    ``model.subject``); ``rate_hz()`` is the frame-set rate now."""

    def __init__(
        self,
        *,
        worker: ProcessWorker,
        jobs: Jobs,
        later: Callable[[Callable[[], None]], None],
        markers: int,
        frames: int,
        path: str | None,
        rate_hz: Callable[[], float],
    ):
        self._worker, self._jobs, self._later = worker, jobs, later
        self._markers, self._frames, self._path, self._rate_hz = markers, frames, path, rate_hz
        self.captures = StaticCaptures()

    def automatic(self) -> None:
        """Start the automatic capture: the subject calibrated from the first frame sets, and saved at ``path``."""
        self._capture(self._frames, calibrate=True, path=self._path, job=None)

    def start(
        self, frames: int | None = None, path: str | None = None, job_timeout_s: float | None = None
    ) -> dict[str, Any]:
        """Start the job (answered at once) of capturing ``frames`` frame sets of the subject standing still,
        labelling them, calibrating the subject and saving it at ``path`` (default ``model.subject``; not saved
        when neither is set); its result is the capture's :func:`~.static_capture.summary`. CommandError when the
        frame sets would take longer than :data:`STATIC_REQUEST_MAX_S` (control thread)."""
        frames = frames or self._frames
        rate = self._rate_hz()
        if frames / rate > STATIC_REQUEST_MAX_S:
            raise CommandError(
                "bad-args",
                f"calibrate-subject: frames: {frames} frame sets take {frames / rate:.0f} s "
                f"at {rate:g} Hz; at most {STATIC_REQUEST_MAX_S:g} s of them "
                f"({int(STATIC_REQUEST_MAX_S * rate)} at this rate)",
            )
        path = path or self._path
        job = self._jobs.start(
            "calibrate-subject",
            {"frames": frames, "path": path},
            timeout_s=job_timeout_s or frames / rate + TIMEOUT_S,
            release=lambda ended: self._later(lambda: self._end(ended)),
            exclusive=True,
        )
        self._later(lambda: self._begin(job.id, frames, path))
        return {"job": messages.job_body(job)}

    def seen(self, frame_set: FrameSet, processed: Processed | None) -> None:
        """A frame set through the processing worker (processing thread): what came of the capture, if it ended."""
        if processed is not None and processed.static is not None:
            self.outcome(processed.static)

    def outcome(self, outcome: StaticOutcome) -> None:
        """What came of a capture in the worker (processing thread)."""
        verdict, capture = self.captures.judge(outcome)
        if verdict is Verdict.FAILED:
            self._jobs.fail(capture.job, outcome.labelled)
        elif verdict is Verdict.RETRY:
            (log.warning if capture.failures == 1 else log.debug)(
                "static pose not labelled yet (%s); trying again on the next %d frame sets%s",
                outcome.labelled,
                capture.frames,
                " (until it is, further attempts are logged at debug level)" if capture.failures == 1 else "",
            )
        elif verdict is Verdict.LABELLED and capture.job is None:
            try:
                self._labelled(capture, outcome)
            except MocapError as e:
                log.warning("subject calibrated but not saved: %s", e)
        elif verdict is Verdict.LABELLED:
            if self._jobs.settle(capture.job, lambda: self._labelled(capture, outcome)) is None:
                log.warning(
                    "job %d: its static pose was labelled after it had ended: the subject is not saved", capture.job
                )

    def _capture(self, frames: int, *, calibrate: bool, path: str | None, job: int | None) -> None:
        """Have the worker label the static pose (and with ``calibrate``, calibrate the subject and save it at
        ``path``) from the next ``frames`` frame sets, for job ``job`` (None: an automatic capture, until it
        succeeds). A capture under way is given up for it."""
        run = self._worker.capture_static(frames, calibrate=calibrate, retry=job is None)
        self.captures.begin(StaticCapture(run, frames, calibrate, path, job))

    def _labelled(self, capture: StaticCapture, outcome: StaticOutcome) -> dict[str, Any]:
        """Save the subject of a capture that succeeded (with ``calibrate`` and a ``path``: a MocapError when that
        fails); its summary."""
        if capture.calibrate and capture.path:
            save_subject(outcome.labelled[0], capture.path)
        result = summary(capture, outcome, self._markers)
        log.info(
            "static pose labelled from frames %d-%d: %d of %d markers%s",
            outcome.first_frame,
            outcome.last_frame,
            result["markers"],
            self._markers,
            "; subject calibrated" if capture.calibrate else "",
        )
        return result

    def _begin(self, job_id: int, frames: int, path: str | None) -> None:
        """Start the capture of job ``job_id``, unless the job has ended already (processing thread)."""
        if self._jobs.running(job_id):
            self._capture(frames, calibrate=True, path=path, job=job_id)

    def _end(self, job: messages.Job) -> None:
        """Give up the capture of job ``job`` (cancelled, timed out), in the worker too, so that it keeps no more
        frame sets (processing thread)."""
        capture = self.captures.end(job.id)
        if capture is not None:
            self._worker.end_static(capture.run)
            log.info("job %d: static capture %d given up (%s)", job.id, capture.run, job.state)
