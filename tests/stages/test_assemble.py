"""The frame-set assembler: synthetic rigs with exact ground truth (offsets, drifts, latencies, drops, missed
triggers, re-opens, run restarts, board resets), property tests, and sim cameras fired by the trigger emulator."""

from __future__ import annotations

import dataclasses
import queue
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapd.daemon.core.config import SyncConfig
from mocapd.daemon.stages.assemble import (
    ANCHOR_FRAMES,
    FrameSet,
    HardwareAssembler,
    IndexAssembler,
    SoftwareAssembler,
    make_assembler,
)
from mocapd.daemon.stages.detect import Centroids
from mocapd.drivers.trigger import Pulse

PERIOD_US = 5000
HOST0_NS = 10**12


def centroids(
    camera_id: str, frame_id: int, t_device_ns: int, t_host_ns: int, trigger_index: int | None = None
) -> Centroids:
    uv = np.zeros((1, 2))
    one = np.ones(1)
    return Centroids(
        camera_id, frame_id, trigger_index, t_device_ns, t_host_ns, uv, uv, one, one, one, np.zeros(1, np.uint8)
    )


@dataclasses.dataclass
class Cam:
    id: str
    offset_ns: int
    drift: float
    latency_ns: int
    counter: int = 0


@dataclasses.dataclass
class Scenario:
    """Events ``(t_host_ns, item)`` (a Pulse, Centroids, or ``("open", camera_id)``) in arrival order, and the
    truth: the pulse ``(run, index)`` of every frame, and per camera the expected counters."""

    events: list
    truth: dict
    delivered: dict
    gaps: dict
    misses: dict
    reopens: dict
    pulses: int


def make_scenario(
    seed: int,
    *,
    cameras: int = 3,
    runs: tuple[int, ...] = (40,),
    drop: float = 0.0,
    miss: float = 0.0,
    reopen: float = 0.0,
    board_reset_before_run: int | None = None,
    jitter_ns: int = 500_000,
) -> Scenario:
    rng = np.random.default_rng(seed)
    cams = [
        Cam(
            f"cam{i}",
            int(rng.integers(0, 10**12)),
            float(rng.uniform(-50e-6, 50e-6)),
            int(rng.integers(1_000_000, 3_000_000)),
        )
        for i in range(cameras)
    ]
    events, truth = [], {}
    delivered = {c.id: 0 for c in cams}
    gaps, misses, reopens = dict(delivered), dict(delivered), dict(delivered)
    last: dict[str, tuple[int, int] | None] = {c.id: None for c in cams}  # (counter, seq) of the last delivered
    true_us, board_offset_us, seq = 0, 1_000_000, 0
    for r, n in enumerate(runs, start=1):
        if board_reset_before_run == r:
            board_offset_us = 50_000 - true_us  # the board clock starts again
            last = {c.id: None for c in cams}
        for k in range(n):
            t = true_us + k * PERIOD_US
            t_board = t + board_offset_us
            host = HOST0_NS + t * 1000 + int(rng.integers(-200_000, 200_000))
            events.append((host + int(rng.integers(0, 300_000)), Pulse(r, k, t_board, host, 0, True)))
            for c in cams:
                if rng.random() < reopen:
                    c.counter, c.offset_ns = 0, int(rng.integers(0, 10**12))
                    events.append((host - 1, ("open", c.id)))
                    reopens[c.id] += 1
                    last[c.id] = None
                # Cameras armed before START expose on and deliver pulse 0 (the run-start anchor's premise).
                if rng.random() < miss and k > 0:
                    continue
                c.counter += 1
                if rng.random() < drop and k > 0:
                    continue
                t_dev = c.offset_ns + int((t_board + 250) * 1000 * (1 + c.drift))
                arrival = host + c.latency_ns + int(rng.integers(0, jitter_ns))
                item = centroids(c.id, c.counter, t_dev, arrival)
                events.append((arrival, item))
                truth[id(item)] = (r, k)
                delivered[c.id] += 1
                if last[c.id] is not None:
                    counter0, seq0 = last[c.id]
                    gaps[c.id] += c.counter - counter0 - 1
                    misses[c.id] += (seq - seq0) - (c.counter - counter0)
                last[c.id] = (c.counter, seq)
            seq += 1
        true_us += n * PERIOD_US + 1_000_000  # a second between runs
    events.sort(key=lambda e: e[0])
    return Scenario(events, truth, delivered, gaps, misses, reopens, seq)


