"""The processing worker's cost per frame set (daemon/service/process_worker.py), while tracking the walking subject of
the default simulated world (8 cameras, the ``lower-extremity`` set, 32 markers worn), broken down as the worker spends
it:

- transfer: the request's round trip (the frame set and the per-camera counters encoded as the daemon sends them on
  the processing link, and decoded as the worker reads them:
  :class:`~mocapd.daemon.service.process_worker.ProcessFrameSet`) and the reply's (the two messages);
- pipeline: correspondence, triangulation, tracking and identification (``MarkerPipeline.process``);
- segment model: segment poses and joint angles (``SegmentModel.process``);
- messages: the ``pose`` and ``markers`` messages (``messages.of_result``);

and their sum; then a real worker (:class:`~mocapd.daemon.service.process_worker.ProcessWorker`, publishing on a
loopback port nobody subscribes to): the CPU it reports per call (its ``cpu_us``: the request's work, publishing
included, without the link), the worker process's whole CPU per frame set (from /proc: with the link's receiving,
decoding and sending, and ZeroMQ's own thread), and the round trip seen by the daemon.

    .venv/bin/python bench/bench_process.py [--passes 5] [--seconds 4]

Frame sets are the true projections of the markers each camera sees (the body's occlusion on), with 0.05 px of noise,
in a random order, at 100 Hz; the subject is calibrated on the standing phase, as the daemon does it
(``Processor.start``), and each pass tracks the walk from its start with a fresh processor, after a warm-up. Each
figure is the median and p99 over the frame sets of every pass, and the median over the passes of the pass's median
over a reference job measured just before it (a fixed mix of small numpy calls and JSON that only the machine's
speed changes): the machine is shared and its speed varies by tens of percent from minute to minute, so compare
the ratios between runs, not the times.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core, as in the worker

import argparse  # noqa: E402
import gc  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from bench_daemon import process_cpu_s  # noqa: E402
from timing import median_s  # noqa: E402

from mocapd.daemon.core.config import PublishConfig  # noqa: E402
from mocapd.daemon.core.worker import settled  # noqa: E402
from mocapd.daemon.service.process_worker import (  # noqa: E402
    PROCESSING,
    FrameSetProcessed,
    ProcessFrameSet,
    ProcessWorker,
    Published,
    WorkerState,
)
from mocapd.daemon.stages.assemble import CameraSyncStats, FrameSet  # noqa: E402
from mocapd.daemon.stages.detect import Centroids  # noqa: E402
from mocapd.daemon.stages.process import IdentificationStatus, Processor, Result  # noqa: E402
from mocapd.daemon.wire import messages  # noqa: E402
from mocapd.sim.world import SimSpec, SimWorld  # noqa: E402

RATE_HZ = 100.0
NOISE_PX = 0.05
STATIC_SETS = 20
"""Frame sets of the standing phase the subject is calibrated on (evenly over it)."""
WARM_UP = 50
"""Frame sets processed before timing starts (the tracker settles into walking)."""
STEPS = ("transfer", "pipeline", "segment model", "messages")


class Frames:
    """The simulated world's frame sets (module docstring), numbered from 0 in the order they are asked for."""

    def __init__(self, world: SimWorld, *, seed: int = 0):
        self.world = world
        self.calibration = world.calibration()
        self._rng = np.random.default_rng(seed)
        self._frame = 0

    def at(self, t_s: float) -> FrameSet:
        truth = self.world.truth(t_s)
        k, t_ns = self._frame, round(t_s * 1e9)
        self._frame += 1
        members = []
        for c, cam in enumerate(self.calibration.cameras):
            ids = self._rng.permutation(np.flatnonzero(truth.visible[c]))
            raw = truth.projections_px[c, ids] + self._rng.normal(0.0, NOISE_PX, (len(ids), 2))
            diameter = truth.diameters_px[c, ids]
            members.append(
                Centroids(
                    cam.id,
                    k,
                    k,
                    t_ns,
                    t_ns + 2_000_000,
                    cam.undistort(raw),
                    raw,
                    np.pi / 4 * diameter**2,
                    diameter,
                    np.full(len(ids), 0.95),
                    np.zeros(len(ids), np.uint8),
                )
            )
        return FrameSet(k, 1, k, k * 10_000, t_ns, t_ns + 3_000_000, self.calibration.ids, tuple(members))

    def static(self) -> list[FrameSet]:
        return [self.at(t) for t in np.linspace(0.0, self.world.spec.static_s, STATIC_SETS, endpoint=False)]

    def walk(self, seconds: float) -> list[FrameSet]:
        start = self.world.spec.static_s
        return [self.at(start + k / RATE_HZ) for k in range(round(seconds * RATE_HZ))]


def reference_s(runs: int = 9, calls: int = 200) -> float:
    """Seconds per call of the reference job (median of ``runs`` runs of ``calls`` calls): 20 small numpy calls and
    the JSON round trip of 40 markers, the kind of work the worker does."""
    a, b = np.arange(3.0), np.ones(3)
    doc = {"markers": [{"name": f"M{i}", "xyz_mm": [i * 1.5, -2.25, 1000.125], "flags": []} for i in range(40)]}

    def job() -> None:
        for _ in range(10):
            np.sqrt(a * b + a)
        json.loads(json.dumps(doc))

    return median_s(job, runs=runs, calls=calls)


STATE = WorkerState(0, Published(), IdentificationStatus())
"""What a reply carries besides its messages."""


