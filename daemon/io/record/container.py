"""The append-only chunk container every file of a session is written in (docs/recording.md, "Container").

A file is a 16-byte header, then chunks, each written whole and never rewritten::

    header  magic b"MOCAPD\\x1aR" (8) | version u16 | reserved u16 (0) | crc32 of the 12 bytes before (u32)
    chunk   sync b"\\xa5MC\\x5a" (4) | type u16 | reserved u16 (0) | seq u32 | length u32 | crc32 of these 16 bytes
            (u32) | payload (length bytes) | crc32 of the payload (u32)

All little endian. ``seq`` numbers the chunks of a file from 0. The header CRC guards the length, so that a flipped
length byte is never trusted; the sync marker lets the reader find the next chunk after a corrupt one.
:class:`ChunkReader` returns every intact chunk and a :class:`Recovery` report of what it skipped and how much of
the end was cut (a write cut by ``kill -9`` or a power cut leaves at most one chunk unfinished).
"""

from __future__ import annotations

import dataclasses
import logging
import mmap
import os
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path

from mocapd.daemon.core.errors import SessionError

log = logging.getLogger(__name__)

MAGIC = b"MOCAPD\x1aR"
VERSION = 1
SYNC = b"\xa5MC\x5a"
_FILE_HEADER = struct.Struct("<8sHH")
_CHUNK_HEADER = struct.Struct("<4sHHII")
_CRC = struct.Struct("<I")
FILE_HEADER_BYTES = _FILE_HEADER.size + _CRC.size
CHUNK_HEADER_BYTES = _CHUNK_HEADER.size + _CRC.size
CHUNK_OVERHEAD_BYTES = CHUNK_HEADER_BYTES + _CRC.size
MAX_PAYLOAD_BYTES = 1 << 30
"""A chunk's payload is at most 1 GiB; a longer length in a header is corruption."""


def _crc(data: bytes | memoryview) -> bytes:
    return _CRC.pack(zlib.crc32(data))


def file_header() -> bytes:
    head = _FILE_HEADER.pack(MAGIC, VERSION, 0)
    return head + _crc(head)


def chunk(kind: int, seq: int, payload: bytes) -> bytes:
    """One chunk of type ``kind`` (1..65535), number ``seq``, as written to the file."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ValueError(f"a chunk payload is at most {MAX_PAYLOAD_BYTES} bytes, got {len(payload)}")
    head = _CHUNK_HEADER.pack(SYNC, kind, 0, seq, len(payload))
    return b"".join((head, _crc(head), payload, _crc(payload)))


class ChunkWriter:
    """Appends chunks to a new file. :meth:`append` buffers; :meth:`sync` writes the buffer, fsyncs the file and
    returns how many chunks are now durable. OSError (a full disk, an I/O error) is raised as it comes: the caller
    decides to stop. The file is created, never opened for rewriting: an existing file is a SessionError."""

    def __init__(self, path: str | Path, *, buffer_bytes: int = 1 << 20):
        self.path = Path(path)
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
        except FileExistsError as e:
            raise SessionError(f"{self.path}: already exists (a session file is never overwritten)") from e
        except OSError as e:
            raise SessionError(f"{self.path}: cannot create: {e.strerror}") from e
        self._file = os.fdopen(fd, "wb", buffering=buffer_bytes)
        self.chunks = 0
        """Chunks appended."""
        self.synced = 0
        """Chunks durable on disk (after the last :meth:`sync`)."""
        self.bytes = 0
        """Bytes appended (header included)."""
        self._write(file_header())

    def _write(self, data: bytes) -> None:
        self._file.write(data)
        self.bytes += len(data)

    def append(self, kind: int, payload: bytes) -> int:
        """Append one chunk; returns its ``seq``."""
        seq = self.chunks
        self._write(chunk(kind, seq, payload))
        self.chunks += 1
        return seq

    def sync(self) -> int:
        """Write out and fsync; returns the number of durable chunks."""
        self._file.flush()
        os.fsync(self._file.fileno())
        self.synced = self.chunks
        return self.synced

    def close(self) -> None:
        """Sync and close; safe to call twice. The file is closed even when the sync fails (and the error is
        raised)."""
        if self._file.closed:
            return
        try:
            self.sync()
        finally:
            try:
                self._file.close()
            except OSError:
                log.debug("%s: close after a failed write", self.path, exc_info=True)


@dataclasses.dataclass(frozen=True)
class Chunk:
    kind: int
    seq: int
    offset: int
    """Byte offset of the chunk's sync marker in the file."""
    payload: bytes


@dataclasses.dataclass(frozen=True)
class Damage:
    """A byte range the reader skipped: ``offset`` and ``length`` bytes, and why."""

    offset: int
    length: int
    reason: str


