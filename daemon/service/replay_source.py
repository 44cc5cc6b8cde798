"""A recorded session as a source of frame sets, in place of the cameras and the assembler (``mocapd replay``).

The frame sets are the session's own, rebuilt exactly (docs/recording.md), each with the per-camera counters its
recorded ``pose`` carried and the ``identification_age`` its recorded ``markers`` had (where the live run took an
identification's answer; :func:`records_identification`); with ``redetect``, the centroids of every member whose
raw frame the session kept are detected again as the session's ``[detect]`` has it.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
import time
from collections.abc import Iterator, Sequence

from mocapd.daemon.core.config import DetectConfig
from mocapd.daemon.io.record.records import RawFrame
from mocapd.daemon.io.record.session import SessionReader
from mocapd.daemon.rig.calfile import Calibration
from mocapd.daemon.stages.assemble import CameraSyncStats, FrameSet
from mocapd.daemon.stages.detect import Detector
from mocapd.daemon.wire import messages
from mocapd.drivers.camera import Frame, FrameStatus

from .processing import Processing

log = logging.getLogger(__name__)

IDENTIFICATION_AGE_SCHEMA = (1, 5)
"""The wire protocol whose ``markers`` first had ``identification_age``."""


def frame_sets(
    session: SessionReader,
    camera_ids: Sequence[str],
    *,
    speed: float | None,
    stopping: threading.Event,
    redetect: tuple[Calibration, DetectConfig] | None = None,
) -> Iterator[tuple[FrameSet, dict[str, CameraSyncStats], int | None]]:
    """The session's frame sets, their counters (cameras ``camera_ids``) and their recorded ``identification_age``
    (:func:`recorded_identification_age`), each when it is due: at the recorded
    pace times ``speed`` from the first (None: at once). Ends early, with nothing more, once ``stopping`` is set.
    ``redetect``: the calibration and detector settings that detect the raw frames again."""
    start_ns, first_ns = time.monotonic_ns(), None
    raw = RawFrames(session, *redetect) if redetect else None
    for frame_set, record in session.frame_sets():
        if raw is not None:
            frame_set = raw.redetected(frame_set)
        first_ns = frame_set.t_trigger_ns if first_ns is None else first_ns
        if speed is not None:
            due_ns = start_ns + (frame_set.t_trigger_ns - first_ns) / speed
            if stopping.wait(max(0.0, (due_ns - time.monotonic_ns()) / 1e9)):
                return
        elif stopping.is_set():
            return
        yield frame_set, recorded_counters(record.published, camera_ids), recorded_identification_age(record.published)


def feed(
    session: SessionReader,
    camera_ids: Sequence[str],
    processing: Processing,
    *,
    speed: float | None,
    stopping: threading.Event,
    redetect: tuple[Calibration, DetectConfig] | None = None,
) -> None:
    """The replay thread: the session's frame sets (:func:`frame_sets` of the cameras ``camera_ids``) to
    ``processing``, none dropped, then :meth:`.Processing.end` (unless the daemon stopped first)."""
    sent = 0
    for frame_set, counters, age in frame_sets(session, camera_ids, speed=speed, stopping=stopping, redetect=redetect):
        if not processing.submit(frame_set, counters, wait=True, identification_age=age):
            return
        sent += 1
    if not stopping.is_set():
        processing.end()
        log.info("replay: all %d frame sets of %s sent", sent, session.directory)


class RawFrames:
    """A session's raw frames, read along with its frame sets (in frame-id order per camera), and detected again as
    ``detect`` (the session's ``[detect]``) has it."""

    def __init__(self, session: SessionReader, calibration: Calibration, detect: DetectConfig):
        self._frames = {cid: session.raw_frames(cid) for cid in session.raw_cameras()}
        self._next: dict[str, RawFrame | None] = {cid: next(it, None) for cid, it in self._frames.items()}
        self._detectors = {cid: Detector.configured(detect, calibration.camera(cid)) for cid in self._frames}

    def _frame(self, camera_id: str, frame_id: int) -> RawFrame | None:
        if camera_id not in self._frames:
            return None
        raw = self._next[camera_id]
        while raw is not None and raw.frame_id < frame_id:
            raw = self._next[camera_id] = next(self._frames[camera_id], None)
        return raw if raw is not None and raw.frame_id == frame_id else None

    def redetected(self, frame_set: FrameSet) -> FrameSet:
        """``frame_set`` with the centroids of every member that has a raw frame found in it again."""
        centroids = []
        for cid, c in zip(frame_set.camera_ids, frame_set.centroids):
            raw = None if c is None else self._frame(cid, c.frame_id)
            if raw is not None:
                frame = Frame(
                    cid, c.frame_id, c.trigger_index, c.t_device_ns, c.t_host_ns, FrameStatus.OK, raw.pixels()
                )
                c = self._detectors[cid].process(frame)
            centroids.append(c)
        return dataclasses.replace(frame_set, centroids=tuple(centroids))


def records_identification(session: SessionReader) -> bool:
    """Whether ``session``'s ``markers`` say where each identification's answer was taken (``identification_age``,
    wire protocol 1.5 on): then a replay takes each there, and labels as the live run did. An older session's are
    taken at once (each frame set waits for its labels)."""
    major, minor = (int(v) for v in session.manifest.schema_version.split(".")[:2])
    return (major, minor) >= IDENTIFICATION_AGE_SCHEMA


def recorded_identification_age(published: Sequence[Sequence[bytes]]) -> int | None:
    """The ``identification_age`` of a recorded ``markers`` message (None when it had none, or none was
    recorded)."""
    for topic, body in published:
        if topic == messages.MARKERS:
            return json.loads(body).get("identification_age")
    return None


def recorded_counters(published: Sequence[Sequence[bytes]], camera_ids: Sequence[str]) -> dict[str, CameraSyncStats]:
    """The per-camera counters a recorded ``pose`` message carried (zeros when the set had no pose)."""
    stats = {cid: CameraSyncStats() for cid in camera_ids}
    for topic, body in published:
        if topic == messages.POSE:
            for cid, c in json.loads(body)["cameras"].items():
                stats[cid] = CameraSyncStats(dropped=c["dropped"], out_of_sync=c["out_of_sync"])
    return stats
