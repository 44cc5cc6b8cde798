"""The inbox of the camera and trigger threads, and the assembler thread that makes frame sets of it.

The camera threads (:mod:`.capture`) hand in their centroids and their comings and goings, the trigger thread the
board's pulses; a full inbox drops the new item and counts it, so capture never waits for what comes after it
(recordings excepted: nothing of theirs is dropped, the threads wait for room instead). The assembler
(:func:`~mocapd.daemon.stages.assemble.make_assembler`) releases each frame set to :meth:`.Processing.submit`.
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import time
from collections.abc import Sequence

from mocapd.daemon.core.config import SyncConfig
from mocapd.daemon.core.errors import DeviceTimeout
from mocapd.daemon.stages.assemble import CameraSyncStats, make_assembler
from mocapd.daemon.stages.detect import Centroids
from mocapd.drivers.trigger import Pulse, PulseStream

from .capture import CameraEvent
from .processing import TICK_S, Processing, wait_room
from .recorder import Recording

log = logging.getLogger(__name__)


@dataclasses.dataclass
class IntakeCounters:
    """``status``'s ``trigger`` and ``assembler`` stages."""

    trigger: int = 0
    """Pulses dropped because the inbox was full."""
    pulses: int = 0
    """Pulses the assembler received."""
    assemble_us: int = 0
    """CPU time of the assembler thread's work, µs."""


class Intake:
    """The inbox (``size`` items) of the cameras ``camera_ids`` and the trigger, assembled into frame sets as
    ``sync`` says; the pulses go to the session being recorded (``recording``) too. ``recorded``: every camera is a
    recording, so nothing is dropped, and :meth:`run` ends once every recording has ended."""

    def __init__(
        self,
        camera_ids: Sequence[str],
        sync: SyncConfig,
        recording: Recording,
        *,
        size: int,
        recorded: bool,
        stopping: threading.Event,
    ):
        self.assembler = make_assembler(camera_ids, sync)
        self.inbox: queue.Queue[Centroids | Pulse | CameraEvent] = queue.Queue(size)
        self.counters = IntakeCounters()
        self._cameras = len(camera_ids)
        self._recording, self._recorded, self._stopping = recording, recorded, stopping
        self._pulses: PulseStream | None = None

    @property
    def stats(self) -> dict[str, CameraSyncStats]:
        """The assembler's counters per camera."""
        return self.assembler.stats

    def offer(self, item: Centroids | Pulse) -> bool:
        """Hand a camera's centroids or a pulse to the assembler without waiting (recordings: once there is room);
        False when the inbox is full (recordings: when the daemon stops first)."""
        if self._recorded:
            return wait_room(self.inbox, item, self._stopping)
        try:
            self.inbox.put_nowait(item)
            return True
        except queue.Full:
            return False

    def event(self, event: CameraEvent) -> None:
        """A camera came or went: this one waits for room (it is rare, and must not be lost)."""
        wait_room(self.inbox, event, self._stopping)

    def forward(self, pulses: PulseStream) -> None:
        """The trigger thread: the board's pulses into the inbox, until the daemon stops."""
        self._pulses = pulses
        while not self._stopping.is_set():
            try:
                pulse = pulses.get(timeout_s=TICK_S)
            except DeviceTimeout:
                continue
            if not self.offer(pulse):
                self.counters.trigger += 1

    def run(self, processing: Processing) -> None:
        """The assembler thread: each frame set to ``processing`` as it is released, until the daemon stops
        (recordings: until every one has ended and its frame sets are submitted, then :meth:`.Processing.end`)."""
        assembler, ended = self.assembler, set()
        while not self._stopping.is_set():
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
                self.counters.pulses += 1
                recorder = self._recording.recorder
                if recorder is not None:
                    recorder.add_pulse(item)
            for frame_set in assembler.process(item, now_ns=now_ns):
                processing.submit(frame_set, assembler.stats)
            self.counters.assemble_us += (time.thread_time_ns() - started_ns) // 1000
            if ended and len(ended) == self._cameras and self.inbox.empty():
                log.info("every recording has ended: %d frame sets", assembler.released)
                processing.end()
                return

    def stages(self, cameras_dropped: int) -> dict[str, dict[str, int]]:
        """``status``'s ``trigger``, ``inbox`` and ``assembler`` stages, the camera threads having dropped
        ``cameras_dropped`` centroid frames for a full inbox."""
        c = self.counters
        return {
            "trigger": {
                "dropped": c.trigger,
                "pulses": c.pulses,
                "stream_dropped": self._pulses.dropped if self._pulses else 0,
            },
            "inbox": {"dropped": cameras_dropped + c.trigger, "queued": self.inbox.qsize()},
            "assembler": {"dropped": 0, "busy_us": c.assemble_us},
        }
