"""Typed, versioned messages between mocapd's processes: the mechanism. The messages themselves are defined by the
layers that own what they carry (the processing worker's in :mod:`mocapd.daemon.service.process_worker`, the
render workers' in :mod:`mocapd.sim.render_workers`).

A message is a frozen dataclass registered with a :class:`Protocol` under a type id (:meth:`Protocol.message`). Each
field is written by a :class:`Codec`: named with :func:`field`, or, for a field annotated ``int``, ``float``,
``bool``, ``str``, ``bytes``, ``int | None``, ``float | None``, ``str | None`` or ``tuple[str, ...]``, the one of
that type (:data:`ANNOTATED`); a field with neither is a TypeError when the class is registered. A message's bytes
are :data:`HEADER` (the protocol's tag, its version, the message's type id), then its fields in their order, each as
its codec writes it, and nothing after them.

Both ends check every message they receive (:meth:`Protocol.decode`): a message of another protocol, of another
version of this one (:class:`VersionMismatch`, naming both versions), of a type the protocol does not have, or whose
fields do not read back to exactly its length, is a :class:`LinkError`, and the link may go on: the message was read
whole. Fields of :data:`PICKLED` are pickled objects, which only a peer running mocapd's own code can read; a message
meant for another host has none.

Every protocol carries the messages of a worker's life (:mod:`.worker`): :class:`Ready`, :class:`Refused` and
:class:`Stop`, type ids 1 to 3; ids below :data:`FIRST_TYPE` are the link's own. A :class:`Link` sends and receives
the messages of one protocol on a :class:`~multiprocessing.connection.Connection`.
"""

from __future__ import annotations

import dataclasses
import math
import operator
import pickle
import struct
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from typing import Any, TypeVar

import numpy as np

from .errors import MocapError, ProtocolError

HEADER = struct.Struct("<4sHH")
"""A message's first bytes: its protocol's tag (4 bytes), the protocol's version, the message's type id."""
FIRST_TYPE = 16
"""The lowest type id a protocol's own messages may have."""

M = TypeVar("M")


class LinkError(ProtocolError):
    """A message on a link between mocapd's processes is not one of its protocol's: another protocol's, an unknown
    type, or bytes that do not read as its fields. The message was read whole: the link goes on."""


class VersionMismatch(LinkError):
    """A message of another version of the protocol than this end's."""


class Codec:
    """How a field's value is written to a message and read back: :meth:`write` appends its bytes (any objects of the
    buffer protocol) to ``out``; :meth:`read` reads a value at offset ``at`` of ``buf`` and gives it and the offset
    after it. A value read that would go beyond ``buf`` is an error (struct.error, ValueError)."""

    def write(self, value: Any, out: list) -> None:
        raise NotImplementedError

    def read(self, buf: memoryview, at: int) -> tuple[Any, int]:
        raise NotImplementedError


class Scalar(Codec):
    """One value of a :mod:`struct` format of one item (``"q"``: an int64, ``"d"``: a float64...), little-endian."""

    def __init__(self, fmt: str):
        self.struct = struct.Struct("<" + fmt)

    def write(self, value: Any, out: list) -> None:
        out.append(self.struct.pack(value))

    def read(self, buf: memoryview, at: int) -> tuple[Any, int]:
        return self.struct.unpack_from(buf, at)[0], at + self.struct.size


_SIZE = struct.Struct("<I")


class Bytes(Codec):
    """Bytes: their length (uint32), then them."""

    def write(self, value: bytes, out: list) -> None:
        out.append(_SIZE.pack(len(value)))
        out.append(value)

    def read(self, buf: memoryview, at: int) -> tuple[bytes, int]:
        (n,) = _SIZE.unpack_from(buf, at)
        at += 4
        if at + n > len(buf):
            raise ValueError(f"{n} bytes beyond the message's end")
        return bytes(buf[at : at + n]), at + n


class Text(Bytes):
    """A str, as UTF-8 :class:`Bytes`."""

    def write(self, value: str, out: list) -> None:
        super().write(value.encode(), out)

    def read(self, buf: memoryview, at: int) -> tuple[str, int]:
        (n,) = _SIZE.unpack_from(buf, at)
        at += 4
        if at + n > len(buf):
            raise ValueError(f"{n} bytes beyond the message's end")
        return str(buf[at : at + n], "utf-8"), at + n


