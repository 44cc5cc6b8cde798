"""The processing stage and the publisher in a process of their own: :class:`ProcessWorker` offers the calls of
:class:`~mocapd.daemon.stages.process.Processor` that the runtime makes, and a worker process (:mod:`.worker`) runs the
Processor itself, makes the frame set's messages and publishes them on the PUB socket
(:class:`~mocapd.daemon.service.publish.Publisher`), which it binds.

Why: processing a frame set is about 1.4 ms of Python and small numpy calls (``bench/bench_process.py``). In the
daemon's process it shares one interpreter lock with eight camera threads, the trigger's threads and the assembler,
each waking hundreds of times a second; on this 2-core machine at 100 Hz that left it a tenth of a core, 19 frame
sets a second, while the same work (then 2.7 ms) in a process of its own, on the same loaded machine, took 3.7 ms a
set. Only frame sets (centroids) go to the worker: pixels never leave the camera threads. The messages go out from
where they are made: handing them back to the daemon's processing thread to publish cost 1.2 ms of the latency
(median, at 50 Hz), the time that thread took to get the interpreter lock back from the camera threads. The daemon's
own messages (``status``, ``description``, ``calibration``) go to the worker to be published; the worker re-sends
the description when due.

Frame sets go to the worker without waiting (:meth:`ProcessWorker.submit`, from the assembler thread): the worker
takes each as soon as it is free, so neither the processing thread's wake-up nor the answer's trip back stands
between a frame set and its pose. Their answers (:class:`Processed`) are collected in the order submitted
(:meth:`ProcessWorker.collect`, by the processing thread). Every other call sends its arguments and waits for its
answer, which comes after those of the frame sets sent before it: it applies from the next frame set on. An error
raised by the stage comes back and is raised again; a worker that has gone is
:class:`~mocapd.daemon.core.worker.WorkerLost`. Frame sets cross the link packed (:func:`pack`, :func:`unpack`), each
field of the centroids as one array over all cameras: eight cameras' frame set is packed and pickled in 0.035 ms
instead of 0.09 (eight Centroids of six arrays each), and unpickled and unpacked in 0.035 ms instead of 0.06.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import pickle
import queue
import socket
import threading
import time
from collections import deque
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from mocapd.daemon.core import log as logs
from mocapd.daemon.core import realtime, worker
from mocapd.daemon.core.config import CorrespondConfig, LabellingConfig, PublishConfig, TrackingConfig
from mocapd.daemon.core.errors import MocapError
from mocapd.daemon.rig.calfile import Calibration
from mocapd.daemon.stages.assemble import CameraSyncStats, FrameSet
from mocapd.daemon.stages.detect import Centroids
from mocapd.daemon.stages.model.markerset import MarkerSet
from mocapd.daemon.stages.model.subject import Subject
from mocapd.daemon.stages.process import IdentificationStatus, Processor
from mocapd.daemon.wire import messages

from .publish import Publisher

NAME = "the processing worker"
log = logging.getLogger(__name__)
LINK_BUFFER_BYTES = 4 << 20
"""The send buffer asked for on the daemon's end of the link (the kernel grants at most ``net.core.wmem_max``)."""
MESSAGE_OVERHEAD_BYTES = 1024
"""What the kernel charges a message on the link beyond its bytes (its buffer's bookkeeping), at most."""


@dataclasses.dataclass(frozen=True)
class Published:
    """The worker's publisher's counters (:class:`~mocapd.daemon.service.publish.Publisher`)."""

    sent: int = 0
    dropped: int = 0


class StaticOutcome(NamedTuple):
    """How static capture ``run`` (:meth:`ProcessWorker.capture_static`) ended, on the ``frames`` frame sets from
    frame ``first_frame`` to ``last_frame``: the subject and the markers not found, or the error (the pose was not
    labelled: a MocapError, or a RuntimeError with the text of another)."""

    run: int
    first_frame: int
    last_frame: int
    frames: int
    labelled: tuple[Subject, tuple[str, ...]] | Exception


class Processed(NamedTuple):
    """What the worker did with one frame set: when its first message had been published (CLOCK_MONOTONIC, ns),
    the messages (``[topic, json]``) for the recorder when it was submitted ``recording`` (none otherwise: they
    would cross the link for nothing), the outcome of the static capture it ended, if any, and the frame sets the
    static capture under way holds after it (0: none is)."""

    t_published_ns: int
    messages: list[list[bytes]]
    static: StaticOutcome | None = None
    static_frames: int = 0


