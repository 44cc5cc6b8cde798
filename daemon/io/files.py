"""Recorded files as cameras, so that footage from any source goes through the same pipeline offline:

- ``file:///path/to/SESSION/cam3``: the raw frames recorded for camera ``cam3`` in a mocapd session
  (:mod:`mocapd.daemon.io.record`), with their recorded frame ids, trigger indices, device times and status (from the
  session's centroid records), at the session's rate. Frames the session did not keep (decimation, drops) show as
  gaps in the frame id;
- ``file:///path/to/video.avi``: a video OpenCV reads (``cv2.VideoCapture``; FFV1 is lossless), reduced to grey, at
  the video's own rate; ``t_device_ns`` is the frame's position in the video;
- ``file:///path/to/directory``: an image sequence, the directory's PNG, TIFF, BMP, PGM and JPEG files in name
  order (8- or 16-bit, colour reduced to grey), at ``rate_hz=`` (else the configured rate); ``t_device_ns`` is the
  frame index over the rate. An image that cannot be read after the first is an incomplete frame (logged).

In a video or an image sequence, frame ids and trigger indices are the frame's index in the recording, from 0, so
that the frames of several recordings are grouped by it whenever each was opened (the assembler's index sync).
``file://relative/path`` (two slashes) is a path relative to the working directory. Parameters: ``rate_hz=200``
(image sequences), ``loop=1`` starts again at the end (frame ids go on growing), ``realtime=1`` paces free-run
frames at the recording's rate (by default they come as fast as they are read). The device id
(``CameraInfo.device_id``) is the session's camera, or the file or directory name; the configuration's id names the
frames. Trigger modes: free run and software. The position in the recording is kept across ``close()`` and
``open()``. The camera is :attr:`~.camera.Camera.finite` (without ``loop``): ``frames()`` ends at the end of the
recording. ``t_host_ns`` is when the frame was read, as for a live camera. Each frame's pixels are its own, read
anew from the file: releasing the frame (:meth:`~.camera.Frame.release`) only makes them unreadable.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from urllib.parse import unquote, urlsplit

import cv2
import numpy as np

from mocapd.daemon.core.errors import DeviceError, DeviceLost, DeviceTimeout, MocapError
from mocapd.daemon.io.record.records import CentroidsRecord
from mocapd.daemon.io.record.session import SessionReader
from mocapd.drivers.backend import flag, positive_number, url_params
from mocapd.drivers.camera import Camera, CameraInfo, CameraSettings, Frame, FrameStatus, TriggerMode

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".bmp", ".pgm", ".jpg", ".jpeg")


PARAMS = {"loop": flag, "realtime": flag, "rate_hz": positive_number}


@dataclasses.dataclass(frozen=True)
class _Item:
    frame_id: int
    trigger_index: int | None
    t_device_ns: int
    status: FrameStatus
    pixels: np.ndarray


Source = Callable[[int], Iterator[_Item]]
"""A recording: the frames from the ``start``-th on."""


@dataclasses.dataclass(frozen=True)
class _Recording:
    frames: Source
    name: str
    """The device id: the session's camera, the video's or the directory's name."""
    rate_hz: float | None
    """The recording's own rate (a session's, a video's); None for images, whose rate is given."""


