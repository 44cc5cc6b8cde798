"""The daemon's headline figures. ``mocapd run --sim`` (8 simulated cameras, 1280×1024, about 40 markers each, the
emulated trigger board, the bundled walk) runs in its own process at each of ``--rates``, ``--runs`` times; a
subscriber in this process measures the latency from mid-exposure to the pose received, as OptiTrack and Qualisys
state theirs: the pulse's host time (``t_trigger_ns``) plus half the exposure, to the pose's arrival. The simulated
cameras deliver each frame when a real GigE Vision camera would (``mocapd.sim.timing``: 3.15 ms after mid-exposure
on average), and count the frames their renderer could not make by then (``late``). The line says how the median
divides: mid-exposure → delivered (the cameras' timing), delivered → complete (detection, and waiting for the
last camera's centroids), complete → made (the assembler's release, reconstruction, identification, poses and the
messages), made → received (publishing and the transport); and beside it the latency from frames-complete
(``t_complete_ns``) as before. After a rate's runs, one line gives the median and the worst run's p99, and the poses
later than 20 ms in all (the goal: at most 1 in 10,000). The daemon's status gives the drops and the CPU time of
each stage. A frame set is lost when its frame number is missing from the poses received (frame numbers have no gaps
by design: a set dropped on the way leaves one) or its pulse never reached the assembler (the trigger stage's
drops); it is incomplete when a camera is missing from it. The share of the segments tracked in each pose (its
median) tells whether identification kept up: a daemon that falls behind skips frame sets, and its tracker may lose
the subject. Then, from the highest of ``--sustain-rates`` down, whether each rate is sustained for ``--sustain``
seconds with no frame set dropped, and with none incomplete either (no frame of any camera lost), until one is both.

    .venv/bin/python bench/bench_daemon.py [--seconds 20] [--runs 3] [--sustain 60] [--rates 50 100 200 250]
        [--realtime-priority 20] [--cpu-latency-us 0] [--subscriber-priority 0] [--walk-in MM] [--onboard]

The daemon runs with ``pipeline.realtime_priority`` 20 and ``pipeline.cpu_latency_us`` 0, as the example
configuration has them (docs/daemon.md, "Real-time scheduling"; ``--realtime-priority 0``: the normal scheduler;
``--cpu-latency-us -1``: no wake-up bound), and the line says how its processes were scheduled and what bound the
processors' wake-up had during the run (read from the kernel: another process may hold a tighter one).
The subscriber runs at normal priority, as a display in a desktop session does, unless ``--subscriber-priority``
puts it under SCHED_FIFO too: on a machine of few cores a normal process waits, now and then, for the daemon's
threads.

With ``--onboard`` the simulated cameras detect on board, as Vicon's and Qualisys' do (``centroids_only``): their
frames carry the centroids, computed by the simulator's render worker, and no image is rendered or detected on the
host, which at 200 Hz takes more of a 2-core machine than it can spare beside the daemon (docs/daemon.md).

CPU is in cores (1.00: one core busy all the time): the daemon process's, its processing
worker's and the simulator's render workers' from /proc, and within the daemon each stage's from its own counters
(``*_us``): detection, the camera threads' other work (the simulated cameras' exposures, the requests to the render
workers, the frames' and centroids' objects), the assembler, and publishing (handing each frame set to the
processing worker, sending its messages, recording). The emulated board, the board's driver and the sockets are in
the rest of the daemon's. Both clocks are CLOCK_MONOTONIC, shared by the processes. The machine is shared: read the
shares and ratios, not the absolute times.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zmq

from mocapd.daemon.core import realtime
from mocapd.daemon.core.config import CaptureConfig
from mocapd.daemon.wire import messages
from mocapd.sim.world import SimSpec

BOUND = re.compile(r"(publish|control) bound to (\S+)")
EXPOSURE_US = CaptureConfig().exposure_us
"""The simulated cameras' exposure (``capture.exposure_us``, which the benchmark leaves as it is): the pulse's
time (``t_trigger_ns``) plus half of it is mid-exposure."""
DELIVERED_MS = SimSpec().timing.mean_delay_us(SimSpec().rig.resolution, EXPOSURE_US) / 1e3
"""From mid-exposure to the frame delivered, on average, by the simulator's camera timing (:mod:`mocapd.sim.timing`)."""
TICK_S = os.sysconf("SC_CLK_TCK")


