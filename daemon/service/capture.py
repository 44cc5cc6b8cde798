"""The capture threads: one per camera, capturing and detecting, with nothing of the runtime but the callables it
is given (DESIGN.md, "Data flow": pixels never leave this thread; only centroids go on)."""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable

from mocapd.daemon.core.config import CaptureConfig
from mocapd.daemon.core.errors import DeviceError, DeviceTimeout, MocapError
from mocapd.daemon.stages.detect import Centroids, Detector
from mocapd.drivers.camera import Camera, Frame, FrameStatus

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class CameraEvent:
    """A camera came (``opened``) or went (``ended``: at the end of its recording, for good): it goes through the
    inbox so that the assembler sees it in order."""

    camera_id: str
    opened: bool
    ended: bool = False


@dataclasses.dataclass
class CaptureCounters:
    """One camera thread's counters."""

    frames: int = 0
    """Frames detected and handed on."""
    incomplete: int = 0
    """Frames the camera delivered incomplete, discarded (a frame set never holds a partial image's centroids)."""
    dropped: int = 0
    """Centroid sets dropped because the inbox was full."""
    errors: int = 0
    """Times the camera failed (vanished, errored) and was closed to be opened again."""
    stalls: int = 0
    """Times the camera delivered nothing for ``capture.frame_timeout_s``."""
    detect_us: int = 0
    """Time spent detecting, in all (µs of this thread's CPU) ..."""
    cpu_us: int = 0
    """... and all the CPU time of the thread (the rest is the camera's driver: for the simulator, its rendering)."""


class CameraThread(threading.Thread):
    """Capture and detection of one camera (:meth:`run`, in a thread of its own until ``stopping`` is set).

    Each complete frame's centroids go to ``emit`` (False: there was no room, and they are counted dropped); before
    the frame's pixels go back to the camera, ``keep`` (when given) sees the frame and its centroids (the recorder's
    tap: what it keeps of the pixels it copies). The camera's comings and goings go to ``event``. A camera that fails
    is closed, reported lost, and opened again every ``settings.reopen_interval_s``; one that delivers nothing for
    ``settings.frame_timeout_s`` is counted stalled, not closed; a recording (``camera.finite``) ends the thread at its
    end."""

    def __init__(
        self,
        camera: Camera,
        camera_id: str,
        detector: Detector,
        *,
        settings: CaptureConfig,
        stopping: threading.Event,
        emit: Callable[[Centroids], bool],
        event: Callable[[CameraEvent], None],
        keep: Callable[[Frame, Centroids], None] | None = None,
    ):
        super().__init__(name=f"camera-{camera_id}", daemon=True)
        self.camera = camera
        self.camera_id = camera_id
        self.detector = detector
        """Replaced when a new calibration is loaded (read once per frame)."""
        self.counters = CaptureCounters()
        self.lost = not camera.is_open
        self._settings, self._stopping = settings, stopping
        self._emit, self._event, self._keep = emit, event, keep

    def stages(self) -> dict[str, dict[str, int]]:
        """``status``'s ``capture.ID`` stage: the counters, and the frames the camera itself reports late."""
        return {f"capture.{self.camera_id}": {**dataclasses.asdict(self.counters), "late": self.camera.stats.late}}

    def run(self) -> None:
        cam, cfg, stopping = self.camera, self._settings, self._stopping
        while not stopping.is_set():
            if not cam.is_open:
                try:
                    cam.open()
                except DeviceError as e:
                    log.debug("%s: not back yet: %s", self.camera_id, e)
                    stopping.wait(cfg.reopen_interval_s)
                    continue
                log.info("%s: camera open again", self.camera_id)
                self.lost = False
                self._event(CameraEvent(self.camera_id, opened=True))
            try:
                for frame in cam.frames(timeout_s=cfg.frame_timeout_s):
                    with frame:  # its pixels go back to the camera once detected
                        if stopping.is_set():
                            return
                        if frame.status is not FrameStatus.OK:
                            self.counters.incomplete += 1
                            continue
                        started_ns = time.thread_time_ns()
                        centroids = self.detector.process(frame)
                        done_ns = time.thread_time_ns()
                        self.counters.detect_us += (done_ns - started_ns) // 1000
                        self.counters.cpu_us = done_ns // 1000
                        self.counters.frames += 1
                        if self._keep is not None:
                            self._keep(frame, centroids)
                    if not self._emit(centroids):
                        self.counters.dropped += 1
                if cam.finite:
                    log.info("%s: the end of its recording (%d frames)", self.camera_id, self.counters.frames)
                    self._event(CameraEvent(self.camera_id, opened=False, ended=True))
                    return
            except DeviceTimeout:
                if not stopping.is_set():
                    self.counters.stalls += 1
                    log.warning("%s: no frame for %.1f s", self.camera_id, cfg.frame_timeout_s)
            except Exception as e:  # a camera that fails never takes the daemon with it
                if stopping.is_set():
                    return
                self.counters.errors += 1
                (log.warning if isinstance(e, MocapError) else log.exception)("%s: lost: %s", self.camera_id, e)
                cam.close()
                self.lost = True
                self._event(CameraEvent(self.camera_id, opened=False, ended=cam.finite))
                if cam.finite:  # a recording that fails would fail again where it stopped
                    log.error("%s: the rest of its recording is left out", self.camera_id)
                    return
