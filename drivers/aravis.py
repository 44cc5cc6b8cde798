"""GenICam cameras (GigE Vision, USB3 Vision) through Aravis 0.8 and PyGObject: ``aravis://ID``.

``ID`` is a device id as ``mocapd devices`` lists it (``Basler-21234567``; percent-encode spaces), the IP address
of a GigE Vision camera (``aravis://192.168.1.20``), or ``Fake_1``, Aravis's in-process fake camera. Parameters:

- ``roi=X,Y,W,H``: the region of interest, px (default: the camera's current region);
- ``pixel_format=Mono8``: Mono8 gives uint8 pixels; Mono10, Mono12, Mono14, Mono16 (2 bytes a pixel, little
  endian) and the packed Mono10p, Mono12p, Mono12Packed give uint16 pixels;
- ``trigger_source=Line1``: the input of :attr:`TriggerMode.EXTERNAL` (default: the first ``LineN`` listed);
- ``buffers=16``: buffers in the stream's pool;
- GigE Vision only: ``packet_size`` (bytes), ``socket_buffer_bytes`` (the stream socket's receive buffer, capped
  by the kernel's ``net.core.rmem_max``), ``packet_socket=0`` (receive through ordinary sockets; Aravis's packet
  socket does not work on the loopback interface, so it is off by default for ``127.x.y.z`` addresses).

Exposure (µs) and gain (dB, or the camera's raw gain units where it has no ``Gain`` in dB) go through Aravis's
helpers, which know the feature names of each vendor (``ExposureTime`` vs ``ExposureTimeAbs``); automatic exposure
and gain are turned off. A pool of buffers is pushed to the stream; :meth:`frames` pops them with a timeout,
copies the pixels out (PyGObject's ``Buffer.get_data`` does) and pushes every buffer back at once: a frame's pixels
are its own, and releasing it only makes them unreadable. A buffer whose status is not SUCCESS is counted in
:attr:`AravisCamera.buffer_errors` by status and re-queued; if it carries a new frame id it is also yielded as an
INCOMPLETE frame (its missing parts hold whatever the buffer held before).

The frame id is the GVSP block id, which wraps from 65535 to 1 (0 is skipped), unwrapped. ``t_device_ns`` is the
buffer's device timestamp plus half the exposure (GenICam cameras stamp the start of exposure); ``t_host_ns`` is
Aravis's system timestamp of the frame's arrival, moved from the real-time clock to ``time.monotonic_ns()`` (a
frame Aravis did not stamp, which keeps its buffer's last stamp, has the previous frame's host time + 1 ns: it came
after it).
"""

from __future__ import annotations

import collections
import ipaddress
import logging
import threading
import time
from collections.abc import Callable, Iterator
from urllib.parse import quote, unquote, urlsplit

import gi
import numpy as np

try:
    gi.require_version("Aravis", "0.8")
except ValueError as e:
    raise ImportError(f"Aravis 0.8 introspection data is missing (Debian: gir1.2-aravis-0.8): {e}") from e
from gi.repository import Aravis, GLib  # noqa: E402

from mocapd.daemon.core.errors import ConfigError, DeviceError, DeviceLost, DeviceTimeout  # noqa: E402

from .backend import Found, FrameCounter, flag, positive_int, url_params  # noqa: E402
from .camera import Camera, CameraInfo, CameraSettings, Frame, FrameStatus, TriggerMode  # noqa: E402

log = logging.getLogger(__name__)

GVSP_BLOCK_ID_PERIOD = 65535
"""GigE Vision 1.x block ids run 1..65535 and skip 0 when they wrap."""

PARTIAL = frozenset(
    {
        Aravis.BufferStatus.MISSING_PACKETS,
        Aravis.BufferStatus.TIMEOUT,
        Aravis.BufferStatus.WRONG_PACKET_ID,
        Aravis.BufferStatus.SIZE_MISMATCH,
    }
)
"""Failed buffer statuses where part of a frame arrived, so that its frame id is valid."""


def _unpack_12p(b: np.ndarray) -> np.ndarray:
    """Mono12p (PFNC): 2 px in 3 bytes, least significant bits first."""
    b = b.reshape(-1, 3).astype(np.uint16)
    return np.stack([b[:, 0] | (b[:, 1] & 0xF) << 8, b[:, 1] >> 4 | b[:, 2] << 4], axis=1)


