"""The trigger board emulator: the firmware's behaviour (docs/trigger-protocol.md) on a real pseudo-terminal.

:class:`TriggerEmulator` opens a pty with ``os.openpty`` and serves the protocol on it from its own thread, so the
host driver talks to it exactly as to ``/dev/ttyACM0``. Its :attr:`~TriggerEmulator.port_path` is a symbolic link
that stays the same across :meth:`~TriggerEmulator.unplug` / :meth:`~TriggerEmulator.replug`, like
``/dev/serial/by-id/...`` for a real board. In-process consumers (sim cameras) subscribe to the pulses with
:meth:`~TriggerEmulator.add_trigger_listener` and drive the exposure inputs with :meth:`~TriggerEmulator.set_input`.

Faults (:class:`Faults`) hit the unsolicited stream -- pulse reports and heartbeats -- never the answers to
commands: garbled lines (one byte changed, which the CRC always catches), lost report lines, and a stall (the board
falls silent, its reports meanwhile dropped). Which line is hit is decided from the seed and the line's identity
(its kind, run and pulse index), not from timing, so a run is reproducible. :attr:`~TriggerEmulator.injected`
counts what was done, for tests to compare with what the host detected.

The board clock is ``time.monotonic_ns`` since the emulator started, optionally running fast or slow by
``Faults.drift_ppm``; :meth:`~TriggerEmulator.host_ns` is the exact inverse, the truth a clock estimate is judged by.
"""

from __future__ import annotations

import logging
import os
import queue
import random
import select
import shutil
import tempfile
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from urllib.parse import SplitResult

import serial

from mocapd.daemon.core.errors import ConfigError, DeviceError, DeviceLost, DeviceTimeout
from mocapd.drivers.trigger import protocol as proto
from mocapd.drivers.trigger.protocol import BoardState, ErrorCode
from mocapd.drivers.trigger.urls import url_query

from .world import fire_installed

logger = logging.getLogger(__name__)

FIRMWARE_ID = "mocapd-trigger-emulator/0.1.0"

TriggerListener = Callable[[int, int], None]
"""Called in the emulator's thread at each pulse with ``(index, t_board_us)``; it must return quickly."""

# Timer1 prescalers of the firmware: clock-select /8, /64, /256 give ticks of 1, 8 and 32 half-microseconds.
_TICKS_HALF_US = (1, 8, 32)


