"""The live runtime: it makes the daemon's parts, starts their threads and hands each what it takes
(docs/architecture.md draws the threads and processes).

The camera threads (:mod:`.capture`) and the trigger thread put centroids and pulses in a bounded inbox; the
assembler thread makes frame sets of them (a replay: :mod:`.replay_source` instead) and sends each to the processing
worker (:mod:`.process_worker`) without waiting; the processing thread takes what came of each, in order: the
messages for the recorder, the outcomes for the jobs (:mod:`.static_job`, :mod:`.wand_job`), and between frame sets
the work handed to it, the ``status`` every second and systemd's notifications. The control thread answers at once;
long work becomes a job in :attr:`Runtime.jobs`. A full queue drops the new item and counts it, so capture never
waits for what comes after it; an error in one frame set's processing is logged and counted, and the next goes on.
With ``pipeline.realtime_priority`` the worker runs under SCHED_FIFO at that priority and the runtime's threads one
below (:mod:`mocapd.daemon.core.realtime`).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import logging
import os
import queue
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import zmq

from mocapd.daemon.core import realtime
from mocapd.daemon.core.config import DaemonConfig, dumps
from mocapd.daemon.core.errors import DeviceError, DeviceTimeout, MocapError
from mocapd.daemon.core.worker import WorkerLost
from mocapd.daemon.io.record.session import Manifest, SessionReader
from mocapd.daemon.rig import calfile
from mocapd.daemon.rig.calfile import Calibration
from mocapd.daemon.stages.assemble import CameraSyncStats, FrameSet, make_assembler
from mocapd.daemon.stages.detect import Centroids, Detector
from mocapd.daemon.stages.model.markerset import MarkerSet, markerset_text
from mocapd.daemon.stages.model.subject import Subject, dumps_subject, load_subject
from mocapd.daemon.wire import messages
from mocapd.drivers.camera import Camera, Frame, TriggerMode
from mocapd.drivers.trigger import Pulse, TriggerBoard

from .capture import CameraEvent, CameraThread
from .control import ControlServer, attach
from .jobs import TIMEOUT_S, Jobs
from .notify import Notifier, status_line
from .process_worker import ProcessWorker
from .recorder import Recorder, Recording
from .replay_source import frame_sets
from .static_job import StaticJobs
from .wand_job import WandJobs

log = logging.getLogger(__name__)

STATUS_INTERVAL_S = 1.0
"""The ``status`` message is published this often."""
CAPTURE_GRACE_S = 1.0
"""A live capture's last frame sets may still be in the pipeline when its time is up: it waits for one triggered
after its end, or for the sync deadline and this long, whichever comes first."""
TICK_S = 0.1
"""The processing thread wakes at least this often (status, description, control requests) when no frame set comes."""
REQUEST_TIMEOUT_S = 30.0
"""What is handed to the processing thread to run there fails after this long without an answer."""
JOIN_TIMEOUT_S = 5.0
END = object()
"""Put in the frame-set queue after the last frame set of a replay, or of a rig of recordings."""

T = TypeVar("T")


@dataclasses.dataclass
class PipelineCounters:
    """The runtime's own counters after the cameras (``status``'s ``stages``)."""

    trigger: int = 0
    """Pulses dropped because the inbox was full."""
    pulses: int = 0
    """Pulses the assembler received."""
    frame_sets: int = 0
    """Frame sets dropped because the processing queue or the worker's link was full."""
    processed: int = 0
    """Frame sets processed."""
    errors: int = 0
    """Frame sets whose processing failed."""
    assemble_us: int = 0
    """CPU time of the assembler thread's work, µs."""
    publish_us: int = 0
    """CPU time of the processing thread's work on the results, µs."""