def stat(pid: int) -> list[str]:
    """The fields of ``/proc/PID/stat`` from the third (the state) on."""
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()


def process_cpu_s(pid: int) -> float:
    """CPU seconds (user + system) of process ``pid`` so far."""
    fields = stat(pid)
    return (int(fields[11]) + int(fields[12])) / TICK_S


def scheduling(pid: int) -> str:
    """The scheduling of process ``pid``'s main thread: ``normal``, ``SCHED_IDLE``, or ``SCHED_FIFO`` and its
    priority."""
    fields = stat(pid)
    priority, policy = int(fields[37]), int(fields[38])
    named = {os.SCHED_OTHER: "normal", os.SCHED_IDLE: "SCHED_IDLE"}
    return named.get(policy) or f"{'SCHED_FIFO' if policy == os.SCHED_FIFO else policy} {priority}"


def cpu_latency() -> str:
    """What the kernel's CPU latency QoS holds the processors' wake-up to now
    (:func:`~mocapd.daemon.core.realtime.cpu_latency_bound_us`)."""
    try:
        us = realtime.cpu_latency_bound_us()
    except OSError as e:
        return f"processors' wake-up bound unknown ({e.strerror})"
    return (
        "processors sleep as deep as they like"
        if us == realtime.NO_CPU_LATENCY_BOUND_US
        else f"processors wake within {us} µs"
    )


WORKERS = {b"render_workers": "render", b"process_worker": "processing", b"identify.background": "identification"}
"""What a worker process's command line names → its kind."""


def processes(pid: int) -> list[tuple[str, int]]:
    """The daemon (``pid``) and its worker processes and theirs, by kind: ``daemon``, ``render`` (the simulator's
    render workers), ``processing`` (the processing worker), ``identification`` (the processing worker's)."""
    out = [("daemon", pid)]
    for _, parent in out:  # the workers found are looked into in their turn
        for task in Path(f"/proc/{parent}/task").iterdir():
            for child in (task / "children").read_text().split():
                command = Path(f"/proc/{child}/cmdline").read_bytes()
                kind = next((k for name, k in WORKERS.items() if name in command), None)
                if kind:
                    out.append((kind, int(child)))
    return out


def cpu_by_process(pid: int) -> dict[str, float]:
    """CPU seconds so far of the daemon (``pid``) and of its worker processes, by kind (:func:`processes`)."""
    out = {"daemon": 0.0, "render": 0.0, "processing": 0.0, "identification": 0.0}
    for kind, p in processes(pid):
        out[kind] += process_cpu_s(p)
    return out