class ProcessWorker:
    """A :class:`~mocapd.daemon.stages.process.Processor` of ``calibration``, ``markerset``, ``subject``,
    ``min_markers`` and the stages' settings ``correspond``, ``labelling`` and ``tracking``, and a
    :class:`~mocapd.daemon.service.publish.Publisher` bound as ``publish`` says, in a worker process (under SCHED_FIFO
    at
    ``realtime_priority`` when that is not 0 and is permitted: :mod:`.realtime`).
    :attr:`subject`, :attr:`labelled`, :attr:`static_missing` and :attr:`static_frames` mirror the worker's,
    :attr:`published` its publisher's counters and :attr:`identification` its processor's
    (:meth:`Processor.identification`, None before the first answer) as of the last answer. :attr:`endpoint` is the
    PUB socket's. :attr:`cpu_us` is the worker's CPU time spent on the calls so far (µs). A binding that fails is the
    ConfigError of :func:`~mocapd.daemon.service.sockets.bind`. :meth:`close` stops the worker (and closes the socket).

    A thread of its own reads the worker's answers as they come, so that the worker never waits to send one.
    :meth:`submit` may be called from any thread; :meth:`collect` and the calls from one thread only (the processing
    thread).

    The subject is identified from its geometry in a worker of the worker's (``identify_in_worker``, the daemon's
    way: the frame sets do not wait for it; :mod:`.identify.background`), or in the frame set that asks for it (the
    labels a :class:`~mocapd.daemon.stages.process.Processor` in this process would give); without a subject, with
    ``template``, from the marker set's template until it is calibrated from its walking (``model.template``)."""

    def __init__(
        self,
        calibration: Calibration,
        markerset: MarkerSet,
        *,
        subject: Subject | None = None,
        min_markers: int = 3,
        correspond: CorrespondConfig = CorrespondConfig(),
        labelling: LabellingConfig = LabellingConfig(),
        tracking: TrackingConfig = TrackingConfig(),
        publish: PublishConfig,
        realtime_priority: int = 0,
        identify_in_worker: bool = True,
        template: bool = False,
    ):
        self._process, self._link = worker.spawn(__name__)
        self.budget_bytes = 0
        """The bytes of frame sets not answered yet that the link may hold, each counted with
        :data:`MESSAGE_OVERHEAD_BYTES`: half its send buffer, so that a frame set's send does not wait for the
        worker (the daemon's own calls, a few kilobytes, are not counted). Beyond them :meth:`submit` refuses the
        frame set."""
        self._send_lock = threading.Lock()
        self._sent: deque[int] = deque()
        """The requests sent and not answered yet, in order: each frame set's size (bytes), 0 for a call (appended
        under the send lock, taken by the reader)."""
        self._sent_bytes = self._answered_bytes = 0
        """The frame sets' bytes sent (under the send lock) and answered (by the reader)."""
        self._answers: queue.SimpleQueue[tuple | worker.WorkerLost] = queue.SimpleQueue()
        """The frame sets' answers, for :meth:`collect`."""
        self._replies: queue.SimpleQueue[tuple | worker.WorkerLost] = queue.SimpleQueue()
        """The other calls' answers."""
        self._captures = 0
        self.cpu_us = 0
        self.published = Published()
        self.identification: IdentificationStatus | None = None
        self.labelled = False
        self._reader: threading.Thread | None = None
        try:
            end = socket.socket(fileno=self._link.fileno())
            try:
                end.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, LINK_BUFFER_BYTES)
                self.budget_bytes = end.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF) // 2
            finally:
                end.detach()  # the link keeps the descriptor
            self._link.send(
                (
                    (calibration, markerset),
                    {
                        "subject": subject,
                        "min_markers": min_markers,
                        "correspond": correspond,
                        "labelling": labelling,
                        "tracking": tracking,
                        "identify_in_worker": identify_in_worker,
                        "template": template,
                    },
                    publish,
                    realtime_priority,
                    logging.getLevelName(logging.getLogger().getEffectiveLevel()),
                )
            )
            worker.started(self._link, NAME)
            self._reader = threading.Thread(
                target=self._read, args=(self._link,), name="processing-answers", daemon=True
            )
            self._reader.start()
            self.endpoint: str = self._call("endpoint")
        except BaseException:
            self.close()
            raise
        self.subject = subject
        self.static_missing: tuple[str, ...] = ()
        """The markers the last static labelling did not find."""
        self.static_frames = 0
        """The frame sets the worker's static capture under way holds, as of the last frame set collected (0: no
        capture is under way)."""

    def submit(
        self,
        frame_set: FrameSet,
        counters: Mapping[str, CameraSyncStats],
        *,
        mode: str,
        recording: bool,
        wait: bool = False,
    ) -> bool:
        """Send ``frame_set`` to be processed and its messages published
        (:func:`~mocapd.daemon.wire.messages.of_result`), without waiting for that; :meth:`collect` gives what came of
        it. False, and nothing sent, when the worker has :attr:`budget_bytes` of frame sets to answer already (``wait``:
        send anyway, waiting for room on the link if need be, as a replay does)."""
        return self._send("messages", (pack(frame_set), counters, mode, recording), frame_set=True, wait=wait)

    def collect(self) -> Processed:
        """What came of the oldest frame set submitted and not collected yet (waiting for it); its processing error
        raised again."""
        t_published_ns, made, static, self.static_frames = self._value(self._answers)
        if static is None:
            return Processed(t_published_ns, made, None, self.static_frames)
        static = StaticOutcome(*static)
        if not isinstance(static.labelled, Exception):
            (self.subject, self.static_missing), self.labelled = static.labelled, True
        return Processed(t_published_ns, made, static, self.static_frames)

    def publish(self, message: list[bytes]) -> None:
        """Publish one of the daemon's own messages (``[topic, json]``)."""
        self._call("publish", message)

    def describe(self, description: messages.Description) -> None:
        """Set the description the worker publishes (:meth:`~mocapd.daemon.service.publish.Publisher.describe`)."""
        self._call("describe", description)

    def capture_static(self, frames: int, *, calibrate: bool, retry: bool) -> int:
        """Label the static pose from the next ``frames`` frame sets submitted (the subject standing still), and
        with ``calibrate`` (or without a subject) calibrate the subject from them, as :meth:`Processor.start` does;
        with ``retry``, on the next ones again until that succeeds. Another capture under way is given up. The
        capture's number: the :class:`StaticOutcome` of the frame set that ends it says how it went."""
        self._captures += 1
        self._call("capture_static", self._captures, frames, calibrate, retry)
        return self._captures

    def end_static(self, run: int) -> None:
        """Give up static capture ``run`` (:meth:`capture_static`) if it is still under way: from the next frame set
        submitted, none is kept for it, and it has no outcome."""
        self._call("end_static", run)

    def replace(self, *, calibration: Calibration | None = None, subject: Subject | None = None) -> None:
        """As :meth:`Processor.replace`, from the next frame set submitted."""
        self._call("replace", calibration, subject)
        if subject is not None:
            self.subject = subject

    def close(self) -> None:
        if not self._send_lock.acquire(timeout=worker.STOP_TIMEOUT_S):
            self._process.kill()  # a send waits on a worker that does not read: it fails now
            self._send_lock.acquire()
        link, self._link = self._link, None
        self._send_lock.release()
        if link is not None:
            worker.stop(self._process, link, reader=self._reader)

    def _call(self, request: str, *args: Any) -> Any:
        self._send(request, args, frame_set=False, wait=True)
        return self._value(self._replies)

    def _send(self, request: str, args: tuple, *, frame_set: bool, wait: bool) -> bool:
        data = pickle.dumps((request, args), pickle.HIGHEST_PROTOCOL)
        with self._send_lock:
            if self._link is None:
                raise worker.WorkerLost(f"{NAME} was stopped")
            size = len(data) + MESSAGE_OVERHEAD_BYTES if frame_set else 0
            if size:
                if not wait and self._sent_bytes - self._answered_bytes + size > self.budget_bytes:
                    return False
                self._sent_bytes += size
            self._sent.append(size)
            try:
                self._link.send_bytes(data)
            except OSError as e:
                raise worker.WorkerLost(f"{NAME} has gone ({e or type(e).__name__})") from e
        return True

    def _read(self, link) -> None:
        """The reader thread: each answer to the queue of its kind, until the link ends, or anything else stops it;
        then WorkerLost to both queues."""
        try:
            while True:
                try:
                    answer = link.recv()
                except (EOFError, OSError):
                    raise
                except Exception as e:  # read whole, but did not unpickle: that request failed
                    answer = (
                        False,
                        RuntimeError(f"its answer did not load: {type(e).__name__}: {e}"),
                        0,
                        tuple(dataclasses.astuple(self.published)),
                        self.identification,
                    )
                size = self._sent.popleft()
                self._answered_bytes += size
                self.cpu_us += answer[2]
                self.published = Published(*answer[3])
                if answer[4] is not None:
                    self.identification = answer[4]
                    self.labelled = self.labelled or answer[4].acquisitions > 0  # identified in its own posture
                (self._answers if size else self._replies).put(answer)
        except Exception as e:
            lost = worker.WorkerLost(f"{NAME} has gone ({e or type(e).__name__})")
            self._answers.put(lost)
            self._replies.put(lost)

    @staticmethod
    def _value(answers: queue.SimpleQueue) -> Any:
        """The next answer's value (waiting for it); the error it carries raised again. WorkerLost stays in the
        queue, for whoever waits next."""
        answer = answers.get()
        if isinstance(answer, worker.WorkerLost):
            answers.put(answer)
            raise answer
        ok, value = answer[:2]
        if not ok:
            raise value
        return value


