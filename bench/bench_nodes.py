"""The central daemon's cost per frame set with camera nodes, against the number of cameras, and the node link's
latency on a veth pair (docs/nodes.md, "What it costs").

    .venv/bin/python bench/bench_nodes.py [--cameras 8 16 32 64] [--seconds 3] [--runs 3] [--veth]

Cost: rigs of N cameras (a ring, ``sim/rig.py``) around the walking subject of the simulated world, whose 32 worn
markers and 8 stray markers fixed in the lab (40 in all) each camera sees as they are (the body's occlusion on;
centroids only, nothing rendered), with 0.05 px of noise, at 200 Hz. Per frame set, each of its two processes:

- the daemon's (its node receiver's and assembler's threads): each camera's ``CentroidFrame`` decoded as it comes
  off the link, taken by the receiver (``NodeReceiver.take``: host time to the central clock, undistorted,
  recorded) and handed to the hardware assembler, which releases the set when the last camera's frame is in;
- the processing worker's (``bench_process.steps_of``): the request over the processing link, correspondence,
  triangulation, tracking and identification, the segment model, the messages;

each p50 and p99 over the sets of the walk after a warm-up, the medians of ``--runs`` runs. At 200 Hz each process
has 5 ms a set, on a core of its own. The latency from the last node's frame to the pose is that frame's own share of
the daemon's cost (its decoding and the set's release), then the worker's cost (with the processing link's
encoding and decoding; not the sockets' own hop, which bench_process.py's worker pass measures), begun once the
worker is done with the set before: each set's, its sets 5 ms apart, and their p99.

``--veth``: a node in a network namespace of its own (``ip netns``, root), on a veth pair, sending 8 cameras × 40
centroids at 200 Hz over CURVE to a node receiver here; the link's latency, node send → receiver, p50 and p99, as
the central daemon's ``status`` shows it (its ``nodes.<name>.latency_*``).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core, as in the worker

import argparse  # noqa: E402
import gc  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import zmq  # noqa: E402
import zmq.auth  # noqa: E402
from bench_process import NOISE_PX, STATIC_SETS, WARM_UP, steps_of  # noqa: E402

from mocapd.daemon.core.config import CentralConfig, NodesConfig, SyncConfig  # noqa: E402
from mocapd.daemon.core.worker import settled  # noqa: E402
from mocapd.daemon.service.node import NodeLink  # noqa: E402
from mocapd.daemon.service.node_clock import NodeClock  # noqa: E402
from mocapd.daemon.service.node_link import NODE, CameraCounters, CentroidFrame  # noqa: E402
from mocapd.daemon.service.nodes import NodeReceiver  # noqa: E402
from mocapd.daemon.stages.assemble import CameraSyncStats, HardwareAssembler  # noqa: E402
from mocapd.daemon.stages.detect import Centroids  # noqa: E402
from mocapd.daemon.stages.process import Processor  # noqa: E402
from mocapd.drivers.trigger import Pulse  # noqa: E402
from mocapd.sim.rig import RigSpec  # noqa: E402
from mocapd.sim.spec import SimSpec, StrayMarkerSpec  # noqa: E402
from mocapd.sim.world import SimWorld  # noqa: E402

RATE_HZ = 200.0
PERIOD_NS = round(1e9 / RATE_HZ)
STRAYS = tuple(
    StrayMarkerSpec(position_mm=(float(x), float(y), 5.0)) for x, y in zip(range(-1400, 1401, 400), (900, -900) * 4)
)
"""8 reflections on the floor, about the treadmill."""
CAMERAS_PER_NODE = 8
LATENCY_BUDGET_S = 4e-3


def world_of(cameras: int) -> SimWorld:
    return SimWorld(SimSpec(rig=RigSpec(cameras=cameras), render_processes=0, stray_markers=STRAYS))


def centroids_at(world: SimWorld, cal, t_s: float, k: int, rng) -> list[Centroids]:
    """Each camera's centroids of frame ``k`` at session time ``t_s``: the markers and strays it sees, in a random
    order, with noise; stamped as a camera of a node would (device and host times of pulse ``k``)."""
    truth = world.truth(t_s)
    out = []
    for c, cam in enumerate(cal.cameras):
        uv = np.concatenate(
            [truth.projections_px[c, truth.visible[c]], truth.strays.projections_px[c, truth.strays.visible[c]]]
        )
        d = np.concatenate(
            [truth.diameters_px[c, truth.visible[c]], truth.strays.diameters_px[c, truth.strays.visible[c]]]
        )
        order = rng.permutation(len(uv))
        raw, d = uv[order] + rng.normal(0.0, NOISE_PX, (len(uv), 2)), d[order]
        t_ns = 10**12 + k * PERIOD_NS
        out.append(
            Centroids(cam.id, k, None, t_ns + 250_000, t_ns + 3_000_000, raw, raw, np.pi / 4 * d**2, d,
                      np.full(len(d), 0.95), np.zeros(len(d), np.uint8))
        )  # fmt: skip
    return out


def cost(cameras: int, seconds: float, rng) -> dict[str, np.ndarray]:
    """Seconds per frame set (the walk after WARM_UP sets) of: the daemon's work for the whole set, the last
    frame's share of it, and the worker's."""
    world = world_of(cameras)
    cal = world.calibration()
    static_t = np.linspace(0.0, world.spec.static_s, STATIC_SETS, endpoint=False)
    walk_t = world.spec.static_s + np.arange(round(seconds * RATE_HZ)) / RATE_HZ
    frames = [centroids_at(world, cal, t, k, rng) for k, t in enumerate([*static_t, *walk_t])]
    messages_of = [[NODE.encode(CentroidFrame(c.t_host_ns, c)) for c in cs] for cs in frames]
    nodes = {cid: (f"n{i // CAMERAS_PER_NODE}", cid) for i, cid in enumerate(cal.ids)}

    assembler = HardwareAssembler(cal.ids, SyncConfig(deadline_ms=20.0))
    released: list = []
    ctx, stopping = zmq.Context(), threading.Event()
    receiver = NodeReceiver(
        nodes,
        NodesConfig(endpoint="tcp://127.0.0.1:*"),
        offer=lambda c: released.extend(assembler.process(c, now_ns=c.t_host_ns)) or True,
        event=lambda e: None,
        keep=lambda c: None,
        calibration=lambda: cal,
        stopping=stopping,
        context=ctx,
    )
    for node in receiver.nodes.values():  # admitted, its clock the central's
        node.identity, node.session, node.lost = b"bench", 1, set()
        node.clock.add(0, 0, 0, 0)
    counters = {cid: CameraSyncStats(frames=1000, matched=990, dropped=3) for cid in cal.ids}
    processor = Processor(cal, world.markerset)
    settled()  # as a worker is at its set-up: the benchmark's world and frames are not the worker's to scan
    static, daemon_s, last_s, worker_s = [], [], [], []
    try:
        for k, data in enumerate(messages_of):
            t_ns = 10**12 + k * PERIOD_NS
            start = time.perf_counter()
            released.extend(assembler.process(Pulse(1, k, k * PERIOD_NS // 1000, t_ns, 0, True), now_ns=t_ns))
            for i, message in enumerate(data):
                if i == len(data) - 1:
                    last = time.perf_counter()
                frame = NODE.decode(message)
                receiver.take(receiver.nodes[nodes[frame.centroids.camera_id][0]], frame, t_ns)
            end = time.perf_counter()
            (fs,) = released
            released.clear()
            if k < STATIC_SETS:  # the standing phase: the subject calibrated on it, untimed
                static.append(fs)
                if k == STATIC_SETS - 1:
                    processor.start(static, calibrate=True)
                    gc.collect()
                continue
            worker_s.append(sum(steps_of(processor, fs, counters)))
            daemon_s.append(end - start)
            last_s.append(end - last)
    finally:
        receiver.close()
        ctx.term()
    cut = slice(WARM_UP, None)
    return {"daemon": np.array(daemon_s[cut]), "last": np.array(last_s[cut]), "worker": np.array(worker_s[cut])}


def latencies(last: np.ndarray, worker: np.ndarray) -> np.ndarray:
    """Each set's latency (s) from its last frame to its pose, the sets 1/RATE_HZ apart: its last frame's share
    (``last``, s), then its worker's time (``worker``, s) from when the worker is done with the set before."""
    out, free = np.empty(len(last)), -np.inf
    for i, (share, work) in enumerate(zip(last, worker)):
        t = i / RATE_HZ
        free = max(t + share, free) + work
        out[i] = free - t
    return out


