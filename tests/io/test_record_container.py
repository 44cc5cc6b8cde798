"""The chunk container: round trip, a cut at any byte of the last chunk, flipped bytes detected and skipped (never
read as data), resynchronisation after a corrupt header, and clear errors for files that are not containers."""

from __future__ import annotations

import os

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mocapd.daemon.core.errors import SessionError
from mocapd.daemon.io.record.container import (
    CHUNK_HEADER_BYTES,
    CHUNK_OVERHEAD_BYTES,
    FILE_HEADER_BYTES,
    ChunkReader,
    ChunkWriter,
)


def payloads(n: int = 6) -> list[bytes]:
    return [bytes((i * 37 + j) % 256 for j in range(10 + 7 * i)) for i in range(n)]


def write(path, items: list[bytes]) -> list[int]:
    """The offsets of the chunks written."""
    w = ChunkWriter(path)
    offsets = []
    for i, p in enumerate(items):
        offsets.append(w.bytes)
        assert w.append(100 + i, p) == i
    w.close()
    return offsets


def read(path) -> tuple[list, object]:
    r = ChunkReader(path)
    chunks = list(r.chunks())
    return chunks, r.recovery


def test_chunks_round_trip_and_a_clean_report(tmp_path):
    items = payloads()
    offsets = write(tmp_path / "a.mcr", items)
    chunks, rec = read(tmp_path / "a.mcr")
    assert [(c.kind, c.seq, c.offset, c.payload) for c in chunks] == [
        (100 + i, i, offsets[i], p) for i, p in enumerate(items)
    ]
    assert rec.clean and rec.chunks == len(items) and "intact" in str(rec)


def test_an_empty_container_reads_as_no_chunks(tmp_path):
    ChunkWriter(tmp_path / "a.mcr").close()
    assert os.path.getsize(tmp_path / "a.mcr") == FILE_HEADER_BYTES
    chunks, rec = read(tmp_path / "a.mcr")
    assert chunks == [] and rec.clean


@pytest.mark.parametrize("keep", [1, 3, 4, CHUNK_HEADER_BYTES - 1, CHUNK_HEADER_BYTES, CHUNK_HEADER_BYTES + 5, -4, -1])
def test_a_cut_inside_the_last_chunk_keeps_every_chunk_before_it(tmp_path, keep):
    path = tmp_path / "a.mcr"
    items = payloads()
    offsets = write(path, items)
    size = os.path.getsize(path)
    last = offsets[-1]
    cut = last + keep if keep > 0 else size + keep
    os.truncate(path, cut)
    chunks, rec = read(path)
    assert [c.payload for c in chunks] == items[:-1]
    assert rec.cut_bytes == cut - last and not rec.damaged
    assert f"the last {cut - last} bytes are an unfinished chunk" in str(rec)


@pytest.mark.parametrize(
    "where, reason",
    [
        (lambda off: off + CHUNK_HEADER_BYTES + 3, "payload of a"),  # in the payload
        (lambda off: off + CHUNK_HEADER_BYTES - 1, "header is corrupt"),  # in the header CRC
        (lambda off: off + 14, "header is corrupt"),  # in the length
        (lambda off: off + 1, "no sync marker"),  # in the sync marker
    ],
)
def test_a_flipped_byte_is_detected_and_only_its_chunk_is_lost(tmp_path, where, reason):
    path = tmp_path / "a.mcr"
    items = payloads()
    offsets = write(path, items)
    with open(path, "r+b") as f:
        pos = where(offsets[2])
        f.seek(pos)
        byte = f.read(1)
        f.seek(pos)
        f.write(bytes([byte[0] ^ 0x40]))
    chunks, rec = read(path)
    assert [c.seq for c in chunks] == [0, 1, 3, 4, 5]
    assert [c.payload for c in chunks] == items[:2] + items[3:]
    assert rec.missing_seq == 1 and len(rec.damaged) == 1 and not rec.cut_bytes
    d = rec.damaged[0]
    assert (d.offset, d.length) == (offsets[2], offsets[3] - offsets[2]) and reason in d.reason
    assert f"skipped {d.length} bytes at offset {offsets[2]}" in str(rec)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    flips=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(1, 255)), min_size=1, max_size=4),
    cut=st.one_of(st.none(), st.floats(0, 1)),
)
def test_damage_anywhere_never_yields_a_chunk_that_was_not_written(tmp_path, flips, cut):
    path = tmp_path / "h.mcr"
    path.unlink(missing_ok=True)
    items = payloads(8)
    write(path, items)
    original = path.read_bytes()
    data = bytearray(original)
    body = len(data) - FILE_HEADER_BYTES
    for at, mask in flips:
        data[FILE_HEADER_BYTES + int(at * body)] ^= mask
    if cut is not None:
        data = data[: FILE_HEADER_BYTES + int(cut * body)]
    path.write_bytes(bytes(data))
    chunks, rec = read(path)
    for c in chunks:
        assert c.payload == items[c.seq] and c.kind == 100 + c.seq
    assert rec.chunks == len(chunks)
    if cut is None and data != original:  # a flip is always noticed (a cut at a boundary is not)
        assert not rec.clean and len(chunks) < len(items)


def test_files_that_are_not_containers_are_named_in_the_error(tmp_path):
    with pytest.raises(SessionError, match="missing.mcr: cannot read"):
        ChunkReader(tmp_path / "missing.mcr")
    (tmp_path / "text.mcr").write_text("hello, this is not a session file at all")
    with pytest.raises(SessionError, match="text.mcr: not a mocapd session file"):
        ChunkReader(tmp_path / "text.mcr")
    write(tmp_path / "a.mcr", payloads(1))
    with open(tmp_path / "a.mcr", "r+b") as f:
        f.seek(9)
        f.write(b"\x07")
    with pytest.raises(SessionError, match="a.mcr: the file header is corrupt"):
        ChunkReader(tmp_path / "a.mcr")


def test_a_container_is_never_overwritten(tmp_path):
    write(tmp_path / "a.mcr", payloads(1))
    with pytest.raises(SessionError, match="a.mcr: already exists"):
        ChunkWriter(tmp_path / "a.mcr")
    assert read(tmp_path / "a.mcr")[1].chunks == 1


def test_chunk_overhead_is_what_the_format_says(tmp_path):
    write(tmp_path / "a.mcr", [b"x" * 100])
    assert os.path.getsize(tmp_path / "a.mcr") == FILE_HEADER_BYTES + CHUNK_OVERHEAD_BYTES + 100
