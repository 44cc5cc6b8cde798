"""What a running daemon does for each control command (the commands themselves are the table of
:mod:`mocapd.daemon.wire.commands`; :func:`.control.attach` registers these against it). Each answers at once:
work that takes longer is a job (:mod:`.jobs`) of one of the daemon's parts."""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mocapd.daemon.core.config import DaemonConfig
from mocapd.daemon.core.errors import MocapError
from mocapd.daemon.wire import messages

from .jobs import Jobs
from .loading import Loading
from .recorder import Recording
from .static_job import StaticJobs
from .wand_job import WandJobs

log = logging.getLogger(__name__)


def subjects_folder(config: DaemonConfig) -> Path:
    """Where ``calibrate-subject`` may write: ``model.subjects``, else the folder of ``model.subject``."""
    return _folder(config.model.subjects, config.model.subject)


def calibrations_folder(config: DaemonConfig) -> Path:
    """Where ``calibrate-wand`` may write: ``capture.calibrations``, else the folder of ``capture.calibration``."""
    return _folder(config.capture.calibrations, config.capture.calibration)


@dataclasses.dataclass
class Commands:
    """The :class:`.control.Daemon` of a daemon configured by ``config``, made of its parts; ``replaying``: it
    replays a session (no live wand calibration then). ``status``, ``description`` and ``shutdown`` are the
    runtime's own; ``publish`` publishes a message."""

    config: dataclasses.InitVar[DaemonConfig]
    jobs: Jobs
    static: StaticJobs
    wand: WandJobs
    loading: Loading
    recording: Recording
    replaying: bool
    status: Callable[[], messages.Status]
    description: Callable[[], messages.Description]
    shutdown: Callable[[], None]
    publish: Callable[[list[bytes]], None]
    """Publish a message (from the processing thread, which the worker's calls are made from)."""

    def __post_init__(self, config: DaemonConfig):
        self.subjects_folder = subjects_folder(config)
        self.calibrations_folder = calibrations_folder(config)

    def calibrate_subject(
        self, frames: int | None = None, path: str | None = None, job_timeout_s: float | None = None
    ) -> dict[str, Any]:
        """Start the job of a static capture (:meth:`.static_job.StaticJobs.start`)."""
        return self.static.start(frames, path, job_timeout_s)

    def calibrate_wand(self, args: dict[str, Any], job_timeout_s: float | None = None) -> dict[str, Any]:
        """Start a live wand calibration of ``args`` (the ``calibrate-wand`` command's) as a job
        (:meth:`.wand_job.WandJobs.start`); a MocapError in a replay."""
        if self.replaying:
            raise MocapError(
                "calibrate-wand: the daemon is replaying a session: calibrate from the session itself "
                "(mocapd calibrate wand SESSION)"
            )
        return self.wand.start(args, job_timeout_s=job_timeout_s)

    def load_subject(self, path: str, job_timeout_s: float | None = None) -> dict[str, Any]:
        """Start the job of loading a subject file (:meth:`.loading.Loading.load_subject`)."""
        return self.loading.load_subject(path, job_timeout_s)

    def load_calibration(self, path: str, job_timeout_s: float | None = None) -> dict[str, Any]:
        """Start the job of loading a calibration file (:meth:`.loading.Loading.load_calibration`)."""
        return self.loading.load_calibration(path, job_timeout_s)

    def job(self, job_id: int) -> dict[str, Any]:
        return {"job": messages.job_body(self.jobs.get(job_id))}

    def cancel(self, job_id: int) -> dict[str, Any]:
        return {"job": messages.job_body(self.jobs.cancel(job_id))}

    def record_start(self, name: str | None = None) -> dict[str, Any]:
        """Record from now into ``record.directory``/``name`` (:meth:`.recorder.Recording.start`)."""
        recorder = self.recording.start(name)
        log.info("recording into %s", recorder.directory)
        return {"directory": str(recorder.directory)}

    def record_stop(self) -> dict[str, Any]:
        """Stop recording; the recorder's final counters."""
        stats = self.recording.stop()
        log.info(
            "recorded %s: %d chunks, %d bytes, %d dropped",
            stats.directory,
            stats.chunks,
            stats.bytes_written,
            stats.dropped,
        )
        return dataclasses.asdict(stats)

    def event(self, label: str, t_ns: int | None = None, source: str | None = None) -> dict[str, Any]:
        """Publish the event marker ``label`` at ``t_ns`` (CLOCK_MONOTONIC ns; default now), from ``source``, on
        the ``event`` topic, and keep it with the session being recorded, if any."""
        e = messages.Event(label, time.monotonic_ns() if t_ns is None else t_ns, source)
        recorder = self.recording.recorder
        recorded = recorder is not None and recorder.recording
        if recorded:
            recorder.add_event(e)
        self.publish(messages.event(e, t_publish_ns=time.monotonic_ns()))
        return {"t_ns": e.t_ns, "recorded": recorded}


def _folder(folder: str | None, file: str | None) -> Path:
    """``folder``, else the folder of ``file``, else the working directory."""
    return Path(folder) if folder is not None else Path(file).parent if file is not None else Path(".")