def ms(v: np.ndarray, q: float) -> float:
    return float(np.percentile(v, q)) * 1e3


def report_cost(camera_counts: list[int], seconds: float, runs: int) -> None:
    """Each rig ``runs`` times: the medians of the runs' figures, each run's latency p99, and whether the rig
    holds 200 Hz within the budget in the median run."""
    rng = np.random.default_rng(0)
    held = None
    for n in camera_counts:
        figures = []
        for _ in range(runs):
            r = cost(n, seconds, rng)
            figures.append(
                {f"{part}{q}": ms(r[part], q) for part in ("daemon", "worker") for q in (50, 99)}
                | {"latency": ms(latencies(r["last"], r["worker"]), 99), "sets": len(r["daemon"])}
            )
        m = {key: float(np.median([f[key] for f in figures])) for key in figures[0]}
        holds = max(m["daemon99"], m["worker99"]) < 1e3 / RATE_HZ and m["latency"] <= LATENCY_BUDGET_S * 1e3
        held = n if holds else held
        each = ", ".join(f"{f['latency']:.2f}" for f in figures)
        print(
            f"{n:3d} cameras: daemon p50 {m['daemon50']:6.3f} p99 {m['daemon99']:6.3f} ms | "
            f"worker p50 {m['worker50']:6.3f} p99 {m['worker99']:6.3f} ms | "
            f"last frame → pose p99 {m['latency']:6.3f} ms (runs: {each}) "
            f"| {'holds' if holds else 'does not hold'} 200 Hz (medians of {runs} runs of {m['sets']:.0f} sets)",
            flush=True,
        )
    print(f"the most cameras of these at which one host holds 200 Hz with p99 ≤ 4 ms (in the median run): {held}")


