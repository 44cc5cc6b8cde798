"""The camera interface every backend implements (simulated, Aravis, depthai, V4L2, recorded files).

A camera is opened and closed (also as a context manager), configured, and then yields frozen :class:`Frame`
objects from :meth:`Camera.frames`. A Frame owns its pixels: the backend copies them out of its driver buffer (or
the buffer is never re-queued while the Frame lives), and the array is read-only. Every buffer goes back to the
driver on every path; an incomplete frame is yielded with ``status=INCOMPLETE`` and counted, never raised. A gap in
the frame counter is counted as dropped. A camera that vanishes raises :class:`~mocapd.daemon.errors.DeviceLost`
from ``frames()``; the caller may ``open()`` it again once it is back.
"""

from __future__ import annotations

import abc
import dataclasses
import enum
import logging
from collections.abc import Iterator

import numpy as np

log = logging.getLogger(__name__)


class TriggerMode(enum.Enum):
    FREE_RUN = "free-run"
    """The camera runs on its own clock at ``rate_hz``."""
    EXTERNAL = "external"
    """One frame per pulse on the camera's trigger input (hardware sync)."""
    SOFTWARE = "software"
    """One frame per :meth:`Camera.software_trigger` call."""


class FrameStatus(enum.Enum):
    OK = "ok"
    INCOMPLETE = "incomplete"
    """Some of the pixels did not arrive (a lost packet, a truncated buffer): the rest are valid, the frame must
    not be trusted for detection."""


@dataclasses.dataclass(frozen=True, eq=False)
class Frame:
    """One image. ``pixels`` is ``(H, W)`` uint8 (or uint16 for 10/12-bit formats), read-only. A backend with a
    buffer pool may reuse its memory once more frames have been taken (as real drivers do): keep what is found in
    a frame, not its pixels.

    ``frame_id`` is the camera's own counter (unwrapped: it only grows), ``trigger_index`` the trigger pulse index
    when the backend knows it (None otherwise), ``t_device_ns`` the camera's timestamp of mid-exposure in its own
    clock, ``t_host_ns`` the host's ``time.monotonic_ns()`` when the frame was received.
    """

    camera_id: str
    frame_id: int
    trigger_index: int | None
    t_device_ns: int
    t_host_ns: int
    status: FrameStatus
    pixels: np.ndarray

    def __post_init__(self) -> None:
        if self.pixels.ndim != 2:
            raise ValueError(f"{self.camera_id}: pixels must be (H, W), got {self.pixels.shape}")
        self.pixels.flags.writeable = False


@dataclasses.dataclass(frozen=True)
class CameraInfo:
    """What the device says it is. ``device_id`` is its own name (``Fake_1``, ``video0``, an OAK's mxid and
    socket), which is not the id the configuration gives it (:attr:`Camera.camera_id`)."""
    device_id: str
    url: str
    resolution: tuple[int, int]
    """``(width, height)`` px."""
    pixel_format: str = "Mono8"
    trigger_modes: tuple[TriggerMode, ...] = (TriggerMode.FREE_RUN,)
    vendor: str = ""
    model: str = ""
    serial: str = ""


@dataclasses.dataclass
class CameraStats:
    """Counters a camera keeps from ``open()`` on; read by the runtime's status reports."""
    frames: int = 0
    """Frames yielded, incomplete ones included."""
    dropped: int = 0
    """Frames the counter says were taken but never arrived (gaps in ``frame_id`` since ``open()``)."""
    incomplete: int = 0
    timeouts: int = 0
    lost: int = 0
    """Times the device vanished."""


@dataclasses.dataclass(frozen=True)
class CameraSettings:
    exposure_us: float = 500.0
    gain_db: float = 0.0
    rate_hz: float = 100.0
    trigger_mode: TriggerMode = TriggerMode.FREE_RUN


