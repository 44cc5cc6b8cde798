"""The processing stage and the publisher in a process of their own: :class:`ProcessWorker` offers the calls of
:class:`~mocapd.daemon.stages.process.Processor` that the runtime makes, and a worker process (:mod:`.worker`) runs the
Processor itself, makes the frame set's messages and publishes them on the PUB socket
(:class:`~mocapd.daemon.service.publish.Publisher`), which it binds.

The worker has an interpreter lock of its own: the daemon's camera threads, trigger threads and assembler do not take
it from the processing stage. Only frame sets (centroids) go to the worker: pixels never leave the camera threads.
The messages go out from where they are made, the worker, not handed back to the daemon to publish. The daemon's own
messages (``status``, ``description``, ``calibration``) go to the worker to be published; the worker re-sends the
description when due. (What this costs and saves: ``docs/daemon.md``, "The processing worker".)

Frame sets go to the worker without waiting (:meth:`ProcessWorker.submit`, from the assembler thread): the worker
takes each as soon as it is free, so neither the processing thread's wake-up nor the answer's trip back stands
between a frame set and its pose. Their answers (:class:`Processed`) are collected in the order submitted
(:meth:`ProcessWorker.collect`, by the processing thread). Every other call sends its arguments and waits for its
answer, which comes after those of the frame sets sent before it: it applies from the next frame set on. An error
raised by the stage comes back and is raised again; a worker that has gone is
:class:`~mocapd.daemon.core.worker.WorkerLost`.

The link's messages (:data:`PROCESSING`, :mod:`mocapd.daemon.core.link`): the worker is set up from a :class:`Start`,
and each request (:class:`ProcessFrameSet`, :class:`CaptureStatic`, :class:`EndStatic`, :class:`Replace`,
:class:`Publish`, :class:`Describe`, :class:`AskEndpoint`) has one reply, in order: :class:`FrameSetProcessed`,
:class:`Done`, :class:`EndpointIs`, or :class:`Failed` with the error. A request the worker cannot read (another
version of the protocol, say) is answered with that error, and the worker goes on. A frame set crosses the link as
:class:`FrameSets` writes it: each field of the centroids as one array over all the cameras.
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from mocapd.daemon.core import link, realtime, worker
from mocapd.daemon.core import log as logs
from mocapd.daemon.core.config import CorrespondConfig, DaemonConfig, LabellingConfig, PublishConfig, TrackingConfig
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

PROCESSING = link.Protocol("the processing link", b"MPRC", 1)
"""The messages between the daemon and its processing worker. Its version changes whenever one of them does (the
frame sets' and counters' codecs, :class:`FrameSets` and :class:`Counters`, included)."""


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


# --- the link's codecs -------------------------------------------------------------------------------------------

_SET_FIELDS = ("frame", "run", "index", "t_board_us", "t_trigger_ns", "t_complete_ns", "camera_ids", "centroids")
_SET_FIELDS += ("skew_ns",)
_CENTROID_SCALARS = ("camera_id", "frame_id", "trigger_index", "t_device_ns", "t_host_ns")
_CENTROID_ARRAYS = ("uv_px", "raw_px", "area_px", "diameter_px", "roundness", "flags")
for _cls, _names in ((FrameSet, _SET_FIELDS), (Centroids, _CENTROID_SCALARS + _CENTROID_ARRAYS)):
    if tuple(f.name for f in dataclasses.fields(_cls)) != _names:  # a field the codec would leave out
        raise TypeError(
            f"{PROCESSING.name}: FrameSets writes the {_cls.__name__} fields {', '.join(_names)}, and it has "
            f"{', '.join(f.name for f in dataclasses.fields(_cls))}: update FrameSets and the protocol's version"
        )
_SET = struct.Struct("<7qB")
"""A frame set's numbers: ``frame``, ``run``, ``index``, ``t_board_us``, ``t_trigger_ns``, ``t_complete_ns``,
``skew_ns`` (0 for None), then which of ``run``, ``index``, ``t_board_us`` and ``skew_ns`` are None (bits 0 to 3)."""
_MEMBER = "qqqqq?"
"""A present camera's numbers (one :mod:`struct` of them all, ``<`` and these items per camera): ``frame_id``,
``trigger_index`` (0 for None), ``t_device_ns``, ``t_host_ns``, its centroids' count, and whether ``trigger_index``
is None."""


_LAYOUTS: dict[int, struct.Struct] = {}


def _members(n: int) -> struct.Struct:
    """The numbers of ``n`` present cameras (:data:`_MEMBER`)."""
    layout = _LAYOUTS.get(n)
    if layout is None:
        layout = struct.Struct("<" + _MEMBER * n)
        if n <= 64:
            _LAYOUTS[n] = layout
    return layout


class FrameSets(link.Codec):
    """A :class:`~mocapd.daemon.stages.assemble.FrameSet`: its numbers (:data:`_SET`), its camera ids, whether each
    camera is present (a byte each), the present cameras' ids and numbers (:data:`_MEMBER`), and per array field of
    the centroids (``uv_px`` ... ``flags``) the present cameras' arrays end to end (:class:`~.link.Array`: each
    field's dtype and shape as they are). Read back with the same values; each camera's arrays are views into the
    message's."""

    def write(self, fs: FrameSet, out: list) -> None:
        nones = (fs.run is None) | (fs.index is None) << 1 | (fs.t_board_us is None) << 2 | (fs.skew_ns is None) << 3
        out.append(
            _SET.pack(
                fs.frame,
                fs.run or 0,
                fs.index or 0,
                fs.t_board_us or 0,
                fs.t_trigger_ns,
                fs.t_complete_ns,
                fs.skew_ns or 0,
                nones,
            )
        )
        link.TEXTS.write(fs.camera_ids, out)
        link.BYTES.write(bytes(c is not None for c in fs.centroids), out)
        members = [c for c in fs.centroids if c is not None]
        link.TEXTS.write([c.camera_id for c in members], out)
        numbers = []
        for c in members:
            trigger = c.trigger_index
            numbers += (c.frame_id, trigger or 0, c.t_device_ns, c.t_host_ns, len(c), trigger is None)
        out.append(_members(len(members)).pack(*numbers))
        if members:
            for name in _CENTROID_ARRAYS:
                link.ARRAY.write(np.concatenate([getattr(c, name) for c in members]), out)

    def read(self, buf: memoryview, at: int) -> tuple[FrameSet, int]:
        frame, run, index, t_board_us, t_trigger_ns, t_complete_ns, skew_ns, nones = _SET.unpack_from(buf, at)
        camera_ids, at = link.TEXTS.read(buf, at + _SET.size)
        present, at = link.BYTES.read(buf, at)
        member_ids, at = link.TEXTS.read(buf, at)
        layout = _members(len(member_ids))
        numbers = layout.unpack_from(buf, at)
        at += layout.size
        members = []
        if member_ids:
            arrays = []
            for _ in _CENTROID_ARRAYS:
                array, at = link.ARRAY.read(buf, at)
                arrays.append(array)
            uv, raw, area, diameter, roundness, flags = arrays
            end, each = 0, iter(numbers)
            for camera_id, frame_id, trigger, t_device_ns, t_host_ns, n, no_trigger in zip(member_ids, *[each] * 6):
                start, end = end, end + n
                members.append(
                    Centroids(
                        camera_id,
                        frame_id,
                        None if no_trigger else trigger,
                        t_device_ns,
                        t_host_ns,
                        uv[start:end],
                        raw[start:end],
                        area[start:end],
                        diameter[start:end],
                        roundness[start:end],
                        flags[start:end],
                    )
                )
            if any(len(a) != end for a in arrays):
                raise ValueError(f"arrays of {[len(a) for a in arrays]} centroids for {end}")
        if len(present) != len(camera_ids) or sum(present) != len(members) or max(present, default=0) > 1:
            raise ValueError(f"{len(camera_ids)} cameras, {bytes(present)} present, {len(members)} with centroids")
        members = iter(members)
        fs = FrameSet(
            frame,
            None if nones & 1 else run,
            None if nones & 2 else index,
            None if nones & 4 else t_board_us,
            t_trigger_ns,
            t_complete_ns,
            camera_ids,
            tuple(next(members) if p else None for p in present),
            None if nones & 8 else skew_ns,
        )
        return fs, at


