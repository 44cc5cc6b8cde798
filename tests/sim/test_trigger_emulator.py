"""The host driver against the board emulator on a real pseudo-terminal: injected faults (garbled lines, lost
reports, a stall, an unplugged cable, a board reset) are detected, counted and survived; board time maps to host
time; URLs; the emulator driving in-process consumers."""

from __future__ import annotations

import os
import threading

import pytest

from mocapd.daemon.core.errors import ConfigError, DeviceLost, DeviceTimeout, ProtocolError
from mocapd.drivers.trigger import TriggerBoard, TriggerSettings
from mocapd.sim.pulses import PulseLine
from mocapd.sim.trigger_emulator import Faults, TriggerEmulator

FAST = TriggerSettings(rate_hz=400, width_us=500, heartbeat_ms=50)


def url(emulator: TriggerEmulator) -> str:
    return f"serial://{emulator.port_path}"


def run(emulator: TriggerEmulator, settings: TriggerSettings, count: int):
    with TriggerBoard(url(emulator), settings) as board, board.subscribe() as stream:
        board.arm()
        board.start(count)
        summary = board.wait_run_end(timeout_s=10.0)
        return stream.drain(), summary, board.stats


def assert_gap_free_and_exact(pulses, count: int, period_us: int) -> None:
    assert [p.index for p in pulses] == list(range(count))
    assert {b.t_board_us - a.t_board_us for a, b in zip(pulses, pulses[1:])} == {period_us}
    assert all((p.exposed is None) == (not p.reported) for p in pulses)


@pytest.mark.parametrize("faults", [Faults(garble=0.2), Faults(lose=0.2)], ids=["garbled", "lost"])
def test_faults_are_detected_counted_and_survived(faults):
    with TriggerEmulator(seed=7, faults=faults) as emulator:
        pulses, summary, stats = run(emulator, FAST, 200)
        injected = emulator.injected
    assert_gap_free_and_exact(pulses, 200, 2500)
    assert stats.garbled == injected.garbled_lines
    assert stats.lost_reports == summary.lost_reports == injected.lost_pulses
    assert sum(not p.reported for p in pulses) == injected.lost_pulses >= 20
    if faults.garble:
        assert injected.garbled_lines >= 20  # heartbeats too
    else:
        assert injected.garbled_lines == 0
    assert stats.connected and not stats.stalled and stats.out_of_order == 0


def test_the_same_seed_makes_the_same_faults():
    lost = []
    for _ in range(2):
        with TriggerEmulator(seed=11, faults=Faults(lose=0.3)) as emulator:
            pulses, _, _ = run(emulator, FAST, 60)
        lost.append([p.index for p in pulses if not p.reported])
    assert lost[0] == lost[1] and len(lost[0]) >= 5


def test_a_stall_is_detected_and_its_pulses_filled_in():
    faults = Faults(stall_after=40, stall_s=0.5)
    with TriggerEmulator(faults=faults) as emulator:
        pulses, summary, stats = run(emulator, TriggerSettings(rate_hz=200, width_us=1000, heartbeat_ms=50), 200)
        injected = emulator.injected
    assert injected.stalls == 1 and stats.stalls == 1 and not stats.stalled
    assert_gap_free_and_exact(pulses, 200, 5000)
    silent = [p.index for p in pulses if not p.reported]
    assert silent == list(range(41, 41 + len(silent))) and 80 <= len(silent) <= 110  # 0.5 s at 200 Hz
    assert stats.board_dropped == summary.lost_reports == injected.lost_pulses == len(silent)


def test_unplugged_board_is_reconnected_and_its_run_restarted():
    with TriggerEmulator() as emulator:
        board = TriggerBoard(url(emulator), TriggerSettings(rate_hz=200, width_us=1000), reconnect_interval_s=0.05)
        with board, board.subscribe() as stream:
            board.arm()
            board.start()
            pulses = [stream.get(timeout_s=5.0)]
            emulator.unplug(timeout_s=2.0)
            emulator.replug(timeout_s=2.0)  # the board boots with its defaults: 100 Hz
            while pulses[-1].run == 1:
                pulses.append(stream.get(timeout_s=5.0))
            pulses += [stream.get(timeout_s=5.0) for _ in range(5)]
            stats = board.stats
            restarted = [p for p in pulses if p.run == 2]
    assert (stats.disconnects, stats.reconnects, stats.connected) == (1, 1, True)
    assert [p.index for p in restarted] == list(range(6))
    assert {b.t_board_us - a.t_board_us for a, b in zip(restarted, restarted[1:])} == {5000}  # settings restored
    first_run = [p.index for p in pulses if p.run == 1]
    assert first_run == list(range(first_run[0], first_run[0] + len(first_run)))


def test_a_board_that_resets_itself_gets_its_settings_and_run_back():
    with TriggerEmulator() as emulator:
        with TriggerBoard(url(emulator), TriggerSettings(rate_hz=200, width_us=1000)) as board:
            with board.subscribe() as stream:
                board.arm()
                board.start()
                stream.get(timeout_s=5.0)
                emulator.reset(timeout_s=2.0)
                pulse = stream.get(timeout_s=5.0)
                while pulse.run == 1:
                    pulse = stream.get(timeout_s=5.0)
                second = stream.get(timeout_s=5.0)
            stats = board.stats
    assert (pulse.run, pulse.index, second.index) == (2, 0, 1)
    assert second.t_board_us - pulse.t_board_us == 5000
    assert stats.board_resets == 1 and stats.disconnects == 0


