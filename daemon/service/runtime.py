"""The live runtime: it makes the daemon's parts, starts their threads and hands each what it takes
(docs/architecture.md draws the threads and processes).

The camera threads (:mod:`.capture`) and the trigger thread hand centroids and pulses to the inbox, and the
assembler thread makes frame sets of them (:mod:`.intake`; a replay: :func:`.replay_source.feed` instead). Each
frame set goes to the processing worker (:mod:`.process_worker`) without waiting, and the processing thread
(:mod:`.processing`) takes what came of it, in order, for the recorder (:mod:`.recorder`) and the jobs
(:mod:`.static_job`, :mod:`.wand_job`, :mod:`.loading`). The control thread (:mod:`.control`) answers at once; long
work becomes a job in :attr:`Runtime.jobs`. A full queue drops the new item and counts it, so capture never waits
for what comes after it; an error in one frame set's processing is logged and counted, and the next goes on. With
``pipeline.realtime_priority`` the worker runs under SCHED_FIFO at that priority and the runtime's threads one
below (:mod:`mocapd.daemon.core.realtime`).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import zmq

from mocapd.daemon.core import realtime
from mocapd.daemon.core.config import DaemonConfig
from mocapd.daemon.core.errors import DeviceError
from mocapd.daemon.core.worker import WorkerLost
from mocapd.daemon.io.record.session import SessionReader
from mocapd.daemon.rig.calfile import Calibration
from mocapd.daemon.stages.assemble import CameraSyncStats
from mocapd.daemon.stages.detect import Detector
from mocapd.daemon.stages.model.markerset import MarkerSet
from mocapd.daemon.stages.model.subject import Subject
from mocapd.daemon.wire import messages
from mocapd.drivers.camera import Camera
from mocapd.drivers.trigger import TriggerBoard

from .capture import CameraThread
from .commands import Commands, calibrations_folder
from .control import ControlServer, attach
from .devices import Devices
from .intake import Intake
from .jobs import Jobs
from .loading import Loading
from .nodes import NodeReceiver
from .notify import Notifier
from .process_worker import ProcessWorker
from .processing import Processing, Requests
from .recorder import Recording, manifest
from .replay_source import feed, records_identification
from .static_job import StaticJobs
from .wand_job import WandJobs

log = logging.getLogger(__name__)

CAPTURE_GRACE_S = 1.0
"""A live capture's last frame sets may still be in the pipeline when its time is up: it waits for one triggered
after its end, or for the sync deadline and this long, whichever comes first."""
JOIN_TIMEOUT_S = 5.0


class Runtime:
    """The running daemon. ``calibration`` lists the cameras in frame-set order and ``cameras`` gives their
    devices in that order (closed; the runtime configures and opens them). ``board`` (closed) is the trigger board
    of hardware sync, None in software sync. ``replay``: a recorded session instead of cameras (``mode``
    ``replay``), at ``speed`` × recorded (None: as fast as the processing goes), with ``redetect`` its raw frames
    detected again, and each identification's answer taken in the frame set the session took it in when it says
    so (:func:`.replay_source.records_identification`; not ``as_recorded``, with another calibration or subject: at
    once). ``remote``: the calibrated cameras that camera nodes serve instead (camera id → the node's
    name and its camera id: :mod:`.nodes`), which ``cameras`` leaves out.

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
        remote: Mapping[str, tuple[str, str]] | None = None,
        as_recorded: bool = True,
    ):
        remote = remote or {}
        if replay is None and len(cameras) + len(remote) != len(calibration.cameras):
            raise ValueError("one camera device or node camera per calibrated camera")
        hardware = replay is None and config.sync.mode == "hardware"
        if hardware and board is None:
            raise DeviceError("hardware sync needs a trigger board (capture.trigger)")
        realtime.use(config.pipeline.thread_priority)  # before any thread of the runtime starts
        self.config, self.markerset, self.board, self.replay, self.speed = config, markerset, board, replay, speed
        self.mode: messages.Mode = "live" if replay is None else "replay"
        self.camera_ids = calibration.ids
        self.notifier = notifier or Notifier()
        self.recorded = bool(cameras) and not remote and all(c.finite for c in cameras)
        """Every camera is a recording (``file://``): nothing is dropped (the threads wait for room instead), and the
        run stops once every recording has ended and its frame sets are processed."""
        self.stopping = threading.Event()
        self.failed = False
        """Whether a thread of the runtime failed (the daemon then stops, and ``mocapd run`` exits with 3)."""
        self.recording = Recording(
            config.record,
            self.camera_ids,
            lambda name: manifest(
                name,
                config=config,
                calibration=self.loading.calibration,
                subject=self.processor.subject,
                threads=self.cameras,
            ),
        )
        self.intake = Intake(
            self.camera_ids,
            config.sync,
            self.recording,
            size=config.pipeline.inbox,
            recorded=self.recorded,
            stopping=self.stopping,
        )
        self.cameras = [
            CameraThread(
                cam,
                cid,
                Detector.configured(config.detect, calibration.camera(cid)),
                settings=config.capture,
                stopping=self.stopping,
                emit=self.intake.offer,
                event=self.intake.event,
                keep=self.recording.keep,
            )
            for cam, cid in zip(cameras, [cid for cid in self.camera_ids if cid not in remote])
        ]
        self.devices = Devices(self.cameras, board if hardware else None, config.capture)
        self._own_context = context is None
        self._context = zmq.Context() if context is None else context
        self.control = ControlServer(config.control, context=self._context)
        self.nodes: NodeReceiver | None = None
        """The camera nodes' links (:mod:`.nodes`), when a camera is a node's."""
        try:
            if remote:
                self.nodes = NodeReceiver(
                    remote,
                    config.nodes,
                    offer=self.intake.offer,
                    event=self.intake.event,
                    keep=self.recording.keep_centroids,
                    calibration=lambda: self.loading.calibration,
                    stopping=self.stopping,
                    context=self._context,
                )
            self.processor = ProcessWorker.configured(
                config,
                calibration,
                markerset,
                subject,
                replay=replay is not None,
                recorded=replay is not None and as_recorded and records_identification(replay),
            )
            """The processing stage and the publisher, in a worker process of their own (:mod:`.process_worker`)."""
        except BaseException:
            if self.nodes is not None:
                self.nodes.close()
            self.control.close()
            raise
        self.jobs = Jobs()
        """The control socket's jobs (:mod:`.jobs`): each command that starts work answers with one at once."""
        requests = Requests()
        self.loading = Loading(
            calibration, markerset, self.processor, self.cameras, jobs=self.jobs, requests=requests, config=config
        )
        self.static = StaticJobs(
            worker=self.processor,
            jobs=self.jobs,
            later=requests.later,
            markers=len(markerset.names),
            frames=config.pipeline.static_frames,
            path=config.model.subject,
            rate_hz=lambda: self.processing.rate_hz or config.capture.rate_hz,
        )
        """The static captures (``calibrate-subject``, and the automatic one at start)."""
        self.wand = WandJobs(
            jobs=self.jobs,
            later=requests.later,
            calibration=lambda: self.loading.calibration,
            read=self.loading.read_calibration,
            load=self.loading.use_calibration,
            publish=lambda p: self.processor.publish(messages.calibration(p, t_publish_ns=time.monotonic_ns())),
            folder=calibrations_folder(config),
            grace_s=config.sync.deadline_ms / 1e3 + CAPTURE_GRACE_S,
        )
        """The live wand calibrations (``calibrate-wand``)."""
        self.processing = Processing(
            self.processor,
            self.recording,
            requests,
            self.notifier,
            size=config.pipeline.frame_sets,
            wait=self.recorded,
            live=replay is None,
            cameras=len(self.cameras),
            stopping=self.stopping,
            seen=(self.wand.seen, self.static.seen),
            ticks=(self.jobs.expire, self.wand.tick),
            status=self.status,
            description=self.description,
        )
        self.commands = Commands(
            config,
            self.jobs,
            self.static,
            self.wand,
            self.loading,
            self.recording,
            replaying=replay is not None,
            status=self.status,
            description=self.description,
            shutdown=self.shutdown,
            publish=lambda message: requests.later(lambda: self.processor.publish(message)),
        )
        """What the control commands do (:mod:`.commands`)."""
        attach(self.control, self.commands)
        self._source: Callable[[], None] = (
            (lambda: self.intake.run(self.processing))
            if replay is None
            else lambda: feed(
                replay,
                self.camera_ids,
                self.processing,
                speed=speed,
                stopping=self.stopping,
                redetect=(calibration, config.detect) if redetect else None,
            )
        )
        self._threads: list[threading.Thread] = []
        self._cpu_latency: int | None = None
        """The file descriptor of the daemon's CPU latency request while it holds one (``pipeline.cpu_latency_us``)."""
        self._closed = False

    def start(self) -> Runtime:
        """Open the board and the cameras, start the threads and the trigger. DeviceError when a camera or the
        board cannot be opened at start (nothing is left open)."""
        self.devices.open()
        if self.config.pipeline.calibrate_subject:  # (a subject file's subject is identified in any posture)
            self.static.automatic()  # from the first frame set
        if self.config.pipeline.cpu_latency_us is not None:
            self._cpu_latency = realtime.hold_cpu_latency(self.config.pipeline.cpu_latency_us)
        loops = {"assembler" if self.replay is None else "replay": self._source, "processing": self.processing.run}
        loops["control"] = lambda: self.control.serve(self.stopping)
        if self.devices.pulses is not None:
            loops["trigger"] = lambda: self.intake.forward(self.devices.pulses)
        if self.nodes is not None:
            self.nodes.start()
            loops["nodes"] = self.nodes.run
        self._threads = [
            *self.cameras,
            *(threading.Thread(target=self._guarded, args=(f,), name=name, daemon=True) for name, f in loops.items()),
        ]
        for t in self._threads:
            t.start()
        self.devices.start_trigger()
        cfg, speed = self.config, "full speed" if self.speed is None else f"{self.speed:g}x"
        source = (
            f"running: {len(self.cameras)} cameras, {cfg.sync.mode} sync at {cfg.capture.rate_hz:g} Hz"
            if self.replay is None
            else f"replaying {self.replay.directory} at {speed}"
        )
        log.info("%s; publishing on %s, control on %s", source, self.processor.endpoint, self.control.endpoint)
        log.info(
            "control requests may write sessions in %s, subjects in %s, calibrations in %s",
            Path(self.config.record.directory).resolve(),
            self.commands.subjects_folder.resolve(),
            self.commands.calibrations_folder.resolve(),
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
        self.devices.stop_trigger()
        for t in self._threads:
            t.join(JOIN_TIMEOUT_S)
            if t.is_alive():
                log.error("thread %s did not stop within %.0f s", t.name, JOIN_TIMEOUT_S)
        self.devices.close()
        self.processor.close()
        self.recording.close()
        self.control.close()
        if self.nodes is not None:
            self.nodes.close()
        if self._own_context:
            self._context.term()
        if self._cpu_latency is not None:
            os.close(self._cpu_latency)
            self._cpu_latency = None
        self.notifier.close()

    def __enter__(self) -> Runtime:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- what the control socket asks (control thread) ----------------------------------------------------------

    def status(self) -> messages.Status:
        stages: dict[str, dict[str, int]] = {}
        for t in self.cameras:
            stages |= t.stages()
        stages |= self.intake.stages(sum(t.counters.dropped for t in self.cameras))
        stages |= self.processing.stages()
        stages |= self.control.stages() | self.recording.stages()
        remote_lost = set()
        if self.nodes is not None:
            stages |= self.nodes.stages()
            remote_lost = self.nodes.lost()
        recorder = self.recording.recorder
        cameras = self.intake.stats if self.replay is None else {cid: CameraSyncStats() for cid in self.camera_ids}
        return messages.Status(
            mode=self.mode,
            recording=recorder is not None and recorder.recording,
            rate_hz=self.processing.rate_hz,
            frames=self.processing.frames,
            cameras={cid: dataclasses.replace(s) for cid, s in cameras.items()},
            stages=stages,
            lost=frozenset({t.camera_id for t in self.cameras if t.lost} | remote_lost),
            latency_ms=self.processing.latency,
            trigger=self.board.stats if self.board is not None else None,
            calibration=self.wand.progress,
            jobs=self.jobs.jobs(),
            identification=self.processor.identification,
            nodes=self.nodes.reports() if self.nodes is not None else {},
        )

    def description(self) -> messages.Description:
        return messages.Description(self.markerset, self.camera_ids)