def run(assembler, events, *, end_ns: int | None = None) -> list[FrameSet]:
    out = []
    for t, item in events:
        if isinstance(item, tuple):
            assembler.camera_opened(item[1])
            continue
        out += assembler.process(item, now_ns=t)
    out += assembler.poll(now_ns=end_ns if end_ns is not None else events[-1][0] + 10**10)
    return out


def assert_never_mixed(sets: list[FrameSet], truth: dict) -> None:
    seen = set()
    for fs in sets:
        for c in fs.centroids:
            if c is not None:
                assert truth[id(c)] == (fs.run, fs.index), f"{c.camera_id} frame {c.frame_id} in set {fs.index}"
                assert id(c) not in seen
                seen.add(id(c))


def hardware(cams=3, **kw) -> HardwareAssembler:
    """An assembler whose deadline (100 ms) outlasts a camera's anchoring (ANCHOR_FRAMES pulses), so that in a
    synthetic rig without stalls every frame makes its set."""
    return HardwareAssembler([f"cam{i}" for i in range(cams)], SyncConfig(**{"deadline_ms": 100.0, **kw}))


def test_clean_rig_gives_complete_sets_on_every_pulse():
    sc = make_scenario(1, runs=(60,))
    a = hardware()
    sets = run(a, sc.events)
    assert [fs.frame for fs in sets] == list(range(60)) and [fs.index for fs in sets] == list(range(60))
    assert all(fs.complete for fs in sets)
    assert_never_mixed(sets, sc.truth)
    for fs in sets:
        assert fs.t_complete_ns == max(c.t_host_ns for c in fs.centroids)
        assert fs.skew_ns is None and len(fs.uv_px()) == 3
    for cid, s in a.stats.items():
        assert (s.matched, s.dropped, s.out_of_sync, s.anchors) == (60, 0, 0, 1)
        assert 1_000_000 <= a.latency_ns(cid) <= 3_500_000


def test_drops_and_missed_triggers_are_told_apart():
    sc = make_scenario(2, runs=(300,), drop=0.1, miss=0.1)
    a = hardware()
    sets = run(a, sc.events)
    assert_never_mixed(sets, sc.truth)
    assert len(sets) == 300
    for cid, s in a.stats.items():
        assert s.matched == sc.delivered[cid] and s.dropped == 300 - sc.delivered[cid]
        assert s.counter_gaps == sc.gaps[cid] > 0 and s.missed_triggers == sc.misses[cid] > 0
        assert s.out_of_sync == s.unmatched == s.late == 0


def test_runs_restarting_at_index_zero_and_a_board_reset_keep_sets_apart():
    sc = make_scenario(3, runs=(30, 30, 30), board_reset_before_run=3, drop=0.05)
    a = hardware()
    sets = run(a, sc.events)
    assert [(fs.run, fs.index) for fs in sets] == [(r, k) for r in (1, 2, 3) for k in range(30)]
    assert [fs.frame for fs in sets] == list(range(90))
    assert_never_mixed(sets, sc.truth)
    assert all(s.anchors == 2 for s in a.stats.values())  # once, and again after the board reset