class Pickled(Bytes):
    """Any object, pickled (:data:`pickle.HIGHEST_PROTOCOL`), as :class:`Bytes`: for what only mocapd's own code
    reads (a calibration, a configuration section, an exception)."""

    def write(self, value: Any, out: list) -> None:
        super().write(pickle.dumps(value, pickle.HIGHEST_PROTOCOL), out)

    def read(self, buf: memoryview, at: int) -> tuple[Any, int]:
        value, at = super().read(buf, at)
        return pickle.loads(value), at


class Maybe(Codec):
    """A value of ``codec``, or None: a byte (0: None, 1: a value follows), then the value."""

    def __init__(self, codec: Codec):
        self.codec = codec

    def write(self, value: Any, out: list) -> None:
        if value is None:
            out.append(b"\0")
        else:
            out.append(b"\1")
            self.codec.write(value, out)

    def read(self, buf: memoryview, at: int) -> tuple[Any, int]:
        flag = buf[at]
        if flag == 0:
            return None, at + 1
        if flag != 1:
            raise ValueError(f"an optional value's flag is {flag}, neither 0 nor 1")
        return self.codec.read(buf, at + 1)


class Many(Codec):
    """A sequence of values of ``codec``: their count (uint32), then each; read back as a ``kind`` (tuple, list)."""

    def __init__(self, codec: Codec, kind: Callable[[list], Sequence] = tuple):
        self.codec, self.kind = codec, kind

    def write(self, value: Sequence, out: list) -> None:
        out.append(_SIZE.pack(len(value)))
        for item in value:
            self.codec.write(item, out)

    def read(self, buf: memoryview, at: int) -> tuple[Sequence, int]:
        (n,) = _SIZE.unpack_from(buf, at)
        at += 4
        if n > len(buf) - at:  # every item takes a byte at least
            raise ValueError(f"{n} items, more than the bytes left")
        items = []
        for _ in range(n):
            item, at = self.codec.read(buf, at)
            items.append(item)
        return self.kind(items), at


class Texts(Codec):
    """A sequence of str, read back as a tuple: their count (uint32), their lengths in UTF-8 (uint32 each), then
    them, end to end (what :class:`Many` of :data:`TEXT` says, in fewer steps). The last sequence written and read
    are kept, so that one sent in every message (a frame set's camera ids) is encoded and decoded once."""

    def __init__(self):
        self._written: tuple[Sequence[str] | None, bytes] = (None, b"")
        self._read: tuple[bytes, tuple[str, ...]] = (b"", ())

    def write(self, value: Sequence[str], out: list) -> None:
        last, data = self._written
        if value is not last or not isinstance(value, tuple):  # (a tuple is what it was)
            encoded = [text.encode() for text in value]
            data = struct.pack(f"<I{len(encoded)}I", len(encoded), *map(len, encoded)) + b"".join(encoded)
            self._written = value, data
        out.append(data)

    def read(self, buf: memoryview, at: int) -> tuple[tuple[str, ...], int]:
        start = at
        (n,) = _SIZE.unpack_from(buf, at)
        if n > len(buf) - at:
            raise ValueError(f"{n} texts, more than the bytes left")
        lengths = struct.unpack_from(f"<{n}I", buf, at + 4)
        at += 4 + 4 * n
        end = at + sum(lengths)
        if end > len(buf):
            raise ValueError(f"texts of {end - at} bytes beyond the message's end")
        data = bytes(buf[start:end])
        last, texts = self._read
        if data == last:
            return texts, end
        block: bytes | str = data[at - start :]
        if block.isascii():  # a character a byte: sliced as the bytes are
            block = block.decode()
        items, at = [], 0
        for length in lengths:
            items.append(block[at : at + length])
            at += length
        texts = tuple(items) if isinstance(block, str) else tuple(item.decode() for item in items)
        self._read = data, texts
        return texts, end


