"""The frame sets on their way through the processing worker, and the processing thread that takes what came of each.

Whoever makes the frame sets (the assembler thread of :mod:`.intake`, or a replay's :func:`.replay_source.feed`)
hands each to :meth:`Processing.submit`, which sends it to the worker (:mod:`.process_worker`) without waiting and
queues it for the processing thread, with the recorder it was submitted for. The processing thread
(:meth:`Processing.run`) takes the worker's outcome of each, in order: the messages for the recorder, the frame set
and its outcome for the jobs, and between frame sets the work handed to it (:class:`Requests`), the ``status``
every second and systemd's notifications.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import logging
import queue
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from typing import Any, TypeVar

from mocapd.daemon.core.errors import MocapError
from mocapd.daemon.core.worker import WorkerLost
from mocapd.daemon.stages.assemble import CameraSyncStats, FrameSet
from mocapd.daemon.wire import messages

from .notify import Notifier, status_line
from .process_worker import Processed, ProcessWorker
from .recorder import Recorder, Recording

log = logging.getLogger(__name__)

STATUS_INTERVAL_S = 1.0
"""The ``status`` message is published this often."""
TICK_S = 0.1
"""The processing thread wakes at least this often (status, jobs, requests) when no frame set comes; so does a
thread that waits for room in a queue, to see the daemon stopping."""
REQUEST_TIMEOUT_S = 30.0
"""What is handed to the processing thread to run there fails after this long without an answer."""
END = object()
"""Queued after the last frame set of a replay, or of a rig of recordings: the processing thread stops there."""

T = TypeVar("T")


def wait_room(into: queue.Queue, item: object, stopping: threading.Event) -> bool:
    """Put ``item`` in ``into`` once there is room; False when ``stopping`` is set first."""
    while not stopping.is_set():
        try:
            into.put(item, timeout=TICK_S)
            return True
        except queue.Full:
            continue
    return False


class Requests:
    """Work handed to the processing thread, run there between two frame sets (:meth:`run`), so that what it
    changes (the worker's calibration or subject, a job's state) never changes under a frame set."""

    def __init__(self):
        self._queue: queue.SimpleQueue[tuple[Callable[[], Any], concurrent.futures.Future]] = queue.SimpleQueue()

    def call(self, job: Callable[[], T], *, timeout_s: float = REQUEST_TIMEOUT_S) -> T:
        """Run ``job`` in the processing thread and return what it returns (raise what it raises); MocapError when
        it has not run within ``timeout_s``."""
        outcome: concurrent.futures.Future = concurrent.futures.Future()
        self._queue.put((job, outcome))
        try:
            return outcome.result(timeout=timeout_s)
        except concurrent.futures.TimeoutError:
            raise MocapError(f"no answer from the processing thread within {timeout_s:.0f} s") from None

    def later(self, job: Callable[[], Any]) -> None:
        """Have ``job`` run in the processing thread without waiting for it (what it raises is logged)."""

        def logged() -> None:
            try:
                job()
            except Exception:
                log.exception("the processing thread's %s failed", getattr(job, "__qualname__", "job"))

        self._queue.put((logged, concurrent.futures.Future()))

    def run(self) -> None:
        """Run what was handed in so far (processing thread)."""
        while True:
            try:
                job, outcome = self._queue.get_nowait()
            except queue.Empty:
                return
            try:
                outcome.set_result(job())
            except Exception as e:
                outcome.set_exception(e)


@dataclasses.dataclass
class ProcessingCounters:
    """The frame sets past the assembler (``status``'s ``processing`` and ``publish`` stages)."""

    dropped: int = 0
    """Frame sets dropped because the processing queue or the worker's link was full."""
    processed: int = 0
    errors: int = 0
    """Frame sets whose processing failed."""
    publish_us: int = 0
    """CPU time of the processing thread's work on the results, µs."""


class Processing:
    """The frame sets submitted to ``worker`` and the processing thread that takes what came of them.

    ``size`` bounds the frame sets in flight; with ``wait`` (every camera a recording) a submission waits for room
    instead of being dropped. ``live``: latencies are measured (not in a replay, whose frame sets are old).
    ``seen`` are called with each frame set and what came of it (None when its processing failed), ``ticks`` every
    time the thread goes round; ``status()`` is the ``status`` published every :data:`STATUS_INTERVAL_S`,
    ``description()`` the ``description`` the worker starts with. ``cameras`` is the rig's size, for the log."""

    def __init__(
        self,
        worker: ProcessWorker,
        recording: Recording,
        requests: Requests,
        notifier: Notifier,
        *,
        size: int,
        wait: bool,
        live: bool,
        cameras: int,
        stopping: threading.Event,
        seen: Sequence[Callable[[FrameSet, Processed | None], None]],
        ticks: Sequence[Callable[[], Any]],
        status: Callable[[], messages.Status],
        description: Callable[[], messages.Description],
    ):
        self.worker, self.recording, self.requests, self.notifier = worker, recording, requests, notifier
        self.queue: queue.Queue[tuple[FrameSet, Recorder | None] | object] = queue.Queue(size)
        self._wait, self._live, self._cameras, self._stopping = wait, live, cameras, stopping
        self._mode: messages.Mode = "live" if live else "replay"
        self._seen, self._ticks, self._status, self._description = seen, ticks, status, description
        self.counters = ProcessingCounters()
        self.frames = 0
        """Frame sets processed."""
        self.rate_hz = 0.0
        """The frame sets processed per second over the last status interval."""
        self.latency = messages.Latency()
        """Frame set complete → published, over the last status interval (live only)."""
        self._latency_ns: deque[int] = deque(maxlen=100_000)
        self._ready = False

    def submit(
        self,
        frame_set: FrameSet,
        counters: Mapping[str, CameraSyncStats],
        *,
        wait: bool | None = None,
        identification_age: int | None = None,
    ) -> bool:
        """Send ``frame_set`` (with the cameras' ``counters``; a replay's: with the ``identification_age`` its
        recorded labels had) to the worker and queue it for the processing thread; False, and neither done, when the
        queue or the worker's link is full (counted dropped). ``wait`` (default: the ``wait`` given at
        construction) waits for room instead, and is False only when the daemon stops first (the set sent but not
        queued). One thread submits."""
        wait = self._wait if wait is None else wait
        recorder = self.recording.recorder
        recording = recorder is not None and recorder.recording
        if wait:
            sent = self.worker.submit(
                frame_set,
                counters,
                mode=self._mode,
                recording=recording,
                wait=True,
                identification_age=identification_age,
            )
            return sent and wait_room(self.queue, (frame_set, recorder if recording else None), self._stopping)
        # only the submitting thread fills the queue: not full now, it has room after the send
        if self.queue.full() or not self.worker.submit(frame_set, counters, mode=self._mode, recording=recording):
            self.counters.dropped += 1
            return False
        self.queue.put_nowait((frame_set, recorder if recording else None))
        return True

    def end(self) -> None:
        """No frame set follows: the processing thread stops the daemon once it has taken those before."""
        wait_room(self.queue, END, self._stopping)

    def run(self) -> None:
        """The processing thread, until the daemon stops (or :meth:`end`)."""
        status_due_s = time.monotonic() + STATUS_INTERVAL_S
        self.worker.describe(self._description())
        period_start_s, period_frames = time.monotonic(), 0
        while not self._stopping.is_set():
            try:
                item = self.queue.get(timeout=TICK_S)
            except queue.Empty:
                item = None
            if item is END:
                log.info("finished: %d frame sets processed", self.frames)
                self._stopping.set()
                return
            if item is not None:
                self._one(*item)
                period_frames += 1
                self.notifier.alive(now_s=time.monotonic())
            self.requests.run()
            for tick in self._ticks:
                tick()
            now_s = time.monotonic()
            if now_s >= status_due_s:
                self.rate_hz = period_frames / (now_s - period_start_s)
                self.latency = _percentiles(self._latency_ns)
                self._latency_ns.clear()
                period_start_s, period_frames, status_due_s = now_s, 0, now_s + STATUS_INTERVAL_S
                status = self._status()
                self.worker.publish(messages.status(status, t_publish_ns=time.monotonic_ns()))
                dropped = self.counters.dropped + self.counters.errors
                self.notifier.status(
                    status_line(rate_hz=status.rate_hz, dropped_sets=dropped, lost_cameras=len(status.lost))
                )

    def _one(self, frame_set: FrameSet, recorder: Recorder | None) -> None:
        """What the processing thread does with a frame set submitted (for ``recorder``, if not None)."""
        started_ns = time.thread_time_ns()
        try:
            processed = self.worker.collect()
        except WorkerLost:
            raise
        except Exception:  # one bad frame set never stops the stream
            self.counters.errors += 1
            if self.counters.errors <= 10 or self.counters.errors % 1000 == 0:
                log.exception("frame %d: processing failed (%d so far)", frame_set.frame, self.counters.errors)
            for seen in self._seen:
                seen(frame_set, None)
            return
        self.counters.processed += 1
        self.frames += 1
        if self._live:
            self._latency_ns.append(processed.t_published_ns - frame_set.t_complete_ns)
        if recorder is not None:
            recorder.add_frame_set(frame_set, processed.messages)
        self.counters.publish_us += (time.thread_time_ns() - started_ns) // 1000
        if not self._ready and frame_set.complete:
            self._ready = True
            self.notifier.ready(f"{self._cameras} cameras, first frame set complete")
            log.info("ready: first complete frame set (frame %d)", frame_set.frame)
        for seen in self._seen:
            seen(frame_set, processed)

    def stages(self) -> dict[str, dict[str, int]]:
        """``status``'s ``processing`` and ``publish`` stages."""
        c, worker, published = self.counters, self.worker, self.worker.published
        return {
            "processing": {
                "dropped": c.dropped,
                "queued": self.queue.qsize(),
                "processed": c.processed,
                "errors": c.errors,
                "labelled": int(worker.labelled),
                "subject": int(worker.subject is not None),
                "static_frames": worker.static_frames,
                "busy_us": worker.cpu_us,
            },
            "publish": {"dropped": published.dropped, "sent": published.sent, "busy_us": c.publish_us},
        }


def _percentiles(latency_ns: Sequence[int]) -> messages.Latency:
    if not latency_ns:
        return messages.Latency()
    ms = sorted(x / 1e6 for x in latency_ns)
    return messages.Latency(p50=statistics.median(ms), p99=ms[min(len(ms) - 1, int(0.99 * len(ms)))], max=ms[-1])