_STATS = tuple(f.name for f in dataclasses.fields(CameraSyncStats))


class Counters(link.Codec):
    """The per-camera counters (camera id → :class:`~mocapd.daemon.stages.assemble.CameraSyncStats`): the camera
    ids, then each camera's counters as int64s, in the order of the dataclass's fields. Read back as a dict."""

    def write(self, counters: Mapping[str, CameraSyncStats], out: list) -> None:
        link.TEXTS.write(tuple(counters), out)
        values = [getattr(stats, name) for stats in counters.values() for name in _STATS]
        out.append(struct.pack(f"<{len(values)}q", *values))

    def read(self, buf: memoryview, at: int) -> tuple[dict[str, CameraSyncStats], int]:
        ids, at = link.TEXTS.read(buf, at)
        n = len(_STATS)
        values = struct.unpack_from(f"<{len(ids) * n}q", buf, at)
        counters = {cid: CameraSyncStats(*values[k * n : (k + 1) * n]) for k, cid in enumerate(ids)}
        return counters, at + 8 * len(values)


class StaticOutcomes(link.Codec):
    """A :class:`StaticOutcome`: its four numbers, then what it labelled or the error, pickled."""

    _NUMBERS = struct.Struct("<4q")

    def write(self, outcome: StaticOutcome, out: list) -> None:
        out.append(self._NUMBERS.pack(outcome.run, outcome.first_frame, outcome.last_frame, outcome.frames))
        link.PICKLED.write(outcome.labelled, out)

    def read(self, buf: memoryview, at: int) -> tuple[StaticOutcome, int]:
        numbers = self._NUMBERS.unpack_from(buf, at)
        labelled, at = link.PICKLED.read(buf, at + self._NUMBERS.size)
        return StaticOutcome(*numbers, labelled), at


