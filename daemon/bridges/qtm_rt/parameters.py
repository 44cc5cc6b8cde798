"""The XML a ``GetParameters`` command is answered with (docs/qtm-rt.md): ``General`` (the frame rate), ``3D`` (the
labelled markers' names, in the order of the ``3D`` component) and ``6D`` (the bodies: mocapd's segments, in the
order of the ``6D`` components, with names and colours), inside ``<QTM_Parameters_Ver_1.MINOR>``.

The ``6D`` settings have two layouts: up to protocol 1.20 a ``Bodies`` count, then each ``Body`` with ``Name``,
``RGBColor`` and its ``Point`` elements; from 1.21 each ``Body`` with ``Name``, ``Enabled``, ``Color R G B``, its
tracking settings, ``Points`` and its data origin and orientation. The client's clients parse the one of the
version it set, and some (the C++ SDK) fail on an element missing.
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from collections.abc import Mapping

from mocapd.daemon.core.errors import ProtocolError

GROUPS = ("general", "3d", "6d")
"""The parameter groups mocapd answers (``all`` is the three)."""
OTHER_GROUPS = ("analog", "force", "image", "gazevector", "eyetracker", "skeleton", "skeleton:global", "calibration")
"""The protocol's other groups, which mocapd has nothing for (refused, named)."""
NEW_6D_LAYOUT = (1, 21)
"""The protocol version from which ``6D`` has its newer layout."""

SIDE_COLOURS = {"right": (230, 60, 50), "left": (50, 110, 230), None: (240, 200, 40)}
"""A segment's colour (R, G, B) by its side (``description.segments[].side``): right red, left blue, the others
(the pelvis) yellow."""
MARKER_COLOUR = (255, 255, 255)


@dataclasses.dataclass(frozen=True)
class Names:
    """What the parameters describe: the labelled markers and the segments, in the order of the data components,
    each segment's side (``right``, ``left`` or None), and the frame rate (Hz)."""

    markers: tuple[str, ...]
    segments: tuple[str, ...]
    sides: Mapping[str, str | None]
    rate_hz: float


def _rgb_int(rgb: tuple[int, int, int]) -> str:
    """QTM's ``RGBColor``: R + 256 G + 65536 B."""
    r, g, b = rgb
    return str(r | g << 8 | b << 16)


def _sub(parent: ET.Element, tag: str, value: object = None, **attrib: str) -> ET.Element:
    e = ET.SubElement(parent, tag, attrib)
    if value is not None:
        e.text = str(value)
    return e


def _general(root: ET.Element, names: Names) -> None:
    g = _sub(root, "General")
    _sub(g, "Frequency", f"{names.rate_hz:g}")
    _sub(g, "Capture_Time", "0")
    _sub(g, "Start_On_External_Trigger", "false")
    _sub(g, "Start_On_Trigger_NO", "false")
    _sub(g, "Start_On_Trigger_NC", "false")
    _sub(g, "Start_On_Trigger_Software", "false")


def _3d(root: ET.Element, names: Names) -> None:
    t = _sub(root, "The_3D")
    _sub(t, "AxisUpwards", "+Z")
    _sub(t, "CalibrationTime", "")
    _sub(t, "Labels", len(names.markers))
    for name in names.markers:
        label = _sub(t, "Label")
        _sub(label, "Name", name)
        _sub(label, "RGBColor", _rgb_int(MARKER_COLOUR))
        _sub(label, "Trajectory_Type", "Measured")
    _sub(t, "Bones")


def _6d(root: ET.Element, names: Names, version: tuple[int, int]) -> None:
    t = _sub(root, "The_6D")
    new = version >= NEW_6D_LAYOUT
    if not new:
        _sub(t, "Bodies", len(names.segments))
    for name in names.segments:
        r, g, b = SIDE_COLOURS.get(names.sides.get(name), SIDE_COLOURS[None])
        body = _sub(t, "Body")
        _sub(body, "Name", name)
        if not new:
            _sub(body, "RGBColor", _rgb_int((r, g, b)))
            continue
        _sub(body, "Enabled", "true")
        _sub(body, "Color", R=str(r), G=str(g), B=str(b))
        _sub(body, "MaximumResidual", "0")
        _sub(body, "MinimumMarkersInBody", "3")
        _sub(body, "BoneLengthTolerance", "0")
        _sub(body, "Filter", Preset="No filter")
        _sub(body, "Points")
        _sub(body, "Data_origin", "0", X="0", Y="0", Z="0", Relative_body="0")
        identity = {f"R{i}{j}": "1" if i == j else "0" for i in (1, 2, 3) for j in (1, 2, 3)}
        _sub(body, "Data_orientation", "0", Relative_body="0", **identity)
    euler = _sub(t, "Euler")
    for tag, angle in (("First", "Roll"), ("Second", "Pitch"), ("Third", "Yaw")):
        _sub(euler, tag, angle)


def groups(words: list[str]) -> tuple[str, ...]:
    """The groups a ``GetParameters`` command's ``words`` ask for (``all`` for the three), in the protocol's order;
    ProtocolError naming a group mocapd does not have, or none given."""
    asked = {w.lower() for w in words}
    if not asked:
        raise ProtocolError("GetParameters needs the parameters asked for (All, General, 3D, 6D)")
    unknown = sorted(asked - set(GROUPS) - {"all"})
    if unknown:
        have = "mocapd has no" if unknown[0] in OTHER_GROUPS else "unknown parameters"
        raise ProtocolError(f"{have} {unknown[0]!r} (mocapd serves All, General, 3D and 6D)")
    return GROUPS if "all" in asked else tuple(g for g in GROUPS if g in asked)


def xml(names: Names, asked: tuple[str, ...], version: tuple[int, int]) -> str:
    """The XML document of the groups ``asked`` (from :func:`groups`) for a client of protocol ``version``."""
    root = ET.Element(f"QTM_Parameters_Ver_{version[0]}.{version[1]}")
    for group in asked:
        if group == "general":
            _general(root, names)
        elif group == "3d":
            _3d(root, names)
        else:
            _6d(root, names, version)
    return ET.tostring(root, encoding="unicode")
