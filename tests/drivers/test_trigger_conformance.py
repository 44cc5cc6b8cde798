"""One suite, two boards: the emulator (mocapd.sim.trigger_emulator) and the real firmware built with avr-gcc and
run in simavr (mocapd.drivers.trigger.simavr), each behind a real pseudo-terminal, driven through the host driver
or with raw protocol lines. Both must answer alike, byte for byte where the protocol fixes the bytes.

Then the firmware alone, seen from the simulator's cycle-accurate view of its output pins (16 cycles per
microsecond): hardware-exact periods, pulses never cut short, every report delivered up to the maximum rate."""

from __future__ import annotations

import re
import subprocess
import time
from collections.abc import Iterator, Sequence

import pytest
import serial

from mocapd.drivers.trigger import PROTOCOL_VERSION, BoardRefused, TriggerBoard, TriggerSettings, simavr
from mocapd.drivers.trigger import protocol as proto
from mocapd.drivers.trigger.protocol import ErrorCode
from mocapd.drivers.trigger.simavr import CPU_HZ, Edge
from mocapd.sim.trigger_emulator import TriggerEmulator, timer_settings

BACKENDS = ["emulator", "simavr"]
CYCLES_PER_US = CPU_HZ // 1_000_000
# simavr delivers timer events at instruction boundaries: a pin change can be logged up to a few cycles late (an
# instruction takes at most 4 cycles, 5 for a call), never accumulating. The chip itself switches on the tick.
EVENT_SLACK_CYCLES = 5


@pytest.fixture(scope="module")
def firmware(tmp_path_factory: pytest.TempPathFactory) -> simavr.FirmwareBuild:
    missing = simavr.missing_tools()
    if missing:
        pytest.skip(f"cannot build and simulate the firmware, missing: {', '.join(missing)}")
    return simavr.build(tmp_path_factory.mktemp("trigger-firmware"))


def emulated_cameras(emulator: TriggerEmulator, cameras: Sequence[simavr.Camera], misses: set[tuple[int, int]]):
    """Cameras on the emulator's inputs: an exposure edge right after each pulse, as the harness makes them."""
    for j, camera in enumerate(cameras):
        emulator.set_input(j, camera.active_low)  # idle level

    def on_pulse(index: int, t_board_us: int) -> None:
        for j, camera in enumerate(cameras):
            if (j, index) not in misses:
                emulator.set_input(j, not camera.active_low)
                emulator.set_input(j, camera.active_low)

    emulator.add_trigger_listener(on_pulse)


@pytest.fixture(params=BACKENDS)
def make_board(request: pytest.FixtureRequest) -> Iterator:
    """``make_board(cameras=..., misses=...)`` starts a board of the parametrised kind and returns its URL.
    ``misses`` are (camera, pulse index) pairs on which that camera does not expose (first run after power-on)."""
    stops = []

    def make(*, cameras: Sequence[simavr.Camera] = (), misses: Sequence[tuple[int, int]] = ()) -> str:
        if request.param == "emulator":
            emulator = TriggerEmulator(seed=0).start()
            stops.append(emulator.close)
            emulated_cameras(emulator, cameras, set(misses))
            return f"serial://{emulator.port_path}"
        board = simavr.SimulatedBoard(request.getfixturevalue("firmware"), cameras=cameras, misses=misses).start()
        stops.append(board.cleanup)
        stops.append(board.close)
        return board.url

    yield make
    for stop in reversed(stops):
        stop()


class RawPort:
    """The board's terminal without the driver: raw lines in, answers out."""

    def __init__(self, url: str) -> None:
        self.port = serial.Serial(url.removeprefix("serial://"), proto.BAUD_RATE, timeout=2.0)

    def ask(self, line: bytes, *, answer_types: bytes = b"KE") -> bytes:
        """Send one line and return the answer, skipping heartbeats and the boot banner."""
        self.port.write(line)
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            answer = self.port.readline()
            if answer and answer[0] in answer_types:
                return answer
        raise AssertionError(f"no answer to {line!r}")

    def close(self) -> None:
        self.port.close()


def refusal(code: ErrorCode, command: str) -> bytes:
    return proto.Refusal(code, command).encode()


def test_handshake_gives_the_protocol_version(make_board):
    with TriggerBoard(make_board()) as board:
        assert board.version is not None
        assert board.version.protocol == PROTOCOL_VERSION
        assert board.version.firmware.startswith("mocapd-trigger")
        assert board.version.inputs == proto.INPUT_COUNT
        assert board.stats.connected and board.stats.heartbeats >= 1 and board.clock.ready