def _unpack_12_packed(b: np.ndarray) -> np.ndarray:
    """Mono12Packed (GigE Vision): 2 px in 3 bytes, the high 8 bits of each in bytes 0 and 2."""
    b = b.reshape(-1, 3).astype(np.uint16)
    return np.stack([b[:, 0] << 4 | (b[:, 1] & 0xF), b[:, 2] << 4 | b[:, 1] >> 4], axis=1)


def _unpack_10p(b: np.ndarray) -> np.ndarray:
    """Mono10p (PFNC): 4 px in 5 bytes, least significant bits first."""
    b = b.reshape(-1, 5).astype(np.uint16)
    return np.stack(
        [
            b[:, 0] | (b[:, 1] & 0x3) << 8,
            b[:, 1] >> 2 | (b[:, 2] & 0xF) << 6,
            b[:, 2] >> 4 | (b[:, 3] & 0x3F) << 4,
            b[:, 3] >> 6 | b[:, 4] << 2,
        ],
        axis=1,
    )


PACKED: dict[str, tuple[int, int, Callable[[np.ndarray], np.ndarray]]] = {
    "Mono10p": (4, 5, _unpack_10p),
    "Mono12p": (2, 3, _unpack_12p),
    "Mono12Packed": (2, 3, _unpack_12_packed),
}
"""Packed format → (pixels, bytes) of a group, unpacker."""
UNPACKED = {"Mono8": np.dtype(np.uint8), **{f"Mono{n}": np.dtype("<u2") for n in (10, 12, 14, 16)}}