def _grey(pixels: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(pixels, cv2.COLOR_BGR2GRAY) if pixels.ndim == 3 else pixels


def _session(path: Path) -> _Recording:
    reader = SessionReader(path.parent)
    camera = path.name
    reader.raw_frames(camera)  # SessionError when the camera has no frames
    timing = {
        r.centroids.frame_id: r
        for r in reader.records()
        if isinstance(r, CentroidsRecord) and r.centroids.camera_id == camera
    }

    def frames(start: int) -> Iterator[_Item]:
        for raw in itertools.islice(reader.raw_frames(camera), start, None):
            t = timing.get(raw.frame_id)
            c = None if t is None else t.centroids
            yield _Item(
                raw.frame_id,
                None if c is None else c.trigger_index,
                0 if c is None else c.t_device_ns,
                FrameStatus.OK if t is None else t.status,
                raw.pixels(),
            )

    return _Recording(frames, camera, reader.manifest.rate_hz)


def _video(path: Path) -> _Recording:
    capture = cv2.VideoCapture(str(path))
    rate_hz = capture.get(cv2.CAP_PROP_FPS) if capture.isOpened() else 0.0
    capture.release()

    def frames(start: int) -> Iterator[_Item]:
        capture = cv2.VideoCapture(str(path))
        try:
            if not capture.isOpened():
                raise DeviceError(f"{path}: OpenCV cannot open this video")
            if start:
                capture.set(cv2.CAP_PROP_POS_FRAMES, start)
            for index in itertools.count(start):
                ok, pixels = capture.read()
                if not ok:
                    return
                t_ms = capture.get(cv2.CAP_PROP_POS_MSEC)  # after a read: that frame's time
                yield _Item(index, index, int(round(t_ms * 1e6)), FrameStatus.OK, _grey(pixels))
        finally:
            capture.release()

    return _Recording(frames, path.stem, rate_hz if rate_hz > 0 else None)


def _images(path: Path, period_ns: Callable[[], int]) -> _Recording:
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise DeviceError(f"{path}: no images ({', '.join(IMAGE_SUFFIXES)}) in this directory")

    def frames(start: int) -> Iterator[_Item]:
        shape: tuple[tuple[int, int], np.dtype] | None = None
        for index, file in enumerate(files[start:], start):
            pixels = cv2.imread(str(file), cv2.IMREAD_UNCHANGED)
            if pixels is None and shape is None:
                raise DeviceError(f"{file}: OpenCV cannot read this image")
            if pixels is None:  # a frame that did not arrive: the recording goes on without it
                log.warning("%s: OpenCV cannot read this image: frame %d is incomplete", file, index)
                yield _Item(index, index, index * period_ns(), FrameStatus.INCOMPLETE, np.zeros(*shape))
                continue
            pixels = _grey(pixels)
            shape = (pixels.shape, pixels.dtype)
            yield _Item(index, index, index * period_ns(), FrameStatus.OK, pixels)

    return _Recording(frames, path.name, None)


class FileCamera(Camera):
    """A recording played as a camera; see the module's docstring."""

    def __init__(self, url: str):
        super().__init__(url)
        parts = urlsplit(url)
        self.path = Path(unquote(parts.netloc + parts.path))
        self.params = url_params(url, PARAMS)
        self.finite = not self.params.get("loop", False)
        self._recording: _Recording | None = None
        self._info: CameraInfo | None = None
        self._items: Iterator[_Item] | None = None
        self._position = 0
        """Frames of the recording consumed (in this pass)."""
        self._offset = 0
        """Added to the recorded frame ids: grows by a pass's last id + 1 at each ``loop``."""
        self._last_id = -1
        self._triggers: queue.SimpleQueue[None] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._next_due_ns = 0

    @property
    def info(self) -> CameraInfo:
        if self._info is None:
            raise RuntimeError(f"{self.url}: info is known once the camera is open")
        return self._info

    @property
    def rate_hz(self) -> float:
        """The recording's rate, Hz: its own (a session's, a video's), else ``rate_hz=`` of the URL, else the
        configured rate. Reads the recording (DeviceError when it cannot), but does not open the camera."""
        if self._recording is None:
            self._load()
        own = self._recording.rate_hz
        return own if own is not None else self._given_rate_hz()

    def _given_rate_hz(self) -> float:
        return self.params.get("rate_hz", self.settings.rate_hz)

    def _load(self) -> None:
        path = self.path
        try:
            if path.is_dir():
                recording = _images(path, lambda: round(1e9 / self._given_rate_hz()))
            elif path.is_file():
                recording = _video(path)
            elif path.parent.is_dir() and (path.parent / "manifest.json").is_file():
                recording = _session(path)
            else:
                raise DeviceError(
                    f"{self.url}: {path} is neither a video, an image directory nor a camera of a recorded session"
                )
            first = next(recording.frames(0), None)
        except DeviceError:
            raise
        except MocapError as e:
            raise DeviceError(f"{self.url}: {e}") from e
        if first is None:
            raise DeviceError(f"{self.url}: the recording holds no frames")
        height, width = first.pixels.shape
        pixel_format = "Mono16" if first.pixels.dtype == np.uint16 else "Mono8"
        self._recording = recording
        self._info = CameraInfo(
            recording.name,
            self.url,
            (width, height),
            pixel_format,
            (TriggerMode.FREE_RUN, TriggerMode.SOFTWARE),
            model="recorded file",
            serial=str(path),
        )

    def _open(self) -> None:
        if self._recording is None:
            self._load()
        self._items = self._recording.frames(self._position)
        self._stop.clear()
        self._next_due_ns = time.monotonic_ns()

    def _close(self) -> None:
        self._stop.set()
        self._items = None

    def _apply(self, settings: CameraSettings) -> None:
        if settings.trigger_mode not in (TriggerMode.FREE_RUN, TriggerMode.SOFTWARE):
            raise ValueError(f"{self.url}: a recorded file has no trigger input")

    def software_trigger(self) -> None:
        self._triggers.put(None)

    def _next(self) -> _Item | None:
        """The next frame of the recording; None at its end (without ``loop``)."""
        item = next(self._items, None)
        if item is None and not self.finite:
            self._offset += self._last_id + 1
            self._position = 0
            self._items = self._recording.frames(0)
            item = next(self._items, None)
        if item is None:
            log.info("%s: the end of the recording (%d frames)", self.url, self._position)
            return None
        self._position += 1
        self._last_id = item.frame_id
        return item

    def _wait_turn(self, timeout_s: float) -> None:
        if self.settings.trigger_mode is TriggerMode.SOFTWARE:
            try:
                self._triggers.get(timeout=timeout_s)
            except queue.Empty:
                raise DeviceTimeout(f"{self.url}: no software trigger within {timeout_s} s") from None
        elif self.params.get("realtime"):
            wait_s = (self._next_due_ns - time.monotonic_ns()) / 1e9
            if wait_s > timeout_s:
                raise DeviceTimeout(f"{self.url}: next frame due in {wait_s:.3f} s, beyond {timeout_s} s")
            if wait_s > 0 and self._stop.wait(wait_s):
                raise DeviceLost(f"{self.url}: closed")
            self._next_due_ns = max(self._next_due_ns, time.monotonic_ns() - 10**9) + round(1e9 / self.rate_hz)

    def _frames(self, timeout_s: float) -> Iterator[Frame]:
        while self.is_open:
            self._wait_turn(timeout_s)
            item = self._next()
            if item is None:
                return
            yield Frame(
                self.camera_id,
                self._offset + item.frame_id,
                item.trigger_index,
                item.t_device_ns,
                time.monotonic_ns(),
                item.status,
                item.pixels,
            )


def from_url(url: str) -> FileCamera:
    return FileCamera(url)