_FIELDS = tuple(f.name for f in dataclasses.fields(Centroids))
_SCALARS, _ARRAYS = _FIELDS[: _FIELDS.index("uv_px")], _FIELDS[_FIELDS.index("uv_px") :]
"""A :class:`~mocapd.daemon.stages.detect.Centroids` lists the frame's identity and timing first, then its arrays, from
``uv_px`` on: :func:`pack` sends each array field as one array over the cameras."""
_HEADER = tuple(f.name for f in dataclasses.fields(FrameSet) if f.name != "centroids")


def pack(frame_set: FrameSet) -> tuple:
    """``frame_set`` as plain values for the link: its own fields but the centroids; whether each camera is present
    (bool per camera); per present camera, its centroids' other fields (:data:`_SCALARS`) and count; and per array
    field (:data:`_ARRAYS`), the present cameras' arrays end to end. :func:`unpack` makes the frame set again."""
    members = [c for c in frame_set.centroids if c is not None]
    return (
        tuple(getattr(frame_set, name) for name in _HEADER),
        tuple(c is not None for c in frame_set.centroids),
        tuple(tuple(getattr(c, name) for name in _SCALARS) for c in members),
        tuple(len(c) for c in members),
        tuple(np.concatenate([getattr(c, name) for c in members]) for name in _ARRAYS) if members else (),
    )


