"""The static capture of a subject: ``calibrate-subject`` jobs, and the automatic capture at start
(``pipeline.calibrate_subject``), as a state machine of no threads, sockets or clocks.

The processing worker labels the static pose from the frame sets a capture asks for, and reports each capture's
outcome (:class:`~.process_worker.StaticOutcome`) by its run number. :class:`StaticCaptures` holds the one capture
under way and says what each outcome means for it (:class:`Verdict`); the runtime does the rest (the job, the log,
the subject file).
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Any

from .process_worker import StaticOutcome


@dataclasses.dataclass
class StaticCapture:
    """A static capture asked of the processing worker (its number there, ``run``) over ``frames`` frame sets, for
    the ``calibrate-subject`` job ``job`` (None: an automatic one, tried again until it succeeds). With
    ``calibrate`` the subject is calibrated, and saved at ``path`` when there is one."""

    run: int
    frames: int
    calibrate: bool
    path: str | None
    job: int | None
    failures: int = 0
    """Automatic attempts that failed so far."""


class Verdict(enum.Enum):
    """What an outcome means for the capture under way."""

    STALE = "stale"
    """Not the capture under way (one given up for another, whose labels stand): nothing to do."""
    RETRY = "retry"
    """The automatic capture failed: the worker tries again on the next frame sets; the capture stays."""
    FAILED = "failed"
    """A job's capture failed: the job fails with the outcome's error; the capture is over."""
    LABELLED = "labelled"
    """The static pose was labelled: the subject is saved and the capture is over."""


class StaticCaptures:
    """The capture under way (:attr:`current`, None when there is none)."""

    def __init__(self) -> None:
        self.current: StaticCapture | None = None

    def begin(self, capture: StaticCapture) -> None:
        """Make ``capture`` the one under way; one that was is given up for it."""
        self.current = capture

    def end(self, job: int) -> StaticCapture | None:
        """Give up the capture of job ``job`` (cancelled, timed out): that capture, or None when it was not the one
        under way."""
        capture = self.current
        if capture is None or capture.job != job:
            return None
        self.current = None
        return capture

    def judge(self, outcome: StaticOutcome) -> tuple[Verdict, StaticCapture | None]:
        """The verdict on ``outcome`` and the capture it was of (None when stale). A failed automatic capture counts
        one more failure and stays under way; a failed job's capture and a labelled one are over."""
        capture = self.current
        if capture is None or capture.run != outcome.run:
            return Verdict.STALE, None
        if isinstance(outcome.labelled, Exception):
            if capture.job is None:
                capture.failures += 1
                return Verdict.RETRY, capture
            self.current = None
            return Verdict.FAILED, capture
        self.current = None
        return Verdict.LABELLED, capture


def summary(capture: StaticCapture, outcome: StaticOutcome, markers: int) -> dict[str, Any]:
    """The job's result for a labelled ``outcome`` of ``capture``, of a marker set of ``markers`` markers: the frames
    used, the markers found and missing, and whether (and where) the subject was calibrated."""
    _, missing = outcome.labelled
    return {
        "frames": outcome.frames,
        "first_frame": outcome.first_frame,
        "markers": markers - len(missing),
        "missing": list(missing),
        "calibrated": capture.calibrate,
        "path": capture.path if capture.calibrate else None,
    }