def decode_pixels(data: bytes, pixel_format: str, width: int, height: int, row_padding: int = 0) -> np.ndarray:
    """The ``(height, width)`` image in ``data``: uint8 for Mono8, uint16 otherwise. ``row_padding`` is the bytes
    after each row of an unpacked format; data shorter than the image (a partial buffer) is padded with zeros.
    The array is a new one, or a read-only view of ``data``."""
    if pixel_format in UNPACKED:
        dtype = UNPACKED[pixel_format]
        row = width * dtype.itemsize + row_padding
        rows = np.frombuffer(data.ljust(height * row, b"\0"), np.uint8, count=height * row).reshape(height, row)
        return rows[:, : width * dtype.itemsize].view(dtype)
    group_px, group_bytes, unpack = PACKED[pixel_format]
    size = -(-width * height // group_px) * group_bytes
    packed = np.frombuffer(data.ljust(size, b"\0"), np.uint8, count=size)
    return unpack(packed).reshape(-1)[: width * height].reshape(height, width)


def _roi(text: str) -> tuple[int, int, int, int]:
    parts = text.split(",")
    if len(parts) != 4:
        raise ValueError("expected X,Y,WIDTH,HEIGHT px")
    x, y, w, h = (int(p) for p in parts)
    if x < 0 or y < 0 or w <= 0 or h <= 0:
        raise ValueError("expected X, Y >= 0 and WIDTH, HEIGHT > 0")
    return x, y, w, h


def _pixel_format(text: str) -> str:
    if text not in UNPACKED and text not in PACKED:
        raise ValueError(f"expected one of {', '.join([*UNPACKED, *PACKED])}")
    return text


PARAMS = {
    "roi": _roi,
    "pixel_format": _pixel_format,
    "trigger_source": str,
    "buffers": positive_int,
    "packet_size": positive_int,
    "socket_buffer_bytes": positive_int,
    "packet_socket": flag,
}


def _is_loopback(device_id: str) -> bool:
    try:
        return ipaddress.ip_address(device_id).is_loopback
    except ValueError:
        return False


def _enable_fake_interface(device_id: str) -> None:
    """Aravis lists its in-process fake camera only once its interface is enabled."""
    if device_id.startswith("Fake_"):
        Aravis.enable_interface("Fake")


def realtime_offset_ns(tries: int = 3) -> int:
    """CLOCK_REALTIME minus CLOCK_MONOTONIC now, ns, from the tightest of ``tries`` monotonic reads bracketing a
    real-time read: a thread preempted between two reads would otherwise shift the offset by the time it was away,
    and two frames' host times converted with it could come out of order."""
    best_ns, offset_ns = None, 0
    for _ in range(tries):
        before_ns, real_ns, after_ns = time.monotonic_ns(), time.time_ns(), time.monotonic_ns()
        if best_ns is None or after_ns - before_ns < best_ns:
            best_ns, offset_ns = after_ns - before_ns, real_ns - (before_ns + after_ns) // 2
    return offset_ns


class AravisCamera(Camera):
    """One GenICam camera. See the module's docstring for the URL and what each frame holds."""

    def __init__(self, url: str):
        super().__init__(url)
        parts = urlsplit(url)
        self.device_id = unquote(parts.netloc or parts.path.lstrip("/"))
        if not self.device_id:
            raise ConfigError(f"{url}: expected aravis://ID (a device id, an IP address or Fake_1)")
        self.params = url_params(url, PARAMS)
        self.pixel_format: str = self.params.get("pixel_format", "Mono8")
        self.buffer_errors: collections.Counter[str] = collections.Counter()
        """Buffers that came back with another status than SUCCESS, by Aravis's status name."""
        self._camera: Aravis.Camera | None = None
        self._stream: Aravis.Stream | None = None
        self._info: CameraInfo | None = None
        self._trigger_source = ""
        self._streaming: tuple[TriggerMode, float] | None = None
        self._control_lost = threading.Event()
        self._counter = FrameCounter(GVSP_BLOCK_ID_PERIOD)
        self._last_arrival_ns = 0
        """The latest buffer arrival time (CLOCK_REALTIME ns) taken as a frame's: a recycled buffer that comes back
        with it again was not stamped by Aravis this time."""
        self._last_host_ns = 0
        """The host time of the latest frame."""

    @property
    def info(self) -> CameraInfo:
        if self._info is None:
            raise RuntimeError(f"{self.url}: info is known once the camera is open")
        return self._info

    @property
    def aravis_camera(self) -> Aravis.Camera:
        """The underlying ``Aravis.Camera`` (open cameras only), for features this class does not wrap."""
        if self._camera is None:
            raise RuntimeError(f"{self.url}: not open")
        return self._camera

    # --- lifecycle -----------------------------------------------------------------------------------------------

    def _open(self) -> None:
        _enable_fake_interface(self.device_id)
        try:
            camera = Aravis.Camera.new(self.device_id)
        except GLib.Error as e:
            raise DeviceError(f"{self.url}: cannot open camera {self.device_id!r}: {e.message}") from e
        self._control_lost.clear()
        camera.get_device().connect("control-lost", lambda _device: self._control_lost.set())
        try:
            self._configure_format(camera)
            stream = self._create_stream(camera)
        except GLib.Error as e:
            raise DeviceError(f"{self.url}: cannot set up camera {self.device_id!r}: {e.message}") from e
        self._camera, self._stream = camera, stream
        self._streaming = None
        self._counter.restart()

    def _configure_format(self, camera: Aravis.Camera) -> None:
        available = camera.dup_available_pixel_formats_as_strings()
        if self.pixel_format not in available:
            raise ConfigError(
                f"{self.url}: pixel format {self.pixel_format} not offered (the camera has {', '.join(available)})"
            )
        camera.set_acquisition_mode(Aravis.AcquisitionMode.CONTINUOUS)
        camera.set_pixel_format_from_string(self.pixel_format)
        if "roi" in self.params:
            self._set_region(camera, *self.params["roi"])
        sources = camera.dup_available_trigger_sources() or []
        lines = [s for s in sources if s.startswith("Line")]
        self._trigger_source = self.params.get("trigger_source", lines[0] if lines else "")
        if self._trigger_source and self._trigger_source not in sources:
            raise ConfigError(
                f"{self.url}: no trigger source {self._trigger_source!r} (the camera has {', '.join(sources)})"
            )
        modes = [TriggerMode.FREE_RUN]
        if self._trigger_source:
            modes.append(TriggerMode.EXTERNAL)
        if camera.is_software_trigger_supported():
            modes.append(TriggerMode.SOFTWARE)
        region = camera.get_region()
        self._info = CameraInfo(
            self.device_id,
            self.url,
            (region.width, region.height),
            self.pixel_format,
            tuple(modes),
            vendor=camera.get_vendor_name() or "",
            model=camera.get_model_name() or "",
            serial=camera.get_device_serial_number() or "",
        )

    def _set_region(self, camera: Aravis.Camera, x: int, y: int, width: int, height: int) -> None:
        sensor = camera.get_sensor_size()
        for name, value, start, bounds, step in (
            ("width", width, 0, camera.get_width_bounds(), camera.get_width_increment()),
            ("height", height, 0, camera.get_height_bounds(), camera.get_height_increment()),
        ):
            if not bounds.min <= value <= bounds.max or (value - bounds.min) % max(step, 1):
                raise ConfigError(
                    f"{self.url}: roi {name} {value} px: expected {bounds.min}..{bounds.max} in steps of {step}"
                )
        if x + width > sensor.width or y + height > sensor.height:
            raise ConfigError(
                f"{self.url}: roi {x},{y},{width},{height} lies outside the {sensor.width}x{sensor.height} px sensor"
            )
        camera.set_region(x, y, width, height)

    def _create_stream(self, camera: Aravis.Camera) -> Aravis.Stream:
        gv = camera.is_gv_device()
        if gv:
            if not self.params.get("packet_socket", not _is_loopback(self.device_id)):
                camera.gv_set_stream_options(Aravis.GvStreamOption.PACKET_SOCKET_DISABLED)
            if "packet_size" in self.params:
                camera.gv_set_packet_size(self.params["packet_size"])
        elif camera.is_uv_device():
            self._counter = FrameCounter(None)  # USB3 Vision block ids are 64-bit
        stream = camera.create_stream(None, None)
        if stream is None:
            raise DeviceError(f"{self.url}: Aravis could not create a stream")
        payload = camera.get_payload()
        if gv:
            stream.set_property("socket-buffer", Aravis.GvStreamSocketBuffer.FIXED)
            stream.set_property("socket-buffer-size", self.params.get("socket_buffer_bytes", min(16 * payload, 2**28)))
        for _ in range(self.params.get("buffers", 16)):
            stream.push_buffer(Aravis.Buffer.new_allocate(payload))
        return stream

    def _close(self) -> None:
        camera, self._camera, self._stream = self._camera, None, None
        if camera is not None and not self._control_lost.is_set():
            try:
                camera.stop_acquisition()
            except GLib.Error as e:
                log.info("%s: stopping the acquisition failed (the camera may be gone): %s", self.url, e.message)

    def _apply(self, settings: CameraSettings) -> None:
        camera = self.aravis_camera
        if settings.trigger_mode not in self.info.trigger_modes:
            raise ValueError(f"{self.url}: trigger mode {settings.trigger_mode.value} is not supported")
        try:
            self._check_bounds("exposure_us", settings.exposure_us, camera.get_exposure_time_bounds())
            if camera.is_exposure_auto_available():
                camera.set_exposure_time_auto(Aravis.Auto.OFF)
            camera.set_exposure_time(settings.exposure_us)
            if camera.is_gain_available():
                self._check_bounds("gain_db", settings.gain_db, camera.get_gain_bounds())
                if camera.is_gain_auto_available():
                    camera.set_gain_auto(Aravis.Auto.OFF)
                camera.set_gain(settings.gain_db)
            elif settings.gain_db:
                raise ValueError(f"{self.url}: the camera has no gain")
            if self._streaming != (settings.trigger_mode, settings.rate_hz):
                self._restart_acquisition(camera, settings)
        except GLib.Error as e:
            raise DeviceError(f"{self.url}: cannot apply {settings}: {e.message}") from e

    def _check_bounds(self, name: str, value: float, bounds: object) -> None:
        if not bounds.min <= value <= bounds.max:
            raise ValueError(f"{self.url}: {name} {value:g} out of the camera's range {bounds.min:g}..{bounds.max:g}")

    def _restart_acquisition(self, camera: Aravis.Camera, settings: CameraSettings) -> None:
        """Stop, set the trigger mode and frame rate, start again; the frames still queued are given back."""
        if self._streaming is not None:
            camera.stop_acquisition()
            while (buffer := self._stream.try_pop_buffer()) is not None:
                self._stream.push_buffer(buffer)
            self._counter.restart()
        mode = settings.trigger_mode
        if mode is TriggerMode.FREE_RUN:
            camera.clear_triggers()
            if camera.is_frame_rate_available():
                self._check_bounds("rate_hz", settings.rate_hz, camera.get_frame_rate_bounds())
                camera.set_frame_rate(settings.rate_hz)
        else:
            camera.set_trigger("Software" if mode is TriggerMode.SOFTWARE else self._trigger_source)
        camera.start_acquisition()
        self._streaming = (mode, settings.rate_hz)

    def software_trigger(self) -> None:
        try:
            self.aravis_camera.software_trigger()
        except GLib.Error as e:
            raise DeviceError(f"{self.url}: software trigger failed: {e.message}") from e

    # --- frames --------------------------------------------------------------------------------------------------

    def _frames(self, timeout_s: float) -> Iterator[Frame]:
        timeout_us = max(1, int(timeout_s * 1e6))
        while (stream := self._stream) is not None:
            # The local reference keeps the stream alive should close() run in another thread during the pop; it
            # is dropped before the yield, so that a suspended iterator holds neither the stream nor the device.
            buffer = stream.timeout_pop_buffer(timeout_us)
            if buffer is None:
                if not self.is_open:
                    return
                if self._control_lost.is_set():
                    self.stats.lost += 1
                    self.close()
                    raise DeviceLost(f"{self.url}: the camera stopped answering (control lost)")
                self.stats.timeouts += 1
                raise DeviceTimeout(f"{self.url}: no frame within {timeout_s} s")
            try:
                frame = self._frame(buffer)
            finally:
                stream.push_buffer(buffer)
            del stream, buffer
            if frame is not None:
                yield frame

    def _frame(self, buffer: Aravis.Buffer) -> Frame | None:
        """The Frame of a popped buffer (its pixels copied out), or None when it holds no new frame."""
        status = buffer.get_status()
        ok = status == Aravis.BufferStatus.SUCCESS
        if not ok:
            self.buffer_errors[status.value_nick] += 1
            if status not in PARTIAL:
                return None
        frame_id = self._counter.unwrap(buffer.get_frame_id())
        if frame_id is None:
            return None
        width, height = self.info.resolution
        if not ok:  # Aravis tells the geometry of complete buffers only: it is the region's
            pixels = decode_pixels(buffer.get_data(), self.pixel_format, width, height)
        elif (buffer.get_image_width(), buffer.get_image_height()) == (width, height):
            pixels = decode_pixels(
                buffer.get_data(), self.pixel_format, width, height, buffer.get_image_padding().x_padding
            )
        else:  # the camera's region changed under us
            self.buffer_errors["wrong-size"] += 1
            ok = False
            pixels = np.zeros((height, width), np.uint8 if self.pixel_format == "Mono8" else np.uint16)
        stamp_ns = buffer.get_timestamp()
        t_device_ns = stamp_ns + int(self.settings.exposure_us * 500) if stamp_ns else 0
        now_ns = time.monotonic_ns()
        arrived_ns = buffer.get_system_timestamp()
        if arrived_ns > self._last_arrival_ns:
            self._last_arrival_ns = arrived_ns
            t_host_ns = min(now_ns, arrived_ns - realtime_offset_ns())
        else:  # no arrival time, or the buffer's stale one (an incomplete frame on the GigE Vision fake under load):
            t_host_ns = min(now_ns, self._last_host_ns + 1) if self._last_host_ns else now_ns  # after the last
        self._last_host_ns = t_host_ns
        return Frame(
            self.camera_id,
            frame_id,
            None,
            t_device_ns,
            t_host_ns,
            FrameStatus.OK if ok else FrameStatus.INCOMPLETE,
            pixels,
        )


def from_url(url: str) -> AravisCamera:
    return AravisCamera(url)


def discover() -> list[Found]:
    """The GenICam cameras Aravis sees now (GigE Vision discovery takes about a second)."""
    Aravis.update_device_list()
    found = []
    for i in range(Aravis.get_n_devices()):
        device_id = Aravis.get_device_id(i)
        found.append(
            Found(
                f"aravis://{quote(device_id, safe='')}",
                f"{Aravis.get_device_vendor(i)} {Aravis.get_device_model(i)}, serial "
                f"{Aravis.get_device_serial_nbr(i)}, {Aravis.get_device_protocol(i)} "
                f"{Aravis.get_device_address(i)}",
            )
        )
    return found
