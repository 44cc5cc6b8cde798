"""The two LSL streams of type ``MoCap`` and their metadata (the XDF "MoCap" meta-data convention):

- ``NAME-markers``: the labelled markers in the marker set's order, 3 float32 channels each (x, y, z, mm), NaN
  where a marker is not seen;
- ``NAME-segments``: per segment 7 float32 channels, its origin (x, y, z, mm) and the unit quaternion
  ``[w, x, y, z]`` of its orientation in the GCS (of ``Rᵀ``, docs/protocol.md), NaN when it is not tracked; then
  per joint 3 channels, its angles (flexion, adduction, rotation, degrees), NaN where unknown.

Each channel has ``label``, ``marker`` (markers) or ``object`` (segments, joints), ``type`` (``PositionX``,
``PositionY``, ``PositionZ``; ``OrientationA`` to ``OrientationD`` for w, x, y, z; ``JointAngleFlexion``...) and
``unit`` (``mm``, ``normalized``, ``degrees``); ``setup`` lists the ``markers`` and ``objects``; ``acquisition``
names ``manufacturer`` (mocapd), ``model`` and ``version``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pylsl

from mocapd.daemon.client import Description

from ..feed import Frame

TYPE = "MoCap"
POSITION = (("X", "PositionX"), ("Y", "PositionY"), ("Z", "PositionZ"))
ORIENTATION = (("W", "OrientationA"), ("QX", "OrientationB"), ("QY", "OrientationC"), ("QZ", "OrientationD"))
ANGLES = (("Flexion", "JointAngleFlexion"), ("Adduction", "JointAngleAdduction"), ("Rotation", "JointAngleRotation"))


@dataclasses.dataclass(frozen=True)
class Layout:
    """The names the streams' channels follow, from the daemon's ``description``."""

    markerset: str
    markers: tuple[str, ...]
    segments: tuple[str, ...]
    joints: tuple[str, ...]

    @classmethod
    def of(cls, d: Description) -> Layout:
        return cls(d.markerset, d.markers, tuple(s.name for s in d.segments), tuple(j.name for j in d.joints))


def _channel(channels: pylsl.XMLElement, label: str, kind: str, key: str, name: str, type_: str, unit: str) -> None:
    c = channels.append_child("channel")
    c.append_child_value("label", label)
    c.append_child_value(key, name)
    c.append_child_value("type", type_)
    c.append_child_value("unit", unit)
    c.append_child_value("kind", kind)


def _acquisition(info: pylsl.StreamInfo, software: str, layout: Layout) -> None:
    a = info.desc().append_child("acquisition")
    a.append_child_value("manufacturer", "mocapd")
    a.append_child_value("model", f"mocapd live motion capture ({layout.markerset} marker set)")
    a.append_child_value("version", software)


def markers_info(layout: Layout, *, name: str, source_id: str, rate_hz: float, software: str) -> pylsl.StreamInfo:
    """The ``NAME-markers`` stream's info, with its metadata."""
    info = pylsl.StreamInfo(
        f"{name}-markers", TYPE, 3 * len(layout.markers), rate_hz, pylsl.cf_float32, f"{source_id}-markers"
    )
    channels = info.desc().append_child("channels")
    for m in layout.markers:
        for axis, type_ in POSITION:
            _channel(channels, f"{m}_{axis}", "marker", "marker", m, type_, "mm")
    setup = info.desc().append_child("setup").append_child("markers")
    for m in layout.markers:
        setup.append_child("marker").append_child_value("label", m)
    _acquisition(info, software, layout)
    return info


def segments_info(layout: Layout, *, name: str, source_id: str, rate_hz: float, software: str) -> pylsl.StreamInfo:
    """The ``NAME-segments`` stream's info, with its metadata."""
    count = 7 * len(layout.segments) + 3 * len(layout.joints)
    info = pylsl.StreamInfo(f"{name}-segments", TYPE, count, rate_hz, pylsl.cf_float32, f"{source_id}-segments")
    channels = info.desc().append_child("channels")
    for s in layout.segments:
        for axis, type_ in POSITION:
            _channel(channels, f"{s}_{axis}", "segment", "object", s, type_, "mm")
        for axis, type_ in ORIENTATION:
            _channel(channels, f"{s}_{axis}", "segment", "object", s, type_, "normalized")
    for j in layout.joints:
        for angle, type_ in ANGLES:
            _channel(channels, f"{j}_{angle}", "joint", "object", j, type_, "degrees")
    objects = info.desc().append_child("setup").append_child("objects")
    for s in layout.segments:
        o = objects.append_child("object")
        o.append_child_value("label", s)
        o.append_child_value("class", "Rigid")
    for j in layout.joints:
        o = objects.append_child("object")
        o.append_child_value("label", j)
        o.append_child_value("class", "Joint")
    _acquisition(info, software, layout)
    return info


def markers_sample(frame: Frame) -> np.ndarray:
    """The ``NAME-markers`` sample of ``frame`` (3 M,) float32."""
    return frame.markers_mm.astype(np.float32).ravel()


def segments_sample(frame: Frame) -> np.ndarray:
    """The ``NAME-segments`` sample of ``frame`` (7 S + 3 J,) float32."""
    poses = np.concatenate([frame.origin_mm, frame.quaternion_wxyz], axis=1).ravel()
    return np.concatenate([poses, frame.angles_deg.ravel()]).astype(np.float32)
