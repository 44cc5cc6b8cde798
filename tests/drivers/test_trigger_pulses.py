"""What the trigger driver hands to consumers: gap-free runs of Pulse records, per-subscriber streams that drop
(and count) rather than block."""

import threading

import pytest

from mocapd.daemon.core.errors import DeviceTimeout
from mocapd.drivers.trigger.pulses import Pulse, PulseStream, Report, RunTracker

PERIOD_US = 5000


def tracker() -> RunTracker:
    return RunTracker(run=3, period_us=PERIOD_US, to_host_ns=lambda t_us: 1_000_000 + 1000 * t_us)


def test_reports_in_order_become_pulses():
    run = tracker()
    assert run.report(Report(0, 10_000, 3)) == [Pulse(3, 0, 10_000, 11_000_000, 3, True)]
    assert run.report(Report(1, 15_000, 1)) == [Pulse(3, 1, 15_000, 16_000_000, 1, True)]
    assert (run.next_index, run.lost) == (2, 0)


def test_a_gap_is_filled_from_the_exact_period():
    run = tracker()
    run.report(Report(0, 10_000, 0))
    pulses = run.report(Report(4, 30_000, 0))
    assert [(p.index, p.t_board_us, p.exposed, p.reported) for p in pulses] == [
        (1, 15_000, None, False),
        (2, 20_000, None, False),
        (3, 25_000, None, False),
        (4, 30_000, 0, True),
    ]
    assert run.lost == 3


def test_lost_first_reports_are_filled_once_a_later_one_arrives():
    run = tracker()
    pulses = run.report(Report(2, 20_000, 0))
    assert [(p.index, p.t_board_us, p.reported) for p in pulses] == [
        (0, 10_000, False),
        (1, 15_000, False),
        (2, 20_000, True),
    ]


def test_lost_last_reports_are_filled_at_the_end():
    run = tracker()
    run.report(Report(0, 10_000, 0))
    assert [(p.index, p.t_board_us) for p in run.end(fired=3)] == [(1, 15_000), (2, 20_000)]
    assert run.lost == 2


def test_a_run_without_any_report_counts_its_pulses_lost():
    run = tracker()
    assert run.end(fired=5) == []
    assert run.lost == 5


def test_a_repeated_report_is_counted_not_delivered():
    run = tracker()
    run.report(Report(0, 10_000, 0))
    run.report(Report(1, 15_000, 0))
    assert run.report(Report(1, 15_000, 0)) == []
    assert run.out_of_order == 1


def pulse(index: int) -> Pulse:
    return Pulse(1, index, index * PERIOD_US, index * PERIOD_US * 1000, 0, True)


def test_stream_hands_out_oldest_first_and_drops_the_oldest_when_full():
    closed = []
    stream = PulseStream(3, closed.append)
    for k in range(5):
        stream.put(pulse(k))
    assert stream.dropped == 2
    assert stream.get(timeout_s=0.1).index == 2
    assert [p.index for p in stream.drain()] == [3, 4]
    assert stream.drain() == []
    with stream:
        pass
    assert closed == [stream]


def test_stream_get_waits_for_a_pulse_and_times_out():
    stream = PulseStream(10, lambda s: None)
    with pytest.raises(DeviceTimeout):
        stream.get(timeout_s=0.05)
    threading.Timer(0.05, stream.put, [pulse(7)]).start()
    assert stream.get(timeout_s=5.0).index == 7


def test_stream_needs_room():
    with pytest.raises(ValueError):
        PulseStream(0, lambda s: None)
