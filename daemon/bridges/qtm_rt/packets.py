"""The QTM real-time protocol's binary packets (protocol versions 1.1 and later), little endian (docs/qtm-rt.md).

Every packet is a header of two uint32, ``size`` (of the whole packet, the header included) and ``type``
(:class:`PacketType`), and a body. The bodies of error, command and XML packets are ASCII text ending in a NUL; an
event's is one byte (:class:`Event`); a data packet's is::

    int64  timestamp (µs)
    uint32 frame number
    uint32 component count
    then each component: uint32 size (its 8-byte header included), uint32 type (:class:`Component`), its data

The components mocapd sends (per item, float32 unless said otherwise; each starts with a count and two uint16,
the 2-D drop and out-of-sync rates, which mocapd leaves 0):

======================  ==================  =====================================================
component               count               per item
======================  ==================  =====================================================
``3D``                  uint32 markers      x, y, z (mm)
``3DRes``               uint32 markers      x, y, z, residual (mm)
``3DNoLabels``          uint32 markers      x, y, z, uint32 id
``3DNoLabelsRes``       uint32 markers      x, y, z, uint32 id, residual
``6D``                  int32 bodies        x, y, z, the 9 elements of the rotation matrix
``6DRes``               int32 bodies        as ``6D``, residual
``6DEuler``             int32 bodies        x, y, z, 3 angles (degrees)
``6DEulerRes``          int32 bodies        as ``6DEuler``, residual
======================  ==================  =====================================================
"""

from __future__ import annotations

import enum
import struct

import numpy as np

from mocapd.daemon.core.errors import ProtocolError

HEADER = struct.Struct("<II")
"""A packet's header: size (bytes, the header included), type."""
DATA_HEADER = struct.Struct("<qII")
"""A data packet's body starts with: timestamp (µs), frame number, component count."""
COMPONENT_HEADER = struct.Struct("<II")
"""Each component starts with: size (bytes, this header included), type."""
MAX_RECEIVED_BYTES = 65536
"""A packet from a client longer than this is not read (a command is a line of text; an XML of settings, which
mocapd refuses, is short too): the client is told and dropped."""


class PacketType(enum.IntEnum):
    ERROR = 0
    COMMAND = 1
    XML = 2
    DATA = 3
    NO_MORE_DATA = 4
    C3D_FILE = 5
    EVENT = 6
    DISCOVER = 7
    QTM_FILE = 8


class Component(enum.IntEnum):
    """The data components, by their number in the protocol; :data:`NAMES` has those mocapd sends by the name a
    ``StreamFrames`` or ``GetCurrentFrame`` command gives them."""

    MARKERS_3D = 1
    MARKERS_3D_NO_LABELS = 2
    BODIES_6D = 5
    BODIES_6D_EULER = 6
    MARKERS_3D_RES = 9
    MARKERS_3D_NO_LABELS_RES = 10
    BODIES_6D_RES = 11
    BODIES_6D_EULER_RES = 12


NAMES = {
    "3d": Component.MARKERS_3D,
    "3dres": Component.MARKERS_3D_RES,
    "3dnolabels": Component.MARKERS_3D_NO_LABELS,
    "3dnolabelsres": Component.MARKERS_3D_NO_LABELS_RES,
    "6d": Component.BODIES_6D,
    "6dres": Component.BODIES_6D_RES,
    "6deuler": Component.BODIES_6D_EULER,
    "6deulerres": Component.BODIES_6D_EULER_RES,
}
"""The components mocapd serves, by their name in the commands (lower case: the commands are not case sensitive)."""
OTHER_COMPONENTS = (
    "2d", "2dlin", "analog", "analogsingle", "force", "forcesingle", "image", "gazevector", "eyetracker",
    "timecode", "skeleton", "skeleton:global",
)  # fmt: skip
"""The protocol's other components, which mocapd has no data for (a request for one is refused, naming it)."""


class Event(enum.IntEnum):
    CONNECTED = 1
    CONNECTION_CLOSED = 2
    CAPTURE_STARTED = 3
    CAPTURE_STOPPED = 4
    CALIBRATION_STARTED = 6
    CALIBRATION_STOPPED = 7
    RT_FROM_FILE_STARTED = 8
    RT_FROM_FILE_STOPPED = 9
    CAMERA_SETTINGS_CHANGED = 11
    QTM_SHUTTING_DOWN = 12


def packet(kind: PacketType, body: bytes) -> bytes:
    """A whole packet: header and ``body``."""
    return HEADER.pack(HEADER.size + len(body), kind) + body


def text(kind: PacketType, message: str) -> bytes:
    """An error, command or XML packet of ``message`` (ASCII; other characters as XML character references in an
    XML packet, ``?`` elsewhere), NUL-terminated."""
    errors = "xmlcharrefreplace" if kind == PacketType.XML else "replace"
    return packet(kind, message.encode("ascii", errors) + b"\0")


def error(message: str) -> bytes:
    return text(PacketType.ERROR, message)


def command(message: str) -> bytes:
    return text(PacketType.COMMAND, message)


def event(e: Event) -> bytes:
    return packet(PacketType.EVENT, bytes([e]))


def parse_header(header: bytes) -> tuple[int, int]:
    """``(body_size, type)`` of a received packet's 8-byte header; ProtocolError naming the problem when its size is
    below the header's or above :data:`MAX_RECEIVED_BYTES` (a big-endian client reads so), or its type unknown."""
    size, kind = HEADER.unpack(header)
    if not HEADER.size <= size <= MAX_RECEIVED_BYTES:
        raise ProtocolError(
            f"packet size {size} is not within {HEADER.size} to {MAX_RECEIVED_BYTES} bytes "
            "(this server speaks the little-endian protocol, version 1.1 or later)"
        )
    if kind not in PacketType._value2member_map_:
        raise ProtocolError(f"unknown packet type {kind}")
    return size - HEADER.size, kind