_DIMS = struct.Struct("<BB")
_CODES: dict[int, tuple[np.dtype, bytes]] = {}
"""id of a dtype → it and its code (:attr:`numpy.dtype.str`, ASCII), for those written so far."""
_DTYPES: dict[bytes, np.dtype] = {}
"""The dtypes read so far, by their code."""
_SHAPES: dict[int, struct.Struct] = {}
"""The shapes of arrays of so many dimensions."""


def _shape(ndim: int) -> struct.Struct:
    layout = _SHAPES.get(ndim)
    if layout is None:
        layout = _SHAPES[ndim] = struct.Struct(f"<{ndim}Q")
    return layout


class Array(Codec):
    """A numpy array: its dtype (:attr:`numpy.dtype.str`, ASCII, a byte of length first), its dimensions (a byte),
    its shape (uint64 each), then its items in C order. Read back as a view into the message's buffer (read-only
    when that is bytes). ``dtype`` and ``ndim``, when given, are what the array must have (ValueError on writing or
    reading another). Arrays of objects are refused."""

    def __init__(self, dtype: Any = None, ndim: int | None = None):
        self.dtype = None if dtype is None else np.dtype(dtype)
        self.ndim = ndim

    def write(self, value: np.ndarray, out: list) -> None:
        if not value.flags.c_contiguous:
            value = np.ascontiguousarray(value)
        dtype, shape = value.dtype, value.shape
        known = _CODES.get(id(dtype))
        if known is None or known[0] is not dtype:
            if dtype.hasobject:
                raise ValueError(f"an array of {dtype} (objects) is not sent")
            known = _CODES[id(dtype)] = dtype, dtype.str.encode()
        if self.dtype is not None or self.ndim is not None:
            self._check(dtype, len(shape))
        code = known[1]
        out.append(_DIMS.pack(len(code), len(shape)) + code + _shape(len(shape)).pack(*shape))
        out.append(value)

    def read(self, buf: memoryview, at: int) -> tuple[np.ndarray, int]:
        n, ndim = _DIMS.unpack_from(buf, at)
        at += 2
        code = bytes(buf[at : at + n])
        dtype = _DTYPES.get(code)
        if dtype is None:
            dtype = np.dtype(code.decode())
            if dtype.hasobject:
                raise ValueError(f"an array of {dtype} (objects) is not sent")
            _DTYPES[code] = dtype
        layout = _shape(ndim)
        shape = layout.unpack_from(buf, at + n)
        at += n + layout.size
        if self.dtype is not None or self.ndim is not None:
            self._check(dtype, ndim)
        count = math.prod(shape)
        size = count * dtype.itemsize
        if at + size > len(buf):
            raise ValueError(f"an array of {size} bytes beyond the message's end")
        return np.frombuffer(buf, dtype, count, at).reshape(shape), at + size

    def _check(self, dtype: np.dtype, ndim: int) -> None:
        if self.dtype is not None and dtype != self.dtype:
            raise ValueError(f"an array of {dtype}, not {self.dtype}")
        if self.ndim is not None and ndim != self.ndim:
            raise ValueError(f"an array of {ndim} dimensions, not {self.ndim}")


INT = Scalar("q")
"""An int64."""
UINT = Scalar("Q")
"""A uint64 (a bit mask, say)."""
FLOAT = Scalar("d")
"""A float64."""
BOOL = Scalar("?")
BYTES = Bytes()
TEXT = Text()
PICKLED = Pickled()
TEXTS = Texts()
ARRAY = Array()
"""A numpy array of any dtype and shape (but of objects)."""

ANNOTATED: dict[str, Codec] = {
    "int": INT,
    "float": FLOAT,
    "bool": BOOL,
    "str": TEXT,
    "bytes": BYTES,
    "int | None": Maybe(INT),
    "float | None": Maybe(FLOAT),
    "str | None": Maybe(TEXT),
    "tuple[str, ...]": TEXTS,
}
"""The codec of a field annotated so (as written, when the annotations are strings)."""


def field(codec: Codec, **kwargs: Any) -> Any:
    """A dataclass field written by ``codec`` (``kwargs``: those of :func:`dataclasses.field`)."""
    return dataclasses.field(metadata={"link": codec}, **kwargs)


