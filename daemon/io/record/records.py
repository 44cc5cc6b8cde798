"""The records of a session and their chunk payloads (docs/recording.md, "Records").

Each record is one chunk of :mod:`.container`; its type is a :class:`Kind`. Integers are little-endian int64
unless said otherwise, and an absent value (``None``: no trigger index, no board time in software sync, a camera
missing from a frame set) is written as :data:`NONE` (−2⁶³). Arrays are C-ordered little-endian float64, flags
uint8. Cameras are named by their index in the manifest's ``cameras``.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import struct
from collections.abc import Sequence

import cv2
import numpy as np

from mocapd.daemon.stages.assemble import FrameSet
from mocapd.daemon.stages.detect import Centroids
from mocapd.daemon.wire.messages import Event
from mocapd.drivers.camera import FrameStatus
from mocapd.drivers.trigger import Pulse

NONE = -(1 << 63)
"""An absent integer."""


class Kind(enum.IntEnum):
    CENTROIDS = 1
    PULSE = 2
    FRAME_SET = 3
    RAW_FRAME = 4
    END = 5
    EVENT = 6


STATUS_CODES = {FrameStatus.OK: 0, FrameStatus.INCOMPLETE: 1}
_STATUSES = {v: k for k, v in STATUS_CODES.items()}

_CENTROIDS = struct.Struct("<HBxqqqqI")
"""camera index u16, status u8, pad, frame_id, trigger_index, t_device_ns, t_host_ns, N u32; then uv_px (N, 2),
raw_px (N, 2), area_px, diameter_px, roundness (N,) float64 and flags (N,) uint8."""
_FLOATS_PER_CENTROID = 7
_PULSE = struct.Struct("<qqqqqB")
"""run, index, t_board_us, t_host_ns, exposed, reported u8."""
_FRAME_SET = struct.Struct("<qqqqqqqH")
"""frame, run, index, t_board_us, t_trigger_ns, t_complete_ns, skew_ns, C u16; then C camera indices u16 and C
frame ids int64; then the published messages (:func:`_pack_messages`)."""
_RAW = struct.Struct("<q")
"""frame_id; then the PNG."""
_EVENT = struct.Struct("<q")
"""t_ns; then ``{"label": ..., "source": ...}`` as UTF-8 JSON."""
_COUNT = struct.Struct("<H")
_LENGTH = struct.Struct("<I")


def _opt(value: int | None) -> int:
    return NONE if value is None else int(value)


def _unopt(value: int) -> int | None:
    return None if value == NONE else value


@dataclasses.dataclass(frozen=True)
class CentroidsRecord:
    """One camera frame's centroids, and the frame's status."""

    centroids: Centroids
    status: FrameStatus


@dataclasses.dataclass(frozen=True)
class FrameSetRecord:
    """One frame set as recorded: ``frame_set`` with its timing and cameras but every centroid None
    (:meth:`~.session.SessionReader.frame_sets` puts them back), ``members`` which camera frames made it (camera
    id → frame_id, None where missing, in the set's camera order), and the multipart messages published for it
    (each a list of frames: ``[topic, json]``)."""

    frame_set: FrameSet
    members: dict[str, int | None]
    published: list[list[bytes]]


@dataclasses.dataclass(frozen=True)
class End:
    """The last record of a session stopped cleanly: what the writer counted (``summary``, JSON)."""

    summary: dict


@dataclasses.dataclass(frozen=True)
class RawFrame:
    camera_id: str
    frame_id: int
    png: bytes
    """The frame's pixels, a lossless PNG (8- or 16-bit grey)."""

    def pixels(self) -> np.ndarray:
        """``(H, W)`` uint8 or uint16, as recorded."""
        pixels = cv2.imdecode(np.frombuffer(self.png, np.uint8), cv2.IMREAD_UNCHANGED)
        if pixels is None or pixels.ndim != 2:
            raise ValueError(f"{self.camera_id} frame {self.frame_id}: not a grey PNG")
        return pixels


def encode_png(pixels: np.ndarray, *, compression: int = 1) -> bytes:
    """A lossless PNG of ``(H, W)`` uint8 or uint16 ``pixels``. ``compression`` 1 (the default) is Huffman coding
    alone with no row filter, the fastest coding that still shrinks a dark, noisy camera frame; 2 to 9 are deflate at
    that level with the default filters (smaller, much slower)."""
    if pixels.ndim != 2 or pixels.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"raw frames are (H, W) uint8 or uint16, got {pixels.shape} {pixels.dtype}")
    params = [cv2.IMWRITE_PNG_COMPRESSION, compression]
    if compression <= 1:
        params += [
            cv2.IMWRITE_PNG_STRATEGY,
            cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
            cv2.IMWRITE_PNG_FILTER,
            cv2.IMWRITE_PNG_FILTER_NONE,
        ]
    ok, png = cv2.imencode(".png", pixels, params)
    if not ok:
        raise ValueError("OpenCV could not encode the frame as PNG")
    return png.tobytes()


def pack_centroids(c: Centroids, status: FrameStatus, camera: int) -> bytes:
    n = len(c)
    head = _CENTROIDS.pack(
        camera, STATUS_CODES[status], c.frame_id, _opt(c.trigger_index), c.t_device_ns, c.t_host_ns, n
    )
    floats = [np.asarray(a, "<f8").reshape(-1) for a in (c.uv_px, c.raw_px, c.area_px, c.diameter_px, c.roundness)]
    return b"".join([head, *(a.tobytes() for a in floats), np.asarray(c.flags, np.uint8).tobytes()])


