"""A session directory: its manifest, :class:`SessionWriter` (one thread) and :class:`SessionReader`
(docs/recording.md)::

    SESSION/manifest.json          what was recorded, written once at the start (:class:`Manifest`)
    SESSION/session.mcr            centroids, trigger pulses, frame sets with their published messages, the end
    SESSION/frames/<camera>.mcr    raw frames of that camera (PNG), only when recorded

The ``.mcr`` files are chunk containers (:mod:`.container`) of the records of :mod:`.records`, in the order the
writer got them.
"""

from __future__ import annotations

import collections
import dataclasses
import datetime
import enum
import json
import logging
import os
import re
import struct
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from importlib.metadata import version
from pathlib import Path
from typing import Any

import numpy as np

from mocapd.daemon.core.errors import SessionError
from mocapd.daemon.stages.assemble import FrameSet
from mocapd.daemon.stages.detect import Centroids
from mocapd.daemon.wire.messages import SCHEMA_VERSION, Event
from mocapd.drivers.camera import FrameStatus
from mocapd.drivers.trigger import Pulse

from . import records
from .container import FILE_HEADER_BYTES, ChunkReader, ChunkWriter, Recovery
from .records import CentroidsRecord, End, FrameSetRecord, Kind, RawFrame

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
DATA = "session.mcr"
FRAMES = "frames"
FORMAT_VERSION = 1
"""The session format (manifest and records); a reader refuses a newer one."""
CAMERA_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
"""Camera ids name files (``frames/<id>.mcr``), so they are restricted to these characters."""
Record = CentroidsRecord | Pulse | FrameSetRecord | Event | End


def _jsonable(value: Any) -> Any:
    """Enums by value, tuples as lists, dataclasses as dicts: what a camera's info holds."""
    if isinstance(value, enum.Enum):
        return value.value
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return _jsonable(dataclasses.asdict(value))
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


