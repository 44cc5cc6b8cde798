"""The job table: the long work the control socket starts (a static capture, a wand capture and solve, a file load),
each a :class:`~mocapd.daemon.wire.messages.Job` the control thread answers with at once (docs/protocol.md, "Jobs").

:class:`Jobs` knows nothing of what the jobs do. Whoever starts one gives its kind, its arguments, its timeout and
what to call to release what it holds (``release(job)``, given the job as it ended). The work then ends it with
:meth:`Jobs.settle` (its outcome) or :meth:`Jobs.fail`; a client may :meth:`~Jobs.cancel` it; :meth:`~Jobs.expire`
fails it with ``timeout`` once its deadline passes. A job that was cancelled or timed out is released once, and
its outcome, when it comes, is dropped: :meth:`~Jobs.settle` does not run what would apply it. While the outcome is
being applied (the subject saved, the calibration loaded) the job can neither be cancelled nor time out.

Thread-safe: the control thread starts, reads and cancels jobs, the processing thread and the jobs' own threads end
them. ``release`` and the outcome are called outside the table's lock, so they may take the time they need, but a
``release`` is called from whichever thread cancels or expires the job (the control thread among them): it must not
wait for work. The finished jobs kept are the last :data:`HISTORY`.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

from mocapd.daemon.core.errors import MocapError
from mocapd.daemon.wire.messages import Job

from .control import CommandError

log = logging.getLogger(__name__)

T = TypeVar("T")

TIMEOUT_S = 30.0
"""A job's default timeout (a request's ``job_timeout_s`` instead): a file load's whole, a static capture's beyond
the time its frames take."""

HISTORY = 16
"""The finished jobs kept, for ``job`` and ``status``."""

Release = Callable[[Job], None]


@dataclasses.dataclass
class _Running:
    job: Job
    release: Release | None
    settling: bool = False
    """Its outcome is being applied: too late to cancel or to time out."""


class Jobs:
    """The running jobs and the last ``history`` finished ones (module docstring)."""

    def __init__(self, *, history: int = HISTORY):
        self._lock = threading.Lock()
        self._running: dict[int, _Running] = {}
        self._finished: deque[Job] = deque(maxlen=history)
        self._ids = itertools.count(1)
        self._last = 0

    def start(
        self,
        kind: str,
        args: Mapping[str, Any],
        *,
        timeout_s: float,
        release: Release | None = None,
        exclusive: bool = False,
    ) -> Job:
        """A new running job of ``kind`` (the command's name) and ``args`` (JSON values), failed with ``timeout``
        after ``timeout_s``; ``exclusive``: CommandError ``failed`` instead while another of its kind runs."""
        with self._lock:
            if exclusive:
                other = next((r.job for r in self._running.values() if r.job.kind == kind), None)
                if other is not None:
                    raise CommandError(
                        "failed",
                        f"{kind}: job {other.id} is running already: wait for it to end, "
                        f"or cancel it (cancel id={other.id})",
                    )
            now_ns = time.monotonic_ns()
            job = Job(next(self._ids), kind, dict(args), now_ns, now_ns + round(timeout_s * 1e9))
            self._last = job.id
            self._running[job.id] = _Running(job, release)
        log.info("job %d: %s started (timeout %g s)", job.id, kind, timeout_s)
        return job

    def load(self, kind: str, path: str, read: Callable[[str], T], use: Callable[[T], Any], *, timeout_s: float) -> Job:
        """Start the job ``kind`` (exclusive) of loading the file ``path``: ``read(path)`` in a thread of its own (its
        error fails the job), then ``use`` of what was read, whose result is the job's. RuntimeError, and the job
        failed, when no thread can be started."""
        job = self.start(kind, {"path": path}, timeout_s=timeout_s, exclusive=True)

        def load() -> None:
            try:
                loaded = read(path)
            except Exception as e:
                self.fail(job.id, e)
                return
            self.settle(job.id, lambda: use(loaded))

        try:
            threading.Thread(target=load, name=f"job-{job.id}-{kind}", daemon=True).start()
        except RuntimeError as e:
            self.fail(job.id, e)
            raise
        return job

    def running(self, job_id: int) -> bool:
        """Whether job ``job_id`` is still running (its work may go on)."""
        with self._lock:
            return job_id in self._running

    def settle(self, job_id: int, outcome: Callable[[], Any]) -> Job | None:
        """End running job ``job_id`` with ``outcome()``: ``done`` with what it returns, ``failed`` with the error it
        raises (:meth:`fail`). While it runs, the job can be neither cancelled nor timed out. The job as it ended;
        None, and ``outcome`` not called, when it was no longer running (cancelled, timed out: its outcome is
        dropped)."""
        with self._lock:
            running = self._running.get(job_id)
            if running is None or running.settling:
                return None
            running.settling = True
        try:
            result = outcome()
        except Exception as e:
            return self._end(job_id, "failed", error=_error(e, running.job))
        return self._end(job_id, "done", result=result)

    def fail(self, job_id: int, error: BaseException) -> Job | None:
        """End running job ``job_id`` as ``failed`` by ``error``: code ``failed`` with its message for a MocapError,
        ``internal`` for another (a bug, logged with its traceback). The job as it ended, None when it was no longer
        running."""
        with self._lock:
            running = self._running.get(job_id)
            if running is None or running.settling:
                return None
            running.settling = True
        return self._end(job_id, "failed", error=_error(error, running.job))

    def cancel(self, job_id: int) -> Job:
        """Cancel running job ``job_id`` and release what it holds; the job as it ended. CommandError ``failed``
        for a job that is over, being finished, or unknown."""
        with self._lock:
            running = self._running.get(job_id)
            if running is None:
                raise CommandError("failed", f"cancel: {self._not_running(job_id)}")
            if running.settling:
                raise CommandError(
                    "failed",
                    f"cancel: job {job_id} ({running.job.kind}) is being finished: its "
                    "outcome is being applied, too late to cancel",
                )
            job = self._finish(job_id, "cancelled", error=("cancelled", "cancelled by the cancel command"))
        self._release(running, job)
        return job

    def expire(self) -> list[Job]:
        """Fail every running job whose deadline has passed with ``timeout``, and release what each holds; the
        jobs that timed out."""
        now_ns = time.monotonic_ns()
        with self._lock:
            due = [r for r in self._running.values() if not r.settling and now_ns >= r.job.t_deadline_ns]
            ended = [
                (
                    r,
                    self._finish(
                        r.job.id,
                        "failed",
                        error=(
                            "timeout",
                            f"{r.job.kind}: not over within its timeout of "
                            f"{(r.job.t_deadline_ns - r.job.t_start_ns) / 1e9:g} s",
                        ),
                    ),
                )
                for r in due
            ]
        for running, job in ended:
            log.warning("job %d: %s", job.id, job.error[1])
            self._release(running, job)
        return [job for _, job in ended]

    def get(self, job_id: int) -> Job:
        """Job ``job_id`` as it is now (those past their deadline expired first); CommandError ``failed`` for one
        that is not known (any more)."""
        self.expire()
        with self._lock:
            if job_id in self._running:
                return self._running[job_id].job
            job = self._finished_job(job_id)
            if job is None:
                raise CommandError("failed", f"job: {self._not_running(job_id)}")
            return job

    def jobs(self) -> tuple[Job, ...]:
        """The running jobs and the finished ones kept, by id (those past their deadline expired first)."""
        self.expire()
        with self._lock:
            return tuple(sorted([*(r.job for r in self._running.values()), *self._finished], key=lambda j: j.id))

    def _end(self, job_id: int, state: str, **outcome: Any) -> Job:
        with self._lock:
            job = self._finish(job_id, state, **outcome)
        if job.error is None:
            log.info("job %d: %s done", job.id, job.kind)
        else:
            log.warning("job %d: %s failed: %s", job.id, job.kind, job.error[1])
        return job

    def _finish(self, job_id: int, state: str, **outcome: Any) -> Job:
        """(Under the lock.) Move job ``job_id`` from the running to the finished, ended as ``state``."""
        job = dataclasses.replace(self._running.pop(job_id).job, state=state, t_end_ns=time.monotonic_ns(), **outcome)
        self._finished.append(job)
        return job

    def _finished_job(self, job_id: int) -> Job | None:
        return next((j for j in self._finished if j.id == job_id), None)

    def _not_running(self, job_id: int) -> str:
        """(Under the lock.) Why job ``job_id`` is not running, in words."""
        job = self._finished_job(job_id)
        if job is not None:
            return f"job {job_id} ({job.kind}) is over: {job.state}" + (
                "" if job.error is None else f" ({job.error[0]})"
            )
        if 0 < job_id <= self._last:
            return f"job {job_id} ended long ago: only the last {self._finished.maxlen} finished jobs are kept"
        return f"no job {job_id}" + (
            f": the last one started is job {self._last}" if self._last else ": none has been started"
        )

    @staticmethod
    def _release(running: _Running, job: Job) -> None:
        if running.release is None:
            return
        try:
            running.release(job)
        except Exception:  # a bug in a release: logged, the table goes on
            log.exception("job %d: releasing %s failed", job.id, job.kind)


def _error(error: BaseException, job: Job) -> tuple[str, str]:
    """A failed job's ``(code, message)`` for ``error``."""
    if isinstance(error, MocapError):
        return "failed", str(error)
    log.error("job %d: %s: a bug", job.id, job.kind, exc_info=error)
    return "internal", f"internal error: {type(error).__name__}: {error}"