def unpack(packed: tuple) -> FrameSet:
    """The frame set of :func:`pack`, with the same values; each camera's arrays are views into the packed ones."""
    header, present, scalars, counts, arrays = packed
    ends = list(itertools.accumulate(counts))
    members = iter(
        [Centroids(*values, *[a[end - n : end] for a in arrays]) for values, n, end in zip(scalars, counts, ends)]
    )
    return FrameSet(**dict(zip(_HEADER, header)), centroids=tuple(next(members) if p else None for p in present))


@dataclasses.dataclass
class _Capture:
    """A static capture under way in the worker: the next ``frames`` frame sets, labelled (and with ``calibrate``,
    the subject calibrated from them) once they are all in; tried again on the next ones when that fails (``retry``).
    ``run`` names it in the outcome."""

    run: int
    frames: int
    calibrate: bool
    retry: bool
    sets: list[FrameSet] = dataclasses.field(default_factory=list)


class _Worker:
    """What the worker serves: a Processor, a Publisher and the static capture under way, if any. Each request
    (:data:`REQUESTS`) is the method of its name."""

    def __init__(self, processor: Processor, publisher: Publisher):
        self.processor, self.publisher = processor, publisher
        self.capture: _Capture | None = None

    def messages(
        self, frame_set: tuple, counters: Mapping[str, CameraSyncStats], mode: str, recording: bool
    ) -> tuple[int, list[list[bytes]], tuple | None, int]:
        """The fields of a :class:`Processed` (this module is ``__main__`` here: the daemon makes it)."""
        fs = unpack(frame_set)
        made, t_published_ns = [], 0
        for message in messages.of_result(self.processor.process(fs), counters, mode=mode, recording=recording):
            self.publisher.publish(message)
            made.append(message)
            t_published_ns = t_published_ns or time.monotonic_ns()
        static = None if self.capture is None else self._static(fs)
        self.processor.predict()
        held = 0 if self.capture is None else len(self.capture.sets)
        return t_published_ns, made if recording else [], static, held

    def _static(self, frame_set: FrameSet) -> tuple | None:
        """Add ``frame_set`` to the capture; once it has them all, label them: the fields of a
        :class:`StaticOutcome`."""
        capture = self.capture
        capture.sets.append(frame_set)
        if len(capture.sets) < capture.frames:
            return None
        sets, first, last = capture.sets, capture.sets[0].frame, frame_set.frame
        capture.sets = []
        if not capture.retry:
            self.capture = None
        try:
            subject = self.processor.start(
                sets, calibrate=capture.calibrate, static=f"{len(sets)} live frame sets from frame {first}"
            )
        except MocapError as e:
            return capture.run, first, last, len(sets), e
        except Exception as e:  # a bug: the capture ends all the same, and says why
            log.exception("static capture %d failed", capture.run)
            return capture.run, first, last, len(sets), RuntimeError(f"{type(e).__name__}: {e}")
        self.capture = None
        labels = self.processor.pipeline.static_labels  # (None: identified in its own posture already)
        missing = tuple(labels.missing) if labels is not None else self.processor.unlabelled()
        return capture.run, first, last, len(sets), (subject, missing)

    def capture_static(self, run: int, frames: int, calibrate: bool, retry: bool) -> None:
        self.capture = _Capture(run, frames, calibrate, retry)

    def end_static(self, run: int) -> None:
        if self.capture is not None and self.capture.run == run:
            self.capture = None

    def replace(self, calibration: Calibration | None, subject: Subject | None) -> None:
        self.processor.replace(calibration=calibration, subject=subject)

    def publish(self, message: list[bytes]) -> None:
        self.publisher.publish(message)

    def describe(self, description: messages.Description) -> None:
        self.publisher.describe(description, now_s=time.monotonic())

    def endpoint(self) -> str:
        return self.publisher.endpoint