class Camera(abc.ABC):
    """Base of every camera backend. Subclasses implement the ``_open``, ``_close``, ``_apply`` and ``_frames``
    hooks; this class keeps the state, the settings and the counters, and the context-manager protocol."""

    finite = False
    """A recording, not a live device: ``frames()`` ends at its end, and nothing is lost by waiting for it (so the
    runtime waits for such cameras rather than drop what they give)."""

    def __init__(self, url: str):
        self.url = url
        self.configured_id: str | None = None
        """The id the configuration names the camera by (:func:`.registry.camera_for_url`); None: the device's."""
        self.settings = CameraSettings()
        self.stats = CameraStats()
        self._open_now = False
        self._last_frame_id: int | None = None

    @property
    @abc.abstractmethod
    def info(self) -> CameraInfo:
        """What the camera is; valid once open."""

    @property
    def camera_id(self) -> str:
        """The id that names the camera's frames, and so its centroids, status and recordings: the configured one,
        else the device's own (``info.device_id``, known once open)."""
        return self.info.device_id if self.configured_id is None else self.configured_id

    @property
    def rate_hz(self) -> float:
        """The rate the camera delivers at, Hz: its settings' (a recording's own, where it has one)."""
        return self.settings.rate_hz

    @property
    def is_open(self) -> bool:
        return self._open_now

    def open(self) -> Camera:
        """Connect to the device and apply the current settings. Raises DeviceError if it is not there."""
        if not self._open_now:
            self._open()
            try:
                self._apply(self.settings)
            except BaseException:
                self._close()
                raise
            self._open_now = True
            self._last_frame_id = None
        return self

    def close(self) -> None:
        """Stop streaming and release the device; safe to call twice."""
        if self._open_now:
            self._open_now = False
            self._close()

    def __enter__(self) -> Camera:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def configure(self, *, exposure_us: float | None = None, gain_db: float | None = None,
                  rate_hz: float | None = None, trigger_mode: TriggerMode | None = None) -> CameraSettings:
        """Change some settings (the others keep their values); applied now if open, else at ``open()`` (where a
        value the device refuses raises, and the camera stays closed). A refused value leaves the settings as they
        were."""
        changes = {k: v for k, v in (("exposure_us", exposure_us), ("gain_db", gain_db), ("rate_hz", rate_hz),
                                     ("trigger_mode", trigger_mode)) if v is not None}
        new = dataclasses.replace(self.settings, **changes)
        if new.exposure_us <= 0 or new.rate_hz <= 0:
            raise ValueError(f"{self.url}: exposure_us and rate_hz must be positive, got {new}")
        if self._open_now and new.trigger_mode not in self.info.trigger_modes:
            raise ValueError(f"{self.url}: trigger mode {new.trigger_mode.value} is not supported")
        if self._open_now:
            self._apply(new)
        self.settings = new
        return new

    def frames(self, *, timeout_s: float) -> Iterator[Frame]:
        """Yield frames as they arrive. Raises DeviceTimeout when none arrives within ``timeout_s`` and DeviceLost
        when the device vanishes; either ends the iteration, and ``frames()`` may be called again (after ``open()``
        for a lost device). A :attr:`finite` camera's iteration ends at the end of its recording. Gaps in
        ``frame_id`` since ``open()`` are counted as dropped. The camera must be open."""
        if not self._open_now:
            raise RuntimeError(f"{self.url}: frames() on a closed camera")
        for frame in self._frames(timeout_s):
            last = self._last_frame_id
            if last is not None and frame.frame_id > last + 1:
                self.stats.dropped += frame.frame_id - last - 1
            self._last_frame_id = frame.frame_id
            self.stats.frames += 1
            if frame.status is FrameStatus.INCOMPLETE:
                self.stats.incomplete += 1
            yield frame

    def software_trigger(self) -> None:
        """Take one frame now (``TriggerMode.SOFTWARE``)."""
        raise NotImplementedError(f"{self.url}: no software trigger")

    @abc.abstractmethod
    def _open(self) -> None: ...

    @abc.abstractmethod
    def _close(self) -> None: ...

    @abc.abstractmethod
    def _apply(self, settings: CameraSettings) -> None: ...

    @abc.abstractmethod
    def _frames(self, timeout_s: float) -> Iterator[Frame]: ...