# --- the link's latency on a veth pair --------------------------------------------------------------------------

NS = f"mcbench{os.getpid() % 100000}"
CENTRAL, NODE_ADDRESS = "10.78.0.1", "10.78.0.2"


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


def send(endpoint: str, keys: str, seconds: float) -> None:
    """The node's side (run in its namespace): 8 cameras × 40 centroids at 200 Hz for ``seconds``."""
    folder = Path(keys)
    ctx, stopping = zmq.Context(), threading.Event()
    central = CentralConfig(
        endpoint=endpoint, curve_server_key=str(folder / "central.key"), curve_secret_key=str(folder / "n0.key_secret")
    )
    ids = [f"cam{i}" for i in range(CAMERAS_PER_NODE)]
    link = NodeLink(
        "n0",
        ids,
        central,
        clock=NodeClock(),
        cameras=lambda: tuple(CameraCounters(c, 0, 0, 0, 0, 0, False) for c in ids),
        stopping=stopping,
        context=ctx,
    )
    thread = threading.Thread(target=link.run, daemon=True)
    thread.start()
    rng = np.random.default_rng(1)
    raw = rng.uniform(100, 900, (40, 2))
    ones = np.ones(40)
    start = time.monotonic_ns()
    for k in range(round(seconds * RATE_HZ)):
        due = start + k * PERIOD_NS
        time.sleep(max(0.0, (due - time.monotonic_ns()) / 1e9))
        for cid in ids:
            link.offer(
                Centroids(cid, k, None, due, time.monotonic_ns(), raw, raw, ones, ones, ones, np.zeros(40, np.uint8))
            )
    stopping.set()
    thread.join()
    link.close()
    ctx.term()


def report_veth(seconds: float) -> None:
    with tempfile.TemporaryDirectory() as keys:
        for name in ("central", "n0"):
            zmq.auth.create_certificates(keys, name)
        allowed = Path(keys) / "allowed"
        allowed.mkdir()
        (allowed / "n0.key").write_bytes((Path(keys) / "n0.key").read_bytes())
        _ip("netns", "add", NS)
        try:
            _ip("link", "add", f"{NS}a", "type", "veth", "peer", "name", "eth0", "netns", NS)
            _ip("addr", "add", f"{CENTRAL}/30", "dev", f"{NS}a")
            _ip("link", "set", f"{NS}a", "up")
            _ip("-n", NS, "addr", "add", f"{NODE_ADDRESS}/30", "dev", "eth0")
            _ip("-n", NS, "link", "set", "eth0", "up")
            world = world_of(8)
            cal = world.calibration()
            ctx, stopping = zmq.Context(), threading.Event()
            settings = NodesConfig(
                endpoint=f"tcp://{CENTRAL}:5572",
                allow_remote=True,
                curve_secret_key=str(Path(keys) / "central.key_secret"),
                curve_clients=str(allowed),
            )
            receiver = NodeReceiver(
                {cid: ("n0", cid) for cid in cal.ids}, settings, offer=lambda c: True, event=lambda e: None,
                keep=lambda c: None, calibration=lambda: cal, stopping=stopping, context=ctx,
            )  # fmt: skip
            thread = threading.Thread(target=receiver.run, daemon=True)
            thread.start()
            node = subprocess.Popen(
                ["ip", "netns", "exec", NS, sys.executable, __file__, "--send", receiver.endpoint, keys, str(seconds)]
            )
            node.wait()
            report = receiver.reports()["n0"]
            stopping.set()
            thread.join()
            receiver.close()
            ctx.term()
        finally:
            subprocess.run(["ip", "netns", "del", NS], capture_output=True)
            subprocess.run(["ip", "link", "del", f"{NS}a"], capture_output=True)
    print(
        f"veth, CURVE, 8 cameras × 40 centroids at 200 Hz: node send → receiver p50 {report.latency_p50_us:.0f} µs, "
        f"p99 {report.latency_p99_us:.0f} µs ({report.frames} frames; clock ± {report.clock_uncertainty_us:.0f} µs)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cameras", type=int, nargs="+", default=[8, 16, 32, 64])
    parser.add_argument("--seconds", type=float, default=3.0, help="of walk per rig, at 200 Hz (default 3)")
    parser.add_argument("--runs", type=int, default=3, help="of each rig (default 3): the medians are reported")
    parser.add_argument("--veth", action="store_true", help="the link's latency on a veth pair (root)")
    parser.add_argument("--send", nargs=3, metavar=("ENDPOINT", "KEYS", "SECONDS"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.send:
        send(args.send[0], args.send[1], float(args.send[2]))
        return
    report_cost(args.cameras, args.seconds, args.runs)
    if args.veth:
        report_veth(args.seconds * 2)


if __name__ == "__main__":
    main()