def body_text(body: bytes) -> str:
    """A command or XML packet's text, without its NUL; ProtocolError when it is not ASCII."""
    try:
        return body.rstrip(b"\0").decode("ascii")
    except UnicodeDecodeError as e:
        raise ProtocolError(f"the packet's text is not ASCII (byte {e.start})") from e


_BODIES = (Component.BODIES_6D, Component.BODIES_6D_RES, Component.BODIES_6D_EULER, Component.BODIES_6D_EULER_RES)


def _component(kind: Component, count: int, rows: np.ndarray) -> bytes:
    """A component of ``count`` items: its header, the count (int32 for bodies, uint32 for markers), the two
    rates (0) and the little-endian ``rows``."""
    data = struct.pack("<ihh" if kind in _BODIES else "<Ihh", count, 0, 0) + rows.tobytes()
    return COMPONENT_HEADER.pack(COMPONENT_HEADER.size + len(data), kind) + data


_NO_LABELS = np.dtype([("xyz", "<f4", 3), ("id", "<u4")])
_NO_LABELS_RES = np.dtype([("xyz", "<f4", 3), ("id", "<u4"), ("residual", "<f4")])


def markers_3d(xyz_mm: np.ndarray, residual_mm: np.ndarray | None = None) -> bytes:
    """``3D`` (or ``3DRes`` with ``residual_mm``) of the labelled markers ``xyz_mm`` (M, 3) mm, NaN where unseen
    (its residual then -1, as QTM has it)."""
    if residual_mm is None:
        return _component(Component.MARKERS_3D, len(xyz_mm), np.ascontiguousarray(xyz_mm, "<f4"))
    residual = np.where(np.isnan(xyz_mm[:, 0]), -1.0, residual_mm)
    rows = np.column_stack([xyz_mm, residual]).astype("<f4")
    return _component(Component.MARKERS_3D_RES, len(xyz_mm), rows)


def markers_no_labels(xyz_mm: np.ndarray, residual_mm: np.ndarray | None = None) -> bytes:
    """``3DNoLabels`` (or ``3DNoLabelsRes`` with ``residual_mm``) of the unlabelled points ``xyz_mm`` (U, 3) mm,
    numbered 0 to U − 1 in the frame (mocapd does not follow unlabelled points from frame to frame)."""
    rows = np.zeros(len(xyz_mm), _NO_LABELS if residual_mm is None else _NO_LABELS_RES)
    rows["xyz"] = xyz_mm
    rows["id"] = np.arange(len(xyz_mm))
    if residual_mm is not None:
        rows["residual"] = residual_mm
    kind = Component.MARKERS_3D_NO_LABELS if residual_mm is None else Component.MARKERS_3D_NO_LABELS_RES
    return _component(kind, len(xyz_mm), rows)


def rotation_elements(R: np.ndarray) -> np.ndarray:
    """The protocol's 9 rotation elements per body (S, 9) from mocapd's ``R`` (S, 3, 3). QTM's rotation matrix
    turns the body's coordinates into the global ones (``P_global = R_qtm P_local + origin``), which is mocapd's
    ``Rᵀ``, and goes on the wire column by column: ``R_qtm`` column j is mocapd's row j, so the 9 elements are
    mocapd's ``R`` row by row."""
    return R.reshape(len(R), 9)


def euler_deg(R: np.ndarray) -> np.ndarray:
    """The ``6DEuler`` angles (S, 3) degrees of mocapd's ``R`` (S, 3, 3), NaN where ``R`` is: QTM's default
    convention (roll, pitch, yaw about rotated axes X, Y, Z: ``R_qtm = Rx(a1) Ry(a2) Rz(a3)``, ``R_qtm = Rᵀ``)."""
    q = np.transpose(R, (0, 2, 1))  # R_qtm
    a2 = np.degrees(np.arcsin(np.clip(q[:, 0, 2], -1.0, 1.0)))
    a1 = np.degrees(np.arctan2(-q[:, 1, 2], q[:, 2, 2]))
    a3 = np.degrees(np.arctan2(-q[:, 0, 1], q[:, 0, 0]))
    return np.column_stack([a1, a2, a3])


def bodies_6d(
    origin_mm: np.ndarray, R: np.ndarray, residual_mm: np.ndarray | None = None, *, euler: bool = False
) -> bytes:
    """``6D``, ``6DRes``, ``6DEuler`` or ``6DEulerRes`` of the bodies ``origin_mm`` (S, 3) mm and mocapd's ``R``
    (S, 3, 3), with ``residual_mm`` (S,) for the ``Res`` ones; all NaN for a body not tracked."""
    rotation = euler_deg(R) if euler else rotation_elements(R)
    columns = [origin_mm, rotation] + ([] if residual_mm is None else [residual_mm[:, None]])
    rows = np.concatenate(columns, axis=1).astype("<f4") if len(origin_mm) else np.zeros((0,), "<f4")
    kind = {
        (False, False): Component.BODIES_6D,
        (False, True): Component.BODIES_6D_RES,
        (True, False): Component.BODIES_6D_EULER,
        (True, True): Component.BODIES_6D_EULER_RES,
    }[euler, residual_mm is not None]
    return _component(kind, len(origin_mm), rows)


def data(timestamp_us: int, frame: int, components: list[bytes]) -> bytes:
    """A data packet of the encoded ``components`` (each from one of the functions above)."""
    body = DATA_HEADER.pack(timestamp_us, frame & 0xFFFFFFFF, len(components)) + b"".join(components)
    return packet(PacketType.DATA, body)