def _round_div(n: int, d: int) -> int:
    return (n + d // 2) // d


def timer_settings(rate_mhz: int, width_us: int) -> tuple[int, int] | None:
    """The period and width in microseconds that the firmware's Timer1 achieves for a requested rate (mHz) and
    width (µs), rounded as the firmware rounds them; None when out of range (the board answers ``E 4``)."""
    if not proto.RATE_MIN_MHZ <= rate_mhz <= proto.RATE_MAX_MHZ or width_us < proto.WIDTH_MIN_US:
        return None
    wanted_half = 2 * _round_div(1_000_000_000, rate_mhz)
    for tick_half in _TICKS_HALF_US:
        ticks = _round_div(wanted_half, tick_half)
        if ticks > 0xFFFF:
            continue
        period_us = ticks * tick_half // 2
        actual_width_us = _round_div(2 * width_us, tick_half) * tick_half // 2
        if actual_width_us < proto.WIDTH_MIN_US or actual_width_us + proto.GAP_MIN_US > period_us:
            return None
        return period_us, actual_width_us
    return None


@dataclass(frozen=True)
class Faults:
    """What the emulator does wrong, on purpose.

    ``garble`` and ``lose`` are probabilities per line (``lose`` only for pulse report lines); ``stall_after``
    is a pulse index after whose report the board falls silent for ``stall_s`` seconds, in every run;
    ``drift_ppm`` makes the board clock run fast (positive) or slow."""

    garble: float = 0.0
    lose: float = 0.0
    stall_after: int | None = None
    stall_s: float = 0.0
    drift_ppm: float = 0.0

    def __post_init__(self) -> None:
        if not (0.0 <= self.garble <= 1.0 and 0.0 <= self.lose <= 1.0):
            raise ValueError("garble and lose are probabilities")
        if self.stall_s < 0 or abs(self.drift_ppm) >= 1e5:
            raise ValueError("stall_s must be >= 0 and |drift_ppm| < 1e5")


@dataclass(frozen=True)
class Injected:
    """What the emulator did wrong so far: lines garbled, pulses whose report never arrived intact (lost or
    garbled lines, or dropped while stalled), stalls."""

    garbled_lines: int = 0
    lost_pulses: int = 0
    stalls: int = 0


@dataclass(frozen=True)
class _Outgoing:
    line: bytes
    kind: str  # the line type letter
    key: tuple[int, ...]  # its identity, for fault decisions
    pulses: int = 0  # pulse reports it carries


class _Board:
    """The firmware's state machine against a board clock in microseconds; no I/O. ``advance(t)`` runs it up to
    board time ``t`` and returns the unsolicited lines due; ``command`` answers one command line."""

    def __init__(self, t_us: int, on_pulse: TriggerListener, version: proto.Version, stall_after: int | None) -> None:
        self._on_pulse = on_pulse
        self.version = version
        self.stall_after = stall_after  # the board falls silent once this pulse's report is out
        self.state = BoardState.IDLE
        self.period_us, self.width_us = timer_settings(proto.DEFAULT_RATE_MHZ, proto.DEFAULT_WIDTH_US) or (0, 0)
        self.phase_us = t_us  # a BOTTOM of the free-running timer
        self.inputs = 0
        self.active_low = 0
        self._levels = 0  # electrical levels of the inputs
        self.batch = 1
        self.heartbeat_ms = proto.DEFAULT_HEARTBEAT_MS
        self.next_heartbeat_us = t_us
        self.silent = False  # stalled: records are dropped, nothing is sent (the emulator ends it)
        self.stalled = False  # set when a stall begins, for the emulator to time it
        self.silent_drops = 0  # records dropped while silent, not yet accounted by the emulator
        self.heartbeats = 0
        self.run = 0
        self._reset_run()

    def _reset_run(self) -> None:
        """ARM (and power-on): counters to zero."""
        self.fired = 0
        self.dropped = 0
        self._end_run()

    def _end_run(self) -> None:
        """The run is over: nothing scheduled any more; its counters stay for the heartbeats until ARM."""
        self.t_first_us: int | None = None
        self.last_index: int | None = None
        self.done_at_us: int | None = None
        self.ended = False  # the run's pulses and windows are over; D follows its last reports
        self.pending: deque[tuple[int, int]] = deque()
        self.window: int | None = None  # index of the pulse whose exposure window is open
        self.exposed = 0

    # --- inputs ---

    def _active(self) -> int:
        return (self._levels ^ self.active_low) & self.inputs

    def set_input(self, index: int, high: bool) -> None:
        before = self._active()
        self._levels = self._levels | (1 << index) if high else self._levels & ~(1 << index)
        self.exposed |= self._active() & ~before

    # --- time ---

    def _pulse_time(self, index: int) -> int:
        assert self.t_first_us is not None
        return self.t_first_us + index * self.period_us

    def _next_event(self) -> int | None:
        events = []
        if self.window is not None:
            events.append(self._pulse_time(self.window) + self.period_us)
        if self.t_first_us is not None and (self.last_index is None or self.fired <= self.last_index):
            events.append(self._pulse_time(self.fired))
        if self.done_at_us is not None:
            events.append(self.done_at_us)
        return min(events) if events else None

    def next_wakeup_us(self) -> int:
        """Board time of the next thing to do."""
        event = self._next_event()
        return self.next_heartbeat_us if event is None else min(event, self.next_heartbeat_us)

    def _record(self, index: int, exposed: int) -> None:
        if self.silent:
            self.dropped += 1
            self.silent_drops += 1
        else:
            self.pending.append((index, exposed))

    def _step(self, t_us: int) -> None:
        """Handle the earliest event, due at or before ``t_us``."""
        if self.window is not None and self._pulse_time(self.window) + self.period_us <= t_us:
            self._record(self.window, self.exposed)  # the window closes at the next rising-edge time
            self.window = None
        elif (
            self.done_at_us is not None
            and self.done_at_us <= t_us
            and self.window is None
            and not (self.last_index is not None and self.fired <= self.last_index)
        ):
            self.done_at_us = None
            self.ended = True
        else:
            index = self.fired
            t_pulse = self._pulse_time(index)
            self.fired += 1
            self.exposed = 0
            if self.inputs:
                self.window = index
            self._on_pulse(index, t_pulse)
            if not self.inputs:
                self._record(index, 0)
            if index == self.last_index:
                self.done_at_us = t_pulse + (self.period_us if self.inputs else self.width_us)

    def advance(self, t_us: int) -> list[_Outgoing]:
        while (event := self._next_event()) is not None and event <= t_us:
            self._step(t_us)
        if self.silent:
            return []
        out = self._reports(done=self.ended)
        if self.silent:  # a stall began with the last of those reports
            return out
        if self.ended and not self.pending:
            out.append(_Outgoing(proto.RunEnded(self.fired, self.dropped).encode(), "D", (self.run,)))
            self.state = BoardState.IDLE
            self._end_run()
        if t_us >= self.next_heartbeat_us:
            heartbeat = proto.Heartbeat(t_us, self.state, self.fired, self.dropped)
            self.heartbeats += 1
            out.append(_Outgoing(heartbeat.encode(), "H", (self.heartbeats,)))
            self.next_heartbeat_us = t_us + 1000 * self.heartbeat_ms
        return out

    def _reports(self, *, done: bool) -> list[_Outgoing]:
        # Lines of exactly `batch` consecutive records (fewer at a gap or at the end): with no transmit queue to
        # wait for, the emulator never needs the firmware's catch-up batching, and a seed then always hits the
        # same pulses whatever the thread timing.
        out = []
        while self.pending and (len(self.pending) >= self.batch or done):
            first, mask = self.pending.popleft()
            masks = [mask]
            while len(masks) < self.batch and self.pending and self.pending[0][0] == first + len(masks):
                masks.append(self.pending.popleft()[1])
            t_us = self._pulse_time(first)
            if len(masks) == 1:
                line = proto.PulseReport(first, t_us, mask).encode()
            else:
                line = proto.PulseBatch(first, t_us, tuple(masks)).encode()
            out.append(_Outgoing(line, line[:1].decode(), (self.run, first), len(masks)))
            if self.stall_after is not None and first <= self.stall_after < first + len(masks):
                self.silent = self.stalled = True  # what is still queued is lost with the stall
                while self.pending:
                    self._record(*self.pending.popleft())
                break
        return out

    # --- commands ---

    def command(self, line: bytes, t_us: int) -> bytes:
        try:
            cmd = proto.decode_command(line)
            return self._execute(cmd, t_us)
        except proto.CommandRefused as e:
            logger.debug("emulated board refuses %r: %s", line, e)
            return proto.Refusal(e.code, e.command).encode()

    def _execute(self, cmd: proto.Command, t_us: int) -> bytes:
        name, args = cmd.name, cmd.args

        def refuse(code: ErrorCode) -> proto.CommandRefused:
            return proto.CommandRefused(code, name, f"{name}: {code.name}")

        if name == "HELLO":
            return self.version.encode()
        if name == "CONFIG":
            if self.state is not BoardState.IDLE:
                raise refuse(ErrorCode.STATE)
            settings = timer_settings(*args)
            if settings is None:
                raise refuse(ErrorCode.RANGE)
            self.period_us, self.width_us = settings
            self.phase_us = t_us
            return proto.Ack(name, settings).encode()
        if name == "INPUTS":
            if self.state is not BoardState.IDLE:
                raise refuse(ErrorCode.STATE)
            if (args[0] | args[1]) >> proto.INPUT_COUNT:
                raise refuse(ErrorCode.RANGE)
            self.inputs, self.active_low = args[0], args[1] & args[0]
        elif name == "BATCH":
            if not 1 <= args[0] <= proto.BATCH_MAX:
                raise refuse(ErrorCode.RANGE)
            self.batch = args[0]
        elif name == "HB":
            if not proto.HEARTBEAT_MIN_MS <= args[0] <= proto.HEARTBEAT_MAX_MS:
                raise refuse(ErrorCode.RANGE)
            self.heartbeat_ms = args[0]
            self.next_heartbeat_us = t_us
        elif name == "ARM":
            if self.state is BoardState.RUNNING:
                raise refuse(ErrorCode.STATE)
            self._reset_run()
            self.state = BoardState.ARMED
        elif name == "START":
            if self.state is not BoardState.ARMED:
                raise refuse(ErrorCode.STATE)
            self._start(args[0], t_us)
        elif name == "STOP":
            self._stop(t_us)
            return proto.Ack(name, (t_us,)).encode()
        return proto.Ack(name, args).encode()

    def _start(self, count: int, t_us: int) -> None:
        # The outputs connect at the first compare point (BOTTOM + width) after now; pulse 0 rises at the BOTTOM
        # after that.
        p, w = self.period_us, self.width_us
        m = -(-(t_us - self.phase_us - w) // p)
        self.t_first_us = self.phase_us + (m + 1) * p
        self.last_index = count - 1 if count else None
        self.state = BoardState.RUNNING
        self.run += 1

    def _stop(self, t_us: int) -> None:
        if self.state is not BoardState.RUNNING:
            self.state = BoardState.IDLE
            return
        if self.t_first_us is None:  # stopped before its first pulse already
            return
        p, w = self.period_us, self.width_us
        if t_us < self.t_first_us - p + w:  # not connected yet: no pulse at all
            self.t_first_us = None
            self.last_index = -1
            self.done_at_us = t_us
            return
        # Disconnected at the next compare point: the current pulse is the last if it is still high.
        last = self.fired - 1 if self.fired and t_us < self._pulse_time(self.fired - 1) + w else self.fired
        if self.last_index is None or last < self.last_index:
            self.last_index = last
        if self.last_index < self.fired:
            self.done_at_us = self._pulse_time(self.last_index) + (p if self.inputs else w)


class TriggerEmulator:
    """An emulated trigger board on a pseudo-terminal. Use as a context manager, or :meth:`start` and
    :meth:`close`. ``protocol_version`` emulates a board flashed with another firmware."""

    def __init__(
        self, *, seed: int = 0, faults: Faults = Faults(), protocol_version: int = proto.PROTOCOL_VERSION
    ) -> None:
        self.seed = seed
        self.faults = faults
        self._version = proto.Version(protocol_version, FIRMWARE_ID, proto.INPUT_COUNT)
        self._rate = 1.0 + faults.drift_ppm * 1e-6
        self._dir = tempfile.mkdtemp(prefix="mocapd-trigger-")
        self.port_path = os.path.join(self._dir, "ttyTRIG0")
        self._listeners: list[TriggerListener] = []
        self._lock = threading.RLock()  # the board's state; listeners may call set_input while it is held
        self._requests: queue.Queue[tuple[Callable[[], None], threading.Event]] = queue.Queue()
        self._wake_r, self._wake_w = os.pipe()
        self._master: int | None = None
        self._slave: int | None = None
        self._framer = proto.LineFramer()
        self._thread: threading.Thread | None = None
        self._closing = False
        self._silent_until_ns = 0
        self._injected = Injected()
        self.overflowed_lines = 0  # lines dropped because nobody read the terminal
        self._t0_ns = time.monotonic_ns()  # board time 0, reset when the board boots
        self._board = _Board(0, self._pulse, self._version, self.faults.stall_after)

    # --- clock ---

    def board_us(self, t_host_ns: int) -> int:
        """Board time (µs) at host time ``t_host_ns`` (time.monotonic_ns)."""
        return int((t_host_ns - self._t0_ns) * self._rate / 1000)

    def host_ns(self, t_board_us: int) -> int:
        """Host time (time.monotonic_ns) at board time ``t_board_us``: the truth for a clock estimate."""
        return self._t0_ns + round(t_board_us * 1000 / self._rate)

    # --- public API ---

    @property
    def injected(self) -> Injected:
        with self._lock:
            return self._injected

    def add_trigger_listener(self, listener: TriggerListener) -> None:
        """Call ``listener(index, t_board_us)`` at each pulse, in the emulator's thread."""
        with self._lock:
            self._listeners.append(listener)

    def set_input(self, index: int, high: bool) -> None:
        """Drive exposure input ``index`` (A0..A3 on the board) to an electrical level, as a camera's
        exposure-active output does."""
        if not 0 <= index < proto.INPUT_COUNT:
            raise ValueError(f"exposure input {index} does not exist (0..{proto.INPUT_COUNT - 1})")
        with self._lock:
            self._board.set_input(index, high)

    def start(self) -> TriggerEmulator:
        if self._thread is not None:
            raise RuntimeError("emulator already started")
        self._plug()
        self._thread = threading.Thread(target=self._serve, name="trigger-emulator", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop serving and remove the terminal."""
        if self._thread is not None:
            self._closing = True
            os.write(self._wake_w, b"x")
            self._thread.join(timeout=5.0)
            if self._thread.is_alive():
                raise DeviceError("trigger emulator thread did not stop within 5 s")
            self._thread = None
        self._unplug()
        for fd in (self._wake_r, self._wake_w):
            os.close(fd)
        self._wake_r = self._wake_w = -1
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> TriggerEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def unplug(self, *, timeout_s: float) -> None:
        """Pull the cable: the terminal and its link vanish, the host's reads fail."""
        self._request(self._unplug, timeout_s=timeout_s)

    def replug(self, *, timeout_s: float) -> None:
        """Plug it back: a new terminal behind the same :attr:`port_path`; the board boots afresh."""
        self._request(self._plug, timeout_s=timeout_s)

    def reset(self, *, timeout_s: float) -> None:
        """Reset the board (a brown-out, the reset button): it boots afresh on the same terminal."""
        self._request(self._boot, timeout_s=timeout_s)

    # --- the serving thread ---

    def _request(self, action: Callable[[], None], *, timeout_s: float) -> None:
        done = threading.Event()
        self._requests.put((action, done))
        os.write(self._wake_w, b"x")
        if not done.wait(timeout_s):
            raise DeviceTimeout(f"trigger emulator did not act within {timeout_s} s")

    def _plug(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing: a byte pipe, like a USB serial port
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        os.symlink(os.ttyname(slave), self.port_path + ".new")
        os.replace(self.port_path + ".new", self.port_path)
        self._boot()

    def _boot(self) -> None:
        """Power-on: defaults, board clock from 0, the version banner."""
        self._framer = proto.LineFramer()
        self._silent_until_ns = 0
        with self._lock:
            self._t0_ns = time.monotonic_ns()
            self._board = _Board(0, self._pulse, self._version, self.faults.stall_after)
        self._write(self._version.encode())

    def _unplug(self) -> None:
        if os.path.lexists(self.port_path):
            os.unlink(self.port_path)
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None

    def _pulse(self, index: int, t_board_us: int) -> None:
        for listener in list(self._listeners):
            try:
                listener(index, t_board_us)
            except Exception:  # a faulty consumer must not stop the board
                logger.exception("trigger listener %r failed at pulse %d", listener, index)

    def _serve(self) -> None:
        while not self._closing:
            while not self._requests.empty():
                action, done = self._requests.get()
                action()
                done.set()
            now_ns = time.monotonic_ns()
            with self._lock:
                board = self._board
                if board.silent and now_ns >= self._silent_until_ns:
                    board.silent = False
                outgoing = board.advance(self.board_us(now_ns)) if self._master is not None else []
                if board.stalled:
                    board.stalled = False
                    self._silent_until_ns = now_ns + int(self.faults.stall_s * 1e9)
                    self._count(stalls=1)
                wakeup_ns = self.host_ns(board.next_wakeup_us())
                silent = board.silent
            for item in outgoing:
                self._send(item)
            with self._lock:
                if board.silent_drops:  # counted after the lines before the stall
                    self._count(lost=board.silent_drops)
                    board.silent_drops = 0
            if silent:
                wakeup_ns = min(wakeup_ns, self._silent_until_ns)
            timeout_s = max(0.0, (wakeup_ns - time.monotonic_ns()) / 1e9)
            readers = [self._wake_r] + ([self._master] if self._master is not None and not silent else [])
            ready, _, _ = select.select(readers, [], [], timeout_s)
            if self._wake_r in ready:
                os.read(self._wake_r, 64)
            if self._master is not None and self._master in ready:
                self._read_commands()

    def _read_commands(self) -> None:
        assert self._master is not None
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:
            return
        except OSError:  # EIO: the host side is not open; nothing to read
            return
        for line in self._framer.feed(data):
            with self._lock:
                reply = self._board.command(line, self.board_us(time.monotonic_ns()))
            self._write(reply)

    def _faulted(self, what: str, item: _Outgoing, probability: float) -> bool:
        """Whether ``item`` gets fault ``what``, of ``probability``: decided by its own seeded draw, so the same
        items are faulted whatever the timing (and no draw is made for a fault that is off: seeding one costs
        more than the rest of a pulse's line)."""
        return probability > 0 and random.Random(f"{self.seed}/{what}/{item.kind}/{item.key}").random() < probability

    def _count(self, *, garbled: int = 0, lost: int = 0, stalls: int = 0) -> None:
        with self._lock:
            i = self._injected
            self._injected = Injected(i.garbled_lines + garbled, i.lost_pulses + lost, i.stalls + stalls)

    def _send(self, item: _Outgoing) -> None:
        if item.kind not in "PBH":  # answers, boot banner and run end are never faulted
            self._write(item.line)
            return
        if item.pulses and self._faulted("lose", item, self.faults.lose):
            self._count(lost=item.pulses)
        elif self._faulted("garble", item, self.faults.garble):
            self._count(garbled=1, lost=item.pulses)
            self._write(self._garble(item))
        else:
            self._write(item.line)

    def _garble(self, item: _Outgoing) -> bytes:
        rng = random.Random(f"{self.seed}/garble-byte/{item.kind}/{item.key}")
        line = bytearray(item.line)
        position = rng.randrange(len(line) - 1)  # never the newline
        line[position] = rng.choice([c for c in range(0x20, 0x7F) if c != line[position]])
        return bytes(line)

    def _write(self, line: bytes) -> None:
        if self._master is None:
            return
        try:
            written = os.write(self._master, line)
        except BlockingIOError:
            written = 0
        except OSError:  # the terminal is going away
            return
        if written < len(line):
            self.overflowed_lines += 1
            logger.debug("emulated board: terminal full, line dropped: %r", line)


_QUERY = {"seed": int, "garble": float, "lose": float, "stall_after": int, "stall_s": float, "drift_ppm": float}


class EmulatorSource:
    """The port source of ``sim-trigger://`` URLs: an emulator of its own, opened through its terminal."""

    def __init__(self, emulator: TriggerEmulator) -> None:
        self.emulator = emulator
        self.description = f"emulated trigger board {emulator.port_path}"

    def open(self) -> serial.SerialBase:
        try:
            return serial.Serial(self.emulator.port_path, proto.BAUD_RATE, exclusive=True)
        except serial.SerialException as e:
            raise DeviceLost(f"{self.description}: cannot open: {e}") from e

    def close(self) -> None:
        self.emulator.close()


def open_source(url: SplitResult) -> EmulatorSource:
    """``sim-trigger://?seed=..&garble=..&lose=..&stall_after=..&stall_s=..&drift_ppm=..`` (all optional); its
    pulses expose the cameras of the installed simulated world (``sim://camN``)."""
    query = url_query(url, _QUERY)
    seed = int(query.pop("seed", 0))  # type: ignore[call-overload]
    try:
        faults = Faults(**query)  # type: ignore[arg-type]
    except ValueError as e:
        raise ConfigError(f"{url.geturl()}: {e}") from e
    emulator = TriggerEmulator(seed=seed, faults=faults)
    emulator.add_trigger_listener(
        lambda index, t_board_us: fire_installed(index, t_board_us, emulator.host_ns(t_board_us))
    )
    return EmulatorSource(emulator.start())