FRAME_SETS = FrameSets()
COUNTERS = Counters()
MESSAGES = link.Many(link.Many(link.BYTES, list), list)
"""Multipart messages, each a list of frames (``[topic, json]``), in a list."""


def encode_frame_set(frame_set: FrameSet) -> bytes:
    """``frame_set`` as the link writes it (:class:`FrameSets`)."""
    out: list = []
    FRAME_SETS.write(frame_set, out)
    return b"".join(out)


def decode_frame_set(data: bytes | bytearray | memoryview) -> FrameSet:
    """The frame set of :func:`encode_frame_set`; ValueError (struct.error) for bytes that are not one, whole."""
    fs, end = FRAME_SETS.read(memoryview(data), 0)
    if end != len(data):
        raise ValueError(f"a frame set with {len(data) - end} bytes beyond its end")
    return fs


# --- the link's messages: the requests ---------------------------------------------------------------------------


@PROCESSING.message(16)
@dataclasses.dataclass(frozen=True)
class Start:
    """What the worker sets up from: the Processor's arguments, the publisher's settings, the real-time priority and
    the daemon's log level (:class:`ProcessWorker`)."""

    calibration: Calibration = link.field(link.PICKLED)
    markerset: MarkerSet = link.field(link.PICKLED)
    subject: Subject | None = link.field(link.PICKLED)
    min_markers: int
    correspond: CorrespondConfig = link.field(link.PICKLED)
    labelling: LabellingConfig = link.field(link.PICKLED)
    tracking: TrackingConfig = link.field(link.PICKLED)
    identify_in_worker: bool
    template: bool
    recorded: bool
    publish: PublishConfig = link.field(link.PICKLED)
    realtime_priority: int
    log_level: str


@PROCESSING.message(17)
@dataclasses.dataclass(frozen=True)
class ProcessFrameSet:
    """Process ``frame_set`` and publish its messages (:meth:`ProcessWorker.submit`)."""

    frame_set: FrameSet = link.field(FRAME_SETS)
    counters: Mapping[str, CameraSyncStats] = link.field(COUNTERS)
    mode: str
    recording: bool
    identification_age: int | None = link.field(link.Maybe(link.INT), default=None)
    """A replay's: the ``identification_age`` the frame set's recorded labels had (:meth:`ProcessWorker.submit`)."""


