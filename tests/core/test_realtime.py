"""Real-time scheduling (``pipeline.realtime_priority``): what the kernel says of the threads and processes, in
this process and in a daemon; and, where it is not permitted, a warning and normal priority."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from daemon_support import SMALL, SYNC, DaemonProcess

from mocapd.daemon.cli import run
from mocapd.daemon.core import config, realtime
from mocapd.daemon.core.config import DaemonConfig
from mocapd.sim import rig
from mocapd.sim.render_workers import RenderWorkers
from mocapd.sim.world import SimSpec


def policy_of(pid: int, tid: int | None = None) -> tuple[int, int]:
    """``(policy, real-time priority)`` of a process's main thread, or of its thread ``tid``."""
    path = Path(f"/proc/{pid}") / ("" if tid is None else f"task/{tid}") / "stat"
    fields = path.read_text().rsplit(")", 1)[1].split()
    return int(fields[38]), int(fields[37])


def in_thread(job):
    """``job()`` in a new thread (which the test can put under SCHED_FIFO without touching pytest's own); its
    result."""
    out = []
    t = threading.Thread(target=lambda: out.append(job()))
    t.start()
    t.join()
    return out[0]


needs_rt = pytest.mark.skipif(
    not realtime.permitted(5),
    reason="real-time scheduling is not permitted here (no CAP_SYS_NICE, and RLIMIT_RTPRIO is below 5)",
)


