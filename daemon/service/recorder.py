"""The recorder sink: a :class:`~.session.SessionWriter` in its own thread behind a bounded queue.

The runtime's threads call the ``add_*`` methods; they never block on the disk and never raise (a full queue
drops the record and counts it). The thread writes the records in the order they were queued, fsyncs on the
policy (every ``fsync_interval_ms``, so that a power cut loses at most that much plus what was queued), and stops
cleanly on an error of the disk (full, failing) or when the disk is too slow (records kept being dropped for
``stall_s``): the state becomes ``failed``, :meth:`Recorder.stats` says why, and what was written up to then
stays readable. Calling the ``add_*`` methods after that is harmless.

Raw frames are recorded for the cameras in ``raw_cameras``, every ``raw_every``-th frame id; the camera thread
asks :meth:`Recorder.wants_raw` first so as not to hand over frames that would be left out. The pixels are not
copied: a :class:`~mocapd.drivers.camera.Frame`'s pixels are read-only and owned by the frame. PNG encoding runs in
the recorder's thread.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import re
import threading
import time
from collections.abc import Callable, Collection, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from mocapd.daemon.core import realtime
from mocapd.daemon.core.config import DaemonConfig, RecordConfig, dumps
from mocapd.daemon.core.errors import SessionError
from mocapd.daemon.io.record.session import Manifest, SessionWriter
from mocapd.daemon.rig import calfile
from mocapd.daemon.rig.calfile import Calibration
from mocapd.daemon.stages.assemble import FrameSet
from mocapd.daemon.stages.detect import Centroids
from mocapd.daemon.stages.model.markerset import markerset_text
from mocapd.daemon.stages.model.subject import Subject, dumps_subject
from mocapd.daemon.wire.messages import Event
from mocapd.drivers.camera import Frame, FrameStatus
from mocapd.drivers.trigger import Pulse

from .capture import CameraThread

log = logging.getLogger(__name__)

State = Literal["recording", "stopped", "failed"]
_RECORD_OVERHEAD_BYTES = 64
"""What a queued record is counted as besides its arrays, for the queue's byte budget."""


@dataclasses.dataclass(frozen=True)
class RecorderStats:
    """What the daemon's ``status`` reports of the recorder."""

    state: State
    directory: str
    bytes_written: int
    """Bytes handed to the files (a little ahead of the disk until the next fsync)."""
    chunks: int
    """Records written, in all files."""
    durable_chunks: int
    """Records fsynced: those a power cut now would keep."""
    dropped: int
    """Records dropped because the queue was full (raw frames included)."""
    dropped_raw: int
    """Raw frames among ``dropped``."""
    rejected: int
    """Records refused as malformed (an unknown camera, pixels of the wrong shape): a bug of the caller."""
    queued: int
    last_fsync_ns: int | None
    """``time.monotonic_ns()`` of the last fsync, None before the first."""
    error: str | None
    """Why the recorder failed, for a person."""


