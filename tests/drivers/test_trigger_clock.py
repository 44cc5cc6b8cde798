"""Board→host clock mapping (mocapd.drivers.trigger.clock) on synthetic arrival times with known truth."""

import random

import pytest

from mocapd.drivers.trigger.clock import ClockMapper

OFFSET_NS = 7_000_000_000_000  # host time of board time 0
MIN_LATENCY_NS = 1_500_000  # a heartbeat's transmission at 115200 baud


def true_host_ns(t_board_us: int, board_fast_ppm: float) -> float:
    return OFFSET_NS + t_board_us * 1000 / (1 + board_fast_ppm * 1e-6)


def feed(mapper: ClockMapper, *, seconds: float, board_fast_ppm: float, seed: int, start_us: int = 0) -> None:
    """Heartbeats every 250 ms, arriving after the minimum latency plus USB and scheduling jitter (exponential,
    mean 300 µs) and, one time in ten, a much longer delay (a busy host)."""
    rng = random.Random(seed)
    for i in range(int(seconds * 4)):
        t_board_us = start_us + i * 250_000
        jitter_ns = rng.expovariate(1 / 300_000) + (rng.uniform(5e6, 50e6) if rng.random() < 0.1 else 0)
        mapper.observe(t_board_us, round(true_host_ns(t_board_us, board_fast_ppm) + MIN_LATENCY_NS + jitter_ns))


def host_faster_ppm(board_fast_ppm: float) -> float:
    return (1 / (1 + board_fast_ppm * 1e-6) - 1) * 1e6


@pytest.mark.parametrize("board_fast_ppm", [0.0, 120.0, -4800.0])  # a crystal, a resonator
def test_recovers_offset_and_drift(board_fast_ppm):
    mapper = ClockMapper()
    feed(mapper, seconds=40, board_fast_ppm=board_fast_ppm, seed=1)
    assert mapper.drift_ppm == pytest.approx(host_faster_ppm(board_fast_ppm), abs=1.0)
    for t_board_us in (1_000_000, 20_000_000, 39_000_000, 40_250_000):  # the last one extrapolated
        error_ns = mapper.to_host_ns(t_board_us) - true_host_ns(t_board_us, board_fast_ppm)
        # Late by the minimum latency, give or take the few µs the envelope sits above it.
        assert error_ns == pytest.approx(MIN_LATENCY_NS, abs=20_000)


def test_a_single_sample_gives_the_offset_two_give_the_line_through_them():
    mapper = ClockMapper(min_span_s=0.0)
    assert not mapper.ready
    with pytest.raises(RuntimeError):
        mapper.to_host_ns(0)
    mapper.observe(1000, 5_000_000)
    assert mapper.ready and mapper.drift_ppm == 0.0
    assert mapper.to_host_ns(3000) == 7_000_000
    mapper.observe(2000, 6_500_000)
    assert mapper.samples == 2
    assert (mapper.to_host_ns(1000), mapper.to_host_ns(2000)) == (5_000_000, 6_500_000)
    mapper.observe(2000, 6_000_000)  # the same board time again, sooner: the better sample replaces it
    assert mapper.to_host_ns(2000) == 6_000_000
    with pytest.raises(ValueError, match="before the previous"):
        mapper.observe(1500, 6_000_000)


def test_no_drift_before_the_minimum_span():
    mapper = ClockMapper(min_span_s=2.0)
    mapper.observe(0, 1_000_000)
    mapper.observe(1_900_000, 1_900_000_000 + 1_000_000 + 50_000)  # 50 µs later than the first: latency, or drift?
    assert mapper.drift_ppm == 0.0 and mapper.to_host_ns(1_900_000) == 1_900_000_000 + 1_000_000
    mapper.observe(2_000_000, 2_000_000_000 + 1_000_000 + 50_000)
    assert mapper.drift_ppm == pytest.approx(25.0)


def test_late_samples_do_not_pull_the_estimate():
    mapper = ClockMapper()
    for i in range(100):
        late_ns = 0 if i % 10 == 0 else 40_000_000  # nine lines in ten arrive 40 ms late
        mapper.observe(i * 100_000, OFFSET_NS + i * 100_000_000 + MIN_LATENCY_NS + late_ns)
    assert mapper.drift_ppm == pytest.approx(0.0, abs=1e-9)
    assert mapper.to_host_ns(5_000_000) == OFFSET_NS + 5_000_000_000 + MIN_LATENCY_NS


def test_follows_a_changing_oscillator():
    mapper = ClockMapper(window_s=20.0)
    feed(mapper, seconds=30, board_fast_ppm=0.0, seed=2)
    # The board warms up: from now on it runs 200 ppm fast. Only the last twenty seconds count.
    rng = random.Random(3)
    t0 = 30_000_000
    for i in range(160):
        t = t0 + i * 250_000
        host = true_host_ns(t0, 0.0) + (t - t0) * 1000 / 1.0002
        mapper.observe(t, round(host + MIN_LATENCY_NS + rng.expovariate(1 / 300_000)))
    assert mapper.drift_ppm == pytest.approx(host_faster_ppm(200.0), abs=2.0)


def test_reset_forgets():
    mapper = ClockMapper()
    feed(mapper, seconds=5, board_fast_ppm=300.0, seed=4)
    mapper.reset()
    assert not mapper.ready and mapper.samples == 0 and mapper.drift_ppm == 0.0
    mapper.observe(0, 42)
    assert mapper.offset_ns == 42


def test_rejects_nonsense_parameters():
    with pytest.raises(ValueError):
        ClockMapper(window_s=0)
    with pytest.raises(ValueError):
        ClockMapper(max_samples=1)
    with pytest.raises(ValueError):
        ClockMapper(window_s=2.0, min_span_s=2.0)