def test_bad_commands_are_refused_alike_and_change_nothing(make_board):
    port = RawPort(make_board())
    try:
        exchanges = [
            (b"HELLO*0000\n", refusal(ErrorCode.CRC, "-")),
            (proto.encode_line("FIRE"), refusal(ErrorCode.UNKNOWN, "FIRE")),
            (proto.encode_line("CONFIG", 200_000), refusal(ErrorCode.SYNTAX, "CONFIG")),
            (proto.encode_line("CONFIG", "3Z", 1000), refusal(ErrorCode.SYNTAX, "CONFIG")),
            (proto.encode_line("CONFIG", 999, 1000), refusal(ErrorCode.RANGE, "CONFIG")),
            (proto.encode_line("CONFIG", 200_000, 4951), refusal(ErrorCode.RANGE, "CONFIG")),
            (proto.encode_line("BATCH", 0), refusal(ErrorCode.RANGE, "BATCH")),
            (proto.encode_line("BATCH", 33), refusal(ErrorCode.RANGE, "BATCH")),
            (proto.encode_line("HB", 49), refusal(ErrorCode.RANGE, "HB")),
            (proto.encode_line("INPUTS", 16, 0), refusal(ErrorCode.RANGE, "INPUTS")),
            (proto.encode_line("START", 5), refusal(ErrorCode.STATE, "START")),
            (b"HB " + b"1" * 60 + b"*0000\n", refusal(ErrorCode.TOO_LONG, "-")),
            (proto.encode_line("ARM"), proto.Ack("ARM").encode()),
            (proto.encode_line("CONFIG", 200_000, 1000), refusal(ErrorCode.STATE, "CONFIG")),
            (proto.encode_line("INPUTS", 1, 0), refusal(ErrorCode.STATE, "INPUTS")),
            (proto.encode_line("STOP"), "STOP"),
            (proto.encode_line("CONFIG", 200_000, 1000), proto.Ack("CONFIG", (5000, 1000)).encode()),
        ]
        for line, expected in exchanges:
            answer = port.ask(line)
            if expected == "STOP":  # K STOP <board time>
                stop = proto.decode_board_line(answer[:-1])
                assert isinstance(stop, proto.Ack) and stop.command == "STOP" and len(stop.values) == 1
            else:
                assert answer == expected, line
        # A run stopped at once, twice: the second STOP is harmless.
        assert port.ask(proto.encode_command("ARM")) == proto.Ack("ARM").encode()
        assert port.ask(proto.encode_command("START", 0)) == proto.Ack("START", (0,)).encode()
        for _ in range(2):
            assert port.ask(proto.encode_command("STOP")).startswith(b"K STOP ")
        answer = proto.decode_board_line(port.ask(proto.encode_command("HELLO"), answer_types=b"V")[:-1])
        assert isinstance(answer, proto.Version) and answer.protocol == PROTOCOL_VERSION
    finally:
        port.close()


def test_config_is_rounded_like_timer1(make_board):
    with TriggerBoard(make_board()) as board:
        for rate_hz, width_us in [(200, 1000), (120, 500), (2000, 100), (7, 1001), (3, 1000)]:
            board.configure(rate_hz=rate_hz, width_us=width_us)
            assert (board.period_us, board.width_us) == timer_settings(rate_hz * 1000, width_us)
        board.configure(rate_hz=120, width_us=500)
        assert (board.period_us, board.width_us) == (8333, 500)


def test_a_run_at_200_hz_is_exact_and_loses_no_report(make_board, record_property):
    settings = TriggerSettings(rate_hz=200, width_us=1000, heartbeat_ms=50)
    with TriggerBoard(make_board(), settings) as board, board.subscribe() as stream:
        heartbeats_before = board.stats.heartbeats
        board.arm()
        board.start(200)
        summary = board.wait_run_end(timeout_s=10.0)
        pulses = stream.drain()
        stats = board.stats
    assert (summary.fired, summary.lost_reports) == (200, 0)
    assert [p.index for p in pulses] == list(range(200))
    assert all(p.reported and p.run == 1 and p.exposed == 0 for p in pulses)
    periods_us = [b.t_board_us - a.t_board_us for a, b in zip(pulses, pulses[1:])]
    period_error_us = max(abs(p - 5000) for p in periods_us)
    record_property("period_error_us", period_error_us)
    assert period_error_us <= 1
    assert (stats.garbled, stats.lost_reports, stats.board_dropped, stats.out_of_order) == (0, 0, 0, 0)
    assert stats.heartbeats - heartbeats_before >= 10  # 1 s at 50 ms