class Recorder:
    """Records a session into ``directory`` (created now; SessionError when it exists or cannot be created) with
    ``manifest``, until :meth:`stop`.

    ``queue_records`` and ``queue_bytes`` bound the queue (arrays and pixels counted by their size);
    ``stall_s``: records dropped continuously for this long mean the disk cannot keep up, and the recorder
    stops."""

    def __init__(
        self,
        directory: str | Path,
        manifest: Manifest,
        *,
        fsync_interval_ms: float = 500.0,
        queue_records: int = 8192,
        queue_bytes: int = 64 << 20,
        raw_cameras: Collection[str] = (),
        raw_every: int = 1,
        stall_s: float = 5.0,
        png_compression: int = 1,
    ):
        if raw_every < 1 or queue_records < 1 or queue_bytes < 1 or not stall_s > 0:
            raise ValueError("recorder: raw_every, queue_records, queue_bytes and stall_s must be positive")
        unknown = set(raw_cameras) - set(manifest.cameras)
        if unknown:
            raise ValueError(
                f"recorder: raw_cameras {sorted(unknown)} are not among the cameras {list(manifest.cameras)}"
            )
        self._writer = SessionWriter(
            directory, manifest, fsync_interval_ms=fsync_interval_ms, png_compression=png_compression
        )
        self.directory = self._writer.directory
        self.manifest = self._writer.manifest
        self._raw_cameras = frozenset(raw_cameras)
        self._raw_every = raw_every
        self._max_records, self._max_bytes = queue_records, queue_bytes
        self._stall_ns = int(stall_s * 1e9)
        self._cond = threading.Condition()
        self._queue: collections.deque[tuple[Callable[..., Any], tuple, int]] = collections.deque()
        self._queued_bytes = 0
        self._state: State = "recording"
        self._stopping = False
        self._error: str | None = None
        self._dropped = self._dropped_raw = self._rejected = 0
        self._dropped_since_take = 0
        self._first_drop_ns: int | None = None
        self._durable = 0
        self._last_fsync_ns: int | None = None
        self._thread = threading.Thread(target=self._run, name=f"recorder {self.directory.name}", daemon=True)
        self._thread.start()

    # --- the runtime's side (any thread, never blocks on the disk, never raises) -----------------------------------

    @property
    def recording(self) -> bool:
        """Whether records are still being taken (not stopped, not failed)."""
        return self._state == "recording"

    def wants_raw(self, camera_id: str, frame_id: int) -> bool:
        """Whether :meth:`add_raw` would record this frame."""
        return self._state == "recording" and camera_id in self._raw_cameras and frame_id % self._raw_every == 0

    def add_centroids(self, c: Centroids, status: FrameStatus = FrameStatus.OK) -> None:
        """One camera frame's centroids (and the frame's status)."""
        self._put(self._writer.write_centroids, (c, status), lambda: 7 * 8 * len(c))

    def add_pulse(self, p: Pulse) -> None:
        """One trigger pulse, as the board's stream gave it."""
        self._put(self._writer.write_pulse, (p,), lambda: 0)

    def add_frame_set(self, fs: FrameSet, published: Sequence[Sequence[bytes]]) -> None:
        """One frame set (which camera frames made it) and the multipart messages published for it."""
        self._put(
            self._writer.write_frame_set,
            (fs, published),
            lambda: sum(len(part) for message in published for part in message),
        )

    def add_event(self, e: Event) -> None:
        """One event marker (the ``event`` command's)."""
        self._put(self._writer.write_event, (e,), lambda: len(e.label))

    def add_raw(self, camera_id: str, frame_id: int, pixels: np.ndarray) -> None:
        """One camera frame's pixels ``(H, W)`` uint8/uint16 (read-only, not copied); ignored unless
        :meth:`wants_raw`."""
        if self.wants_raw(camera_id, frame_id):
            self._put(self._writer.write_raw, (camera_id, frame_id, pixels), lambda: pixels.nbytes, raw=True)

    def _put(self, write: Callable[..., Any], args: tuple, size: Callable[[], int], *, raw: bool = False) -> None:
        try:
            nbytes = _RECORD_OVERHEAD_BYTES + size()
        except (TypeError, AttributeError):
            log.exception("recorder: a malformed record for %s", write.__name__)
            with self._cond:
                self._rejected += 1
            return
        with self._cond:
            if self._state != "recording" or self._stopping:
                return
            if len(self._queue) >= self._max_records or self._queued_bytes + nbytes > self._max_bytes:
                self._dropped += 1
                self._dropped_raw += raw
                self._dropped_since_take += 1
                if self._first_drop_ns is None:
                    self._first_drop_ns = time.monotonic_ns()
                return
            self._queue.append((write, args, nbytes))
            self._queued_bytes += nbytes
            self._cond.notify()

    def stats(self) -> RecorderStats:
        with self._cond:
            return RecorderStats(
                self._state,
                str(self.directory),
                self._writer.bytes,
                self._writer.chunks,
                self._durable,
                self._dropped,
                self._dropped_raw,
                self._rejected,
                len(self._queue),
                self._last_fsync_ns,
                self._error,
            )

    def stop(self, *, timeout_s: float = 10.0) -> RecorderStats:
        """Write what is queued, the end record, fsync and close; returns the final stats. Safe to call twice.
        When the disk does not finish within ``timeout_s`` the thread is left to it and the stats say so."""
        with self._cond:
            self._stopping = True
            self._cond.notify()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.error("recorder %s: the disk did not finish writing within %s s", self.directory, timeout_s)
        return self.stats()

    # --- the recorder's thread -------------------------------------------------------------------------------------

    def _take(self) -> tuple[list, bool]:
        with self._cond:
            while not self._queue and not self._stopping:
                wait_ns = self._writer.sync_due(time.monotonic_ns())
                if wait_ns <= 0:
                    break
                self._cond.wait(wait_ns / 1e9)
            batch = list(self._queue)
            self._queue.clear()
            self._queued_bytes = 0
            if not self._dropped_since_take:
                self._first_drop_ns = None
            self._dropped_since_take = 0
            return batch, self._stopping and not batch

    def _run(self) -> None:
        realtime.normal()  # encoding and fsync, off the frame path
        try:
            while True:
                batch, done = self._take()
                if done:
                    break
                for write, args, _ in batch:
                    try:
                        write(*args)
                    except ValueError as e:
                        log.error("recorder: %s refused: %s", write.__name__, e)
                        with self._cond:
                            self._rejected += 1
                now = time.monotonic_ns()
                if self._writer.sync_due(now) <= 0:
                    self._sync()
                first_drop = self._first_drop_ns
                if first_drop is not None and now - first_drop > self._stall_ns:
                    self._fail(
                        f"the disk is too slow: records were dropped for more than "
                        f"{self._stall_ns / 1e9:g} s ({self._dropped} so far)"
                    )
                    return
            self._writer.close(self._summary())
            with self._cond:
                self._durable, self._last_fsync_ns = self._writer.chunks, self._writer.last_sync_ns
                self._state = "stopped"
            log.info(
                "recorder: %s stopped, %d records, %d bytes", self.directory, self._writer.chunks, self._writer.bytes
            )
        except OSError as e:
            self._fail(f"{e.filename or self.directory}: {e.strerror or e}")

    def _sync(self) -> None:
        self._writer.sync()
        with self._cond:
            self._durable, self._last_fsync_ns = self._writer.chunks, self._writer.last_sync_ns

    def _summary(self) -> dict[str, int]:
        with self._cond:
            return {
                "records": self._writer.chunks,
                "dropped": self._dropped,
                "dropped_raw": self._dropped_raw,
                "rejected": self._rejected,
            }

    def _fail(self, reason: str) -> None:
        """Stop recording: close what can be closed, keep what was written, and say why."""
        with self._cond:
            self._state = "failed"
            self._error = f"recording stopped: {reason}"
            self._queue.clear()
            self._queued_bytes = 0
        log.error("recorder %s: %s", self.directory, self._error)
        try:
            self._writer.close(self._summary() | {"failed": reason})
        except OSError:
            log.debug("recorder %s: closing after the failure failed too", self.directory, exc_info=True)


