"""The calibration and the subject a running daemon goes on with, loaded from files: on command (each a job of
:class:`~.jobs.Jobs`, answered at once), after a live wand calibration, and again from the configuration on SIGHUP.
A file is read and checked in the job's own thread; the processing thread then puts it to use between two frame
sets, so no frame set is processed with half of it."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

from mocapd.daemon.core.config import DaemonConfig
from mocapd.daemon.core.errors import MocapError
from mocapd.daemon.rig import calfile
from mocapd.daemon.rig.calfile import Calibration
from mocapd.daemon.stages.detect import Detector
from mocapd.daemon.stages.model.markerset import MarkerSet
from mocapd.daemon.stages.model.subject import Subject, load_subject
from mocapd.daemon.wire import messages

from .capture import CameraThread
from .jobs import TIMEOUT_S, Jobs
from .process_worker import ProcessWorker
from .processing import Requests

log = logging.getLogger(__name__)

T = TypeVar("T")


class Loading:
    """What ``worker`` and the camera ``threads`` (their detectors) work with: :attr:`calibration` (its cameras
    are the running ones, in frame-set order) and the subject of ``markerset``. ``requests`` runs work in the
    processing thread; the load jobs go in ``jobs``; ``config`` names the files SIGHUP loads again."""

    def __init__(
        self,
        calibration: Calibration,
        markerset: MarkerSet,
        worker: ProcessWorker,
        threads: Sequence[CameraThread],
        *,
        jobs: Jobs,
        requests: Requests,
        config: DaemonConfig,
    ):
        self.calibration = calibration
        """The calibration in use (replaced in the processing thread)."""
        self._markerset, self._worker, self._threads = markerset, worker, threads
        self._jobs, self._requests, self._config = jobs, requests, config

    def load_subject(self, path: str, job_timeout_s: float | None = None) -> dict[str, Any]:
        """Start the job (answered at once) of loading the subject file ``path`` and tracking on with it."""
        return self._load("load-subject", path, self.read_subject, self.use_subject, job_timeout_s)

    def load_calibration(self, path: str, job_timeout_s: float | None = None) -> dict[str, Any]:
        """Start the job (answered at once) of loading the calibration file ``path`` and going on with it."""
        return self._load("load-calibration", path, self.read_calibration, self.use_calibration, job_timeout_s)

    def reload(self) -> None:
        """Load the calibration and subject files of the configuration again, waiting for it (errors are logged;
        the daemon goes on with what it had)."""
        for what, path, read, use in (
            ("calibration", self._config.capture.calibration, self.read_calibration, self.use_calibration),
            ("subject", self._config.model.subject, self.read_subject, self.use_subject),
        ):
            if path is None:
                continue
            try:
                loaded = read(path)
                self._requests.call(lambda: use(path, loaded))
            except MocapError as e:
                log.error("reload: %s not loaded: %s", what, e)

    def read_subject(self, path: str) -> Subject:
        """The subject file ``path``, of the running marker set (a MocapError naming what is wrong)."""
        return load_subject(path, self._markerset)

    def use_subject(self, path: str, subject: Subject) -> dict[str, Any]:
        """Go on with ``subject``, read from ``path`` (processing thread); the load job's result."""
        self._worker.replace(subject=subject)
        log.info("subject loaded from %s", path)
        return {"path": path, "segments": list(subject.segments), "labelled": self._worker.labelled}

    def read_calibration(self, path: str) -> Calibration:
        """The calibration file ``path``, reduced to the running cameras (a MocapError when one is missing)."""
        return calfile.load(path).running(self.calibration.ids, path)

    def use_calibration(self, path: str, calibration: Calibration) -> dict[str, Any]:
        """Go on with ``calibration``, read from ``path`` (processing thread); the load job's result."""
        self._worker.replace(calibration=calibration)
        for t in self._threads:
            t.detector = Detector(t.detector.settings, camera=calibration.camera(t.camera_id), mask=t.detector.mask)
        self.calibration = calibration
        log.info("calibration loaded from %s", path)
        return {"path": path, "cameras": list(calibration.ids)}

    def _load(
        self,
        kind: str,
        path: str,
        read: Callable[[str], T],
        use: Callable[[str, T], dict[str, Any]],
        job_timeout_s: float | None,
    ) -> dict[str, Any]:
        """Start job ``kind`` (:meth:`.jobs.Jobs.load`): ``read(path)``, then ``use(path, what was read)`` in the
        processing thread, which gives the job's result."""
        job = self._jobs.load(
            kind,
            path,
            read,
            lambda loaded: self._requests.call(lambda: use(path, loaded)),
            timeout_s=job_timeout_s or TIMEOUT_S,
        )
        return {"job": messages.job_body(job)}