class Record(Codec):
    """A dataclass's fields in their order, each by its codec (``codecs``, by field name, then as for a message:
    :func:`field`, :data:`ANNOTATED`); read back as a new instance. TypeError for a field without a codec, or one
    that its ``__init__`` does not take."""

    def __init__(self, cls: type, **codecs: Codec):
        if not dataclasses.is_dataclass(cls):
            raise TypeError(f"{cls.__name__} is not a dataclass")
        self.cls = cls
        self.fields: list[tuple[str, Codec]] = []
        for f in dataclasses.fields(cls):
            if not f.init:
                raise TypeError(f"{cls.__name__}.{f.name} is not an argument of its __init__")
            t = f.type
            annotation = t if isinstance(t, str) else t.__name__ if isinstance(t, type) else str(t)
            codec = codecs.pop(f.name, None) or f.metadata.get("link") or ANNOTATED.get(annotation)
            if codec is None:
                raise TypeError(
                    f"{cls.__name__}.{f.name}: no codec for {annotation!r} (give it one: mocapd.daemon.core.link.field)"
                )
            self.fields.append((f.name, codec))
        if codecs:
            raise TypeError(f"{cls.__name__} has no field {', '.join(codecs)}")
        self._steps: list[tuple[Callable[[Any], Any], Codec | struct.Struct]] = []
        """The fields in turn: each run of :class:`Scalar` fields as one struct (its values, a tuple, taken at
        once), each other field by its codec."""
        run: list[tuple[str, Scalar]] = []
        for name, codec in [*self.fields, ("", None)]:
            if isinstance(codec, Scalar):
                run.append((name, codec))
                continue
            if run:
                names = [n for n, _ in run]
                layout = struct.Struct("<" + "".join(c.struct.format[1:] for _, c in run))
                self._steps.append((operator.attrgetter(*names) if len(names) > 1 else _one(names[0]), layout))
                run = []
            if codec is not None:
                self._steps.append((operator.attrgetter(name), codec))

    def write(self, value: Any, out: list) -> None:
        for get, step in self._steps:
            if isinstance(step, struct.Struct):
                out.append(step.pack(*get(value)))
            else:
                step.write(get(value), out)

    def read(self, buf: memoryview, at: int) -> tuple[Any, int]:
        values: list = []
        for _, step in self._steps:
            if isinstance(step, struct.Struct):
                values += step.unpack_from(buf, at)
                at += step.size
            else:
                value, at = step.read(buf, at)
                values.append(value)
        return self.cls(*values), at


def _one(name: str) -> Callable[[Any], tuple]:
    """The value of attribute ``name``, in a tuple of one."""
    get = operator.attrgetter(name)
    return lambda value: (get(value),)


@dataclasses.dataclass(frozen=True)
class Ready:
    """A worker is set up and serving (:func:`~.worker.set_up`)."""


@dataclasses.dataclass(frozen=True)
class Refused:
    """A worker could not set up: one of mocapd's errors (``error``, raised again by the parent), or the text of
    another (``reason``, ``error`` None)."""

    reason: str
    error: MocapError | None = field(Maybe(PICKLED), default=None)


@dataclasses.dataclass(frozen=True)
class Stop:
    """A worker is to stop (:func:`~.worker.stop`)."""


