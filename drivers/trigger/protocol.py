"""The trigger board's serial protocol: one module that encodes and decodes every line, shared by the host
driver (:mod:`mocapd.drivers.trigger.board`) and the board emulator (:mod:`mocapd.sim.trigger_emulator`).

``docs/trigger-protocol.md`` is the authoritative specification; :data:`PROTOCOL_VERSION` is held equal to the
version it states by a test. In short: 115200 baud 8N1; each line is ``<payload>*<crc>\\n`` where the payload is
space-separated ASCII fields, numbers in lowercase hexadecimal, and ``<crc>`` is the CRC-16/CCITT-FALSE of the
payload in four hex digits. A line that fails its CRC or its grammar is garbled: it is counted and dropped, never
acted upon.
"""

from __future__ import annotations

import binascii
import enum
import re
from dataclasses import dataclass
from typing import ClassVar

from mocapd.daemon.core.errors import ProtocolError

PROTOCOL_VERSION = 1
BAUD_RATE = 115200
MAX_LINE_BYTES = 96
"""Longest line, newline included, that the host accepts; longer ones are garbled."""
COMMAND_MAX_BYTES = 48
"""Longest command line, without its newline, that the board accepts (else ``E 6 -``)."""

# Limits of the board's commands (the firmware's config.h holds the same values).
RATE_MIN_MHZ = 1_000
RATE_MAX_MHZ = 2_000_000
WIDTH_MIN_US = 10
GAP_MIN_US = 50
"""Low time a pulse must leave before the next one, in microseconds."""
BATCH_MAX = 32
HEARTBEAT_MIN_MS = 50
HEARTBEAT_MAX_MS = 10_000
INPUT_COUNT = 4
DEFAULT_RATE_MHZ = 100_000
DEFAULT_WIDTH_US = 500
DEFAULT_HEARTBEAT_MS = 250

COMMAND_ARGUMENTS = {
    "HELLO": 0,
    "CONFIG": 2,  # rate_mhz, width_us
    "INPUTS": 2,  # enabled mask, active-low mask
    "BATCH": 1,  # pulses per report line, at least
    "HB": 1,  # heartbeat interval, ms
    "ARM": 0,
    "START": 1,  # pulse count, 0 = until STOP
    "STOP": 0,
}
"""Every command the board accepts, with its number of hexadecimal arguments."""


class ErrorCode(enum.IntEnum):
    """Codes of the board's ``E`` line."""

    CRC = 1
    """The command line failed its CRC or its framing."""
    UNKNOWN = 2
    """No such command."""
    SYNTAX = 3
    """Wrong number of fields, or a field is not hexadecimal."""
    RANGE = 4
    """A value is out of range."""
    STATE = 5
    """Not allowed in the board's current state."""
    TOO_LONG = 6
    """The command line overflowed the board's receive buffer."""


class BoardState(enum.Enum):
    """The board's state, as its heartbeat reports it."""

    IDLE = "I"
    ARMED = "A"
    RUNNING = "R"


_HEX = re.compile(rb"[0-9a-f]{1,16}")
_MASKS = re.compile(rb"[0-9a-f]+")
_WORD = re.compile(rb"[!-)+-~]{1,32}")  # printable, no space, no '*'
_LINE = re.compile(rb"([ -)+-~]{1,%d})\*([0-9a-f]{4})" % (MAX_LINE_BYTES - 6))


def crc16(payload: bytes) -> int:
    """CRC-16/CCITT-FALSE (polynomial 0x1021, initial 0xFFFF, no reflection): ``crc16(b"123456789") == 0x29B1``."""
    return binascii.crc_hqx(payload, 0xFFFF)


def _field(value: int | str) -> str:
    if isinstance(value, int):
        if value < 0:
            raise ValueError(f"protocol numbers are unsigned, not {value}")
        return format(value, "x")
    return value


def encode_line(*fields: int | str) -> bytes:
    """One line from its fields: ints in hexadecimal, strings as they are; with its CRC and newline."""
    payload = " ".join(_field(f) for f in fields).encode("ascii")
    if len(payload) + 6 > MAX_LINE_BYTES:
        raise ValueError(f"line too long for the protocol ({len(payload) + 6} > {MAX_LINE_BYTES} bytes)")
    return b"%s*%04x\n" % (payload, crc16(payload))


def open_line(line: bytes) -> list[bytes]:
    """The fields of one received line (without its newline; a trailing ``\\r`` is ignored), after checking its
    framing and CRC. Raises :class:`ProtocolError` for a garbled line."""
    line = line.removesuffix(b"\r")
    match = _LINE.fullmatch(line)
    if match is None:
        raise ProtocolError(f"garbled line (framing): {line[:MAX_LINE_BYTES]!r}")
    payload, crc = match.groups()
    if crc16(payload) != int(crc, 16):
        raise ProtocolError(f"garbled line (CRC): {line!r}")
    fields = payload.split(b" ")
    if b"" in fields:
        raise ProtocolError(f"garbled line (empty field): {line!r}")
    return fields