@needs_rt
def test_the_thread_and_what_it_starts_go_fifo_and_normal_takes_it_back():
    def job():
        assert realtime.use(5)
        mine = policy_of(os.getpid(), threading.get_native_id())
        started = in_thread(lambda: policy_of(os.getpid(), threading.get_native_id()))
        child = subprocess.run(
            [sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        realtime.normal()
        back = policy_of(os.getpid(), threading.get_native_id())
        return mine, started, int(child), back

    mine, started, child, back = in_thread(job)
    assert mine == started == (os.SCHED_FIFO, 5) and child == os.SCHED_FIFO
    assert back == (os.SCHED_OTHER, 0)
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # pytest's own thread untouched


def test_priority_0_leaves_the_thread_as_it_is():
    assert in_thread(lambda: (realtime.use(0), os.sched_getscheduler(0))) == (False, os.SCHED_OTHER)


@pytest.mark.skipif(
    os.geteuid() == 0 and not shutil.which("setpriv"),
    reason="no setpriv (util-linux), to take CAP_SYS_NICE away from root",
)
def test_where_it_is_not_permitted_a_warning_says_what_would_permit_it():
    code = (
        "import logging, os, resource; from mocapd.daemon.core import realtime; logging.basicConfig(); "
        "resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0)); "
        "print(realtime.permitted(7), realtime.use(7), os.sched_getscheduler(0))"
    )
    without_cap = ["setpriv", "--bounding-set", "-sys_nice", "--inh-caps", "-sys_nice"] if os.geteuid() == 0 else []
    result = subprocess.run([*without_cap, sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["False", "False", str(os.SCHED_OTHER)]
    assert "pipeline.realtime_priority = 7" in result.stderr and "LimitRTPRIO=" in result.stderr


@needs_rt
@pytest.mark.slow
def test_a_daemon_runs_its_processing_worker_fifo_its_threads_one_below_and_the_render_workers_idle(tmp_path):
    daemon = DaemonProcess(tmp_path, scenario=SMALL, extra=SYNC + "[pipeline]\nrealtime_priority = 3\n")
    with daemon:
        pid = daemon.process.pid
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not any("running:" in line for line in daemon.log_lines):
            time.sleep(0.1)
        assert any("the daemon runs under SCHED_FIFO at priority 2" in line for line in daemon.log_lines)
        threads = {
            Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip() + f" {tid}": policy_of(pid, int(tid))
            for tid in os.listdir(f"/proc/{pid}/task")
        }
        children = [
            int(c)
            for t in os.listdir(f"/proc/{pid}/task")
            for c in Path(f"/proc/{pid}/task/{t}/children").read_text().split()
        ]
        kinds = {c: Path(f"/proc/{c}/cmdline").read_bytes() for c in children}
        workers = [c for c, cmd in kinds.items() if b"process_worker" in cmd]
        renderers = [c for c, cmd in kinds.items() if b"render_workers" in cmd]
        worker_threads = {
            Path(f"/proc/{workers[0]}/task/{t}/comm").read_text().strip() + f" {t}": policy_of(workers[0], int(t))
            for t in os.listdir(f"/proc/{workers[0]}/task")
        }
        renderer_policies = [policy_of(c) for c in renderers]
    fifo = [name for name, policy in threads.items() if policy == (os.SCHED_FIFO, 2)]
    assert set(threads.values()) <= {(os.SCHED_FIFO, 2), (os.SCHED_OTHER, 0)}
    # the main thread, the runtime's (8 cameras, assembler, processing, control, trigger, the worker's answers, the
    # emulated board's 3) and libzmq's 2; the pools the daemon's native libraries started at import (OpenBLAS's,
    # OpenCV's) stay normal, and idle; the worker's, started after, inherit it
    assert len(fifo) >= 1 + 13 + 3 + 2 and sum(name.startswith("ZMQbg") for name in fifo) == 2, sorted(threads.items())
    # the worker one above, the frame set's last stage first: its main thread and libzmq's; the pools its libraries
    # started at import, before it raised its own priority, stay at the daemon's, and idle
    assert len(workers) == 1 and set(worker_threads.values()) <= {(os.SCHED_FIFO, 2), (os.SCHED_FIFO, 3)}
    raised = [name for name, policy in worker_threads.items() if policy == (os.SCHED_FIFO, 3)]
    assert len(raised) == 1 + 2 and sum(name.startswith("ZMQbg") for name in raised) == 2, sorted(
        worker_threads.items()
    )
    assert len(renderers) == 2 and set(renderer_policies) == {(os.SCHED_IDLE, 0)}


@pytest.mark.parametrize("priority", [0, pytest.param(4, marks=needs_rt)])
@pytest.mark.parametrize(
    "centroids_only, beside_realtime, policy, nice",
    [
        (False, True, (os.SCHED_IDLE, 0), 0),
        (False, False, (os.SCHED_OTHER, 0), 10),
        (True, True, (os.SCHED_OTHER, 0), 0),
        (True, False, (os.SCHED_OTHER, 0), 0),
    ],
)
def test_render_workers_are_scheduled_for_what_they_stand_in_for_whoever_starts_them(
    priority, centroids_only, beside_realtime, policy, nice
):
    """Rendering (the cameras' sensors): idle beside a real-time frame path, in the background beside a normal one;
    computing centroids (the cameras' own processors): at normal priority, whatever the thread that starts them runs
    at (real-time at 4, say)."""
    spec = SimSpec(
        rig=rig.RigSpec(cameras=2, resolution=(64, 48)),
        render_processes=1,
        frame_buffers=2,
        centroids_only=centroids_only,
    )

    def job():
        assert realtime.use(priority) == bool(priority)
        return RenderWorkers(spec, 2, beside_realtime=beside_realtime)

    workers = in_thread(job)
    try:
        if centroids_only:  # set up and serving
            assert workers.sense(0, 1.0)()[0].shape[1] == 2
        else:
            assert workers.expose(0, 1.0, exposure_us=500.0, gain_db=0.0)().shape == (48, 64)
        assert [policy_of(p.pid) for p in workers._processes] == [policy]
        assert [os.getpriority(os.PRIO_PROCESS, p.pid) for p in workers._processes] == [nice]
    finally:
        workers.close()


@pytest.mark.parametrize(
    "priority, policy",
    [
        pytest.param(
            20,
            os.SCHED_IDLE,
            marks=pytest.mark.skipif(
                not realtime.permitted(20),
                reason="real-time "
                "scheduling at 20 is not permitted here (no CAP_SYS_NICE, and RLIMIT_RTPRIO is below 20)",
            ),
        ),
        (0, os.SCHED_OTHER),
    ],
)
def test_the_sim_runs_its_render_workers_idle_beside_a_real_time_frame_path_only(tmp_path, priority, policy):
    """Beside a daemon at normal priority, SCHED_IDLE render workers would wait for its threads and lose frames:
    they run at nice 10 (and a priority that is not permitted leaves the daemon at normal priority:
    realtime.permitted)."""
    (tmp_path / "scenario.toml").write_text(SMALL)
    cfg = config.loads(
        DaemonConfig,
        f'[capture]\nsim = "{tmp_path / "scenario.toml"}"\n[pipeline]\nrealtime_priority = {priority}\n',
        source="test",
    )
    _, world = run.sim_config(cfg, rate_hz=20.0)
    try:
        assert [policy_of(p.pid) for p in world._workers._processes] == [(policy, 0)] * 2
    finally:
        world.close()


# --- the CPU latency QoS (pipeline.cpu_latency_us) -------------------------------------------------------------


def loosest_held() -> int:
    """:func:`realtime.cpu_latency_bound_us`, skipping the test when another process already holds the processors
    at 0 or 1 µs, which leaves no tighter bound to ask for."""
    before = realtime.cpu_latency_bound_us()
    if before <= 1:
        pytest.skip(f"another process holds the processors' wake-up at {before} µs")
    return before


needs_qos = pytest.mark.skipif(
    not os.access(realtime.CPU_LATENCY, os.R_OK | os.W_OK),
    reason=f"{realtime.CPU_LATENCY} is missing or not this user's to read and write "
    "(root's, unless a udev rule says otherwise)",
)


@needs_qos
def test_a_cpu_latency_request_holds_while_its_file_is_open():
    before = loosest_held()
    target = min(before - 1, 1234)
    fd = realtime.hold_cpu_latency(target)
    try:
        assert realtime.cpu_latency_bound_us() == target
    finally:
        os.close(fd)
    assert realtime.cpu_latency_bound_us() == before


def test_without_the_device_a_warning_says_what_would_permit_it(tmp_path, caplog):
    assert realtime.hold_cpu_latency(0, device=str(tmp_path / "cpu_dma_latency")) is None
    assert "pipeline.cpu_latency_us = 0: cannot open" in caplog.text and "99-mocapd.rules" in caplog.text


@needs_qos
@pytest.mark.slow
def test_a_daemon_holds_its_cpu_latency_request_while_it_runs_and_lets_go_when_it_stops(tmp_path):
    before = loosest_held()
    target = min(before - 1, 7)
    daemon = DaemonProcess(tmp_path, scenario=SMALL, extra=SYNC + f"[pipeline]\ncpu_latency_us = {target}\n")
    with daemon:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not any("running:" in line for line in daemon.log_lines):
            time.sleep(0.1)
        fds = Path(f"/proc/{daemon.process.pid}/fd")
        held = [fd for fd in fds.iterdir() if os.readlink(fd) == realtime.CPU_LATENCY]
        running = realtime.cpu_latency_bound_us()
        assert daemon.stop() == 0, daemon.log()
    assert len(held) == 1 and running == target
    assert realtime.cpu_latency_bound_us() == before