def unpack_centroids(payload: bytes, cameras: Sequence[str]) -> CentroidsRecord:
    camera, status, frame_id, trigger, t_device, t_host, n = _CENTROIDS.unpack_from(payload)
    expected = _CENTROIDS.size + n * (8 * _FLOATS_PER_CENTROID + 1)
    if len(payload) != expected:
        raise ValueError(f"a centroids record of {n} centroids is {expected} bytes, not {len(payload)}")
    floats = np.frombuffer(payload, "<f8", n * _FLOATS_PER_CENTROID, _CENTROIDS.size)
    uv, raw = floats[: 2 * n].reshape(n, 2), floats[2 * n : 4 * n].reshape(n, 2)
    area, diameter, roundness = floats[4 * n : 5 * n], floats[5 * n : 6 * n], floats[6 * n :]
    flags = np.frombuffer(payload, np.uint8, n, _CENTROIDS.size + 8 * n * _FLOATS_PER_CENTROID)
    c = Centroids(
        cameras[camera], frame_id, _unopt(trigger), t_device, t_host, uv, raw, area, diameter, roundness, flags
    )
    return CentroidsRecord(c, _STATUSES[status])


def pack_pulse(p: Pulse) -> bytes:
    return _PULSE.pack(p.run, p.index, p.t_board_us, p.t_host_ns, _opt(p.exposed), p.reported)


def unpack_pulse(payload: bytes) -> Pulse:
    run, index, t_board_us, t_host_ns, exposed, reported = _PULSE.unpack(payload)
    return Pulse(run, index, t_board_us, t_host_ns, _unopt(exposed), bool(reported))


def _pack_messages(published: Sequence[Sequence[bytes]]) -> bytes:
    out = [_COUNT.pack(len(published))]
    for message in published:
        out.append(_COUNT.pack(len(message)))
        for part in message:
            out += [_LENGTH.pack(len(part)), bytes(part)]
    return b"".join(out)


def _unpack_messages(payload: bytes, pos: int) -> list[list[bytes]]:
    def take(s: struct.Struct) -> int:
        nonlocal pos
        (value,) = s.unpack_from(payload, pos)
        pos += s.size
        return value

    messages = []
    for _ in range(take(_COUNT)):
        parts = []
        for _ in range(take(_COUNT)):
            length = take(_LENGTH)
            if pos + length > len(payload):
                raise ValueError("a published message runs past the end of its record")
            parts.append(payload[pos : pos + length])
            pos += length
        messages.append(parts)
    if pos != len(payload):
        raise ValueError(f"{len(payload) - pos} bytes after the published messages")
    return messages


def pack_frame_set(fs: FrameSet, published: Sequence[Sequence[bytes]], index: dict[str, int]) -> bytes:
    head = _FRAME_SET.pack(
        fs.frame,
        _opt(fs.run),
        _opt(fs.index),
        _opt(fs.t_board_us),
        fs.t_trigger_ns,
        fs.t_complete_ns,
        _opt(fs.skew_ns),
        len(fs.camera_ids),
    )
    cams = np.array([index[cid] for cid in fs.camera_ids], "<u2")
    ids = np.array([NONE if c is None else c.frame_id for c in fs.centroids], "<i8")
    return b"".join((head, cams.tobytes(), ids.tobytes(), _pack_messages(published)))


def unpack_frame_set(payload: bytes, cameras: Sequence[str]) -> FrameSetRecord:
    frame, run, index, t_board_us, t_trigger, t_complete, skew, n = _FRAME_SET.unpack_from(payload)
    pos = _FRAME_SET.size
    cams = np.frombuffer(payload, "<u2", n, pos)
    ids = np.frombuffer(payload, "<i8", n, pos + 2 * n)
    members = {cameras[c]: _unopt(int(i)) for c, i in zip(cams, ids)}
    fs = FrameSet(
        frame,
        _unopt(run),
        _unopt(index),
        _unopt(t_board_us),
        t_trigger,
        t_complete,
        tuple(members),
        (None,) * n,
        _unopt(skew),
    )
    return FrameSetRecord(fs, members, _unpack_messages(payload, pos + 10 * n))


def pack_raw(frame_id: int, png: bytes) -> bytes:
    return _RAW.pack(frame_id) + png


def unpack_raw(payload: bytes, camera_id: str) -> RawFrame:
    (frame_id,) = _RAW.unpack_from(payload)
    return RawFrame(camera_id, frame_id, payload[_RAW.size :])


def pack_event(e: Event) -> bytes:
    return _EVENT.pack(e.t_ns) + json.dumps({"label": e.label, "source": e.source}, separators=(",", ":")).encode()


def unpack_event(payload: bytes) -> Event:
    (t_ns,) = _EVENT.unpack_from(payload)
    what = json.loads(payload[_EVENT.size :].decode())
    if not isinstance(what, dict) or not isinstance(what.get("label"), str):
        raise ValueError("the event record has no label")
    source = what.get("source")
    return Event(what["label"], t_ns, source if isinstance(source, str) else None)


def pack_end(summary: dict) -> bytes:
    return json.dumps(summary, separators=(",", ":")).encode()


def unpack_end(payload: bytes) -> End:
    summary = json.loads(payload.decode())
    if not isinstance(summary, dict):
        raise ValueError("the end record is not a JSON object")
    return End(summary)