def parse_hex(field: bytes) -> int:
    """An unsigned hexadecimal field (1 to 16 lowercase digits)."""
    if _HEX.fullmatch(field) is None:
        raise ProtocolError(f"not a hexadecimal field: {field!r}")
    return int(field, 16)


def _word(field: bytes) -> str:
    if _WORD.fullmatch(field) is None:
        raise ProtocolError(f"not a word field: {field!r}")
    return field.decode("ascii")


def _expect(fields: list[bytes], count: int, kind: str) -> None:
    if len(fields) != count:
        raise ProtocolError(f"{kind} line with {len(fields)} fields, expected {count}")


# --- board → host -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Version:
    """``V <protocol> <firmware> <inputs>``: the answer to ``HELLO``, also sent by the board at reset."""

    TYPE: ClassVar[str] = "V"
    protocol: int
    firmware: str
    inputs: int

    def encode(self) -> bytes:
        return encode_line(self.TYPE, self.protocol, self.firmware, self.inputs)

    @classmethod
    def decode(cls, fields: list[bytes]) -> Version:
        _expect(fields, 3, cls.TYPE)
        return cls(parse_hex(fields[0]), _word(fields[1]), parse_hex(fields[2]))


@dataclass(frozen=True)
class Ack:
    """``K <command> [<value>...]``: a command was carried out; the values are the command's results."""

    TYPE: ClassVar[str] = "K"
    command: str
    values: tuple[int, ...] = ()

    def encode(self) -> bytes:
        return encode_line(self.TYPE, self.command, *self.values)

    @classmethod
    def decode(cls, fields: list[bytes]) -> Ack:
        if not fields:
            raise ProtocolError("K line without a command")
        return cls(_word(fields[0]), tuple(parse_hex(f) for f in fields[1:]))


@dataclass(frozen=True)
class Refusal:
    """``E <code> <command>``: a command was refused (``-`` when its name could not be read)."""

    TYPE: ClassVar[str] = "E"
    code: int
    command: str

    def encode(self) -> bytes:
        return encode_line(self.TYPE, self.code, self.command)

    @classmethod
    def decode(cls, fields: list[bytes]) -> Refusal:
        _expect(fields, 2, cls.TYPE)
        return cls(parse_hex(fields[0]), _word(fields[1]))

    @property
    def reason(self) -> str:
        try:
            return ErrorCode(self.code).name
        except ValueError:
            return f"code {self.code}"


@dataclass(frozen=True)
class PulseReport:
    """``P <index> <t_board_us> <exposed>``: one pulse, at its rising edge on the board clock, with the mask of
    enabled exposure inputs that saw an exposure begin within one period after it."""

    TYPE: ClassVar[str] = "P"
    index: int
    t_board_us: int
    exposed: int

    def encode(self) -> bytes:
        return encode_line(self.TYPE, self.index, self.t_board_us, self.exposed)

    @classmethod
    def decode(cls, fields: list[bytes]) -> PulseReport:
        _expect(fields, 3, cls.TYPE)
        exposed = parse_hex(fields[2])
        if exposed >> INPUT_COUNT:
            raise ProtocolError(f"P line with exposure mask {exposed:#x}")
        return cls(parse_hex(fields[0]), parse_hex(fields[1]), exposed)


@dataclass(frozen=True)
class PulseBatch:
    """``B <first index> <t_board_us of the first> <count> <masks>``: consecutive pulses, exactly one period
    apart, with one hexadecimal digit of exposure mask per pulse."""

    TYPE: ClassVar[str] = "B"
    first_index: int
    t_first_us: int
    exposed: tuple[int, ...]

    def encode(self) -> bytes:
        masks = "".join(format(m, "x") for m in self.exposed)
        return encode_line(self.TYPE, self.first_index, self.t_first_us, len(self.exposed), masks)

    @classmethod
    def decode(cls, fields: list[bytes]) -> PulseBatch:
        _expect(fields, 4, cls.TYPE)
        count = parse_hex(fields[2])
        masks = fields[3]
        if not 2 <= count <= BATCH_MAX or len(masks) != count or _MASKS.fullmatch(masks) is None:
            raise ProtocolError(f"B line with count {count} and masks {masks!r}")
        return cls(parse_hex(fields[0]), parse_hex(fields[1]), tuple(int(chr(c), 16) for c in masks))


