"""The camera interface every backend implements (simulated, Aravis, depthai, V4L2, recorded files).

A camera is opened and closed (also as a context manager), configured, and then yields frozen :class:`Frame`
objects from :meth:`Camera.frames`.

One rule holds a frame's pixels: they are valid until the frame is released (``with frame: ...``, or
:meth:`Frame.release`), and until then they never change, whatever the camera delivers meanwhile. Releasing gives
them back: a backend that lends its driver's buffer re-queues it then; one that copies the pixels out of its buffer
just forgets them. Reading ``frame.pixels`` after the release raises :class:`FrameReleased`, and arrays taken from
them before are not valid any more. Whoever keeps pixels past the release keeps :meth:`Frame.copy` (a frame with its
own pixels) or ``np.array(frame.pixels)``. Dropping a frame does not release it.

A lending backend never blocks and never fills a buffer a frame still holds. When its consumer holds all of its
buffers but one (frames it did not release), each frame comes as a copy and its buffer goes back at once (counted
in :attr:`CameraStats.dry_copies`, and logged) until frames are released again. Every buffer goes back to the
driver on every path; an incomplete frame is yielded with ``status=INCOMPLETE`` and counted, never raised. A gap in
the frame counter is counted as dropped. A camera that vanishes raises :class:`~mocapd.daemon.core.errors.DeviceLost`
from ``frames()``; the caller may ``open()`` it again once it is back.
"""

from __future__ import annotations

import abc
import dataclasses
import enum
import logging
from collections.abc import Callable, Iterator

import numpy as np

from mocapd.daemon.core.errors import MocapError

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


class FrameReleased(MocapError):
    """The pixels of a released frame were read."""


@dataclasses.dataclass(frozen=True, eq=False)
class Frame:
    """One image. ``pixels`` is ``(H, W)`` uint8 (or uint16 for 10/12-bit formats), read-only, and valid until the
    frame is released (``with frame:`` or :meth:`release`; the module's docstring has the rule).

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
    pixels: np.ndarray = dataclasses.field(repr=False)
    on_release: Callable[[], object] | None = dataclasses.field(default=None, repr=False)
    """What :meth:`release` calls, once: the backend re-queues the buffer of the pixels (None: they are the
    frame's own)."""
    blobs: tuple[np.ndarray, ...] | None = dataclasses.field(default=None, repr=False)
    """The markers the camera found itself, as a camera that detects on board sends them instead of its image
    (Vicon's, Qualisys'): ``raw_px`` (N, 2), ``area_px``, ``diameter_px``, ``roundness`` (N,) float64 and
    ``flags`` (N,) uint8, as :meth:`mocapd.daemon.stages.detect.Detector.blobs` gives them, which its detector then
    passes on without reading the pixels (None: the detector finds them in the pixels)."""

    def __post_init__(self) -> None:
        if self.pixels.ndim != 2:
            raise ValueError(f"{self.camera_id}: pixels must be (H, W), got {self.pixels.shape}")
        self.pixels.flags.writeable = False

    def __getattr__(self, name: str) -> object:
        # Called only for an attribute that is not there: the pixels, once release() has taken them.
        if name == "pixels":
            raise FrameReleased(
                f"{self.camera_id}: frame {self.frame_id} was released, its pixels are gone "
                "(keep frame.copy() to read them after the release)"
            )
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def release(self) -> None:
        """Give the pixels back to the camera, which may fill their buffer with another frame: reading
        :attr:`pixels` raises :class:`FrameReleased` from now on. Safe to call twice."""
        if "pixels" in self.__dict__:
            object.__delattr__(self, "pixels")  # a frozen dataclass's own __delattr__ refuses
            if self.on_release is not None:
                self.on_release()

    def copy(self) -> Frame:
        """This frame with a copy of its pixels, its own: valid after this one is released."""
        return dataclasses.replace(self, pixels=self.pixels.copy(), on_release=None)

    def __enter__(self) -> Frame:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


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
    dry_copies: int = 0
    """Frames a lending backend handed out as copies, because its consumer held all of its buffers but one."""
    late: int = 0
    """Frames delivered after the time the device should have delivered them (a backend that knows it: the
    simulator, whose renderer may fall behind its cameras' timing)."""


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

    def configure(
        self,
        *,
        exposure_us: float | None = None,
        gain_db: float | None = None,
        rate_hz: float | None = None,
        trigger_mode: TriggerMode | None = None,
    ) -> CameraSettings:
        """Change some settings (the others keep their values); applied now if open, else at ``open()`` (where a
        value the device refuses raises, and the camera stays closed). A refused value leaves the settings as they
        were."""
        changes = {
            k: v
            for k, v in (
                ("exposure_us", exposure_us),
                ("gain_db", gain_db),
                ("rate_hz", rate_hz),
                ("trigger_mode", trigger_mode),
            )
            if v is not None
        }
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