def test_reopened_cameras_are_anchored_again():
    sc = make_scenario(4, runs=(200,), reopen=0.02, drop=0.02, miss=0.02)
    a = hardware()
    sets = run(a, sc.events)
    assert_never_mixed(sets, sc.truth)
    for cid, s in a.stats.items():
        # A re-open forgets the frames still waiting for the anchor of the session before.
        assert s.matched + s.unmatched == sc.delivered[cid] and s.late == 0
        assert s.unmatched <= (ANCHOR_FRAMES - 1) * sc.reopens[cid]
        assert 1 <= s.anchors <= sc.reopens[cid] + 1
        assert s.counter_gaps == sc.gaps[cid] and s.missed_triggers == sc.misses[cid]


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    drop=st.floats(0, 0.3),
    miss=st.floats(0, 0.3),
    reopen=st.floats(0, 0.05),
    runs=st.lists(st.integers(1, 40), min_size=1, max_size=3),
    reset=st.sampled_from([None, 2, 3]),
)
def test_random_faults_never_mix_or_misplace_frames(seed, drop, miss, reopen, runs, reset):
    sc = make_scenario(seed, runs=tuple(runs), drop=drop, miss=miss, reopen=reopen, board_reset_before_run=reset)
    a = hardware()
    sets = run(a, sc.events)
    assert [fs.frame for fs in sets] == list(range(sc.pulses))
    assert_never_mixed(sets, sc.truth)
    for cid, s in a.stats.items():
        assert s.out_of_sync == 0
        assert s.matched + s.late + s.unmatched == s.frames == sc.delivered[cid]
        assert s.matched + s.dropped == sc.pulses
        # Frames are lost only while a camera waits to be anchored: fewer than a window of them per anchoring,
        # per re-open and per pause of the trigger (a run's end).
        assert s.late + s.unmatched <= (ANCHOR_FRAMES - 1) * (s.anchors + sc.reopens[cid] + len(runs))


def test_a_clock_that_goes_back_without_notice_reanchors_and_a_counter_wrap_does_not():
    sc = make_scenario(5, cameras=1, runs=(40,))
    wrapped = []
    for t, e in sc.events:
        if isinstance(e, Centroids):
            fid = e.frame_id if e.frame_id <= 20 else e.frame_id - 20  # the counter restarts at 1
            dev = e.t_device_ns if e.frame_id <= 30 else e.t_device_ns - 10**11  # the clock steps back at 31
            new = dataclasses.replace(e, frame_id=fid, t_device_ns=dev)
            sc.truth[id(new)] = sc.truth[id(e)]
            e = new
        wrapped.append((t, e))
    a = hardware(cams=1)
    sets = run(a, wrapped)
    assert_never_mixed(sets, sc.truth)
    s = a.stats["cam0"]
    assert s.matched == 40 and s.anchors == 2 and s.out_of_sync == 0


def test_frames_between_pulses_are_out_of_sync_and_three_in_a_row_reanchor():
    a = hardware(cams=1)
    pulses = [Pulse(1, k, 1_000_000 + k * PERIOD_US, HOST0_NS + k * PERIOD_US * 1000, 0, True) for k in range(30)]
    out = []
    for k, p in enumerate(pulses):
        out += a.process(p, now_ns=p.t_host_ns)
        shift_us = 2500 if 12 <= k < 15 else 0  # half a period off, three times
        c = centroids("cam0", k + 1, 7 * 10**9 + (k * PERIOD_US + shift_us) * 1000, p.t_host_ns + 2_000_000)
        out += a.process(c, now_ns=c.t_host_ns)
    out += a.poll(now_ns=pulses[-1].t_host_ns + 10**9)
    s = a.stats["cam0"]
    assert (s.out_of_sync, s.anchors, s.matched, s.late, s.unmatched) == (3, 2, 27, 0, 0)
    assert [fs.present for fs in out][11:16] == [("cam0",), (), (), (), ("cam0",)]


def test_frames_that_know_their_trigger_index_use_it():
    a = hardware(cams=1)
    out = []
    for k in range(5):
        p = Pulse(1, k, k * PERIOD_US, HOST0_NS + k * 10**6, 0, True)
        out += a.process(p, now_ns=p.t_host_ns)
        # The host time says nothing here (all frames arrive late together); the index decides.
    for k in (0, 1, 3, 4):
        c = centroids("cam0", k + 1, 10**9 + k * 5_000_000, HOST0_NS + 5 * 10**6, trigger_index=k)
        out += a.process(c, now_ns=c.t_host_ns)
    out += a.poll(now_ns=HOST0_NS + 10**9)
    assert [fs.centroids[0].frame_id if fs.centroids[0] else None for fs in out] == [1, 2, None, 4, 5]
    assert a.stats["cam0"].counter_gaps == 1