class Daemon:
    """``mocapd run --sim --rate-hz RATE`` on ports the system picks, in the simulated world of ``scenario`` (a SimSpec
    TOML file; None: ``--sim``'s own), with the ``[pipeline]`` settings ``pipeline`` (TOML lines) and the config
    tables ``extra`` (TOML)."""

    def __init__(self, rate_hz: float, tmp: Path, scenario: Path | None = None, pipeline: str = "", extra: str = ""):
        cfg = tmp / "mocapd.toml"
        self.token_path = tmp / "control.token"
        cfg.write_text(
            '[publish]\nendpoint = "tcp://127.0.0.1:*"\n[control]\nendpoint = "tcp://127.0.0.1:*"\n'
            f'token_file = "{self.token_path}"\n[pipeline]\n{pipeline}'
            + (f'[capture]\nsim = "{scenario.resolve()}"\n' if scenario else "")
            + extra
        )
        self.process = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "mocapd.daemon.cli.main",
                "run",
                "--sim",
                "--config",
                str(cfg),
                "--rate-hz",
                str(rate_hz),
            ],
            stderr=subprocess.PIPE,
            text=True,
        )
        self.endpoints: dict[str, str] = {}
        for line in self.process.stderr:
            if m := BOUND.search(line):
                self.endpoints[m.group(1)] = m.group(2)
                if len(self.endpoints) == 2:
                    break
        threading.Thread(target=lambda: [None for _ in self.process.stderr], daemon=True).start()

    def status(self, ctx: zmq.Context) -> dict:
        with ctx.socket(zmq.REQ) as req:
            req.setsockopt(zmq.LINGER, 0)
            req.connect(self.endpoints["control"])
            req.send(messages.request("status"))
            if not req.poll(10_000):
                raise TimeoutError("no status reply")
            return messages.parse_reply(req.recv()).result

    def stop(self) -> None:
        self.process.terminate()
        self.process.wait(30)