@dataclass(frozen=True)
class Heartbeat:
    """``H <t_board_us> <state> <fired> <dropped>``: the board clock now, its state, the pulses fired in the
    current run and the pulse records it had to drop (its queue was full)."""

    TYPE: ClassVar[str] = "H"
    t_board_us: int
    state: BoardState
    fired: int
    dropped: int

    def encode(self) -> bytes:
        return encode_line(self.TYPE, self.t_board_us, self.state.value, self.fired, self.dropped)

    @classmethod
    def decode(cls, fields: list[bytes]) -> Heartbeat:
        _expect(fields, 4, cls.TYPE)
        try:
            state = BoardState(fields[1].decode("ascii"))
        except ValueError as e:
            raise ProtocolError(f"H line with state {fields[1]!r}") from e
        return cls(parse_hex(fields[0]), state, parse_hex(fields[2]), parse_hex(fields[3]))


@dataclass(frozen=True)
class RunEnded:
    """``D <fired> <dropped>``: the run is over (its count reached, or STOP) and every report has been sent."""

    TYPE: ClassVar[str] = "D"
    fired: int
    dropped: int

    def encode(self) -> bytes:
        return encode_line(self.TYPE, self.fired, self.dropped)

    @classmethod
    def decode(cls, fields: list[bytes]) -> RunEnded:
        _expect(fields, 2, cls.TYPE)
        return cls(parse_hex(fields[0]), parse_hex(fields[1]))


BoardMessage = Version | Ack | Refusal | PulseReport | PulseBatch | Heartbeat | RunEnded
_BOARD_MESSAGES: dict[bytes, type[BoardMessage]] = {
    cls.TYPE.encode(): cls for cls in (Version, Ack, Refusal, PulseReport, PulseBatch, Heartbeat, RunEnded)
}


def decode_board_line(line: bytes) -> BoardMessage:
    """A line from the board (without its newline) as a message. Raises :class:`ProtocolError` when garbled."""
    fields = open_line(line)
    cls = _BOARD_MESSAGES.get(fields[0])
    if cls is None:
        raise ProtocolError(f"unknown board line type {fields[0]!r}")
    return cls.decode(fields[1:])


# --- host → board -------------------------------------------------------------------------------------------


def encode_command(name: str, *args: int) -> bytes:
    """A command line for the board, e.g. ``encode_command("CONFIG", 200_000, 1000)``."""
    expected = COMMAND_ARGUMENTS.get(name)
    if expected is None:
        raise ValueError(f"unknown trigger board command {name!r}")
    if len(args) != expected:
        raise ValueError(f"{name} takes {expected} arguments, not {len(args)}")
    return encode_line(name, *args)


class CommandRefused(ProtocolError):
    """A command line the board cannot carry out; ``code`` is the :class:`ErrorCode` it answers with and
    ``command`` the command's name, or ``-``."""

    def __init__(self, code: ErrorCode, command: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.command = command


@dataclass(frozen=True)
class Command:
    name: str
    args: tuple[int, ...]


def decode_command(line: bytes) -> Command:
    """A received command line (without its newline), checked as the firmware checks it. Raises
    :class:`CommandRefused` with the code the board answers."""
    line = line.replace(b"\r", b"")  # the firmware skips carriage returns
    if len(line) > COMMAND_MAX_BYTES:
        raise CommandRefused(ErrorCode.TOO_LONG, "-", f"command line of {len(line)} bytes")
    try:
        fields = open_line(line)
    except ProtocolError as e:
        raise CommandRefused(ErrorCode.CRC, "-", str(e)) from e
    try:
        name = _word(fields[0])
    except ProtocolError as e:
        raise CommandRefused(ErrorCode.SYNTAX, "-", str(e)) from e
    expected = COMMAND_ARGUMENTS.get(name)
    if expected is None:
        raise CommandRefused(ErrorCode.UNKNOWN, name, f"unknown command {name!r}")
    if len(fields) - 1 != expected:
        raise CommandRefused(ErrorCode.SYNTAX, name, f"{name} takes {expected} arguments")
    try:
        args = tuple(parse_hex(f) for f in fields[1:])
    except ProtocolError as e:
        raise CommandRefused(ErrorCode.SYNTAX, name, str(e)) from e
    if any(a >= 1 << 32 for a in args):  # the firmware parses at most eight digits
        raise CommandRefused(ErrorCode.SYNTAX, name, f"{name} argument wider than 32 bits")
    return Command(name, args)


class LineFramer:
    """Cuts a byte stream into lines. A line longer than :data:`MAX_LINE_BYTES` is cut there (the rest, up to its
    newline, is dropped), so it fails its CRC and counts as garbled instead of growing without bound."""

    def __init__(self) -> None:
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        """Complete lines (without their newline) found in the bytes received so far."""
        lines = []
        start = 0
        while (end := data.find(b"\n", start)) >= 0:
            self._append(data[start:end])
            lines.append(bytes(self._buffer))
            self._buffer.clear()
            start = end + 1
        self._append(data[start:])
        return lines

    def _append(self, chunk: bytes) -> None:
        # Keeping MAX_LINE_BYTES bytes (one more than any valid line without its newline) marks the cut line.
        self._buffer += chunk[: MAX_LINE_BYTES - len(self._buffer)]