def test_stop_ends_an_unlimited_run_and_a_new_run_starts_at_zero(make_board):
    settings = TriggerSettings(rate_hz=200, width_us=1000)
    with TriggerBoard(make_board(), settings) as board, board.subscribe() as stream:
        board.arm()
        board.start()
        first = [stream.get(timeout_s=5.0) for _ in range(20)]
        summary = board.stop(timeout_s=5.0)
        pulses = first + stream.drain()
        assert summary is not None and summary.run == 1 and summary.lost_reports == 0
        assert [p.index for p in pulses] == list(range(summary.fired))
        # At most one more pulse after STOP took effect, and the one under way is finished.
        assert summary.t_stop_us is not None
        assert summary.t_stop_us - 1000 < pulses[-1].t_board_us <= summary.t_stop_us + 5000 - 1000
        assert board.stop(timeout_s=1.0) is None  # nothing to stop
        board.arm()
        board.start(5)
        assert board.wait_run_end(timeout_s=5.0).fired == 5
        assert [(p.run, p.index) for p in stream.drain()] == [(2, k) for k in range(5)]


def test_a_new_driver_takes_over_a_board_left_running(make_board):
    url = make_board()
    with TriggerBoard(url, TriggerSettings(rate_hz=200, width_us=1000)) as board, board.subscribe() as stream:
        board.arm()
        board.start()
        stream.get(timeout_s=5.0)
    # The driver is gone, the board still pulses: the next one stops that run before sending its settings.
    with TriggerBoard(url, TriggerSettings(rate_hz=400, width_us=500)) as board, board.subscribe() as stream:
        assert board.period_us == 2500
        board.arm()
        board.start(3)
        assert board.wait_run_end(timeout_s=5.0).fired == 3
        assert [p.index for p in stream.drain()] == [0, 1, 2]


def test_settings_are_refused_while_running(make_board):
    with TriggerBoard(make_board(), TriggerSettings(rate_hz=200, width_us=1000)) as board:
        board.arm()
        board.start()
        with pytest.raises(BoardRefused) as refused:
            board.configure(rate_hz=100)
        assert refused.value.code == ErrorCode.STATE
        assert board.settings.rate_hz == 200
        with pytest.raises(BoardRefused):
            board.arm()
        assert board.stop(timeout_s=5.0) is not None


def test_batched_reports(make_board):
    settings = TriggerSettings(rate_hz=400, width_us=500, batch=8)
    with TriggerBoard(make_board(), settings) as board, board.subscribe() as stream:
        board.arm()
        before = board.stats
        board.start(64)
        board.wait_run_end(timeout_s=5.0)
        after = board.stats
        pulses = stream.drain()
    assert [p.index for p in pulses] == list(range(64)) and all(p.reported for p in pulses)
    assert {b.t_board_us - a.t_board_us for a, b in zip(pulses, pulses[1:])} == {2500}
    report_lines = (after.lines - before.lines) - (after.heartbeats - before.heartbeats) - 2  # K START, D
    assert 8 <= report_lines <= 9  # 64 pulses, 8 a line (one line may take a pulse more, if a heartbeat went first)


def test_exposure_inputs_show_which_camera_missed_which_pulse(make_board):
    cameras = [simavr.Camera(delay_us=20, exposure_us=300), simavr.Camera(50, 400, active_low=True)]
    url = make_board(cameras=cameras, misses=[(1, 3), (0, 7)])
    settings = TriggerSettings(rate_hz=200, width_us=1000, inputs=0b11, active_low=0b10)
    with TriggerBoard(url, settings) as board, board.subscribe() as stream:
        board.arm()
        board.start(10)
        board.wait_run_end(timeout_s=5.0)
        pulses = stream.drain()
        stats = board.stats
    expected = {3: 0b01, 7: 0b10}
    assert [p.exposed for p in pulses] == [expected.get(k, 0b11) for k in range(10)]
    assert stats.missed_exposures == (1, 1, 0, 0)


# --- the firmware alone, in simavr ---


def rising(edges: list[Edge], pin: int) -> list[int]:
    return [e.cycle for e in edges if e.pin == pin and e.level == 1]


def widths(edges: list[Edge], pin: int) -> list[int]:
    mine = [e for e in edges if e.pin == pin]
    assert all(a.level != b.level for a, b in zip(mine, mine[1:])), "an edge without its opposite"
    return [b.cycle - a.cycle for a, b in zip(mine, mine[1:]) if a.level == 1]


def run(firmware: simavr.FirmwareBuild, settings: TriggerSettings, count: int, *, timeout_s: float = 10.0):
    """Run ``count`` pulses; return the pulses, the run summary, the driver's counters and the pin edges."""
    with simavr.SimulatedBoard(firmware, log_edges=True) as sim:
        with TriggerBoard(sim.url, settings) as board, board.subscribe() as stream:
            board.arm()
            board.start(count)
            summary = board.wait_run_end(timeout_s=timeout_s)
            pulses = stream.drain()
            stats = board.stats
        sim.close()
        return pulses, summary, stats, sim.edges()


