"""A stand-in for a V4L2 kernel driver, for tests on a machine with no video device and no kernel modules.

This is the one mock of the camera tests, and only of the kernel's side: linuxpy's own code (its Device,
VideoCapture, controls and memory-mapped buffers) runs as it is. :class:`FakeKernel` answers the ioctls that
linuxpy sends (``linuxpy.video.device.ioctl`` is patched) with linuxpy's own ctypes structures, and backs the
"device node" with a regular file, so that linuxpy's ``mmap`` of the buffers is a real one; ``select`` (patched in
linuxpy's IO) waits until the test hands the fake a frame with :meth:`FakeKernel.capture`.
"""

from __future__ import annotations

import collections
import dataclasses
import errno
import os
import threading
import types
from pathlib import Path

from linuxpy.io import IO
from linuxpy.util import to_fd
from linuxpy.video import device as v4l2
from linuxpy.video import raw

IOC = v4l2.IOC
EXPOSURE_AUTO, EXPOSURE_ABSOLUTE, GAIN = (
    v4l2.ControlID.EXPOSURE_AUTO,
    v4l2.ControlID.EXPOSURE_ABSOLUTE,
    v4l2.ControlID.GAIN,
)
BYTES_PER_PIXEL = {"GREY": 1, "YUYV": 2, "Y16": 2, "Y12": 2, "Y10": 2, "MJPG": 2}
PAGE = 4096


@dataclasses.dataclass
class Control:
    id: int
    name: bytes
    type: v4l2.ControlType
    minimum: int
    maximum: int
    value: int
    menu: tuple[int, ...] = ()


@dataclasses.dataclass
class Captured:
    data: bytes
    sequence: int
    timestamp_ns: int
    flags: int