@PROCESSING.message(18)
@dataclasses.dataclass(frozen=True)
class CaptureStatic:
    """:meth:`ProcessWorker.capture_static`."""

    run: int
    frames: int
    calibrate: bool
    retry: bool


@PROCESSING.message(19)
@dataclasses.dataclass(frozen=True)
class EndStatic:
    """:meth:`ProcessWorker.end_static`."""

    run: int


@PROCESSING.message(20)
@dataclasses.dataclass(frozen=True)
class Replace:
    """:meth:`ProcessWorker.replace` (None: keep it)."""

    calibration: Calibration | None = link.field(link.PICKLED)
    subject: Subject | None = link.field(link.PICKLED)


@PROCESSING.message(21)
@dataclasses.dataclass(frozen=True)
class Publish:
    """Publish one of the daemon's messages (``[topic, json]``)."""

    message: list[bytes] = link.field(link.Many(link.BYTES, list))


@PROCESSING.message(22)
@dataclasses.dataclass(frozen=True)
class Describe:
    """Set the description the worker publishes."""

    description: messages.Description = link.field(link.PICKLED)


@PROCESSING.message(23)
@dataclasses.dataclass(frozen=True)
class AskEndpoint:
    """The endpoint of the worker's PUB socket (:class:`EndpointIs`)."""


# --- the replies -------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class WorkerState:
    """What every reply carries: the worker's CPU time on the request (µs), its publisher's counters, and its
    processor's identification (:meth:`~mocapd.daemon.stages.process.Processor.identification`)."""

    cpu_us: int
    published: Published = link.field(link.Record(Published))
    identification: IdentificationStatus = link.field(link.Record(IdentificationStatus))


_STATE = link.Record(WorkerState)


@PROCESSING.message(32)
@dataclasses.dataclass(frozen=True)
class FrameSetProcessed:
    """The reply to a :class:`ProcessFrameSet`: the fields of a :class:`Processed`."""

    t_published_ns: int
    messages: list[list[bytes]] = link.field(MESSAGES)
    static: StaticOutcome | None = link.field(link.Maybe(StaticOutcomes()))
    static_frames: int
    state: WorkerState = link.field(_STATE)


@PROCESSING.message(33)
@dataclasses.dataclass(frozen=True)
class Done:
    """The reply to a request that gives nothing back."""

    state: WorkerState = link.field(_STATE)


@PROCESSING.message(34)
@dataclasses.dataclass(frozen=True)
class EndpointIs:
    """The reply to :class:`AskEndpoint`."""

    endpoint: str
    state: WorkerState = link.field(_STATE)


@PROCESSING.message(35)
@dataclasses.dataclass(frozen=True)
class Failed:
    """The reply to a request that failed: one of mocapd's errors, or a RuntimeError with the text of another.
    ``state`` is None when the daemon could not read the reply, and made this one in its place."""

    error: Exception = link.field(link.PICKLED)
    state: WorkerState | None = link.field(link.Maybe(_STATE))


_REPLIES = (FrameSetProcessed, Done, EndpointIs, Failed)