def steps_of(processor: Processor, fs: FrameSet, counters: dict[str, CameraSyncStats]) -> tuple[float, ...]:
    """Seconds of each of :data:`STEPS` for one frame set."""
    t0 = time.perf_counter()
    request = PROCESSING.decode(PROCESSING.encode(ProcessFrameSet(fs, counters, "live", False)))
    fs, counters = request.frame_set, request.counters
    t1 = time.perf_counter()
    labelled = processor.pipeline.process(fs.uv_px())
    t2 = time.perf_counter()
    kinematics = processor.model.process(labelled.positions_mm[None])
    t3 = time.perf_counter()
    out = list(messages.of_result(Result(fs, labelled, kinematics), counters, mode="live", recording=False))
    t4 = time.perf_counter()
    PROCESSING.decode(PROCESSING.encode(FrameSetProcessed(0, out, None, 0, STATE)))
    t5 = time.perf_counter()
    return t1 - t0 + t5 - t4, t2 - t1, t3 - t2, t4 - t3


def in_process(frames: Frames, static: list[FrameSet], walk: list[FrameSet]) -> np.ndarray:
    """One pass: (timed frame sets, len(STEPS)) seconds."""
    counters = {cid: CameraSyncStats(frames=1000, matched=990, dropped=3) for cid in frames.calibration.ids}
    processor = Processor(frames.calibration, frames.world.markerset)
    settled()  # as a worker is at its set-up: the benchmark's world and frames are not the worker's to scan
    processor.start(static, calibrate=True)
    gc.collect()
    return np.array([steps_of(processor, fs, counters) for fs in walk])[WARM_UP:]


def in_worker(frames: Frames, static: list[FrameSet], walk: list[FrameSet]) -> tuple[np.ndarray, np.ndarray, float]:
    """One pass through a real worker: its reported CPU per call (s), the round trips seen by the caller (s), and
    the worker process's whole CPU per timed frame set (s)."""
    counters = {cid: CameraSyncStats(frames=1000, matched=990, dropped=3) for cid in frames.calibration.ids}
    cpu, trips = [], []
    remote = ProcessWorker(
        frames.calibration, frames.world.markerset, publish=PublishConfig(endpoint="tcp://127.0.0.1:*")
    )
    try:
        remote.capture_static(len(static), calibrate=True, retry=False)
        for fs in static:
            if not remote.submit(fs, counters, mode="live", recording=False):
                raise SystemExit("bench_process: the worker refused a frame set")
        if not isinstance([remote.collect() for _ in static][-1].static.labelled, tuple):
            raise SystemExit("bench_process: the static pose was not labelled")
        for k, fs in enumerate(walk):
            if k == WARM_UP:
                before = process_cpu_s(remote._process.pid)
            cpu_us, start = remote.cpu_us, time.perf_counter()
            if not remote.submit(fs, counters, mode="live", recording=False):
                raise SystemExit("bench_process: the worker refused a frame set")
            remote.collect()
            trips.append(time.perf_counter() - start)
            cpu.append((remote.cpu_us - cpu_us) * 1e-6)
        whole = (process_cpu_s(remote._process.pid) - before) / (len(walk) - WARM_UP)
    finally:
        remote.close()
    return np.array(cpu[WARM_UP:]), np.array(trips[WARM_UP:]), whole


def line(label: str, passes: list[np.ndarray], references: list[float]) -> str:
    """One figure: p50 and p99 over the frame sets of all ``passes`` (seconds), and the median over the passes of
    each pass's p50 over the reference measured just before it."""
    every = np.concatenate(passes)
    p50, p99 = float(np.median(every)), float(np.percentile(every, 99))
    ratio = float(np.median([np.median(t) / r for t, r in zip(passes, references)]))
    return (
        f"{label:46s} p50 {p50 * 1e3:6.3f} ms  p99 {p99 * 1e3:6.3f} ms  = {ratio:5.2f}x the reference "
        f"(over {len(every)} frame sets)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--passes", type=int, default=5, help="walks per figure (default 5)")
    parser.add_argument("--seconds", type=float, default=4.0, help="of walk per pass, at 100 Hz (default 4)")
    args = parser.parse_args()
    frames = Frames(SimWorld(SimSpec()))
    static, walk = frames.static(), frames.walk(args.seconds)
    markers = np.mean([max(len(c) for c in fs.centroids) for fs in walk])
    print(
        f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; {len(frames.calibration.ids)} cameras, "
        f"{markers:.1f} centroids per camera on average"
    )
    local, remote, local_refs, remote_refs = [], [], [], []
    for _ in range(args.passes):  # in process and in the worker in turn, each after the job
        local_refs.append(reference_s())
        local.append(in_process(frames, static, walk))
        remote_refs.append(reference_s())
        remote.append(in_worker(frames, static, walk))
    references = local_refs + remote_refs
    print(
        f"{'reference job, before each pass':46s} p50 {np.median(references) * 1e3:6.3f} ms  (from "
        f"{min(references) * 1e3:.3f} to {max(references) * 1e3:.3f} ms)"
    )
    for i, name in enumerate(STEPS):
        print(line(f"in process: {name}", [steps[:, i] for steps in local], local_refs))
    print(line("in process: sum", [steps.sum(axis=1) for steps in local], local_refs))
    print(line("worker: its CPU per call (cpu_us)", [cpu for cpu, _, _ in remote], remote_refs))
    whole = [w for _, _, w in remote]
    print(
        f"{'worker: process CPU per frame set (/proc)':46s} p50 {np.median(whole) * 1e3:6.3f} ms  "
        f"= {np.median([w / r for w, r in zip(whole, remote_refs)]):5.2f}x the reference (per pass: "
        + " ".join(f"{w * 1e3:.2f}" for w in whole)
        + " ms)"
    )
    print(line("worker: round trip seen by the daemon", [trips for _, trips, _ in remote], remote_refs))


if __name__ == "__main__":
    main()
