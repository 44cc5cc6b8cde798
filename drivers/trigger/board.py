"""The host driver of the trigger board (``serial:///dev/ttyACM0``, ``sim-trigger://``), in pyserial's threaded
style: a reader thread (:class:`_Reader`) feeds a framing class (:class:`_Framing`, line framing and decoding),
which hands each message to the handler, :class:`TriggerBoard`, whose ``_connection_lost`` surfaces the error.

:class:`TriggerBoard` configures the board, arms, starts and stops runs, maps board time to host time
(:class:`~mocapd.drivers.trigger.clock.ClockMapper`), and feeds gap-free :class:`~.pulses.Pulse` records to its
subscribers (:meth:`TriggerBoard.subscribe`). A supervisor thread notices a stall (no line for
``stall_timeout_s``), reconnects after the device vanished (unplugged), and restores the settings and an
unlimited run after a reconnect or a board reset. Garbled lines are counted and dropped; nothing a board sends
can stop the driver.
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import time
from dataclasses import dataclass

import serial
import serial.threaded

from mocapd.daemon.core.errors import DeviceError, DeviceLost, DeviceTimeout, ProtocolError

from . import protocol as proto
from .clock import ClockMapper
from .pulses import Pulse, PulseStream, Report, RunTracker
from .urls import PortSource, port_source

logger = logging.getLogger(__name__)


class BoardRefused(DeviceError):
    """The board answered a command with ``E``; :attr:`code` is its :class:`~.protocol.ErrorCode` value."""

    def __init__(self, message: str, *, code: int, command: str) -> None:
        super().__init__(message)
        self.code = code
        self.command = command


@dataclass(frozen=True)
class TriggerSettings:
    """What the board is set to. ``rate_hz`` is sent in millihertz; the board rounds the period to its timer's
    ticks (0.5 µs from 30.5 Hz up, 4 µs down to 3.8 Hz, 16 µs below) and says what it got. ``inputs`` and
    ``active_low`` are bit masks of the exposure inputs A0..A3; ``batch`` is the least number of pulses per
    report line."""

    rate_hz: float = proto.DEFAULT_RATE_MHZ / 1000
    width_us: int = proto.DEFAULT_WIDTH_US
    inputs: int = 0
    active_low: int = 0
    batch: int = 1
    heartbeat_ms: int = proto.DEFAULT_HEARTBEAT_MS

    def __post_init__(self) -> None:
        rate_mhz = self.rate_mhz
        if not proto.RATE_MIN_MHZ <= rate_mhz <= proto.RATE_MAX_MHZ:
            raise ValueError(
                f"rate_hz = {self.rate_hz}: expected {proto.RATE_MIN_MHZ / 1000} to {proto.RATE_MAX_MHZ / 1000}"
            )
        period_us = 1e9 / rate_mhz
        if not proto.WIDTH_MIN_US <= self.width_us <= period_us - proto.GAP_MIN_US:
            raise ValueError(
                f"width_us = {self.width_us}: expected {proto.WIDTH_MIN_US} to {period_us - proto.GAP_MIN_US:.0f}"
                f" at {self.rate_hz} Hz (a pulse leaves {proto.GAP_MIN_US} µs low)"
            )
        all_inputs = (1 << proto.INPUT_COUNT) - 1
        if self.inputs & ~all_inputs or self.active_low & ~all_inputs:
            raise ValueError(f"inputs and active_low are masks of {proto.INPUT_COUNT} bits")
        if not 1 <= self.batch <= proto.BATCH_MAX:
            raise ValueError(f"batch = {self.batch}: expected 1 to {proto.BATCH_MAX}")
        if not proto.HEARTBEAT_MIN_MS <= self.heartbeat_ms <= proto.HEARTBEAT_MAX_MS:
            raise ValueError(
                f"heartbeat_ms = {self.heartbeat_ms}: expected {proto.HEARTBEAT_MIN_MS} to {proto.HEARTBEAT_MAX_MS}"
            )

    @property
    def rate_mhz(self) -> int:
        return round(self.rate_hz * 1000)


@dataclass
class TriggerStats:
    """Counters since the driver was opened. ``lost_reports`` counts pulses whose report never arrived (they are
    still delivered, as ``reported=False``); ``board_dropped`` is the board's own count of reports it could not
    queue in the current run; ``missed_exposures[j]`` counts reported pulses on which enabled input j saw no
    exposure. :attr:`TriggerBoard.stats` gives a copy; the driver counts in its own, under its lock (not a new
    frozen one per pulse line: three of those were a fifth of the reader's time at 200 Hz)."""

    lines: int = 0
    garbled: int = 0
    pulses: int = 0
    lost_reports: int = 0
    out_of_order: int = 0
    heartbeats: int = 0
    stalls: int = 0
    disconnects: int = 0
    reconnects: int = 0
    board_resets: int = 0
    board_dropped: int = 0
    missed_exposures: tuple[int, ...] = (0,) * proto.INPUT_COUNT
    connected: bool = False
    stalled: bool = False


@dataclass(frozen=True)
class RunSummary:
    """How a run ended: pulses the board fired, reports lost on the way (board-side drops included), and the board
    time at which a STOP took effect (None when the run ended by its count)."""

    run: int
    fired: int
    lost_reports: int
    t_stop_us: int | None = None


_LOST = object()  # put in the reply queue when the connection goes


class _Reader(threading.Thread):
    """Reads the port and feeds a :class:`serial.threaded.Protocol`, like pyserial's ``ReaderThread``; unlike it,
    an ``OSError`` from the port (a vanished pty or USB device fails ``in_waiting`` with EIO) also ends in
    ``connection_lost`` instead of killing the thread silently."""

    def __init__(self, port: serial.SerialBase, protocol: serial.threaded.Protocol) -> None:
        super().__init__(name=f"trigger-reader {port.port}", daemon=True)
        self.port = port
        self.protocol = protocol
        self.alive = True
        self._write_lock = threading.Lock()

    def run(self) -> None:
        self.protocol.connection_made(self)
        error: BaseException | None = None
        while self.alive:
            try:
                data = self.port.read(self.port.in_waiting or 1)
            except (serial.SerialException, OSError) as e:
                error = e
                break
            if data:
                try:
                    self.protocol.data_received(data)
                except Exception as e:  # a bug in the handler: end the connection and surface it
                    logger.exception("trigger board handler failed")
                    error = e
                    break
        stopped = not self.alive
        self.alive = False
        self.protocol.connection_lost(None if stopped else error)

    def write(self, data: bytes) -> None:
        with self._write_lock:
            self.port.write(data)

    def close(self, *, timeout_s: float) -> None:
        """Stop reading and close the port."""
        self.alive = False
        self.port.cancel_read()
        self.join(timeout_s)
        self.port.close()


class _Framing(serial.threaded.Protocol):
    """Cuts the byte stream into lines, stamps each with its host arrival time and decodes it for the handler."""

    def __init__(self, board: TriggerBoard) -> None:
        self._board = board
        self._framer = proto.LineFramer()

    def connection_made(self, transport: object) -> None:
        self._board._connection_made()

    def data_received(self, data: bytes) -> None:
        t_host_ns = time.monotonic_ns()
        for line in self._framer.feed(data):
            try:
                message = proto.decode_board_line(line)
            except ProtocolError as e:
                self._board._garbled(line, e)
                continue
            self._board._message(message, t_host_ns)

    def connection_lost(self, exc: BaseException | None) -> None:
        self._board._connection_lost(exc)


class TriggerBoard:
    """A trigger board at a URL. Open it (or use it as a context manager), then ``arm()`` and ``start()``;
    consumers ``subscribe()`` to its pulses.

    ``command_timeout_s`` bounds the wait for each command's answer; ``stall_timeout_s`` (default four heartbeat
    intervals) is the silence after which the board counts as stalled; ``reconnect_interval_s`` is the pause
    between attempts to reopen a vanished port."""

    def __init__(
        self,
        url: str,
        settings: TriggerSettings | None = None,
        *,
        command_timeout_s: float = 1.0,
        stall_timeout_s: float | None = None,
        reconnect_interval_s: float = 0.5,
    ) -> None:
        self.url = url
        self._settings = settings or TriggerSettings()
        self._command_timeout_s = command_timeout_s
        self._stall_timeout_s = stall_timeout_s
        self._reconnect_interval_s = reconnect_interval_s
        self.clock = ClockMapper()
        self.version: proto.Version | None = None
        self.period_us = 0
        self.width_us = 0
        self._source: PortSource | None = None
        self._reader: _Reader | None = None
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)  # a run ended, a heartbeat came
        self._stats = TriggerStats()
        self._streams: list[PulseStream] = []
        self._tracker: RunTracker | None = None
        self._runs = 0
        self._wanted: int | None = None  # count of the run to keep going (0: unlimited), None: no run wanted
        self._summaries: dict[int, RunSummary] = {}
        self._state: proto.BoardState | None = None
        self._replies: queue.Queue[object] = queue.Queue()
        self._command_lock = threading.Lock()
        self._expecting_version = False
        self._first_line = True
        self._last_line_ns = 0
        self._reset_seen = False
        self._garbled_logged_ns = 0
        self._last_board_us = 0
        self._wake = threading.Event()
        self._closing = False
        self._supervisor: threading.Thread | None = None

    # --- life cycle ---

    def open(self, *, timeout_s: float = 5.0) -> TriggerBoard:
        """Connect, check the protocol version, apply the settings and wait for the first heartbeat (so board time
        can be mapped). ``timeout_s`` covers the board's boot (an Uno resets when its port opens)."""
        if self._source is not None:
            raise DeviceError(f"{self.url}: already open")
        self._closing = False
        self._source = port_source(self.url)
        try:
            self._connect(timeout_s=timeout_s)
        except BaseException:
            self._disconnect()
            self._source.close()
            self._source = None
            raise
        self._supervisor = threading.Thread(target=self._supervise, name="trigger-supervisor", daemon=True)
        self._supervisor.start()
        return self

    def close(self) -> None:
        """Stop the threads and release the port (the board keeps its state; a running board keeps pulsing)."""
        self._closing = True
        self._wake.set()
        if self._supervisor is not None:
            self._supervisor.join(timeout=5.0)
            self._supervisor = None
        self._disconnect()
        if self._source is not None:
            self._source.close()
            self._source = None

    def __enter__(self) -> TriggerBoard:
        return self if self._source is not None else self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- what consumers use ---

    def subscribe(self, *, maxlen: int = 4096) -> PulseStream:
        """A new stream of every pulse from now on (see :class:`~.pulses.PulseStream`)."""
        stream = PulseStream(maxlen, self._unsubscribe)
        with self._lock:
            self._streams.append(stream)
        return stream

    def _unsubscribe(self, stream: PulseStream) -> None:
        with self._lock:
            if stream in self._streams:
                self._streams.remove(stream)

    @property
    def stats(self) -> TriggerStats:
        with self._lock:
            return dataclasses.replace(self._stats)

    @property
    def settings(self) -> TriggerSettings:
        return self._settings

    @property
    def state(self) -> proto.BoardState | None:
        """The board's state in its latest heartbeat."""
        with self._lock:
            return self._state

    # --- commands ---

    def configure(self, **changes: object) -> TriggerSettings:
        """Change settings (fields of :class:`TriggerSettings`) while the board is idle; returns the new ones. The
        board's actual period and width are then in :attr:`period_us` and :attr:`width_us`."""
        settings = dataclasses.replace(self._settings, **changes)  # type: ignore[arg-type]
        self._apply(settings)
        self._settings = settings
        return settings

    def arm(self) -> None:
        """Reset the board's pulse counter and get ready to start."""
        self._command("ARM")

    def start(self, count: int = 0) -> None:
        """Start a run of ``count`` pulses (0: until :meth:`stop`); the board must be armed. An unlimited run is
        restarted after a reconnect or a board reset."""
        if count < 0:
            raise ValueError("count must be >= 0")
        with self._lock:
            self._wanted = count  # before START: a short run may end before its answer is handled
        try:
            self._command("START", count)
        except BaseException:
            with self._lock:
                self._wanted = None
            raise

    def stop(self, *, timeout_s: float = 2.0) -> RunSummary | None:
        """End the run (after at most one more pulse) and wait for its end; None when no run was going."""
        with self._lock:
            self._wanted = None
            run = self._tracker.run if self._tracker is not None else None
        self._command("STOP")
        return None if run is None else self.wait_run_end(run, timeout_s=timeout_s)

    def wait_run_end(self, run: int | None = None, *, timeout_s: float) -> RunSummary:
        """Wait until run ``run`` (default: the current or latest) has ended and return its summary."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            if run is None:
                run = self._runs
            while run not in self._summaries:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise DeviceTimeout(f"{self.url}: run {run} did not end within {timeout_s} s")
                self._changed.wait(remaining)
            return self._summaries[run]

    def _command(self, name: str, *args: int) -> proto.BoardMessage:
        """Send a command and wait for its answer (``command_timeout_s``)."""
        line = proto.encode_command(name, *args)
        with self._command_lock:
            reader = self._reader
            if reader is None or not reader.alive:
                raise DeviceLost(f"{self.url}: not connected")
            while not self._replies.empty():  # answers that came too late for an earlier command
                self._replies.get_nowait()
            self._expecting_version = name == "HELLO"
            try:
                reader.write(line)
            except (serial.SerialException, OSError) as e:
                raise DeviceLost(f"{self.url}: writing {name} failed: {e}") from e
            deadline = time.monotonic() + self._command_timeout_s
            try:
                while True:
                    try:
                        reply = self._replies.get(timeout=max(0.0, deadline - time.monotonic()))
                    except queue.Empty:
                        raise DeviceTimeout(
                            f"{self.url}: no answer to {name} within {self._command_timeout_s} s"
                        ) from None
                    if reply is _LOST:
                        raise DeviceLost(f"{self.url}: connection lost while waiting for the answer to {name}")
                    if name == "HELLO" and isinstance(reply, proto.Version):
                        return reply
                    if isinstance(reply, proto.Ack) and reply.command == name:
                        return reply
                    if isinstance(reply, proto.Refusal) and reply.command in (name, "-"):
                        raise BoardRefused(
                            f"{self.url}: board refused {line.decode().strip()}: {reply.reason}",
                            code=reply.code,
                            command=name,
                        )
            finally:
                self._expecting_version = False

    def _apply(self, settings: TriggerSettings) -> None:
        ack = self._command("CONFIG", settings.rate_mhz, settings.width_us)
        assert isinstance(ack, proto.Ack)
        self.period_us, self.width_us = ack.values
        self._command("INPUTS", settings.inputs, settings.active_low)
        self._command("BATCH", settings.batch)
        self._command("HB", settings.heartbeat_ms)

    # --- connecting ---

    def _connect(self, *, timeout_s: float) -> None:
        assert self._source is not None
        deadline = time.monotonic() + timeout_s
        port = self._source.open()
        self.clock.reset()
        reader = _Reader(port, _Framing(self))
        self._reader = reader
        reader.start()
        self._handshake(deadline)
        heartbeats = self._settle(deadline)
        self._wait_heartbeat(heartbeats, deadline)  # HB made the board send one at once
        with self._lock:
            self._stats.connected, self._stats.stalled = True, False
            self._reset_seen = False
        logger.info(
            "%s: %s, protocol %d, %d µs period, %d µs pulses",
            self.url,
            self.version.firmware if self.version else "?",
            proto.PROTOCOL_VERSION,
            self.period_us,
            self.width_us,
        )

    def _handshake(self, deadline: float) -> None:
        """HELLO until the board answers (it may be booting), then check its protocol version."""
        while True:
            try:
                version = self._command("HELLO")
                break
            except DeviceTimeout:
                if time.monotonic() >= deadline:
                    raise DeviceTimeout(f"{self.url}: the board does not answer HELLO") from None
        assert isinstance(version, proto.Version)
        if version.protocol != proto.PROTOCOL_VERSION:
            raise ProtocolError(
                f"{self.url}: the board speaks trigger protocol {version.protocol}, this driver "
                f"{proto.PROTOCOL_VERSION}; flash the firmware that comes with this mocapd"
            )
        self.version = version

    def _settle(self, deadline: float) -> int:
        """End whatever run the board may still be making (the driver was restarted, or the board kept running
        while its USB link came and went), then send the settings. Returns the heartbeat count before the last
        setting (HB, which makes the board send a heartbeat)."""
        self._command("STOP")
        while True:
            with self._lock:
                heartbeats = self._stats.heartbeats
            try:
                self._apply(self._settings)
                return heartbeats
            except BoardRefused as e:  # the stopped run is still sending its last reports
                if e.code != proto.ErrorCode.STATE or time.monotonic() >= deadline:
                    raise
                self._wait_heartbeat(heartbeats, deadline)

    def _wait_heartbeat(self, seen: int, deadline: float) -> None:
        """Wait for a heartbeat after the ``seen``-th."""
        with self._changed:
            while self._stats.heartbeats == seen or not self.clock.ready:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise DeviceTimeout(f"{self.url}: no heartbeat from the board")
                self._changed.wait(remaining)

    def _disconnect(self) -> None:
        reader, self._reader = self._reader, None
        if reader is not None:
            reader.close(timeout_s=2.0)
        with self._lock:
            self._stats.connected = False

    def _resume(self) -> None:
        """After a reconnect or a board reset, with the settings sent again: the wanted run, if it was unlimited."""
        with self._lock:
            wanted = self._wanted
            if wanted:  # a finite run cannot be resumed: its count is gone with the board's state
                logger.warning("%s: the run of %d pulses was interrupted and is not restarted", self.url, wanted)
                self._wanted = None
        if wanted == 0:
            self._command("ARM")
            self._command("START", 0)
            logger.info("%s: run restarted as run %d", self.url, self._runs)

    def _supervise(self) -> None:
        stall_timeout_s = self._stall_timeout_s or max(0.2, 4 * self._settings.heartbeat_ms / 1000)
        while not self._closing:
            connected = self.stats.connected
            self._wake.wait(stall_timeout_s / 4 if connected else self._reconnect_interval_s)
            self._wake.clear()
            if self._closing:
                break
            try:
                if not connected:
                    self._reconnect()
                elif self._reset_seen:
                    self._reset_seen = False
                    self._settle(time.monotonic() + max(2.0, 2 * self._command_timeout_s))
                    self._resume()
                else:
                    self._check_stall(stall_timeout_s)
            except (DeviceError, ProtocolError) as e:  # the next round tries again
                if connected:
                    logger.warning("%s: %s", self.url, e)
                    self._disconnect()
                else:
                    logger.debug("%s: reconnecting: %s", self.url, e)

    def _reconnect(self) -> None:
        self._disconnect()
        self._connect(timeout_s=max(2.0, 2 * self._command_timeout_s))
        with self._lock:
            self._stats.reconnects += 1
        logger.info("%s: reconnected", self.url)
        self._resume()

    def _check_stall(self, stall_timeout_s: float) -> None:
        silent_s = (time.monotonic_ns() - self._last_line_ns) / 1e9
        with self._lock:
            if silent_s < stall_timeout_s or self._stats.stalled:
                return
            self._stats.stalls += 1
            self._stats.stalled = True
        logger.warning("%s: stalled: nothing received for %.2f s", self.url, silent_s)

    # --- the handler: called in the reader thread ---

    def _connection_made(self) -> None:
        self._first_line = True
        self._last_line_ns = time.monotonic_ns()

    def _connection_lost(self, exc: BaseException | None) -> None:
        if exc is None:  # we closed it
            return
        logger.warning("%s: connection lost: %s", self.url, exc)
        with self._lock:
            self._end_run(None)
            self._stats.connected = False
            self._stats.disconnects += 1
        self._replies.put(_LOST)
        self._wake.set()

    def _garbled(self, line: bytes, error: ProtocolError) -> None:
        if self._first_line:  # the tail of a line sent before the port was opened
            self._first_line = False
            logger.debug("%s: partial first line dropped: %r", self.url, line)
            return
        with self._lock:
            self._stats.garbled += 1
            garbled = self._stats.garbled
        now = time.monotonic_ns()
        if now - self._garbled_logged_ns > 1e9:  # at most one warning a second
            self._garbled_logged_ns = now
            logger.warning("%s: garbled line dropped (%d so far): %s", self.url, garbled, error)

    def _message(self, message: proto.BoardMessage, t_host_ns: int) -> None:
        self._first_line = False
        self._last_line_ns = t_host_ns
        with self._changed:
            stats = self._stats
            if stats.stalled:
                logger.info("%s: the board speaks again", self.url)
            stats.lines += 1
            stats.stalled = False
            if isinstance(message, (proto.PulseReport, proto.PulseBatch)):
                self._reports(message)
            elif isinstance(message, proto.Heartbeat):
                self._heartbeat(message, t_host_ns)
            elif isinstance(message, proto.RunEnded):
                self._end_run(message)
            elif isinstance(message, proto.Ack) and message.command == "START":
                self._runs += 1
                self._tracker = RunTracker(self._runs, self.period_us, self.clock.to_host_ns)
            elif isinstance(message, proto.Ack) and message.command == "STOP" and self._tracker and message.values:
                self._tracker.t_stop_us = message.values[0]
            elif isinstance(message, proto.Version) and not self._expecting_version and stats.connected:
                self._board_reset(message)
            self._changed.notify_all()
        if isinstance(message, (proto.Ack, proto.Refusal, proto.Version)):
            self._replies.put(message)

    # The helpers below run with self._lock held.

    def _deliver(self, pulses: list[Pulse]) -> None:
        inputs, stats = self._settings.inputs, self._stats
        for pulse in pulses:
            if pulse.exposed is not None and inputs & ~pulse.exposed:
                stats.missed_exposures = tuple(
                    n + bool(inputs & ~pulse.exposed & (1 << j)) for j, n in enumerate(stats.missed_exposures)
                )
            for stream in self._streams:
                stream.put(pulse)
        stats.pulses += len(pulses)

    def _tracked(self, update: list[Pulse], tracker: RunTracker, lost_before: int, order_before: int) -> None:
        self._deliver(update)
        self._stats.lost_reports += tracker.lost - lost_before
        self._stats.out_of_order += tracker.out_of_order - order_before

    def _reports(self, message: proto.PulseReport | proto.PulseBatch) -> None:
        tracker = self._tracker
        if tracker is None:  # a run started before we connected: its start time and number are unknown
            self._stats.out_of_order += 1
            return
        if isinstance(message, proto.PulseReport):
            reports = [Report(message.index, message.t_board_us, message.exposed)]
        else:
            reports = [
                Report(message.first_index + i, message.t_first_us + i * tracker.period_us, exposed)
                for i, exposed in enumerate(message.exposed)
            ]
        lost, order = tracker.lost, tracker.out_of_order
        pulses = [pulse for report in reports for pulse in tracker.report(report)]
        self._tracked(pulses, tracker, lost, order)

    def _heartbeat(self, message: proto.Heartbeat, t_host_ns: int) -> None:
        if self.clock.ready and message.t_board_us < self._last_board_us:
            logger.warning("%s: the board clock went back: clock estimate restarted", self.url)
            self.clock.reset()
        self._last_board_us = message.t_board_us
        self.clock.observe(message.t_board_us, t_host_ns)
        self._state = message.state
        self._stats.heartbeats += 1
        self._stats.board_dropped = message.dropped

    def _end_run(self, message: proto.RunEnded | None) -> None:
        """The run is over: with the board's count (``D``), or unknown (connection lost, board reset)."""
        tracker, self._tracker = self._tracker, None
        if tracker is None:
            return
        lost, order = tracker.lost, tracker.out_of_order
        if message is not None:
            self._tracked(tracker.end(message.fired), tracker, lost, order)
            self._stats.board_dropped = message.dropped
            fired = message.fired
        else:
            fired = tracker.next_index
        self._summaries[tracker.run] = RunSummary(tracker.run, fired, tracker.lost, tracker.t_stop_us)
        if self._wanted is not None and message is not None:
            self._wanted = None

    def _board_reset(self, version: proto.Version) -> None:
        logger.warning("%s: the board reset itself (%s): restoring its settings", self.url, version.firmware)
        self._end_run(None)
        self.clock.reset()
        self._stats.board_resets += 1
        self._reset_seen = True
        self._wake.set()