class FakeKernel:
    """The kernel side of one capture device at ``path`` (a regular file that this creates)."""

    def __init__(self, path: Path, *, formats=("GREY", "YUYV"), size=(64, 48)):
        self.path = path
        path.write_bytes(b"")
        self.formats = list(formats)
        self.width, self.height = size
        self.fourcc = formats[0]
        self.fps = (1, 30)  # timeperframe
        self.controls = {
            c.id: c
            for c in (
                Control(EXPOSURE_AUTO, b"Auto Exposure", v4l2.ControlType.MENU, 0, 3, 3, menu=(1, 3)),
                Control(EXPOSURE_ABSOLUTE, b"Exposure Time, Absolute", v4l2.ControlType.INTEGER, 1, 5000, 156),
                Control(GAIN, b"Gain", v4l2.ControlType.INTEGER, 0, 255, 32),
            )
        }
        self.buffers: list[int] = []  # their offsets in the file
        self.queued: collections.deque[int] = collections.deque()
        self.streaming = False
        self.gone = False
        self.dropped = 0
        self.ioctls: collections.Counter[str] = collections.Counter()
        self._frames: collections.deque[Captured] = collections.deque()
        self._ready = threading.Condition()

    # --- what the test does ------------------------------------------------------------------------------------

    def install(self, monkeypatch) -> None:
        monkeypatch.setattr(v4l2, "ioctl", self.ioctl)
        monkeypatch.setattr(IO, "select", types.SimpleNamespace(select=self.select))

    @property
    def bytes_per_line(self) -> int:
        return self.width * BYTES_PER_PIXEL[self.fourcc]

    def capture(self, data: bytes, *, sequence: int, timestamp_ns: int, flags: int = 0) -> None:
        """A frame the device took, for the next queued buffer; dropped when every queued buffer is full already.
        ``flags`` are V4L2 buffer flags; the timestamp is on the monotonic clock unless they say otherwise."""
        if not flags & v4l2.BufferFlag.TIMESTAMP_MASK:
            flags |= v4l2.BufferFlag.TIMESTAMP_MONOTONIC
        with self._ready:
            if len(self._frames) >= len(self.queued):
                self.dropped += 1  # no buffer free: the driver drops it, as real ones do
                return
            self._frames.append(Captured(data, sequence, timestamp_ns, flags))
            self._ready.notify_all()

    def unplug(self) -> None:
        with self._ready:
            self.gone = True
            self._ready.notify_all()

    def replug(self) -> None:
        """A fresh device again: not streaming, no buffers."""
        with self._ready:
            self.gone, self.streaming = False, False
            self.buffers, self._frames = [], collections.deque()
            self.queued.clear()

    def select(self, rlist, wlist, xlist, timeout=None):
        with self._ready:
            self._ready.wait_for(lambda: self.gone or (self.streaming and self._frames), timeout)
            return (list(rlist), [], []) if self.gone or (self.streaming and self._frames) else ([], [], [])

    # --- the kernel's side --------------------------------------------------------------------------------------

    def ioctl(self, fd, request, *args):
        if os.readlink(f"/proc/self/fd/{to_fd(fd)}") != str(self.path):
            raise OSError(errno.ENOTTY, os.strerror(errno.ENOTTY))  # another file: not a V4L2 device
        self.ioctls[request.name] += 1
        if self.gone:
            raise OSError(errno.ENODEV, os.strerror(errno.ENODEV))
        handler = getattr(self, f"_{request.name.lower()}", None)
        if handler is None:
            raise OSError(errno.ENOTTY, os.strerror(errno.ENOTTY))
        handler(*args)
        return args[0] if args else None

    def _querycap(self, caps: raw.v4l2_capability) -> None:
        caps.driver, caps.card, caps.bus_info = b"fakecam", b"Fake Camera", b"usb-fake-1"
        device_caps = v4l2.Capability.VIDEO_CAPTURE | v4l2.Capability.STREAMING
        caps.device_caps = device_caps
        caps.capabilities = device_caps | v4l2.Capability.DEVICE_CAPS

    def _enum_fmt(self, desc: raw.v4l2_fmtdesc) -> None:
        if desc.index >= len(self.formats):
            raise OSError(errno.EINVAL, "no such format")
        desc.pixelformat = raw.v4l2_fourcc(*self.formats[desc.index].ljust(4))
        desc.description = self.formats[desc.index].encode()

    def _g_fmt(self, fmt: raw.v4l2_format) -> None:
        pix = fmt.fmt.pix
        pix.width, pix.height = self.width, self.height
        pix.pixelformat = raw.v4l2_fourcc(*self.fourcc.ljust(4))
        pix.bytesperline, pix.sizeimage = self.bytes_per_line, self.bytes_per_line * self.height

    def _s_fmt(self, fmt: raw.v4l2_format) -> None:
        if self.streaming:
            raise OSError(errno.EBUSY, "streaming")
        pix = fmt.fmt.pix
        name = v4l2.PixelFormat(pix.pixelformat).name
        if name in self.formats:
            self.fourcc = name
        self.width, self.height = min(pix.width, 640), min(pix.height, 480)  # as drivers do: the nearest
        self._g_fmt(fmt)

    def _g_parm(self, parm: raw.v4l2_streamparm) -> None:
        parm.parm.capture.timeperframe.numerator, parm.parm.capture.timeperframe.denominator = self.fps

    def _s_parm(self, parm: raw.v4l2_streamparm) -> None:
        if self.streaming:
            raise OSError(errno.EBUSY, "streaming")
        per_frame = parm.parm.capture.timeperframe
        self.fps = (per_frame.numerator, per_frame.denominator)

    def _query_ext_ctrl(self, query: raw.v4l2_query_ext_ctrl) -> None:
        after = query.id & ~(v4l2.ControlFlag.NEXT_CTRL | v4l2.ControlFlag.NEXT_COMPOUND)
        later = sorted(i for i in self.controls if i > after)
        if not later:
            raise OSError(errno.EINVAL, "no more controls")
        c = self.controls[later[0]]
        query.id, query.type, query.name = c.id, c.type, c.name
        query.minimum, query.maximum, query.step, query.default_value = c.minimum, c.maximum, 1, c.value
        query.flags, query.elem_size, query.elems, query.nr_of_dims = 0, 4, 1, 0

    def _querymenu(self, item: raw.v4l2_querymenu) -> None:
        if item.index not in self.controls[item.id].menu:
            raise OSError(errno.EINVAL, "no such menu item")
        item.name = {1: b"Manual Mode", 3: b"Aperture Priority Mode"}[item.index]

    def _g_ext_ctrls(self, ctrls: raw.v4l2_ext_controls) -> None:
        for i in range(ctrls.count):
            ctrls.controls[i].value = self.controls[ctrls.controls[i].id].value

    def _s_ext_ctrls(self, ctrls: raw.v4l2_ext_controls) -> None:
        for i in range(ctrls.count):
            c = self.controls[ctrls.controls[i].id]
            value = ctrls.controls[i].value
            if not c.minimum <= value <= c.maximum or (c.menu and value not in c.menu):
                raise OSError(errno.ERANGE, f"{c.name.decode()} {value} out of range")
            c.value = value

    def _reqbufs(self, req: raw.v4l2_requestbuffers) -> None:
        if self.streaming:
            raise OSError(errno.EBUSY, "streaming")
        length = -(-self.bytes_per_line * self.height // PAGE) * PAGE
        self.buffers = [i * length for i in range(req.count)]
        self.queued.clear()
        os.truncate(self.path, length * max(req.count, 1))

    def _querybuf(self, buff: raw.v4l2_buffer) -> None:
        buff.length = self.bytes_per_line * self.height
        buff.m.offset = self.buffers[buff.index]

    def _qbuf(self, buff: raw.v4l2_buffer) -> None:
        if buff.index in self.queued:
            raise OSError(errno.EINVAL, "buffer already queued")
        self.queued.append(buff.index)

    def _dqbuf(self, buff: raw.v4l2_buffer) -> None:
        with self._ready:
            if not (self.streaming and self._frames and self.queued):
                raise OSError(errno.EAGAIN, os.strerror(errno.EAGAIN))
            frame = self._frames.popleft()
        buff.index = index = self.queued.popleft()
        with open(self.path, "r+b") as f:
            f.seek(self.buffers[index])
            f.write(frame.data)
        buff.bytesused, buff.flags, buff.sequence = len(frame.data), frame.flags, frame.sequence
        buff.timestamp.secs, buff.timestamp.usecs = divmod(frame.timestamp_ns // 1000, 1_000_000)

    def _streamon(self, _type) -> None:
        self.streaming = True

    def _streamoff(self, _type) -> None:
        self.streaming = False
        self.queued.clear()