class ProcessWorker:
    """A :class:`~mocapd.daemon.stages.process.Processor` of ``calibration``, ``markerset``, ``subject``,
    ``min_markers`` and the stages' settings ``correspond``, ``labelling`` and ``tracking``, and a
    :class:`~mocapd.daemon.service.publish.Publisher` bound as ``publish`` says, in a worker process (under SCHED_FIFO
    at ``realtime_priority`` when that is not 0 and is permitted: :mod:`.realtime`).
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
    ``template``, from the marker set's template until it is calibrated from its walking (``model.template``). With
    ``recorded``, the frame sets are a recording's (a replay): identified in the frame set that asks, each answer
    taken in the frame set the recording took it in (:meth:`submit`'s ``identification_age``)."""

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
        recorded: bool = False,
    ):
        self._process, self._link = worker.spawn(__name__, PROCESSING)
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
        self._answers: queue.SimpleQueue[Any] = queue.SimpleQueue()
        """The frame sets' replies (or WorkerLost), for :meth:`collect`."""
        self._replies: queue.SimpleQueue[Any] = queue.SimpleQueue()
        """The other calls' replies (or WorkerLost)."""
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
                Start(
                    calibration,
                    markerset,
                    subject,
                    min_markers,
                    correspond,
                    labelling,
                    tracking,
                    identify_in_worker,
                    template,
                    recorded,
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
            self.endpoint: str = self._call(AskEndpoint()).endpoint
        except BaseException:
            self.close()
            raise
        self.subject = subject
        self.static_missing: tuple[str, ...] = ()
        """The markers the last static labelling did not find."""
        self.static_frames = 0
        """The frame sets the worker's static capture under way holds, as of the last frame set collected (0: no
        capture is under way)."""

    @classmethod
    def configured(
        cls,
        config: DaemonConfig,
        calibration: Calibration,
        markerset: MarkerSet,
        subject: Subject | None,
        *,
        replay: bool = False,
        recorded: bool = False,
    ) -> ProcessWorker:
        """The worker of a daemon configured by ``config`` (its ``[model]``, ``[correspond]``, ``[labelling]``,
        ``[tracking]``, ``[publish]`` and ``pipeline.realtime_priority``). A ``replay``'s identifies in the worker
        itself: each answer taken where the session says (``recorded``), or at once (each frame set waits for its
        labels, the same every time)."""
        return cls(
            calibration,
            markerset,
            subject=subject,
            min_markers=config.model.min_tracking_markers,
            correspond=config.correspond,
            labelling=config.labelling,
            tracking=config.tracking,
            publish=config.publish,
            realtime_priority=config.pipeline.realtime_priority,
            identify_in_worker=not replay,
            template=config.model.template,
            recorded=recorded,
        )

    def submit(
        self,
        frame_set: FrameSet,
        counters: Mapping[str, CameraSyncStats],
        *,
        mode: str,
        recording: bool,
        wait: bool = False,
        identification_age: int | None = None,
    ) -> bool:
        """Send ``frame_set`` to be processed and its messages published
        (:func:`~mocapd.daemon.wire.messages.of_result`), without waiting for that; :meth:`collect` gives what came of
        it. False, and nothing sent, when the worker has :attr:`budget_bytes` of frame sets to answer already (``wait``:
        send anyway, waiting for room on the link if need be, as a replay does). ``identification_age``: the
        recording's for ``frame_set``, when ``recorded``."""
        request = PROCESSING.encode(ProcessFrameSet(frame_set, counters, mode, recording, identification_age))
        return self._send(request, frame_set=True, wait=wait)

    def collect(self) -> Processed:
        """What came of the oldest frame set submitted and not collected yet (waiting for it); its processing error
        raised again."""
        reply: FrameSetProcessed = self._reply(self._answers)
        self.static_frames, static = reply.static_frames, reply.static
        if static is not None and not isinstance(static.labelled, Exception):
            (self.subject, self.static_missing), self.labelled = static.labelled, True
        return Processed(reply.t_published_ns, reply.messages, static, self.static_frames)

    def publish(self, message: list[bytes]) -> None:
        """Publish one of the daemon's own messages (``[topic, json]``)."""
        self._call(Publish(message))

    def describe(self, description: messages.Description) -> None:
        """Set the description the worker publishes (:meth:`~mocapd.daemon.service.publish.Publisher.describe`)."""
        self._call(Describe(description))

    def capture_static(self, frames: int, *, calibrate: bool, retry: bool) -> int:
        """Label the static pose from the next ``frames`` frame sets submitted (the subject standing still), and
        with ``calibrate`` (or without a subject) calibrate the subject from them, as :meth:`Processor.start` does;
        with ``retry``, on the next ones again until that succeeds. Another capture under way is given up. The
        capture's number: the :class:`StaticOutcome` of the frame set that ends it says how it went."""
        self._captures += 1
        self._call(CaptureStatic(self._captures, frames, calibrate, retry))
        return self._captures

    def end_static(self, run: int) -> None:
        """Give up static capture ``run`` (:meth:`capture_static`) if it is still under way: from the next frame set
        submitted, none is kept for it, and it has no outcome."""
        self._call(EndStatic(run))

    def replace(self, *, calibration: Calibration | None = None, subject: Subject | None = None) -> None:
        """As :meth:`Processor.replace`, from the next frame set submitted."""
        self._call(Replace(calibration, subject))
        if subject is not None:
            self.subject = subject

    def close(self) -> None:
        if not self._send_lock.acquire(timeout=worker.STOP_TIMEOUT_S):
            self._process.kill()  # a send waits on a worker that does not read: it fails now
            self._send_lock.acquire()
        link_, self._link = self._link, None
        self._send_lock.release()
        if link_ is not None:
            worker.stop(self._process, link_, reader=self._reader)

    def _call(self, request: Any) -> Any:
        """Send ``request`` and wait for its reply (its error raised again)."""
        self._send(PROCESSING.encode(request), frame_set=False, wait=True)
        return self._reply(self._replies)

    def _send(self, data: bytes, *, frame_set: bool, wait: bool) -> bool:
        """Send the request encoded as ``data``: a frame set's (counted in the budget) or a call's."""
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

    def _read(self, link_: link.Link) -> None:
        """The reader thread: each reply to the queue of its kind, until the link ends, or anything else stops it;
        then WorkerLost to both queues. A reply that cannot be read (or is not a reply) is a :class:`Failed` of
        that request."""
        try:
            while True:
                try:
                    reply = link_.recv()
                except (EOFError, OSError):
                    raise
                except link.LinkError as e:  # read whole, but not readable: that request failed
                    reply = Failed(RuntimeError(f"its answer did not load: {e}"), None)
                if not isinstance(reply, _REPLIES):
                    reply = Failed(RuntimeError(f"it answered with a {type(reply).__name__}"), None)
                size = self._sent.popleft()
                self._answered_bytes += size
                state = reply.state
                if state is not None:
                    self.cpu_us += state.cpu_us
                    self.published = state.published
                    self.identification = state.identification
                    self.labelled = self.labelled or state.identification.acquisitions > 0  # in its own posture
                (self._answers if size else self._replies).put(reply)
        except Exception as e:
            lost = worker.WorkerLost(f"{NAME} has gone ({e or type(e).__name__})")
            self._answers.put(lost)
            self._replies.put(lost)

    @staticmethod
    def _reply(replies: queue.SimpleQueue) -> Any:
        """The next reply (waiting for it); the error of a :class:`Failed` raised again. WorkerLost stays in the
        queue, for whoever waits next."""
        reply = replies.get()
        if isinstance(reply, worker.WorkerLost):
            replies.put(reply)
            raise reply
        if isinstance(reply, Failed):
            raise reply.error
        return reply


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
    """What the worker serves: a Processor, a Publisher and the static capture under way, if any; each request is
    answered by the method of its type (:attr:`handlers`), which gives its reply but for the worker's state."""

    def __init__(self, processor: Processor, publisher: Publisher, description_interval_s: float):
        self.processor, self.publisher = processor, publisher
        self.description_interval_s = description_interval_s
        self.capture: _Capture | None = None
        self.handlers = {
            ProcessFrameSet: self.process,
            CaptureStatic: self.capture_static,
            EndStatic: self.end_static,
            Replace: self.replace,
            Publish: self.publish,
            Describe: self.describe,
            AskEndpoint: self.endpoint,
        }

    def process(self, request: ProcessFrameSet) -> FrameSetProcessed:
        fs, recording = request.frame_set, request.recording
        made, t_published_ns = [], 0
        for message in messages.of_result(
            self.processor.process(fs, request.identification_age),
            request.counters,
            mode=request.mode,
            recording=recording,
        ):
            self.publisher.publish(message)
            made.append(message)
            t_published_ns = t_published_ns or time.monotonic_ns()
        static = None if self.capture is None else self._static(fs)
        self.processor.predict()
        held = 0 if self.capture is None else len(self.capture.sets)
        return FrameSetProcessed(t_published_ns, made if recording else [], static, held, None)

    def _static(self, frame_set: FrameSet) -> StaticOutcome | None:
        """Add ``frame_set`` to the capture; once it has them all, label them."""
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
            return StaticOutcome(capture.run, first, last, len(sets), e)
        except Exception as e:  # a bug: the capture ends all the same, and says why
            log.exception("static capture %d failed", capture.run)
            return StaticOutcome(capture.run, first, last, len(sets), RuntimeError(f"{type(e).__name__}: {e}"))
        self.capture = None
        labels = self.processor.pipeline.static_labels  # (None: identified in its own posture already)
        missing = tuple(labels.missing) if labels is not None else self.processor.unlabelled()
        return StaticOutcome(capture.run, first, last, len(sets), (subject, missing))

    def capture_static(self, request: CaptureStatic) -> Done:
        self.capture = _Capture(request.run, request.frames, request.calibrate, request.retry)
        return Done(None)

    def end_static(self, request: EndStatic) -> Done:
        if self.capture is not None and self.capture.run == request.run:
            self.capture = None
        return Done(None)

    def replace(self, request: Replace) -> Done:
        self.processor.replace(calibration=request.calibration, subject=request.subject)
        return Done(None)

    def publish(self, request: Publish) -> Done:
        self.publisher.publish(request.message)
        return Done(None)

    def describe(self, request: Describe) -> Done:
        self.publisher.describe(request.description, now_s=time.monotonic())
        return Done(None)

    def endpoint(self, request: AskEndpoint) -> EndpointIs:
        return EndpointIs(self.publisher.endpoint, None)


def _set_up(start: Start) -> _Worker:
    logs.configure(start.log_level)
    realtime.use(start.realtime_priority, who=NAME)  # before the publisher's socket starts libzmq's threads
    processor = Processor(
        start.calibration,
        start.markerset,
        subject=start.subject,
        min_markers=start.min_markers,
        correspond=start.correspond,
        labelling=start.labelling,
        tracking=start.tracking,
        identify_in_worker=start.identify_in_worker,
        template=start.template,
        recorded=start.recorded,
    )
    return _Worker(processor, Publisher(start.publish), start.publish.description_interval_s)


def _serve(link_: link.Link) -> None:
    """The worker: a Processor and a Publisher of the :class:`Start` it is sent first, answering each request with
    its reply until told to stop (:class:`~mocapd.daemon.core.link.Stop`) or the link closes; between requests, the
    description is re-sent when due."""
    served = worker.set_up(link_, Start, _set_up)
    if served is None:
        return
    try:
        while True:
            try:
                request = link_.recv() if link_.poll(served.description_interval_s) else None
            except (EOFError, OSError):
                return
            except link.LinkError as e:  # read whole: answered with its error, and the next one read
                request = e
            if isinstance(request, link.Stop):
                return
            if request is not None:
                _answer(link_, served, request)
            served.publisher.tick(now_s=time.monotonic())
    finally:
        served.publisher.close()
        served.processor.close()


def _answer(link_: link.Link, served: _Worker, request: Any) -> None:
    """Answer ``request`` (a LinkError: the request that could not be read) with its reply and the worker's state;
    an error as :class:`Failed`, whatever it is, and also a reply that cannot be encoded."""
    started_ns = time.thread_time_ns()
    try:
        if isinstance(request, Exception):
            raise request
        handler = served.handlers.get(type(request))
        if handler is None:
            raise link.LinkError(f"{PROCESSING.name}: a {type(request).__name__} is not a request")
        reply = handler(request)
    except MocapError as e:
        reply = Failed(e, None)
    except Exception as e:  # the daemon counts it and goes on; it may not unpickle, so text
        reply = Failed(RuntimeError(f"{type(e).__name__}: {e}"), None)
    publisher = served.publisher
    state = WorkerState(
        (time.thread_time_ns() - started_ns) // 1000,
        Published(publisher.sent, publisher.dropped),
        served.processor.identification(),
    )
    try:
        data = PROCESSING.encode(dataclasses.replace(reply, state=state))
    except Exception as e:  # a value that does not encode (pickle)
        data = PROCESSING.encode(Failed(RuntimeError(f"its answer did not encode: {type(e).__name__}: {e}"), state))
    link_.send_bytes(data)


if __name__ == "__main__":
    _serve(worker.parent_link(PROCESSING))