def measure(
    rate_hz: float,
    seconds: float,
    ctx: zmq.Context,
    scenario: Path | None = None,
    pipeline: str = "",
    walk_in_mm: float = 0.0,
    onboard: bool = False,
) -> dict:
    """One run: warm up until poses come (the subject is calibrated), then ``seconds`` of measurement. With
    ``walk_in_mm``, the subject walks in from that far behind the middle of the volume (and out again), and the
    daemon is given its subject file: it is identified in any posture while the frame sets go on (and again after it
    has left), instead of being calibrated standing at start. With ``onboard``, the cameras detect on board
    (:func:`sim_world`)."""
    with tempfile.TemporaryDirectory() as tmp:
        extra = ""
        if walk_in_mm or onboard:
            scenario, subject = sim_world(Path(tmp), rate_hz, walk_in_mm=walk_in_mm, onboard=onboard)
        if walk_in_mm:
            extra = f'[model]\nsubject = "{subject}"\n'
        daemon = Daemon(rate_hz, Path(tmp), scenario, pipeline, extra)
        sub = ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.RCVHWM, 0)
        sub.setsockopt(zmq.SUBSCRIBE, messages.POSE)
        sub.connect(daemon.endpoints["publish"])
        try:
            deadline = time.monotonic() + 30
            while not sub.poll(100) and time.monotonic() < deadline:
                pass  # the subject is calibrated first (when the sets allow it)
            warm = time.monotonic() + 3.0
            while time.monotonic() < warm:
                if sub.poll(100):
                    sub.recv_multipart()
            before, cpu0, t0 = daemon.status(ctx), cpu_by_process(daemon.process.pid), time.monotonic()
            scheduled = {kind: scheduling(p) for kind, p in processes(daemon.process.pid)}
            latency_bound = cpu_latency()
            latency_ns, made_ns, exposed_ns, frames, tracked, incomplete = [], [], [], [], [], 0
            from_mid_ns = []
            while time.monotonic() < t0 + seconds:
                if not sub.poll(100):
                    continue
                frames_ = sub.recv_multipart()
                received_ns = time.monotonic_ns()
                pose = json.loads(frames_[1])
                from_mid_ns.append(received_ns - pose["t_trigger_ns"] - round(EXPOSURE_US * 500))
                latency_ns.append(received_ns - pose["t_complete_ns"])
                made_ns.append(pose["t_publish_ns"] - pose["t_complete_ns"])
                exposed_ns.append(pose["t_complete_ns"] - pose["t_trigger_ns"])
                frames.append(pose["frame"])
                tracked.append(sum(s["tracked"] for s in pose["segments"]) / len(pose["segments"]))
                incomplete += not all(c["present"] for c in pose["cameras"].values())
            after, cpu1, elapsed = daemon.status(ctx), cpu_by_process(daemon.process.pid), time.monotonic() - t0
        finally:
            sub.close()
            daemon.stop()

    def share(stage: str, key: str = "busy_us") -> float:
        """One core's share of the stages whose name starts with ``stage``, over the measurement."""
        return (
            sum(after["stages"][k][key] - before["stages"][k][key] for k in after["stages"] if k.startswith(stage))
            / 1e6
            / elapsed
        )

    def delta(stage: str, key: str) -> int:
        """The growth over the measurement of the counter ``key`` of the stages whose name starts with ``stage``."""
        return sum(
            after["stages"][k].get(key, 0) - before["stages"][k].get(key, 0)
            for k in after["stages"]
            if k.startswith(stage)
        )

    detect, cameras = share("capture.", "detect_us"), share("capture.", "cpu_us")
    pulses = after["trigger"]["pulses"] - before["trigger"]["pulses"]
    lat = np.array(latency_ns or [np.nan]) / 1e6
    from_mid = np.array(from_mid_ns or [np.nan]) / 1e6
    made = np.array(made_ns or [np.nan]) / 1e6
    exposed = np.array(exposed_ns or [np.nan]) / 1e6
    dropped = sum(after["stages"]["trigger"][k] - before["stages"]["trigger"][k] for k in ("dropped", "stream_dropped"))
    late = [(s["identification"] or {}).get("late", {}) for s in (before, after)]
    return {
        "rate_hz": rate_hz,
        "world": f"scenario {scenario.name}"
        if scenario and not (walk_in_mm or onboard)
        else "8 cameras 1280x1024"
        + (", detecting on board" if onboard else "")
        + (f", the subject walking in from {walk_in_mm / 1000:g} m, identified from its file" if walk_in_mm else ""),
        "pulses": pulses,
        "poses": len(frames),
        "lost": (int(np.sum(np.diff(frames) - 1)) if frames else pulses) + dropped,
        "incomplete": incomplete,
        "tracked": float(np.median(tracked)) if tracked else float("nan"),
        "some_tracked": float(np.mean(np.array(tracked) > 0)) if tracked else float("nan"),
        "mid_p50": float(np.percentile(from_mid, 50)),
        "mid_p99": float(np.percentile(from_mid, 99)),
        "mid_max": float(np.max(from_mid)),
        "over_20": int(np.sum(from_mid > 20.0)),
        "late": delta("capture.", "late"),
        "late_answers": late[1].get("answers", 0) - late[0].get("answers", 0),
        "longest_late": late[1].get("longest_frame_sets", 0),
        "detect_ms": delta("capture.", "detect_us") / 1e3 / max(delta("capture.", "frames"), 1),
        "p50": float(np.percentile(lat, 50)),
        "p99": float(np.percentile(lat, 99)),
        "max": float(np.max(lat)),
        "made_p50": float(np.percentile(made, 50)),
        "made_p99": float(np.percentile(made, 99)),
        "sent_p50": float(np.percentile(lat - made, 50)),
        "sent_p99": float(np.percentile(lat - made, 99)),
        "exposed_p50": float(np.percentile(exposed, 50)),
        "exposed_p99": float(np.percentile(exposed, 99)),
        **{f"cpu_{kind}": (cpu1[kind] - cpu0[kind]) / elapsed for kind in cpu0},
        "cameras": cameras - detect,
        "detect": detect,
        "scheduled": scheduled,
        "cpu_latency": latency_bound,
        "subscriber": "normal" if os.sched_getscheduler(0) == os.SCHED_OTHER else "real-time",
        "assemble": share("assembler"),
        "process": share("processing"),
        "publish": share("publish"),
    }