class Runtime:
    """The running daemon. ``calibration`` lists the cameras in frame-set order and ``cameras`` gives their
    devices in that order (closed; the runtime configures and opens them). ``board`` (closed) is the trigger board
    of hardware sync, None in software sync. ``mode`` is what the messages say (``live`` or ``replay``).

    :meth:`start` opens everything and starts the threads; :meth:`wait` returns once :meth:`shutdown` was called
    (from a signal handler, the control socket or another thread) and everything is closed."""

    def __init__(
        self,
        config: DaemonConfig,
        calibration: Calibration,
        cameras: Sequence[Camera],
        markerset: MarkerSet,
        *,
        board: TriggerBoard | None = None,
        subject: Subject | None = None,
        replay: SessionReader | None = None,
        speed: float | None = 1.0,
        redetect: bool = False,
        notifier: Notifier | None = None,
        context: zmq.Context | None = None,
    ):
        if replay is None and len(cameras) != len(calibration.cameras):
            raise ValueError("one camera device per calibrated camera")
        if replay is None and config.sync.mode == "hardware" and board is None:
            raise DeviceError("hardware sync needs a trigger board (capture.trigger)")
        realtime.use(config.pipeline.thread_priority)  # before any thread of the runtime starts
        self.replay = replay
        """The session replayed instead of live cameras (``mode`` ``replay``), at ``speed`` × recorded (None: as
        fast as the processing goes)."""
        self.speed = speed
        self.redetect = redetect
        """Replay: detect the recorded raw frames again (where there are any) instead of taking their centroids."""
        self.mode: messages.Mode = "live" if replay is None else "replay"
        self.config = config
        self.calibration = calibration
        self.markerset = markerset
        self.board = board
        self.notifier = notifier or Notifier()
        self.camera_ids = calibration.ids
        self.recorded = bool(cameras) and all(c.finite for c in cameras)
        """Every camera is a recording (``file://``): nothing is dropped (the threads wait for room instead), and the
        run stops once every recording has ended and its frame sets are processed."""
        self.stopping = threading.Event()
        self.recording = Recording(config.record, self.camera_ids, self._manifest)
        """The session being recorded (control thread), and its recorder (read by the others)."""
        self.assembler = make_assembler(self.camera_ids, config.sync)
        self.inbox: queue.Queue[Centroids | Pulse | CameraEvent] = queue.Queue(config.pipeline.inbox)
        self.frame_sets: queue.Queue[tuple[FrameSet, Recorder | None]] = queue.Queue(config.pipeline.frame_sets)
        """The frame sets submitted to the processing worker, for the processing thread, each with the recorder it
        was submitted for (the one recording then)."""
        self.cameras = [
            CameraThread(
                cam,
                cid,
                Detector.configured(config.detect, calibration.camera(cid)),
                settings=config.capture,
                stopping=self.stopping,
                emit=self.offer,
                event=self.event,
                keep=self._keep,
            )
            for cam, cid in zip(cameras, self.camera_ids)
        ]
        self._own_context = context is None
        self._context = zmq.Context() if context is None else context
        self.control = ControlServer(config.control, context=self._context)
        attach(self.control, self)
        try:
            self.processor = ProcessWorker(
                calibration,
                markerset,
                subject=subject,
                min_markers=config.model.min_tracking_markers,
                correspond=config.correspond,
                labelling=config.labelling,
                tracking=config.tracking,
                publish=config.publish,
                realtime_priority=config.pipeline.realtime_priority,
                template=config.model.template,
            )
            """The processing stage and the publisher, in a worker process of their own (:mod:`.process_worker`)."""
        except BaseException:
            self.control.close()
            raise
        self._requests: queue.SimpleQueue[tuple[Callable[[], Any], concurrent.futures.Future]] = queue.SimpleQueue()
        self.jobs = Jobs()
        """The control socket's jobs (:mod:`.jobs`): each command that starts work answers with one at once."""
        self.static = StaticJobs(
            worker=self.processor,
            jobs=self.jobs,
            later=self._later,
            markers=len(markerset.names),
            frames=config.pipeline.static_frames,
            path=config.model.subject,
            rate_hz=lambda: self._rate_hz or config.capture.rate_hz,
        )
        """The static captures (``calibrate-subject``, and the automatic one at start)."""
        self.wand = WandJobs(
            jobs=self.jobs,
            later=self._later,
            calibration=lambda: self.calibration,
            read=self._read_calibration,
            load=self._calibration_loaded,
            publish=self._publish_progress,
            folder=self.calibrations_folder,
            grace_s=config.sync.deadline_ms / 1e3 + CAPTURE_GRACE_S,
        )
        """The live wand calibrations (``calibrate-wand``)."""
        self.calibration_progress: messages.CalibrationProgress | None = None
        """The latest progress (or outcome) of a live calibration that was published, for ``status``."""
        self._threads: list[threading.Thread] = []
        self._pulse_stream = None
        self._cpu_latency: int | None = None
        """The file descriptor of the daemon's CPU latency request while it holds one (``pipeline.cpu_latency_us``)."""
        self._counts = PipelineCounters()
        self._latency_ns: deque[int] = deque(maxlen=100_000)
        self._latency = messages.Latency()
        self._rate_hz = 0.0
        self._frames = 0
        self._ready = False
        self._closed = False
        self.failed = False
        """Whether a thread of the runtime failed (the daemon then stops, and ``mocapd run`` exits with 3)."""

    # --- life cycle ---------------------------------------------------------------------------------------------

    def start(self) -> Runtime:
        """Open the board and the cameras, start the threads and the trigger. DeviceError when a camera or the
        board cannot be opened at start (nothing is left open)."""
        cfg = self.config.capture
        hardware = self.replay is None and self.config.sync.mode == "hardware"
        try:
            if hardware:
                self.board.open()
                self._pulse_stream = self.board.subscribe()
            for t in self.cameras:
                t.camera.configure(
                    exposure_us=cfg.exposure_us,
                    gain_db=cfg.gain_db,
                    rate_hz=cfg.rate_hz,
                    trigger_mode=TriggerMode.EXTERNAL if hardware else TriggerMode.FREE_RUN,
                )
                t.camera.open()  # armed before the trigger starts (docs/trigger-protocol.md)
                t.lost = False
                if t.camera.camera_id != t.camera_id:
                    raise DeviceError(
                        f"{t.camera.url}: its frames are named {t.camera.camera_id!r}, not "
                        f"{t.camera_id!r} as the calibration's camera in its place "
                        "(mocapd.drivers.registry.camera_for_url names them)"
                    )
        except BaseException:
            self._close_devices()
            raise
        if self.config.pipeline.calibrate_subject:  # (a subject file's subject is identified in any posture)
            self.static.automatic()  # from the first frame set
        if self.config.pipeline.cpu_latency_us is not None:
            self._cpu_latency = realtime.hold_cpu_latency(self.config.pipeline.cpu_latency_us)
        loops = {"assembler": self._assemble} if self.replay is None else {"replay": self._feed}
        loops |= {"processing": self._process, "control": lambda: self.control.serve(self.stopping)}
        if hardware:
            loops["trigger"] = self._forward_pulses
        self._threads = [
            *self.cameras,
            *(
                threading.Thread(target=self._guarded, args=(loop,), name=name, daemon=True)
                for name, loop in loops.items()
            ),
        ]
        for t in self._threads:
            t.start()
        if hardware:
            self.board.arm()
            self.board.start()
        if self.replay is not None:
            log.info(
                "replaying %s at %s; publishing on %s, control on %s",
                self.replay.directory,
                "full speed" if self.speed is None else f"{self.speed:g}x",
                self.processor.endpoint,
                self.control.endpoint,
            )
        else:
            log.info(
                "running: %d cameras, %s sync at %g Hz; publishing on %s, control on %s",
                len(self.cameras),
                self.config.sync.mode,
                cfg.rate_hz,
                self.processor.endpoint,
                self.control.endpoint,
            )
        log.info(
            "control requests may write sessions in %s, subjects in %s, calibrations in %s",
            Path(self.config.record.directory).resolve(),
            self.subjects_folder.resolve(),
            self.calibrations_folder.resolve(),
        )
        return self

    def _guarded(self, loop: Callable[[], None]) -> None:
        """Run one of the runtime's loops; if it fails (a bug), stop the daemon rather than run on without it."""
        try:
            loop()
        except BaseException as e:
            if isinstance(e, WorkerLost) and self.stopping.is_set():
                return  # the worker was stopped under it, as the daemon stops
            log.critical("thread %s failed; stopping", threading.current_thread().name, exc_info=True)
            self.failed = True
            self.shutdown()

    def shutdown(self) -> None:
        """Begin stopping (safe from a signal handler and from any thread)."""
        self.stopping.set()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait for :meth:`shutdown`, then stop and close everything; False if ``timeout_s`` passed first."""
        if not self.stopping.wait(timeout_s):
            return False
        self.close()
        return True

    def close(self) -> None:
        """Stop the threads, the trigger and the cameras, and close the sockets."""
        if self._closed:
            return
        self._closed = True
        self.stopping.set()
        self.notifier.stopping()
        if self._pulse_stream is not None:  # the board was opened
            try:
                self.board.stop()
            except MocapError as e:
                log.warning("trigger: %s", e)
        for t in self._threads:
            t.join(JOIN_TIMEOUT_S)
            if t.is_alive():
                log.error("thread %s did not stop within %.0f s", t.name, JOIN_TIMEOUT_S)
        self._close_devices()
        self.processor.close()
        self.recording.close()
        self.control.close()
        if self._own_context:
            self._context.term()
        if self._cpu_latency is not None:
            os.close(self._cpu_latency)
            self._cpu_latency = None
        self.notifier.close()

    def _close_devices(self) -> None:
        for t in self.cameras:
            t.camera.close()
        if self._pulse_stream is not None:
            self._pulse_stream.close()
        if self.board is not None:
            self.board.close()

    def __enter__(self) -> Runtime:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- the inbox (camera and trigger threads) -----------------------------------------------------------------

    def offer(self, item: Centroids | Pulse) -> bool:
        """Hand a camera's centroids or a pulse to the assembler without waiting (recordings: once there is room);
        False when the inbox is full (recordings: when the daemon stops first)."""
        if self.recorded:
            return self._wait_room(self.inbox, item)
        try:
            self.inbox.put_nowait(item)
            return True
        except queue.Full:
            return False

    def _keep(self, frame: Frame, centroids: Centroids) -> None:
        """The capture threads' tap while recording: every frame's centroids, and a copy of the raw frames the
        recorder asks for (its pixels go back to the camera when this returns)."""
        recorder = self.recording.recorder
        if recorder is not None:
            recorder.add_centroids(centroids)
            if recorder.wants_raw(centroids.camera_id, frame.frame_id):
                recorder.add_raw(centroids.camera_id, frame.frame_id, frame.pixels.copy())

    def event(self, event: CameraEvent) -> None:
        """A camera came or went: this one waits for room (it is rare, and must not be lost)."""
        self._wait_room(self.inbox, event)

    def _wait_room(self, into: queue.Queue, item: object) -> bool:
        """Put ``item`` in ``into`` once there is room; False when the daemon stops first."""
        while not self.stopping.is_set():
            try:
                into.put(item, timeout=TICK_S)
                return True
            except queue.Full:
                continue
        return False

    def _forward_pulses(self) -> None:
        while not self.stopping.is_set():
            try:
                pulse = self._pulse_stream.get(timeout_s=TICK_S)
            except DeviceTimeout:
                continue
            if not self.offer(pulse):
                self._counts.trigger += 1

    # --- the assembler thread -----------------------------------------------------------------------------------

    def _assemble(self) -> None:
        assembler, ended = self.assembler, set()
        while not self.stopping.is_set():
            due = assembler.next_deadline_ns
            timeout_s = TICK_S if due is None else min(TICK_S, max(0.0, (due - time.monotonic_ns()) / 1e9))
            try:
                item = self.inbox.get(timeout=timeout_s)
            except queue.Empty:
                item = None
            now_ns = time.monotonic_ns()
            if isinstance(item, CameraEvent):
                (assembler.camera_opened if item.opened else assembler.camera_lost)(item.camera_id)
                if item.ended:
                    ended.add(item.camera_id)
                item = None
            started_ns = time.thread_time_ns()
            if isinstance(item, Pulse):
                self._counts.pulses += 1
                recorder = self.recording.recorder
                if recorder is not None:
                    recorder.add_pulse(item)
            for frame_set in assembler.process(item, now_ns=now_ns):
                if not self._dispatch(frame_set, assembler.stats, wait=self.recorded):
                    self._counts.frame_sets += 1
            self._counts.assemble_us += (time.thread_time_ns() - started_ns) // 1000
            if ended and len(ended) == len(self.cameras) and self.inbox.empty():
                log.info("every recording has ended: %d frame sets", assembler.released)
                self._put(END)
                return

    # --- the replay thread (instead of cameras and assembler) ---------------------------------------------------

    def _feed(self) -> None:
        """Put the session's frame sets in the queue as :func:`.replay_source.frame_sets` paces them; none is
        dropped. When they are all out, :data:`END` follows."""
        sent = 0
        redetect = (self.calibration, self.config.detect) if self.redetect else None
        paced = frame_sets(self.replay, self.camera_ids, speed=self.speed, stopping=self.stopping, redetect=redetect)
        for frame_set, counters in paced:
            if not self._dispatch(frame_set, counters, wait=True):
                return
            sent += 1
        if not self.stopping.is_set():
            self._put(END)
            log.info("replay: all %d frame sets of %s sent", sent, self.replay.directory)

    def _dispatch(self, frame_set: FrameSet, counters: Mapping[str, CameraSyncStats], *, wait: bool = False) -> bool:
        """Submit ``frame_set`` to the processing worker, and queue it, with the recorder it was submitted for, for
        the processing thread; False, and neither done, when the queue or the worker's link is full (``wait``: wait
        for room instead, and False only when the daemon stops first, the set sent but not queued)."""
        if not wait and self.frame_sets.full():  # this thread alone fills it
            return False
        recorder = self.recording.recorder
        recording = recorder is not None and recorder.recording
        if not self.processor.submit(frame_set, counters, mode=self.mode, recording=recording, wait=wait):
            return False
        item = (frame_set, recorder if recording else None)
        if wait:
            return self._put(item)
        self.frame_sets.put_nowait(item)
        return True

    def _put(self, item: tuple[FrameSet, Recorder | None] | object) -> bool:
        return self._wait_room(self.frame_sets, item)

    # --- the processing thread ----------------------------------------------------------------------------------

    def _process(self) -> None:
        status_due_s = time.monotonic() + STATUS_INTERVAL_S
        self.processor.describe(self.description())
        period_start_s, period_frames = time.monotonic(), 0
        while not self.stopping.is_set():
            try:
                item = self.frame_sets.get(timeout=TICK_S)
            except queue.Empty:
                item = None
            if item is END:
                log.info("finished: %d frame sets processed", self._frames)
                self.shutdown()
                return
            if item is not None:
                self._one(*item)
                period_frames += 1
                self.notifier.alive(now_s=time.monotonic())
            while True:
                try:
                    job, outcome = self._requests.get_nowait()
                except queue.Empty:
                    break
                self._run(job, outcome)
            self.jobs.expire()
            now_s = time.monotonic()
            self.wand.tick()
            if now_s >= status_due_s:
                self._rate_hz = period_frames / (now_s - period_start_s)
                self._latency = _percentiles(self._latency_ns)
                self._latency_ns.clear()
                period_start_s, period_frames, status_due_s = now_s, 0, now_s + STATUS_INTERVAL_S
                status = self.status()
                self.processor.publish(messages.status(status, t_publish_ns=time.monotonic_ns()))
                self.notifier.status(
                    status_line(
                        rate_hz=status.rate_hz, dropped_sets=self._dropped_sets(), lost_cameras=len(status.lost)
                    )
                )

    def _one(self, frame_set: FrameSet, recorder: Recorder | None) -> None:
        """What the processing thread does with a frame set submitted (for ``recorder``, if not None)."""
        started_ns = time.thread_time_ns()
        self.wand.add(frame_set)
        try:
            processed = self.processor.collect()
        except WorkerLost:
            raise
        except Exception:  # one bad frame set never stops the stream
            self._counts.errors += 1
            if self._counts.errors <= 10 or self._counts.errors % 1000 == 0:
                log.exception("frame %d: processing failed (%d so far)", frame_set.frame, self._counts.errors)
            return
        self._counts.processed += 1
        self._frames += 1
        if self.replay is None:
            self._latency_ns.append(processed.t_published_ns - frame_set.t_complete_ns)
        if recorder is not None:
            recorder.add_frame_set(frame_set, processed.messages)
        self._counts.publish_us += (time.thread_time_ns() - started_ns) // 1000
        if not self._ready and frame_set.complete:
            self._ready = True
            self.notifier.ready(f"{len(self.cameras)} cameras, first frame set complete")
            log.info("ready: first complete frame set (frame %d)", frame_set.frame)
        if processed.static is not None:
            self.static.outcome(processed.static)

    def _publish_progress(self, progress: messages.CalibrationProgress) -> None:
        self.calibration_progress = progress
        self.processor.publish(messages.calibration(progress, t_publish_ns=time.monotonic_ns()))

    def _run(self, job: Callable[[], Any], outcome: concurrent.futures.Future) -> None:
        try:
            outcome.set_result(job())
        except Exception as e:
            outcome.set_exception(e)

    def _in_processing(self, job: Callable[[], T], *, timeout_s: float = REQUEST_TIMEOUT_S) -> T:
        """Run ``job`` in the processing thread, between two frame sets, and return its result."""
        outcome: concurrent.futures.Future = concurrent.futures.Future()
        self._requests.put((job, outcome))
        return _wait(outcome, timeout_s)

    def _later(self, job: Callable[[], Any]) -> None:
        """Have ``job`` run in the processing thread, between two frame sets, without waiting for it (what it
        raises is logged)."""

        def logged() -> None:
            try:
                job()
            except Exception:
                log.exception("the processing thread's %s failed", getattr(job, "__qualname__", "job"))

        self._requests.put((logged, concurrent.futures.Future()))

    # --- what the control socket asks (control thread) ----------------------------------------------------------

    def status(self) -> messages.Status:
        stages: dict[str, dict[str, int]] = {}
        for t in self.cameras:
            stages[f"capture.{t.camera_id}"] = {**dataclasses.asdict(t.counters), "late": t.camera.stats.late}
        stages["trigger"] = {
            "dropped": self._counts.trigger,
            "pulses": self._counts.pulses,
            "stream_dropped": self._pulse_stream.dropped if self._pulse_stream else 0,
        }
        stages["inbox"] = {
            "dropped": sum(t.counters.dropped for t in self.cameras) + self._counts.trigger,
            "queued": self.inbox.qsize(),
        }
        stages["assembler"] = {"dropped": 0, "busy_us": self._counts.assemble_us}
        stages["processing"] = {
            "dropped": self._counts.frame_sets,
            "queued": self.frame_sets.qsize(),
            "processed": self._counts.processed,
            "errors": self._counts.errors,
            "labelled": int(self.processor.labelled),
            "subject": int(self.processor.subject is not None),
            "static_frames": self.processor.static_frames,
            "busy_us": self.processor.cpu_us,
        }
        stages["control"] = {
            "dropped": 0,
            "requests": self.control.requests,
            "errors": self.control.errors,
            "unauthorized": self.control.unauthorized,
        }
        published = self.processor.published
        stages["publish"] = {
            "dropped": published.dropped,
            "sent": published.sent,
            "busy_us": self._counts.publish_us,
        }
        recorder = self.recording.recorder
        if recorder is not None:
            r = recorder.stats()
            stages["recorder"] = {
                "dropped": r.dropped,
                "dropped_raw": r.dropped_raw,
                "bytes": r.bytes_written,
                "chunks": r.chunks,
                "durable_chunks": r.durable_chunks,
                "queued": r.queued,
                "failed": int(r.state == "failed"),
            }
        cameras = self.assembler.stats if self.replay is None else {cid: CameraSyncStats() for cid in self.camera_ids}
        return messages.Status(
            mode=self.mode,
            recording=recorder is not None and recorder.recording,
            rate_hz=self._rate_hz,
            frames=self._frames,
            cameras={cid: dataclasses.replace(s) for cid, s in cameras.items()},
            stages=stages,
            lost=frozenset(t.camera_id for t in self.cameras if t.lost),
            latency_ms=self._latency,
            trigger=self.board.stats if self.board is not None else None,
            calibration=self.calibration_progress,
            jobs=self.jobs.jobs(),
            identification=self.processor.identification,
        )

    def _dropped_sets(self) -> int:
        return self._counts.frame_sets + self._counts.errors

    def description(self) -> messages.Description:
        return messages.Description(self.markerset, self.camera_ids)

    @property
    def subjects_folder(self) -> Path:
        """Where ``calibrate-subject`` may write: ``model.subjects``, else the folder of ``model.subject``."""
        return _folder(self.config.model.subjects, self.config.model.subject)

    @property
    def calibrations_folder(self) -> Path:
        """Where ``calibrate-wand`` may write: ``capture.calibrations``, else the folder of ``capture.calibration``."""
        return _folder(self.config.capture.calibrations, self.config.capture.calibration)

    def calibrate_subject(
        self, frames: int | None = None, path: str | None = None, job_timeout_s: float | None = None
    ) -> dict[str, Any]:
        """Start the job of a static capture (:meth:`.static_job.StaticJobs.start`); answer at once."""
        return self.static.start(frames, path, job_timeout_s)

    def calibrate_wand(self, args: dict[str, Any], job_timeout_s: float | None = None) -> dict[str, Any]:
        """Start a live wand calibration of ``args`` (the ``calibrate-wand`` command's) as a job
        (:meth:`.wand_job.WandJobs.start`); answer at once."""
        if self.replay is not None:
            raise MocapError(
                "calibrate-wand: the daemon is replaying a session: calibrate from the session itself "
                "(mocapd calibrate wand SESSION)"
            )
        return self.wand.start(args, job_timeout_s=job_timeout_s)

    def load_subject(self, path: str, job_timeout_s: float | None = None) -> dict[str, Any]:
        """Start the job (answered at once) of loading the subject file ``path`` and tracking on with it."""
        return self._load("load-subject", path, self._read_subject, self._subject_loaded, job_timeout_s)

    def load_calibration(self, path: str, job_timeout_s: float | None = None) -> dict[str, Any]:
        """Start the job (answered at once) of loading the calibration file ``path`` and going on with it."""
        return self._load("load-calibration", path, self._read_calibration, self._calibration_loaded, job_timeout_s)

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
        job = self.jobs.load(
            kind,
            path,
            read,
            lambda loaded: self._in_processing(lambda: use(path, loaded)),
            timeout_s=job_timeout_s or TIMEOUT_S,
        )
        return {"job": messages.job_body(job)}

    def _read_subject(self, path: str) -> Subject:
        return load_subject(path, self.markerset)

    def _subject_loaded(self, path: str, subject: Subject) -> dict[str, Any]:
        """Go on with ``subject``, read from ``path`` (processing thread)."""
        self.processor.replace(subject=subject)
        log.info("subject loaded from %s", path)
        return {"path": path, "segments": list(subject.segments), "labelled": self.processor.labelled}

    def _read_calibration(self, path: str) -> Calibration:
        return calfile.load(path).running(self.camera_ids, path)

    def _calibration_loaded(self, path: str, calibration: Calibration) -> dict[str, Any]:
        """Go on with ``calibration``, read from ``path`` (processing thread)."""
        self.processor.replace(calibration=calibration)
        for t in self.cameras:
            t.detector = Detector(t.detector.settings, camera=calibration.camera(t.camera_id), mask=t.detector.mask)
        self.calibration = calibration
        log.info("calibration loaded from %s", path)
        return {"path": path, "cameras": list(calibration.ids)}

    def job(self, job_id: int) -> dict[str, Any]:
        return {"job": messages.job_body(self.jobs.get(job_id))}

    def cancel(self, job_id: int) -> dict[str, Any]:
        return {"job": messages.job_body(self.jobs.cancel(job_id))}

    def reload(self) -> None:
        """SIGHUP: load the calibration and subject files of the configuration again (errors are logged; the
        daemon goes on with what it had)."""
        for what, path, read, use in (
            ("calibration", self.config.capture.calibration, self._read_calibration, self._calibration_loaded),
            ("subject", self.config.model.subject, self._read_subject, self._subject_loaded),
        ):
            if path is None:
                continue
            try:
                loaded = read(path)
                self._in_processing(lambda: use(path, loaded))
            except MocapError as e:
                log.error("reload: %s not loaded: %s", what, e)

    # --- recording (control thread) ------------------------------------------------------------------------------

    def record_start(self, name: str | None = None) -> dict[str, Any]:
        """Record from now into ``record.directory``/``name`` (:meth:`.recorder.Recording.start`)."""
        recorder = self.recording.start(name)
        log.info("recording into %s", recorder.directory)
        return {"directory": str(recorder.directory)}

    def _manifest(self, name: str) -> Manifest:
        """The manifest of session ``name``, recorded from now."""
        subject = self.processor.subject
        return Manifest(
            cameras=self.camera_ids,
            rate_hz=self.config.capture.rate_hz,
            config=dumps(self.config),
            calibration=calfile.dumps(self.calibration),
            markerset=markerset_text(self.config.model.markerset),
            subject=None if subject is None else dumps_subject(subject),
            camera_info={
                t.camera_id: t.camera.info if t.camera.is_open else {"url": t.camera.url} for t in self.cameras
            },
            name=name,
        )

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


def _folder(folder: str | None, file: str | None) -> Path:
    """``folder``, else the folder of ``file``, else the working directory."""
    return Path(folder) if folder is not None else Path(file).parent if file is not None else Path(".")


def _wait(outcome: concurrent.futures.Future, timeout_s: float) -> Any:
    try:
        return outcome.result(timeout=timeout_s)
    except concurrent.futures.TimeoutError:
        raise MocapError(f"no answer from the processing thread within {timeout_s:.0f} s") from None


def _percentiles(latency_ns: Sequence[int]) -> messages.Latency:
    if not latency_ns:
        return messages.Latency()
    ms = sorted(x / 1e6 for x in latency_ns)
    return messages.Latency(p50=statistics.median(ms), p99=ms[min(len(ms) - 1, int(0.99 * len(ms)))], max=ms[-1])