@dataclasses.dataclass(frozen=True)
class Manifest:
    """What a session holds besides its streams. The runtime gives the first fields; the writer fills
    ``start_utc``, ``start_host_ns`` and ``mocapd_version``."""

    cameras: tuple[str, ...]
    """Camera ids in frame-set order."""
    rate_hz: float
    """The frame-set (trigger) rate."""
    config: str = ""
    """The daemon's configuration, TOML (``config.dumps(cfg)``)."""
    calibration: str | None = None
    """The camera calibration, TOML (``calfile.dumps``)."""
    subject: str | None = None
    """The subject file, TOML, when the subject was calibrated."""
    markerset: str | None = None
    """The marker set, TOML."""
    camera_info: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """Camera id → what is known of it (its ``CameraInfo``: url, resolution, model...), JSON values."""
    name: str = ""
    start_utc: str = ""
    """ISO 8601 wall-clock time of the start, UTC."""
    start_host_ns: int = 0
    """``time.monotonic_ns()`` at the start: the clock of every ``t_host_ns`` in the streams."""
    mocapd_version: str = ""
    schema_version: str = SCHEMA_VERSION
    """The wire protocol of the published messages (:data:`mocapd.daemon.wire.messages.SCHEMA_VERSION`)."""
    format_version: int = FORMAT_VERSION

    def __post_init__(self) -> None:
        cameras = tuple(self.cameras)
        object.__setattr__(self, "cameras", cameras)
        object.__setattr__(self, "camera_info", _jsonable(self.camera_info))
        bad = [c for c in cameras if not isinstance(c, str) or not CAMERA_ID.fullmatch(c)]
        if not cameras or bad or len(set(cameras)) != len(cameras):
            raise ValueError(
                f"manifest: cameras must be unique ids of letters, digits, '_', '.', '-', got {list(cameras)}"
            )
        if not (isinstance(self.rate_hz, (int, float)) and 0 < self.rate_hz < float("inf")):
            raise ValueError(f"manifest: rate_hz must be a positive number, got {self.rate_hz!r}")

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2) + "\n"

    @classmethod
    def from_json(cls, text: str, *, source: str) -> Manifest:
        """SessionError naming ``source`` when ``text`` is not a manifest this mocapd reads."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise SessionError(f"{source}: not valid JSON: {e.msg} at line {e.lineno}") from e
        if not isinstance(data, dict):
            raise SessionError(f"{source}: not a JSON object")
        fields = {f.name for f in dataclasses.fields(cls)}
        missing = sorted({"cameras", "rate_hz", "format_version"} - set(data))
        unknown = sorted(set(data) - fields)
        if missing:
            raise SessionError(f"{source}: lacks {', '.join(missing)}")
        if not isinstance(data["format_version"], int) or data["format_version"] > FORMAT_VERSION:
            raise SessionError(
                f"{source}: session format {data['format_version']!r}; this mocapd reads up to {FORMAT_VERSION}"
            )
        if unknown:
            log.warning("%s: keys unknown to this mocapd, ignored: %s", source, ", ".join(unknown))
        try:
            return cls(**{k: v for k, v in data.items() if k in fields})
        except (TypeError, ValueError) as e:
            raise SessionError(f"{source}: {e}") from e


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_durably(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


class SessionWriter:
    """Writes a new session directory from one thread (the recorder's). Raw frames go to one file per camera,
    opened at its first frame. Each ``write_*`` appends one record; :meth:`sync_due` tells when the fsync policy
    wants :meth:`sync`. OSError from the disk is raised as it comes (the caller stops); SessionError when the
    directory cannot be created."""

    def __init__(
        self, directory: str | Path, manifest: Manifest, *, fsync_interval_ms: float = 500.0, png_compression: int = 1
    ):
        if not fsync_interval_ms > 0:
            raise ValueError(f"fsync_interval_ms must be positive, got {fsync_interval_ms}")
        self.directory = Path(directory)
        try:
            self.directory.mkdir(parents=True)
        except FileExistsError as e:
            raise SessionError(f"{self.directory}: already exists (a session is never overwritten)") from e
        except OSError as e:
            raise SessionError(f"{self.directory}: cannot create the session directory: {e.strerror}") from e
        now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="milliseconds")
        self.manifest = dataclasses.replace(
            manifest, start_utc=now, start_host_ns=time.monotonic_ns(), mocapd_version=version("mocapd")
        )
        try:
            _write_durably(self.directory / MANIFEST, self.manifest.to_json())
        except OSError as e:
            raise SessionError(f"{self.directory / MANIFEST}: cannot write: {e.strerror}") from e
        self._data = ChunkWriter(self.directory / DATA)
        self._raw: dict[str, ChunkWriter] = {}
        self._index = {cid: i for i, cid in enumerate(self.manifest.cameras)}
        self._interval_ns = int(fsync_interval_ms * 1e6)
        self._png_compression = png_compression
        self.last_sync_ns = time.monotonic_ns()
        """``time.monotonic_ns()`` of the last fsync."""

    @property
    def files(self) -> dict[str, ChunkWriter]:
        """Path relative to the session → its writer."""
        return {DATA: self._data, **{f"{FRAMES}/{cid}.mcr": w for cid, w in self._raw.items()}}

    @property
    def bytes(self) -> int:
        return sum(w.bytes for w in self.files.values())

    @property
    def chunks(self) -> int:
        return sum(w.chunks for w in self.files.values())

    def _camera(self, camera_id: str) -> int:
        try:
            return self._index[camera_id]
        except KeyError:
            raise ValueError(
                f"camera {camera_id!r} is not in the session's cameras ({', '.join(self.manifest.cameras)})"
            ) from None

    def write_centroids(self, c: Centroids, status: FrameStatus = FrameStatus.OK) -> int:
        """Returns the chunk's seq in ``session.mcr`` (as the other ``write_*`` of that file do)."""
        return self._data.append(Kind.CENTROIDS, records.pack_centroids(c, status, self._camera(c.camera_id)))

    def write_pulse(self, p: Pulse) -> int:
        return self._data.append(Kind.PULSE, records.pack_pulse(p))

    def write_frame_set(self, fs: FrameSet, published: Sequence[Sequence[bytes]]) -> int:
        for cid in fs.camera_ids:
            self._camera(cid)
        return self._data.append(Kind.FRAME_SET, records.pack_frame_set(fs, published, self._index))

    def write_event(self, e: Event) -> int:
        return self._data.append(Kind.EVENT, records.pack_event(e))

    def write_raw(self, camera_id: str, frame_id: int, pixels: np.ndarray) -> int:
        """``pixels`` ``(H, W)`` uint8 or uint16, stored as PNG; returns the chunk's seq in the camera's file."""
        self._camera(camera_id)
        png = records.encode_png(pixels, compression=self._png_compression)
        writer = self._raw.get(camera_id)
        if writer is None:
            (self.directory / FRAMES).mkdir(exist_ok=True)
            writer = self._raw[camera_id] = ChunkWriter(self.directory / FRAMES / f"{camera_id}.mcr")
            _fsync_dir(self.directory / FRAMES)
            _fsync_dir(self.directory)
        return writer.append(Kind.RAW_FRAME, records.pack_raw(frame_id, png))

    def sync_due(self, now_ns: int) -> int:
        """ns until the fsync policy wants :meth:`sync` (≤ 0: now)."""
        return self.last_sync_ns + self._interval_ns - now_ns

    def sync(self) -> None:
        for w in self.files.values():
            w.sync()
        self.last_sync_ns = time.monotonic_ns()

    def close(self, summary: Mapping[str, Any] | None = None) -> None:
        """Append the end record (with ``summary``, JSON) and close every file, synced."""
        errors: list[OSError] = []
        try:
            self._data.append(Kind.END, records.pack_end(dict(summary or {})))
        finally:
            for w in self.files.values():
                try:
                    w.close()
                except OSError as e:
                    errors.append(e)
        if errors:
            raise errors[0]
        self.last_sync_ns = time.monotonic_ns()


class SessionReader:
    """Reads a session directory. SessionError naming the file for a missing or bad manifest or data file, or one
    that holds no record at all (its file header only); damage inside the data is skipped and reported
    (:attr:`recovery`, :meth:`report`, and a warning when the records end without the end record)."""

    def __init__(self, directory: str | Path):
        self.directory = Path(directory)
        path = self.directory / MANIFEST
        if not self.directory.is_dir():
            raise SessionError(f"{self.directory}: no such session directory")
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError as e:
            raise SessionError(f"{path}: no manifest: {self.directory} is not a mocapd session") from e
        except (OSError, UnicodeDecodeError) as e:
            raise SessionError(f"{path}: cannot read the manifest: {e}") from e
        self.manifest = Manifest.from_json(text, source=str(path))
        self._data = ChunkReader(self.directory / DATA)
        if (self.directory / DATA).stat().st_size == FILE_HEADER_BYTES:
            raise SessionError(
                f"{self.directory / DATA}: holds no record, only its file header (the recording was "
                "cut before its first write reached the disk): nothing to read"
            )
        self.recovery: dict[str, Recovery] = {}
        """Relative path → what reading it found, for the files read so far."""
        self.unmatched_members = 0
        """Frame-set members whose centroids were not in the recording (:meth:`frame_sets` gave None)."""
        self.end: End | None = None
        """The end record, once :meth:`records` has reached it (None: the recording was cut)."""

    def _chunks(self, reader: ChunkReader, name: str) -> Iterator[tuple[int, bytes, int]]:
        for chunk in reader.chunks():
            yield chunk.kind, chunk.payload, chunk.offset
        self.recovery[name] = reader.recovery

    def _decode(self, name: str, offset: int, kind: int, decode: Callable[..., Any], *args: Any) -> Any:
        try:
            return decode(*args)
        except (ValueError, IndexError, KeyError, UnicodeDecodeError, struct.error) as e:
            raise SessionError(
                f"{self.directory / name}: the {Kind(kind).name.lower()} record at byte {offset} "
                f"is intact but cannot be decoded: {e}"
            ) from e

    def records(self) -> Iterator[Record]:
        """The records of ``session.mcr`` in the order they were written (raw frames: :meth:`raw_frames`)."""
        cams = self.manifest.cameras
        decoders = {
            Kind.CENTROIDS: lambda p: records.unpack_centroids(p, cams),
            Kind.PULSE: records.unpack_pulse,
            Kind.FRAME_SET: lambda p: records.unpack_frame_set(p, cams),
            Kind.EVENT: records.unpack_event,
            Kind.END: records.unpack_end,
        }
        for kind, payload, offset in self._chunks(self._data, DATA):
            if kind not in decoders:
                log.warning("%s: skipping a chunk of unknown type %d at byte %d", self.directory / DATA, kind, offset)
                continue
            record = self._decode(DATA, offset, kind, decoders[kind], payload)
            if isinstance(record, End):
                self.end = record
            yield record
        if self.end is None:
            log.warning(
                "%s: no end record: the recording was cut (a crash or power cut); read up to its last durable record",
                self.directory / DATA,
            )

    def frame_sets(self, *, window: int = 4096) -> Iterator[tuple[FrameSet, FrameSetRecord]]:
        """Every recorded frame set rebuilt with its cameras' recorded Centroids, in recorded order, with its
        record (timing, members, published messages). A set whose centroids come later in the file (the
        runtime's threads race) waits for them up to ``window`` records; a member whose centroids never come is
        None in the set and counted in :attr:`unmatched_members`."""
        frames: dict[str, collections.OrderedDict[int, Centroids]] = {
            cid: collections.OrderedDict() for cid in self.manifest.cameras
        }
        pending: collections.deque[tuple[int, FrameSetRecord]] = collections.deque()

        def ready(r: FrameSetRecord) -> bool:
            return all(fid is None or fid in frames[cid] for cid, fid in r.members.items())

        def build(r: FrameSetRecord) -> tuple[FrameSet, FrameSetRecord]:
            members = tuple(None if fid is None else frames[cid].pop(fid, None) for cid, fid in r.members.items())
            lost = sum(c is None for c, fid in zip(members, r.members.values()) if fid is not None)
            self.unmatched_members += lost
            return dataclasses.replace(r.frame_set, centroids=members), r

        for n, record in enumerate(self.records()):
            if isinstance(record, CentroidsRecord):
                c = record.centroids
                mine = frames[c.camera_id]
                mine[c.frame_id] = c
                if len(mine) > window:
                    mine.popitem(last=False)
            elif isinstance(record, FrameSetRecord):
                pending.append((n, record))
            while pending and (ready(pending[0][1]) or n - pending[0][0] > window):
                yield build(pending.popleft()[1])
        while pending:
            yield build(pending.popleft()[1])
        if self.unmatched_members:
            log.warning(
                "%s: %d frame-set members have no recorded centroids", self.directory / DATA, self.unmatched_members
            )

    def events(self) -> list[Event]:
        """The event markers recorded (the ``event`` command's), in the order they came."""
        return [r for r in self.records() if isinstance(r, Event)]

    def raw_cameras(self) -> list[str]:
        """The cameras with recorded raw frames."""
        return [cid for cid in self.manifest.cameras if (self.directory / FRAMES / f"{cid}.mcr").is_file()]

    def raw_frames(self, camera_id: str) -> Iterator[RawFrame]:
        """The recorded raw frames of one camera, in order. SessionError when it has none."""
        name = f"{FRAMES}/{camera_id}.mcr"
        if camera_id not in self.manifest.cameras or not (self.directory / name).is_file():
            raise SessionError(
                f"{self.directory / name}: no raw frames of camera {camera_id!r} in this session "
                f"(cameras with frames: {', '.join(self.raw_cameras()) or 'none'})"
            )
        return self._raw_frames(ChunkReader(self.directory / name), name, camera_id)

    def _raw_frames(self, reader: ChunkReader, name: str, camera_id: str) -> Iterator[RawFrame]:
        for kind, payload, offset in self._chunks(reader, name):
            if kind == Kind.RAW_FRAME:
                yield self._decode(name, offset, kind, records.unpack_raw, payload, camera_id)

    def report(self) -> str:
        """What reading found, for a person: one line per file read, and whether the session ended cleanly."""
        lines = [str(r) for r in self.recovery.values()]
        if DATA in self.recovery:
            lines.append(
                "stopped cleanly"
                if self.end is not None
                else "no end record: the recording was cut (a crash or power cut); everything before is kept"
            )
        if self.unmatched_members:
            lines.append(f"{self.unmatched_members} frame-set members have no recorded centroids")
        return "\n".join(lines)