def test_firmware_fits_an_uno(firmware):
    sizes = subprocess.run(["avr-size", str(firmware.elf)], capture_output=True, text=True, check=True).stdout
    text, data, bss = (int(n) for n in re.findall(r"^\s*(\d+)\s+(\d+)\s+(\d+)", sizes, re.MULTILINE)[0])
    assert text + data <= 32 * 1024 - 512  # flash, less optiboot
    assert data + bss <= 2048 - 512  # RAM, leaving room for the stack
    assert firmware.hex.stat().st_size > 0


def test_200_hz_period_is_cycle_exact_on_both_outputs(firmware, record_property):
    pulses, summary, stats, edges = run(firmware, TriggerSettings(rate_hz=200, width_us=1000), 200)
    assert (summary.fired, summary.lost_reports, stats.lost_reports) == (200, 0, 0)
    d9, d10 = rising(edges, 1), rising(edges, 2)
    assert len(d9) == 200 and d9 == d10  # exactly the pulses reported, both outputs together
    period = 5000 * CYCLES_PER_US
    errors = [abs(b - a - period) for a, b in zip(d9, d9[1:])]
    record_property("pin_period_error_us", max(errors) / CYCLES_PER_US)
    assert max(errors) <= EVENT_SLACK_CYCLES  # well inside 1 µs
    assert abs(d9[-1] - d9[0] - 199 * period) <= EVENT_SLACK_CYCLES  # and nothing accumulates
    assert all(abs(w - 1000 * CYCLES_PER_US) <= EVENT_SLACK_CYCLES for w in widths(edges, 1) + widths(edges, 2))
    # The board's own times are the pins' times, give or take the microsecond they are rounded to.
    offsets = [cycle / CYCLES_PER_US - p.t_board_us for cycle, p in zip(d9, pulses)]
    assert max(offsets) - min(offsets) <= 1.0
    assert {b.t_board_us - a.t_board_us for a, b in zip(pulses, pulses[1:])} == {5000}


def test_2_khz_with_every_report_delivered(firmware):
    # The narrowest pulse too: 10 µs leaves the overflow ISR just enough time to count each pulse before the
    # compare ISR decides on the next, so the 2000th is the last.
    pulses, summary, stats, edges = run(firmware, TriggerSettings(rate_hz=2000, width_us=10), 2000)
    assert (summary.fired, summary.lost_reports, stats.board_dropped, stats.garbled) == (2000, 0, 0, 0)
    assert [p.index for p in pulses] == list(range(2000)) and all(p.reported for p in pulses)
    assert stats.lines < 1000  # the board batched the reports to keep up at 115200 baud
    d9 = rising(edges, 1)
    assert len(d9) == 2000
    assert max(abs(b - a - 500 * CYCLES_PER_US) for a, b in zip(d9, d9[1:])) <= EVENT_SLACK_CYCLES
    assert all(abs(w - 10 * CYCLES_PER_US) <= EVENT_SLACK_CYCLES for w in widths(edges, 1))


@pytest.mark.parametrize(
    ("rate_hz", "count", "period_us", "width_us"),
    [(25, 4, 40_000, 1000), (3, 2, 333_328, 1008)],  # 4 µs ticks (prescaler 64), 16 µs ticks (256)
)
def test_slow_rates_use_the_slower_prescalers(firmware, rate_hz, count, period_us, width_us):
    pulses, summary, _, edges = run(firmware, TriggerSettings(rate_hz=rate_hz, width_us=1000), count)
    assert summary.fired == count
    assert {b.t_board_us - a.t_board_us for a, b in zip(pulses, pulses[1:])} == {period_us}
    d9 = rising(edges, 1)
    assert len(d9) == count
    assert all(abs(b - a - period_us * CYCLES_PER_US) <= EVENT_SLACK_CYCLES for a, b in zip(d9, d9[1:]))
    assert all(abs(w - width_us * CYCLES_PER_US) <= EVENT_SLACK_CYCLES for w in widths(edges, 1))


def test_stop_never_cuts_a_pulse_nor_adds_more_than_one(firmware):
    width = 300 * CYCLES_PER_US
    with simavr.SimulatedBoard(firmware, log_edges=True) as sim:
        with TriggerBoard(sim.url, TriggerSettings(rate_hz=500, width_us=300)) as board, board.subscribe() as s:
            fired = 0
            for stop_after in (3, 8, 13):
                board.arm()
                board.start()
                seen = [s.get(timeout_s=5.0) for _ in range(stop_after)]
                summary = board.stop(timeout_s=5.0)
                assert summary is not None and summary.t_stop_us is not None
                last = (seen + s.drain())[-1]
                assert last.index == summary.fired - 1
                assert summary.t_stop_us - 300 < last.t_board_us <= summary.t_stop_us + 2000 - 300
                fired += summary.fired
        sim.close()
        edges = sim.edges()
    assert len(rising(edges, 1)) == fired
    assert all(abs(w - width) <= EVENT_SLACK_CYCLES for w in widths(edges, 1))
    assert edges[-1].level == 0