@dataclasses.dataclass
class Recovery:
    """What reading a file found besides its intact chunks."""

    path: Path
    chunks: int = 0
    """Intact chunks read."""
    damaged: list[Damage] = dataclasses.field(default_factory=list)
    """Corrupt ranges skipped (a CRC mismatch, a bad header, bytes with no sync marker)."""
    cut_bytes: int = 0
    """Bytes at the end of the file that do not make a whole chunk: the unfinished last write."""
    missing_seq: int = 0
    """Chunk numbers absent between intact chunks (chunks lost in damaged ranges)."""

    @property
    def clean(self) -> bool:
        return not self.damaged and not self.cut_bytes and not self.missing_seq

    def __str__(self) -> str:
        if self.clean:
            return f"{self.path}: {self.chunks} chunks, intact"
        parts = [f"{self.path}: {self.chunks} intact chunks"]
        if self.cut_bytes:
            parts.append(f"the last {self.cut_bytes} bytes are an unfinished chunk (the recording was cut)")
        if self.missing_seq:
            parts.append(f"{self.missing_seq} chunks lost")
        parts += [f"skipped {d.length} bytes at offset {d.offset}: {d.reason}" for d in self.damaged]
        return "; ".join(parts)


class ChunkReader:
    """Reads the intact chunks of a container file, in file order, skipping damage (see :class:`Recovery`, in
    :attr:`recovery` once :meth:`chunks` has run to the end). SessionError when the file is missing, or its
    header is not a container's."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.recovery = Recovery(self.path)
        try:
            with open(self.path, "rb") as f:
                head = f.read(FILE_HEADER_BYTES)
        except OSError as e:
            raise SessionError(f"{self.path}: cannot read: {e.strerror}") from e
        if len(head) < FILE_HEADER_BYTES or not head.startswith(MAGIC):
            raise SessionError(
                f"{self.path}: not a mocapd session file (no {MAGIC!r} header"
                f"{', the file is ' + str(len(head)) + ' bytes' if len(head) < FILE_HEADER_BYTES else ''})"
            )
        if _crc(head[: _FILE_HEADER.size]) != head[_FILE_HEADER.size :]:
            raise SessionError(f"{self.path}: the file header is corrupt (CRC mismatch)")
        _, version, _ = _FILE_HEADER.unpack(head[: _FILE_HEADER.size])
        if version != VERSION:
            raise SessionError(f"{self.path}: container version {version}, this mocapd reads {VERSION}")

    def chunks(self) -> Iterator[Chunk]:
        """Every intact chunk; the damage goes to :attr:`recovery` (and is logged as a warning at the end)."""
        self.recovery = rec = Recovery(self.path)
        with open(self.path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size == FILE_HEADER_BYTES:
                return
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
                yield from self._scan(m, size, rec)
        if not rec.clean:
            log.warning("%s", rec)

    def _scan(self, m: mmap.mmap, size: int, rec: Recovery) -> Iterator[Chunk]:
        pos, expected_seq = FILE_HEADER_BYTES, 0
        while pos < size:
            problem, end = self._check(m, pos, size)
            if problem == "cut":
                rec.cut_bytes = size - pos
                return
            if problem:
                resume = m.find(SYNC, pos + 1) if end is None else end
                resume = size if resume < 0 else resume
                rec.damaged.append(Damage(pos, resume - pos, problem))
                pos = resume
                continue
            kind, seq, length = self._header(m, pos)
            if seq > expected_seq:
                rec.missing_seq += seq - expected_seq
            expected_seq = seq + 1
            start = pos + CHUNK_HEADER_BYTES
            rec.chunks += 1
            yield Chunk(kind, seq, pos, m[start : start + length])
            pos = end

    @staticmethod
    def _header(m: mmap.mmap, pos: int) -> tuple[int, int, int]:
        _, kind, _, seq, length = _CHUNK_HEADER.unpack_from(m, pos)
        return kind, seq, length

    @staticmethod
    def _check(m: mmap.mmap, pos: int, size: int) -> tuple[str, int | None]:
        """``(problem, end)`` of the chunk at ``pos``: problem ``""`` for an intact chunk, ``"cut"`` when the file
        ends inside it, else what is wrong; ``end`` the offset after it when its header can be trusted."""
        if size - pos < CHUNK_HEADER_BYTES:
            return (
                ("cut", None) if SYNC.startswith(m[pos : pos + len(SYNC)][: size - pos]) else ("no sync marker", None)
            )
        if m[pos : pos + len(SYNC)] != SYNC:
            return "no sync marker", None
        if _crc(m[pos : pos + _CHUNK_HEADER.size]) != m[pos + _CHUNK_HEADER.size : pos + CHUNK_HEADER_BYTES]:
            return "the chunk header is corrupt (CRC mismatch)", None
        _, _, length = ChunkReader._header(m, pos)
        end = pos + CHUNK_OVERHEAD_BYTES + length
        if length > MAX_PAYLOAD_BYTES:
            return f"a chunk length of {length} bytes", None
        if end > size:
            return "cut", None
        start = pos + CHUNK_HEADER_BYTES
        if _crc(m[start : start + length]) != m[end - _CRC.size : end]:
            return f"the payload of a {length}-byte chunk is corrupt (CRC mismatch)", end
        return "", end