REQUESTS = frozenset({"messages", "capture_static", "end_static", "replace", "publish", "describe", "endpoint"})


def _serve(link) -> None:
    """The worker: a Processor and a Publisher of what the first message gives (the Processor's arguments, the
    publisher's settings, the priority and the daemon's log level), answering ``(request, args)`` with ``(ok, value,
    cpu_us, (sent, dropped), identification)`` until told to stop (None) or the link closes; between requests, the
    description is re-sent when due."""
    args, kwargs, publish, priority, level = link.recv()
    logs.configure(level)
    realtime.use(priority, who=NAME)  # before the publisher's socket starts libzmq's threads
    served = worker.set_up(link, lambda: _Worker(Processor(*args, **kwargs), Publisher(publish)))
    if served is None:
        return
    try:
        while True:
            try:
                request = link.recv() if link.poll(publish.description_interval_s) else ()
            except (EOFError, OSError):
                return
            if request is None:
                return
            if request:
                _answer(link, served, *request)
            served.publisher.tick(now_s=time.monotonic())
    finally:
        served.publisher.close()
        served.processor.close()


def _answer(link, served: _Worker, name: str, args: tuple) -> None:
    started_ns = time.thread_time_ns()
    try:
        if name not in REQUESTS:
            raise ValueError(f"no request {name!r}")
        reply = (True, getattr(served, name)(*args))
    except MocapError as e:
        reply = (False, e)
    except Exception as e:  # the daemon counts it and goes on; it may not unpickle, so text
        reply = (False, RuntimeError(f"{type(e).__name__}: {e}"))
    publisher = served.publisher
    link.send(
        (
            *reply,
            (time.thread_time_ns() - started_ns) // 1000,
            (publisher.sent, publisher.dropped),
            served.processor.identification(),
        )
    )


if __name__ == "__main__":
    _serve(worker.parent_link())