SESSION_NAME = re.compile(r"(?!\.+$)[A-Za-z0-9_.-]{1,200}")
"""A session's name: one folder inside ``record.directory`` (not ``.`` nor ``..``)."""


class Recording:
    """The daemon's recording: at most one :class:`Recorder` at a time, into ``settings.directory``, of the cameras
    ``camera_ids`` (the raw frames of those of ``settings.raw_cameras``), with the manifest ``manifest(name)`` makes.
    :meth:`start` and :meth:`stop` come from the control thread; the other threads read :attr:`recorder`."""

    def __init__(self, settings: RecordConfig, camera_ids: Sequence[str], manifest: Callable[[str], Manifest]):
        self.recorder: Recorder | None = None
        """The recorder of the session being recorded or last recorded, None before and after :meth:`stop`."""
        self._settings, self._camera_ids, self._manifest = settings, tuple(camera_ids), manifest
        self._lock = threading.Lock()

    def start(self, name: str | None = None) -> Recorder:
        """Record from now into ``record.directory``/``name`` (default: the local date and time). SessionError
        when ``name`` is not one folder's name, when a session is being recorded already, or when the folder cannot
        be made."""
        cfg = self._settings
        name = name or time.strftime("%Y%m%d-%H%M%S")
        if not SESSION_NAME.fullmatch(name):
            raise SessionError(
                f"record-start: {name!r} is not a session name (letters, digits, '_', '.', '-'; not "
                f"only dots): a folder inside {cfg.directory} (record.directory)"
            )
        with self._lock:
            if self.recorder is not None and self.recorder.recording:
                raise SessionError(f"already recording into {self.recorder.directory}")
            if self.recorder is not None:
                self.recorder.stop()
            self.recorder = Recorder(
                Path(cfg.directory) / name,
                self._manifest(name),
                fsync_interval_ms=cfg.fsync_interval_ms,
                raw_cameras=[c for c in cfg.raw_cameras if c in self._camera_ids],
                raw_every=cfg.raw_every,
            )
            return self.recorder

    def stop(self) -> RecorderStats:
        """Stop recording; the recorder's final counters. SessionError when not recording."""
        with self._lock:
            if self.recorder is None:
                raise SessionError("record-stop: not recording")
            stats = self.recorder.stop()
            self.recorder = None
            return stats

    def keep(self, frame: Frame, centroids: Centroids) -> None:
        """The capture threads' tap (:class:`.capture.CameraThread`'s ``keep``): while recording, every frame's
        centroids, and a copy of the raw frames the recorder asks for (the pixels go back to the camera after)."""
        recorder = self.recorder
        if recorder is not None:
            recorder.add_centroids(centroids)
            if recorder.wants_raw(centroids.camera_id, frame.frame_id):
                recorder.add_raw(centroids.camera_id, frame.frame_id, frame.pixels.copy())

    def keep_centroids(self, centroids: Centroids) -> None:
        """The camera nodes' tap (:class:`.nodes.NodeReceiver`'s ``keep``): while recording, every frame's
        centroids (a node's pixels never reach this host: its raw frames are not recorded)."""
        recorder = self.recorder
        if recorder is not None:
            recorder.add_centroids(centroids)

    def stages(self) -> dict[str, dict[str, int]]:
        """``status``'s ``recorder`` stage while there is a recorder, else nothing."""
        recorder = self.recorder
        if recorder is None:
            return {}
        r = recorder.stats()
        return {
            "recorder": {
                "dropped": r.dropped,
                "dropped_raw": r.dropped_raw,
                "bytes": r.bytes_written,
                "chunks": r.chunks,
                "durable_chunks": r.durable_chunks,
                "queued": r.queued,
                "failed": int(r.state == "failed"),
            }
        }

    def close(self) -> None:
        """Stop the recorder, if any (the daemon stops)."""
        with self._lock:
            if self.recorder is not None:
                self.recorder.stop()


def manifest(
    name: str,
    *,
    config: DaemonConfig,
    calibration: Calibration,
    subject: Subject | None,
    threads: Sequence[CameraThread],
) -> Manifest:
    """The manifest of session ``name``, recorded from now by the daemon of ``config`` with ``calibration`` (its
    cameras in frame-set order) and ``subject``, the devices those of the camera ``threads`` (none in a replay)."""
    return Manifest(
        cameras=calibration.ids,
        rate_hz=config.capture.rate_hz,
        config=dumps(config),
        calibration=calfile.dumps(calibration),
        markerset=markerset_text(config.model.markerset),
        subject=None if subject is None else dumps_subject(subject),
        camera_info={t.camera_id: t.camera.info if t.camera.is_open else {"url": t.camera.url} for t in threads},
        name=name,
    )
