"""The trigger board protocol codec (mocapd.drivers.trigger.protocol) against its spec and the firmware's constants."""

import re
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from mocapd.daemon.core.errors import ProtocolError
from mocapd.drivers.trigger import protocol as proto
from mocapd.drivers.trigger.protocol import ErrorCode
from mocapd.sim.trigger_emulator import timer_settings

ROOT = Path(__file__).resolve().parents[2]
SPEC = ROOT / "docs" / "trigger-protocol.md"
CONFIG_H = ROOT / "drivers" / "trigger" / "firmware" / "config.h"

u32 = st.integers(0, 2**32 - 1)
u64 = st.integers(0, 2**64 - 1)
mask = st.integers(0, 15)
word = st.text(st.characters(min_codepoint=0x21, max_codepoint=0x7E, exclude_characters="*"), min_size=1, max_size=24)
messages = st.one_of(
    st.builds(proto.Version, st.integers(0, 255), word, st.integers(0, 15)),
    st.builds(proto.Ack, st.sampled_from(sorted(proto.COMMAND_ARGUMENTS)), st.lists(u32, max_size=2).map(tuple)),
    st.builds(proto.Refusal, st.sampled_from(list(ErrorCode)).map(int), st.sampled_from(["-", "CONFIG", "START"])),
    st.builds(proto.PulseReport, u32, u64, mask),
    st.builds(proto.PulseBatch, u32, st.integers(0, 2**60), st.lists(mask, min_size=2, max_size=32).map(tuple)),
    st.builds(proto.Heartbeat, u64, st.sampled_from(list(proto.BoardState)), u32, u32),
    st.builds(proto.RunEnded, u32, u32),
)


def test_spec_states_the_codes_protocol_version():
    stated = re.search(r"^Protocol version: \*\*(\d+)\*\*$", SPEC.read_text(), re.MULTILINE)
    assert stated is not None, f"{SPEC} does not state its protocol version"
    assert int(stated.group(1)) == proto.PROTOCOL_VERSION


def test_firmware_constants_are_the_protocols():
    defines = dict(re.findall(r"^#define (\w+) (\S+)", CONFIG_H.read_text(), re.MULTILINE))

    def number(name: str) -> int:
        return int(defines[name].rstrip("UL").rstrip("u"))

    assert number("PROTOCOL_VERSION") == proto.PROTOCOL_VERSION
    assert number("UART_BAUD") == proto.BAUD_RATE
    assert number("INPUT_COUNT") == proto.INPUT_COUNT
    for name in (
        "RATE_MIN_MHZ",
        "RATE_MAX_MHZ",
        "WIDTH_MIN_US",
        "GAP_MIN_US",
        "HEARTBEAT_MIN_MS",
        "HEARTBEAT_MAX_MS",
        "BATCH_MAX",
        "DEFAULT_RATE_MHZ",
        "DEFAULT_WIDTH_US",
        "DEFAULT_HEARTBEAT_MS",
    ):
        assert number(name) == getattr(proto, name), name


def test_every_example_line_of_the_spec_is_valid():
    examples = re.findall(r"[A-Z][A-Z0-9 a-z/.\-]*\*[0-9a-f]{4}", SPEC.read_text())
    assert len(examples) >= 15
    for line in examples:
        proto.open_line(line.encode())


def test_crc_is_ccitt_false():
    assert proto.crc16(b"123456789") == 0x29B1


def test_encoding_matches_the_firmwares_bytes():
    # Lines captured from the firmware running in simavr.
    assert proto.Version(1, "mocapd-trigger/0.1.0", 4).encode() == b"V 1 mocapd-trigger/0.1.0 4*1bb5\n"
    assert proto.Ack("CONFIG", (5000, 1000)).encode() == b"K CONFIG 1388 3e8*8d97\n"
    assert proto.PulseReport(0, 0x270E0, 0).encode() == b"P 0 270e0 0*b14a\n"
    assert proto.RunEnded(3, 0).encode() == b"D 3 0*126c\n"


@given(messages)
def test_every_message_round_trips(message):
    line = message.encode()
    assert line.endswith(b"\n") and len(line) <= proto.MAX_LINE_BYTES
    assert proto.decode_board_line(line[:-1]) == message


@given(messages, st.data())
def test_any_changed_byte_is_detected(message, data):
    line = bytearray(message.encode()[:-1])
    position = data.draw(st.integers(0, len(line) - 1))
    line[position] = data.draw(st.integers(0, 255).filter(lambda b: b not in (line[position], 0x0A)))
    with pytest.raises(ProtocolError):
        proto.decode_board_line(bytes(line))