def sim_world(tmp: Path, rate_hz: float, *, walk_in_mm: float = 0.0, onboard: bool = False) -> tuple[Path, Path | None]:
    """A scenario file of ``--sim``'s world at ``rate_hz``, and the subject's file (calibrated from the world's
    standing pose) when it walks in, from ``walk_in_mm`` (None otherwise). With ``onboard``, the cameras detect on
    board as Vicon's and Qualisys' do (``centroids_only``, computed by ``--sim``'s render worker,
    docs/simulator.md): the daemon's latency without the images' rendering and detection on the host."""
    from mocapd.daemon.cli import run
    from mocapd.daemon.stages.model.subject import calibrate, save_subject
    from mocapd.sim.world import SimWorld, load_spec

    scenario, subject = tmp / "scenario.toml", tmp / "subject.toml"
    scenario.write_text(
        f"frame_buffers = {run.SIM_FRAME_BUFFERS}\nrender_processes = {run.SIM_RENDER_PROCESSES}\n"
        f"walk_speed = {min(1.0, rate_hz / run.SIM_WALK_RATE_HZ)}\nwalk_in_mm = {walk_in_mm}\n"
        f"centroids_only = {str(onboard).lower()}\n"
    )
    if not walk_in_mm:
        return scenario, None
    world = SimWorld(dataclasses.replace(load_spec(scenario), render_processes=0))
    save_subject(calibrate(world.markerset, world.standing[None]), subject)
    return scenario, subject


def line(r: dict) -> str:
    return (
        f"{r['rate_hz']:5.0f} Hz, {r['world']}: latency mid-exposure->pose received ({r['subscriber']} "
        f"subscriber) p50 {r['mid_p50']:.2f} ms, p99 {r['mid_p99']:.2f} ms, max {r['mid_max']:.1f} ms, "
        f"{r['over_20']} later than 20 ms; of it, p50: mid-exposure->delivered {DELIVERED_MS:.2f} (the simulated "
        f"cameras' timing; {r['late']} frames late), delivered->complete "
        f"{r['exposed_p50'] - EXPOSURE_US / 2e3 - DELIVERED_MS:.2f} (detection {r['detect_ms']:.3f} a frame), "
        f"complete->made {r['made_p50']:.2f}, made->received {r['sent_p50']:.2f}; "
        f"complete->pose received p50 {r['p50']:.2f} ms, "
        f"p99 {r['p99']:.2f} ms, max {r['max']:.1f} ms (complete->made p99 "
        f"{r['made_p99']:.2f}, made->received p99 {r['sent_p99']:.2f}; before it, trigger->"
        f"complete p50 {r['exposed_p50']:.1f} p99 {r['exposed_p99']:.1f}); {r['poses']} poses of {r['pulses']} pulses "
        f"({r['lost']} lost, {r['incomplete']} incomplete; segments tracked p50 {r['tracked']:.0%}, "
        f"some in {r['some_tracked']:.0%} of the poses; {r['late_answers']} identification answers late, at most "
        f"{r['longest_late']} frame sets); CPU, in cores: daemon {r['cpu_daemon']:.2f} "
        f"(detection {r['detect']:.2f}, camera threads' other work {r['cameras']:.2f}, assembler "
        f"{r['assemble']:.2f}, publishing {r['publish']:.2f}), processing worker {r['cpu_processing']:.2f} "
        f"(its calls {r['process']:.2f}; its "
        f"identification worker {r['cpu_identification']:.2f}), "
        f"simulator's render workers {r['cpu_render']:.2f}; scheduling: daemon and processing worker "
        f"{r['scheduled']['daemon']}/{r['scheduled']['processing']}, identification worker "
        f"{r['scheduled'].get('identification', 'none')}, render workers {r['scheduled'].get('render', 'none')}; "
        f"{r['cpu_latency']}"
    )