class Protocol:
    """The messages of one kind of link: ``name`` (for errors: ``"the processing link"``), a 4-byte ``tag`` that
    its messages begin with, and its ``version``, which both ends must share: raise it whenever a message of it
    changes. Holds :class:`Ready`, :class:`Refused` and :class:`Stop` from the start."""

    def __init__(self, name: str, tag: bytes, version: int):
        if len(tag) != 4:
            raise ValueError(f"{name}: a protocol's tag is 4 bytes, not {tag!r}")
        self.name, self.tag, self.version = name, tag, version
        self._types: dict[int, Record] = {}
        self._ids: dict[type, tuple[bytes, Record]] = {}
        for type_id, cls in enumerate((Ready, Refused, Stop), 1):
            self._register(type_id, cls)

    def message(self, type_id: int, **codecs: Codec) -> Callable[[type[M]], type[M]]:
        """The decorator registering a frozen dataclass as the message of ``type_id`` (at least
        :data:`FIRST_TYPE`, and one no other message has), its fields written by ``codecs`` (by name) or as
        :class:`Record` says."""

        def register(cls: type[M]) -> type[M]:
            if type_id < FIRST_TYPE:
                raise ValueError(f"{self.name}: type ids below {FIRST_TYPE} are the link's own, not {type_id}")
            self._register(type_id, cls, **codecs)
            return cls

        return register

    def _register(self, type_id: int, cls: type, **codecs: Codec) -> None:
        if not (dataclasses.is_dataclass(cls) and cls.__dataclass_params__.frozen):
            raise TypeError(f"{self.name}: a message is a frozen dataclass, not {cls.__name__}")
        if type_id in self._types:
            raise ValueError(f"{self.name}: type id {type_id} is {self._types[type_id].cls.__name__}'s already")
        if cls in self._ids:
            raise ValueError(f"{self.name}: {cls.__name__} is registered already")
        record = Record(cls, **codecs)
        self._types[type_id] = record
        self._ids[cls] = HEADER.pack(self.tag, self.version, type_id), record

    @property
    def types(self) -> dict[int, type]:
        """Type id → message class, every one this protocol has."""
        return {type_id: record.cls for type_id, record in self._types.items()}

    def encode(self, message: Any) -> bytes:
        """The bytes of ``message``, a message of this protocol (TypeError otherwise; ValueError, struct.error or
        OverflowError for a value its codec cannot write)."""
        try:
            header, record = self._ids[type(message)]
        except KeyError:
            raise TypeError(f"{self.name}: {type(message).__name__} is not one of its messages") from None
        out = [header]
        record.write(message, out)
        return b"".join(out)

    def decode(self, data: bytes | bytearray | memoryview) -> Any:
        """The message of ``data``, checked: LinkError (VersionMismatch) for bytes that are not a message of this
        protocol's version, whole. Its arrays are views into ``data``."""
        buf = memoryview(data)
        if len(buf) < HEADER.size:
            raise LinkError(f"{self.name}: a message of {len(buf)} bytes, shorter than its header ({HEADER.size})")
        tag, version, type_id = HEADER.unpack_from(buf)
        if tag != self.tag:
            raise LinkError(f"{self.name}: not one of its messages (they begin {self.tag!r}, this one {tag!r})")
        if version != self.version:
            raise VersionMismatch(
                f"{self.name}: a message of version {version} of the protocol, and this end speaks version "
                f"{self.version} (both ends must run the same mocapd)"
            )
        record = self._types.get(type_id)
        if record is None:
            raise LinkError(f"{self.name}: no message of type {type_id} in version {self.version}")
        try:
            message, end = record.read(buf, HEADER.size)
        except Exception as e:
            raise LinkError(
                f"{self.name}: a {record.cls.__name__} of {len(buf)} bytes that does not read ({type(e).__name__}: {e})"
            ) from e
        if end != len(buf):
            raise LinkError(f"{self.name}: a {record.cls.__name__} with {len(buf) - end} bytes beyond its fields")
        return message


class Link:
    """The messages of ``protocol`` on ``connection`` (:meth:`~multiprocessing.connection.Connection.send_bytes`,
    :meth:`~multiprocessing.connection.Connection.recv_bytes`). A link that has closed or broken raises as the
    connection does (EOFError, OSError); a message that is not of the protocol is the LinkError of
    :meth:`Protocol.decode`, and the next one is read as usual."""

    def __init__(self, connection: Connection, protocol: Protocol):
        self.connection, self.protocol = connection, protocol

    def send(self, message: Any) -> None:
        self.connection.send_bytes(self.protocol.encode(message))

    def send_bytes(self, data: bytes) -> None:
        """Send a message encoded already (:meth:`Protocol.encode`)."""
        self.connection.send_bytes(data)

    def recv(self) -> Any:
        """The next message (waiting for it); its arrays are read-only views into its bytes."""
        return self.protocol.decode(self.connection.recv_bytes())

    def poll(self, timeout: float | None = 0.0) -> bool:
        return self.connection.poll(timeout)

    def fileno(self) -> int:
        return self.connection.fileno()

    def close(self) -> None:
        self.connection.close()