@given(messages, st.data())
def test_a_truncated_line_is_detected(message, data):
    line = message.encode()[:-1]
    with pytest.raises(ProtocolError):
        proto.decode_board_line(line[: data.draw(st.integers(0, len(line) - 1))])


@pytest.mark.parametrize(
    "line",
    [
        b"P 1 2*0000",  # wrong CRC
        b"",  # empty
        b"*49d6",  # no payload
        proto.encode_line("P", 1, 2)[:-1],  # a field missing
        proto.encode_line("P", 1, 2, 3, 4)[:-1],  # a field too many
        proto.encode_line("P", 1, 2, 16)[:-1],  # exposure mask wider than the inputs
        proto.encode_line("P", "1G", 2, 3)[:-1],  # not hexadecimal
        proto.encode_line("P", "A", 2, 3)[:-1],  # uppercase hex
        proto.encode_line("Q", 1)[:-1],  # unknown type
        proto.encode_line("H", 1, "X", 0, 0)[:-1],  # unknown state
        proto.encode_line("B", 1, 2, 1, "3")[:-1],  # a batch of one
        proto.encode_line("B", 1, 2, 3, "12")[:-1],  # masks do not match the count
        proto.encode_line("P", "1" * 17, 2, 3)[:-1],  # more than 64 bits
        b"P  1 2 3*" + b"%04x" % proto.crc16(b"P  1 2 3"),  # empty field
    ],
)
def test_malformed_lines_are_garbled(line):
    with pytest.raises(ProtocolError):
        proto.decode_board_line(line)


def test_a_trailing_carriage_return_is_ignored():
    assert proto.decode_board_line(b"D 3 0*126c\r") == proto.RunEnded(3, 0)


def test_framer_cuts_lines_across_chunks_and_bounds_long_ones():
    framer = proto.LineFramer()
    assert framer.feed(b"D 3 0*1") == []
    assert framer.feed(b"26c\nD 3") == [b"D 3 0*126c"]
    assert framer.feed(b" 0*126c\n" + b"x" * 1000) == [b"D 3 0*126c"]
    [cut] = framer.feed(b"y" * 1000 + b"\nD 3 0*126c\n")[:1]
    assert len(cut) == proto.MAX_LINE_BYTES
    with pytest.raises(ProtocolError):
        proto.decode_board_line(cut)
    assert framer.feed(b"D 3 0*126c\n") == [b"D 3 0*126c"]


@pytest.mark.parametrize(
    ("line", "code", "command"),
    [
        (b"HELLO*0000", ErrorCode.CRC, "-"),
        (proto.encode_line("FIRE")[:-1], ErrorCode.UNKNOWN, "FIRE"),
        (proto.encode_line("START")[:-1], ErrorCode.SYNTAX, "START"),
        (proto.encode_line("START", "zz")[:-1], ErrorCode.SYNTAX, "START"),
        (proto.encode_line("START", 2**32)[:-1], ErrorCode.SYNTAX, "START"),
        (proto.encode_line("HB", "1" * 41)[:-1], ErrorCode.TOO_LONG, "-"),
    ],
)
def test_bad_commands_get_the_firmwares_error_codes(line, code, command):
    with pytest.raises(proto.CommandRefused) as refused:
        proto.decode_command(line)
    assert (refused.value.code, refused.value.command) == (code, command)


def test_commands_encode_and_decode():
    line = proto.encode_command("CONFIG", 200_000, 1000)
    assert line == b"CONFIG 30d40 3e8*d4fe\n"
    assert proto.decode_command(line[:-1]) == proto.Command("CONFIG", (200_000, 1000))
    with pytest.raises(ValueError, match="takes 2 arguments"):
        proto.encode_command("CONFIG", 1)
    with pytest.raises(ValueError, match="unknown"):
        proto.encode_command("FIRE")


@pytest.mark.parametrize(
    ("rate_mhz", "width_us", "expected"),
    [
        (200_000, 1000, (5000, 1000)),  # prescaler 8, 0.5 µs ticks
        (120_000, 500, (8333, 500)),
        (2_000_000, 100, (500, 100)),
        (30_000, 1000, (33332, 1000)),  # prescaler 64: 4 µs ticks
        (7_000, 1001, (142856, 1000)),
        (3_000, 1000, (333328, 1008)),  # prescaler 256: 16 µs ticks
        (1_000, 100_000, (1_000_000, 100_000)),
        (999, 100, None),  # below 1 Hz
        (2_000_001, 10, None),  # above 2 kHz
        (200_000, 9, None),  # narrower than 10 µs
        (200_000, 4951, None),  # leaves less than 50 µs low
    ],
)
def test_timer_rounding(rate_mhz, width_us, expected):
    assert timer_settings(rate_mhz, width_us) == expected