def stability(runs: list[dict]) -> str:
    """One line on the runs of one rate: the median and the worst run's mid-exposure -> received p99, and the frame
    sets later than 20 ms in all (the goal: at most 1 in 10,000)."""
    p99 = sorted(r["mid_p99"] for r in runs)
    late, poses = sum(r["over_20"] for r in runs), sum(r["poses"] for r in runs)
    return (
        f"{runs[0]['rate_hz']:5.0f} Hz, {len(runs)} runs: mid-exposure->pose received p99 median "
        f"{float(np.median(p99)):.2f} ms, worst {p99[-1]:.2f} ms (each: {', '.join(f'{v:.2f}' for v in p99)}); "
        f"{late} of {poses} poses later than 20 ms ({late / max(poses, 1) * 1e4:.1f} in 10,000); "
        f"{sum(r['lost'] for r in runs)} lost, {sum(r['late'] for r in runs)} frames late at the cameras"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=20.0, help="measurement per rate (s)")
    p.add_argument("--sustain", type=float, default=60.0, help="length of the sustained-rate runs (s)")
    p.add_argument("--rates", type=float, nargs="+", default=[50.0, 100.0, 200.0, 250.0])
    p.add_argument(
        "--scenario",
        type=Path,
        metavar="TOML",
        help="another simulated world (docs/simulator.md), e.g. fewer pixels: its cost apart from the daemon's",
    )
    p.add_argument("--sustain-rates", type=float, nargs="+", default=[200.0, 150.0, 100.0, 80.0, 60.0, 50.0])
    p.add_argument(
        "--realtime-priority",
        type=int,
        default=20,
        metavar="N",
        help="the daemon's pipeline.realtime_priority (default 20, as systemd/mocapd.toml; 0: normal)",
    )
    p.add_argument(
        "--subscriber-priority",
        type=int,
        default=0,
        metavar="N",
        help="run this process, the subscriber, under SCHED_FIFO at N, as a real-time client would (default 0: normal)",
    )
    p.add_argument(
        "--walk-in",
        type=float,
        default=0.0,
        metavar="MM",
        help="the subject walks in from MM behind the middle of the volume, and the daemon identifies it "
        "from its subject file while the frame sets go on (default 0: calibrated standing at start)",
    )
    p.add_argument(
        "--onboard",
        action="store_true",
        help="the simulated cameras detect on board (centroids_only): no images rendered or detected on the host",
    )
    p.add_argument(
        "--runs",
        type=int,
        default=3,
        metavar="N",
        help="runs of --seconds at each rate, for their median and worst (default 3)",
    )
    p.add_argument(
        "--cpu-latency-us",
        type=int,
        default=0,
        metavar="US",
        help="the daemon's pipeline.cpu_latency_us (default 0, as systemd/mocapd.toml; -1: none)",
    )
    args = p.parse_args()
    pipeline = f"realtime_priority = {args.realtime_priority}\n" + (
        f"cpu_latency_us = {args.cpu_latency_us}\n" if args.cpu_latency_us >= 0 else ""
    )
    if args.subscriber_priority and not realtime.use(args.subscriber_priority, who="the subscriber"):
        raise SystemExit("bench_daemon: the subscriber may not use real-time scheduling here")
    ctx = zmq.Context()  # after: libzmq's threads inherit the scheduling
    for rate in args.rates:
        runs = []
        for _ in range(args.runs):
            runs.append(measure(rate, args.seconds, ctx, args.scenario, pipeline, args.walk_in, args.onboard))
            print(line(runs[-1]), flush=True)
        if args.runs > 1:
            print(stability(runs), flush=True)
    if args.sustain > 0:
        for rate in args.sustain_rates:
            r = measure(rate, args.sustain, ctx, args.scenario, pipeline, onboard=args.onboard)
            kept, whole = r["lost"] == 0, r["lost"] == r["incomplete"] == 0
            print(
                f"sustained {args.sustain:.0f} s at {rate:.0f} Hz: no frame set dropped {'yes' if kept else 'no'}, "
                f"none incomplete either {'yes' if whole else 'no'} ({r['lost']} lost, {r['incomplete']} "
                f"incomplete of {r['pulses']}; p99 {r['p99']:.2f} ms)",
                flush=True,
            )
            if whole:
                break
    ctx.destroy(linger=0)


if __name__ == "__main__":
    main()