def test_a_trigger_index_of_a_run_not_heard_of_yet_waits_for_it():
    a = hardware(cams=1)
    out = []
    for run_, start_ns in ((1, HOST0_NS), (2, HOST0_NS + 5 * 10**9)):
        for k in range(300 if run_ == 1 else 5):
            p = Pulse(run_, k, (start_ns - HOST0_NS) // 1000 + k * PERIOD_US, start_ns + k * PERIOD_US * 1000, 0, True)
            if run_ == 2 and k == 0:  # the frame of run 2's first pulse comes before any report of run 2
                c = centroids("cam0", 400, 9 * 10**9, p.t_host_ns + 100_000, trigger_index=0)
                out += a.process(c, now_ns=c.t_host_ns)
            out += a.process(p, now_ns=p.t_host_ns)
    out += a.poll(now_ns=HOST0_NS + 10**10)
    (placed,) = [fs for fs in out if fs.present]
    assert (placed.run, placed.index) == (2, 0) and a.stats["cam0"].late == 0


def test_deadline_lost_camera_and_late_frames():
    a = HardwareAssembler(["cam0", "cam1"], SyncConfig(deadline_ms=10.0))
    pulses = [Pulse(1, k, k * PERIOD_US, HOST0_NS + k * PERIOD_US * 1000, 0, True) for k in range(3)]

    def frame(cid, k, delay_ms=2):
        return centroids(
            cid, k + 1, 10**9 + k * PERIOD_US * 1000, pulses[k].t_host_ns + delay_ms * 1_000_000, trigger_index=k
        )

    a.process(pulses[0], now_ns=pulses[0].t_host_ns)
    assert a.next_deadline_ns == HOST0_NS + 10_000_000
    assert a.process(frame("cam0", 0), now_ns=HOST0_NS + 2_000_000) == []
    (fs,) = a.process(frame("cam1", 0, 3), now_ns=HOST0_NS + 3_000_000)
    assert fs.complete and fs.t_complete_ns == HOST0_NS + 3_000_000
    a.process(pulses[1], now_ns=pulses[1].t_host_ns)
    a.process(frame("cam0", 1), now_ns=pulses[1].t_host_ns + 2_000_000)
    (fs,) = a.poll(now_ns=pulses[1].t_host_ns + 10_000_000)  # cam1 did not make it
    assert not fs.complete and fs.present == ("cam0",) and fs.t_complete_ns == pulses[1].t_host_ns + 10_000_000
    assert a.process(frame("cam1", 1, 11), now_ns=pulses[1].t_host_ns + 11_000_000) == []
    assert a.stats["cam1"].late == 1 and a.stats["cam1"].dropped == 1
    a.camera_lost("cam1")
    a.process(pulses[2], now_ns=pulses[2].t_host_ns)
    c = frame("cam0", 2)
    (fs,) = a.process(c, now_ns=c.t_host_ns)  # no wait for the lost camera
    assert fs.index == 2 and fs.present == ("cam0",) and fs.t_complete_ns == c.t_host_ns
    with pytest.raises(ValueError, match="unknown camera 'cam9'"):
        a.camera_lost("cam9")


def test_a_pulse_while_every_camera_is_lost_is_an_empty_set_at_once():
    """Every camera lost (a rig of camera nodes none of which is admitted yet): each pulse is a set of no camera,
    released when it is polled, and the cameras' dropped counters count it."""
    a = HardwareAssembler(["cam0", "cam1"], SyncConfig(deadline_ms=10.0))
    a.camera_lost("cam0")
    a.camera_lost("cam1")
    pulse = Pulse(1, 0, 0, HOST0_NS, 0, True)
    (fs,) = a.process(pulse, now_ns=HOST0_NS + 1000)
    assert fs.present == () and fs.t_complete_ns == HOST0_NS + 1000
    assert a.stats["cam0"].dropped == a.stats["cam1"].dropped == 1


def _three_pulses_heard():
    """Two cameras whose three pulses the assembler has heard (deadline 100 ms); the pulses; and each camera's frame
    of pulse k, 2 ms after it."""
    a = HardwareAssembler(["cam0", "cam1"], SyncConfig(deadline_ms=100.0))
    pulses = [Pulse(1, k, k * PERIOD_US, HOST0_NS + k * PERIOD_US * 1000, 0, True) for k in range(3)]

    def frame(cid, k):
        return centroids(cid, k + 1, 10**9 + k * PERIOD_US * 1000, pulses[k].t_host_ns + 2_000_000)

    for k in range(3):
        a.process(pulses[k], now_ns=pulses[k].t_host_ns)
    return a, pulses, frame


def test_a_set_does_not_wait_for_a_frame_its_camera_went_past():
    a, pulses, frame = _three_pulses_heard()
    got = [
        fs
        for item in (frame("cam0", 0), frame("cam1", 0), frame("cam0", 1), frame("cam0", 2))
        for fs in a.process(item, now_ns=item.t_host_ns)
    ]
    assert [fs.index for fs in got] == [0]  # set 1 waits: cam1 may still bring its frame
    later = frame("cam1", 2)  # cam1's frame of pulse 1 was lost (its counter skips)
    got = a.process(later, now_ns=later.t_host_ns + 1000)
    assert [(fs.index, fs.present) for fs in got] == [(1, ("cam0",)), (2, ("cam0", "cam1"))]
    assert got[0].t_complete_ns == later.t_host_ns + 1000 < pulses[1].t_host_ns + 100_000_000
    assert a.stats["cam1"].counter_gaps == 1 and a.stats["cam1"].dropped == 1


def test_a_set_no_camera_made_is_final_when_every_camera_went_past_it():
    """Its completion time is when that was known, not its deadline: a time still to come would be a lie (the
    subscriber's latency came out negative)."""
    a, pulses, frame = _three_pulses_heard()
    got = [
        fs
        for item in (frame("cam0", 0), frame("cam1", 0), frame("cam0", 2))
        for fs in a.process(item, now_ns=item.t_host_ns)
    ]
    assert [fs.index for fs in got] == [0]
    later = frame("cam1", 2)  # neither camera made pulse 1
    now_ns = later.t_host_ns + 1000
    got = a.process(later, now_ns=now_ns)
    assert [(fs.index, fs.present) for fs in got] == [(1, ()), (2, ("cam0", "cam1"))]
    assert got[0].t_complete_ns == now_ns < pulses[1].t_host_ns + 100_000_000


def test_a_camera_opened_mid_run_is_anchored_by_host_time_despite_a_slow_first_frame():
    """Opened at pulse 10, its first frame arrives three periods late (a busy start); the anchoring window finds
    the fast ones."""
    a = hardware(cams=1)
    out = []
    for k in range(30):
        p = Pulse(1, k, k * PERIOD_US, HOST0_NS + k * PERIOD_US * 1000, 0, True)
        if k == 10:
            a.camera_opened("cam0")
        out += a.process(p, now_ns=p.t_host_ns)
        if k >= 10:
            delay_ns = 17_000_000 if k == 10 else 1_500_000
            c = centroids("cam0", k - 9, 3 * 10**9 + k * PERIOD_US * 1000, p.t_host_ns + delay_ns)
            out += a.process(c, now_ns=c.t_host_ns)
    out += a.poll(now_ns=HOST0_NS + 10**9)
    assert [fs.centroids[0].frame_id if fs.centroids[0] else None for fs in out] == [None] * 10 + list(range(1, 21))
    assert a.stats["cam0"].anchors == 1


def test_a_camera_idle_at_a_run_start_is_anchored_on_pulse_zero_however_slow():
    """A steady delay of three periods (a loaded host) would fool host-time anchoring; the run start does not."""
    a = hardware(cams=1)
    out = []
    for k in range(20):
        p = Pulse(1, k, k * PERIOD_US, HOST0_NS + k * PERIOD_US * 1000, 0, True)
        out += a.process(p, now_ns=p.t_host_ns)
        c = centroids("cam0", k + 1, 3 * 10**9 + k * PERIOD_US * 1000, p.t_host_ns + 16_000_000)
        out += a.process(c, now_ns=c.t_host_ns)
    out += a.poll(now_ns=HOST0_NS + 10**9)
    assert [fs.centroids[0].frame_id for fs in out] == list(range(1, 21))


def test_the_config_picks_the_mode():
    assert type(make_assembler(["a"], SyncConfig(mode="software"))) is SoftwareAssembler
    assert type(make_assembler(["a"], SyncConfig())) is HardwareAssembler
    with pytest.raises(ValueError, match="unique"):
        make_assembler(["a", "a"], SyncConfig())


def test_software_sync_groups_by_time_and_reports_the_skew():
    rng = np.random.default_rng(7)
    phases_ns = [0, 1_200_000, -900_000]
    offsets = [int(rng.integers(0, 10**12)) for _ in phases_ns]
    events, truth = [], {}
    for n in range(100):
        for i, (phase, offset) in enumerate(zip(phases_ns, offsets)):
            if i == 2 and n % 10 == 5:
                continue  # cam2 drops every tenth frame
            t_exp = HOST0_NS + n * 10_000_000 + phase
            arrival = t_exp + 3_000_000 + int(rng.integers(0, 2_000_000))  # one-sided delivery jitter
            c = centroids(f"cam{i}", n + 1, offset + t_exp - HOST0_NS, arrival)
            events.append((arrival, c))
            truth[id(c)] = n
    events.sort(key=lambda e: e[0])
    a = SoftwareAssembler(["cam0", "cam1", "cam2"], SyncConfig(software_tolerance_ms=4.0))
    sets = run(a, events)
    assert len(sets) == 100 and [fs.frame for fs in sets] == list(range(100))
    for fs in sets:
        assert len({truth[id(c)] for c in fs.centroids if c is not None}) == 1
    assert sum(not fs.complete for fs in sets) == 10 and a.stats["cam2"].counter_gaps == 10
    # The skew is the true phase spread (2.1 ms), to the jitter of the clock envelope, once it has settled.
    skews = [fs.skew_ns for fs in sets[20:] if fs.complete]
    assert np.allclose(skews, 2_100_000, atol=200_000)
    assert a.stats["cam0"].dropped == 0 and a.stats["cam2"].dropped == 10


def assemble_live(assembler, items: queue.SimpleQueue, n: int, *, timeout_s: float = 10.0) -> list[FrameSet]:
    """The runtime's loop, in short: feed what the threads put in ``items`` until ``n`` sets are out."""
    sets: list[FrameSet] = []
    deadline = time.monotonic() + timeout_s
    while len(sets) < n and time.monotonic() < deadline:
        try:
            item = items.get(timeout=0.05)
        except queue.Empty:
            item = None
        sets += assembler.process(item, now_ns=time.monotonic_ns())
    return sets


def test_sim_cameras_on_the_emulators_pulses_with_faults():
    """Sim cameras (no trigger index, like GigE) exposed by the trigger emulator through the host driver, each in
    its own thread with detection, as the runtime will run them: every placed frame is on the pulse that really
    exposed it (``camera.exposures``), and the counters tell the injected faults apart."""
    from mocapd.daemon.stages.detect import Detector
    from mocapd.drivers.camera import TriggerMode
    from mocapd.drivers.trigger import TriggerBoard, TriggerSettings
    from mocapd.sim import rig
    from mocapd.sim.trigger_emulator import TriggerEmulator
    from mocapd.sim.world import FaultSpec, SimSpec, SimWorld

    # (Seeded: the faults spare pulse 0, which the cameras, armed before START, anchor on.)
    faults = (
        FaultSpec("cam0", drop=0.05),
        FaultSpec("cam1", miss_trigger=0.05),
        FaultSpec("cam2", late=0.01, late_ms=700.0),
    )
    w = SimWorld(SimSpec(seed=3, rig=rig.RigSpec(cameras=3, resolution=(320, 256), focal_px=300.0), faults=faults))
    ids = ["cam0", "cam1", "cam2"]
    cams = [w.camera(cid) for cid in ids]
    items: queue.SimpleQueue = queue.SimpleQueue()
    stop = threading.Event()

    def capture(cam):
        detector = Detector()
        while not stop.is_set():
            try:
                for frame in cam.frames(timeout_s=0.2):
                    with frame:
                        items.put(detector.process(frame))
            except Exception as e:  # DeviceTimeout between runs ends one frames() call
                if not stop.is_set() and type(e).__name__ != "DeviceTimeout":
                    raise

    n = 200
    # A deadline long enough that only the injected lateness makes frames late on this shared machine.
    assembler = HardwareAssembler(ids, SyncConfig(deadline_ms=500.0))
    with TriggerEmulator() as emulator:
        emulator.add_trigger_listener(w.line.fire)
        with (
            TriggerBoard(f"serial://{emulator.port_path}", TriggerSettings(rate_hz=100)) as board,
            board.subscribe() as stream,
        ):
            for cam in cams:
                cam.configure(trigger_mode=TriggerMode.EXTERNAL)
                cam.open()
            threads = [threading.Thread(target=capture, args=(cam,), daemon=True) for cam in cams]
            for t in threads:
                t.start()

            def forward():
                while not stop.is_set():
                    for p in stream.drain():
                        items.put(p)
                    stop.wait(0.001)

            forwarder = threading.Thread(target=forward, daemon=True)
            forwarder.start()
            board.arm()
            board.start(n)
            sets = assemble_live(assembler, items, n)
            stop.set()
            for t in (*threads, forwarder):
                t.join(timeout=2)
            for cam in cams:
                cam.close()
    assert [fs.index for fs in sets] == list(range(n))
    truth = {
        id(c): (1, cam.exposures[c.frame_id].pulse)
        for fs in sets
        for c, cam in zip(fs.centroids, cams)
        if c is not None
    }
    assert_never_mixed(sets, truth)
    s = assembler.stats
    exposed = {cid: [e.pulse for e in cam.exposures.values()] for cid, cam in zip(ids, cams)}
    assert s["cam1"].missed_triggers == n - len(exposed["cam1"]) > 0 and s["cam1"].counter_gaps == 0
    assert s["cam0"].counter_gaps == n - s["cam0"].frames > 0 and s["cam0"].missed_triggers == 0
    for cid in ("cam0", "cam1"):
        # Only frames that came in a burst while the camera was being anchored (a busy start) are left out.
        assert s[cid].late == s[cid].out_of_sync == 0 and s[cid].matched + s[cid].unmatched == s[cid].frames
        assert s[cid].unmatched < ANCHOR_FRAMES
    assert s["cam2"].late > 0 and s["cam2"].matched + s["cam2"].late == s["cam2"].frames
    assert all(x.anchors == 1 for x in s.values())


def test_software_sync_of_free_running_sim_cameras_reports_their_true_skew():
    """Two sim cameras free-running at 100 Hz on their own (drifting) clocks, paced in real time: each set holds
    one frame of each, and its skew is the true offset of their exposures on the host clock."""
    from mocapd.daemon.stages.detect import Detector
    from mocapd.sim import rig
    from mocapd.sim.world import SimSpec, SimWorld

    w = SimWorld(SimSpec(seed=4, rig=rig.RigSpec(cameras=2, resolution=(160, 128), focal_px=150.0)), realtime=True)
    cams = [w.camera("cam0"), w.camera("cam1")]
    items: queue.SimpleQueue = queue.SimpleQueue()
    stop = threading.Event()

    def capture(cam):
        detector = Detector()
        for frame in cam.frames(timeout_s=1.0):
            with frame:
                items.put(detector.process(frame))
            if stop.is_set():
                return

    for cam in cams:
        cam.configure(rate_hz=100.0)
        cam.open()
    threads = [threading.Thread(target=capture, args=(cam,), daemon=True) for cam in cams]
    for t in threads:
        t.start()
    assembler = SoftwareAssembler(["cam0", "cam1"], SyncConfig(software_tolerance_ms=4.0, deadline_ms=50.0))
    sets = assemble_live(assembler, items, 200)
    stop.set()
    for t in threads:
        t.join(timeout=2)
    for cam in cams:
        cam.close()
    assert len(sets) == 200

    def exposed_ns(cam, c):  # mid-exposure on the host clock, as the sim paced it
        return cam._started_ns + int(cam.exposures[c.frame_id].t_s * 1e9)

    # The clock envelope (lowest delivery delay seen) needs samples: judge the last 100 of 200 sets (2 s at 100 Hz).
    # How many of them are complete depends on the cameras' true skew (set by when each opened, and their drifts)
    # against the 4 ms tolerance, and on thread scheduling on this 2-core machine: a majority must be, and every
    # complete one must report its true skew.
    settled = [fs for fs in sets[100:] if fs.complete]
    assert len(settled) >= 50
    for fs in settled:
        true_skew = abs(exposed_ns(cams[0], fs.centroids[0]) - exposed_ns(cams[1], fs.centroids[1]))
        assert true_skew <= 4_000_000
        assert abs(fs.skew_ns - true_skew) < 1_000_000  # the clock envelope is good to a delivery jitter
    assert all(s.unmatched == s.out_of_sync == 0 for s in assembler.stats.values())


# --- index sync ------------------------------------------------------------------------------------------------


@given(st.randoms(use_true_random=False), st.integers(0, 3))
@settings(max_examples=50, deadline=None)
def test_index_sync_groups_by_index_whatever_order_and_pace_the_cameras_come_in(rnd, lost_at):
    """Three recordings, one lacking index 5, read in a random interleaving (as camera threads opened at any time
    and reading at any pace deliver them): every set holds exactly the frames of its index, in order, none is
    mixed or lost; a camera at its end (lost) is no longer waited for."""
    ids = ("side", "front", "overhead")
    n = 12
    streams = {cid: [k for k in range(n) if not (cid == "front" and k == 5)] for cid in ids}
    streams["overhead"] = streams["overhead"][: n - lost_at]  # ends early
    assembler = IndexAssembler(ids)
    order = [cid for cid, ks in streams.items() for _ in ks]
    rnd.shuffle(order)
    position = dict.fromkeys(ids, 0)
    sets = []
    for cid in order:
        k = streams[cid][position[cid]]
        position[cid] += 1
        sets += assembler.process(centroids(cid, 1000 + k, 0, k, trigger_index=k), now_ns=0)
    assembler.camera_lost("overhead")  # the end of its recording
    sets += assembler.process(None, now_ns=0)
    assembler.camera_lost("side")
    assembler.camera_lost("front")
    sets += assembler.process(None, now_ns=0)
    assert [fs.index for fs in sets] == list(range(n)) == [fs.frame for fs in sets]
    for fs in sets:
        assert {cid for cid in fs.present} == {cid for cid in ids if fs.index in streams[cid]}
        assert all(c.trigger_index == fs.index and c.frame_id == 1000 + fs.index for c in fs.centroids if c)
    assert assembler.stats["front"].dropped == 1 and assembler.stats["front"].counter_gaps == 1
    assert assembler.next_deadline_ns is None


def test_index_sync_gives_an_index_no_recording_has_as_an_empty_set_final_when_known():
    assembler = IndexAssembler(("a", "b"))
    sets = []
    for k in (0, 1, 3):
        for cid in ("a", "b"):
            sets += assembler.process(centroids(cid, k, 0, 10 * k, trigger_index=k), now_ns=1000 + k)
    assert [(fs.index, fs.present) for fs in sets] == [(0, ("a", "b")), (1, ("a", "b")), (2, ()), (3, ("a", "b"))]
    assert sets[2].t_complete_ns == 1003  # when index 3 came from both: not a deadline to come


def test_index_sync_discards_frames_without_an_index_or_going_back():
    assembler = IndexAssembler(("a", "b"))
    assert assembler.process(centroids("a", 0, 0, 0, trigger_index=None), now_ns=0) == []
    assembler.process(centroids("a", 1, 0, 0, trigger_index=3), now_ns=0)
    assembler.process(centroids("a", 2, 0, 0, trigger_index=3), now_ns=0)
    (fs,) = assembler.process(centroids("b", 1, 0, 0, trigger_index=3), now_ns=0)
    assert fs.index == 3 and fs.complete
    assembler.process(centroids("b", 2, 0, 0, trigger_index=2), now_ns=0)
    assert assembler.stats["a"].out_of_sync == 2 and assembler.stats["b"].out_of_sync == 1