def test_board_time_maps_to_host_time_despite_a_fast_oscillator():
    board_fast_ppm = 500.0
    with TriggerEmulator(faults=Faults(drift_ppm=board_fast_ppm)) as emulator:
        settings = TriggerSettings(rate_hz=200, width_us=1000, heartbeat_ms=50)
        with TriggerBoard(url(emulator), settings) as board, board.subscribe() as stream:
            board.arm()
            board.start(700)
            board.wait_run_end(timeout_s=10.0)
            pulses = stream.drain()
            errors_us = [(p.t_host_ns - emulator.host_ns(p.t_board_us)) / 1e3 for p in pulses]
            drift_ppm = board.clock.drift_ppm
    # The host runs slower than the board by ~500 ppm; measured over 3.5 s of heartbeats with pty jitter.
    assert drift_ppm == pytest.approx((1 / (1 + board_fast_ppm * 1e-6) - 1) * 1e6, abs=60.0)
    # Mapped times are late by the minimum transport latency (here a pty and two Python threads), give or take the
    # drift estimate's error over the extrapolation to the pulse (up to 50 ppm over a 50 ms heartbeat interval, more
    # in the first seconds: 100 µs). What the assembler needs is under half a period (2.5 ms at 200 Hz) to place a
    # frame by host time; on this shared 2-core machine the latency floor itself has reached 1 ms.
    assert -100 < min(errors_us) and max(errors_us) < 2500 and sum(errors_us) > 0


def test_a_board_speaking_another_protocol_is_refused():
    with TriggerEmulator(protocol_version=2) as emulator:
        board = TriggerBoard(url(emulator))
        with pytest.raises(ProtocolError, match="protocol 2"):
            board.open(timeout_s=2.0)
        assert not board.stats.connected


def test_a_silent_port_times_out_and_an_absent_one_is_lost():
    master, slave = os.openpty()
    try:
        board = TriggerBoard(f"serial://{os.ttyname(slave)}", command_timeout_s=0.2)
        with pytest.raises(DeviceTimeout, match="does not answer HELLO"):
            board.open(timeout_s=0.5)
    finally:
        os.close(master)
        os.close(slave)
    with pytest.raises(DeviceLost, match="cannot open"):
        TriggerBoard("serial:///dev/mocapd-no-such-port").open(timeout_s=0.5)


def test_sim_trigger_url_runs_its_own_emulator():
    with TriggerBoard("sim-trigger://?seed=3&lose=0.2", TriggerSettings(rate_hz=400, width_us=500)) as board:
        with board.subscribe() as stream:
            board.arm()
            board.start(100)
            summary = board.wait_run_end(timeout_s=5.0)
            pulses = stream.drain()
    assert [p.index for p in pulses] == list(range(100))
    assert summary.lost_reports == sum(not p.reported for p in pulses) > 0


@pytest.mark.parametrize(
    ("bad_url", "message"),
    [
        ("usb://board", "unknown trigger board scheme"),
        ("serial://dev/ttyACM0", "three slashes"),
        ("serial:///dev/ttyACM0?baud=9600", "unknown parameter 'baud'"),
        ("serial:///dev/ttyACM0?baudrate=fast", "is not a int"),
        ("sim-trigger://?garble=2", "probabilities"),
        ("sim-trigger://?seed=1&seed=2", "given 2 times"),
    ],
)
def test_bad_urls_are_config_errors(bad_url, message):
    with pytest.raises(ConfigError, match=message):
        TriggerBoard(bad_url).open(timeout_s=1.0)


def test_settings_are_checked_before_any_hardware():
    for bad in (
        {"rate_hz": 0.5},
        {"rate_hz": 2001},
        {"width_us": 5},
        {"rate_hz": 200, "width_us": 4990},
        {"inputs": 16},
        {"batch": 0},
        {"heartbeat_ms": 20},
    ):
        with pytest.raises(ValueError):
            TriggerSettings(**bad)


def test_a_slow_subscriber_drops_and_counts_without_slowing_anyone():
    with TriggerEmulator() as emulator:
        with TriggerBoard(url(emulator), FAST) as board:
            slow, fast = board.subscribe(maxlen=5), board.subscribe()
            board.arm()
            board.start(40)
            board.wait_run_end(timeout_s=5.0)
    assert slow.dropped == 35 and [p.index for p in slow.drain()] == list(range(35, 40))
    assert fast.dropped == 0 and len(fast.drain()) == 40


def test_the_emulator_drives_sim_cameras_and_survives_a_failing_listener():
    line = PulseLine()
    tap = line.tap()
    with TriggerEmulator() as emulator:
        emulator.add_trigger_listener(line.fire)
        failures = threading.Event()

        def broken(index: int, t_board_us: int) -> None:
            failures.set()
            raise RuntimeError("a consumer bug")

        emulator.add_trigger_listener(broken)
        pulses, summary, _ = run(emulator, FAST, 10)
    assert failures.is_set() and summary.fired == 10
    fired = [tap.get(timeout=1.0)[0] for _ in range(10)]
    assert [(p.index, p.t_board_us) for p in fired] == [(p.index, p.t_board_us) for p in pulses]


def test_closing_the_emulator_removes_its_terminal():
    emulator = TriggerEmulator().start()
    path = emulator.port_path
    assert os.path.exists(path)
    emulator.close()
    assert not os.path.lexists(path) and not os.path.exists(os.path.dirname(path))
