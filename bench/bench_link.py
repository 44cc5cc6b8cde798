"""The processing worker's link (daemon/service/process_worker.py) against the scheme it replaced: one frame set's
request (8 cameras of 40 centroids each, with the per-camera counters) encoded and decoded, as the daemon sends it and
the worker reads it.

    .venv/bin/python bench/bench_link.py [--runs 15] [--calls 2000]

New: the typed message :class:`~mocapd.daemon.service.process_worker.ProcessFrameSet`, encoded and decoded by its
protocol (:data:`~mocapd.daemon.service.process_worker.PROCESSING`: the envelope checked, the frame set's numbers and
arrays written explicitly). Old: the request as a tuple ``("messages", (pack(frame_set), counters, mode,
recording))``, pickled and unpickled, the frame set unpacked (:func:`_pack` and :func:`_unpack` below, as the worker
had them). Each figure is the median over ``--runs`` runs of the CPU time per call over ``--calls`` calls, the two
taking turns within each run (the machine is shared: read the ratio). One line: the two times and the ratio new/old.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import pickle
import time

import numpy as np
from timing import medians_s

from mocapd.daemon.service.process_worker import PROCESSING, ProcessFrameSet
from mocapd.daemon.stages.assemble import CameraSyncStats, FrameSet
from mocapd.daemon.stages.detect import Centroids

CAMERAS = 8
CENTROIDS = 40

_FIELDS = tuple(f.name for f in dataclasses.fields(Centroids))
_SCALARS, _ARRAYS = _FIELDS[: _FIELDS.index("uv_px")], _FIELDS[_FIELDS.index("uv_px") :]
_HEADER = tuple(f.name for f in dataclasses.fields(FrameSet) if f.name != "centroids")


def _pack(frame_set: FrameSet) -> tuple:
    """The old scheme's frame set as plain values, each array field of the centroids as one array over the
    cameras."""
    members = [c for c in frame_set.centroids if c is not None]
    return (
        tuple(getattr(frame_set, name) for name in _HEADER),
        tuple(c is not None for c in frame_set.centroids),
        tuple(tuple(getattr(c, name) for name in _SCALARS) for c in members),
        tuple(len(c) for c in members),
        tuple(np.concatenate([getattr(c, name) for c in members]) for name in _ARRAYS) if members else (),
    )


def _unpack(packed: tuple) -> FrameSet:
    header, present, scalars, counts, arrays = packed
    ends = list(itertools.accumulate(counts))
    members = iter(
        [Centroids(*values, *[a[end - n : end] for a in arrays]) for values, n, end in zip(scalars, counts, ends)]
    )
    return FrameSet(**dict(zip(_HEADER, header)), centroids=tuple(next(members) if p else None for p in present))


def frame_set(rng: np.random.Generator, frame: int) -> FrameSet:
    """A frame set of :data:`CAMERAS` cameras of :data:`CENTROIDS` centroids each, with the detector's dtypes."""
    ids = tuple(f"cam{i}" for i in range(1, CAMERAS + 1))
    members = []
    for cid in ids:
        raw = rng.uniform(0, 1024, (CENTROIDS, 2))
        members.append(
            Centroids(
                cid,
                frame,
                frame,
                frame * 5_000_000,
                frame * 5_000_000 + 2_000_000,
                raw + 0.25,
                raw,
                rng.uniform(10, 80, CENTROIDS),
                rng.uniform(3, 10, CENTROIDS),
                rng.uniform(0.5, 1, CENTROIDS),
                np.zeros(CENTROIDS, np.uint8),
            )
        )
    return FrameSet(
        frame, 1, frame, frame * 5000, frame * 5_000_000, frame * 5_000_000 + 3_000_000, ids, tuple(members)
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=15)
    parser.add_argument("--calls", type=int, default=2000)
    args = parser.parse_args()
    fs = frame_set(np.random.default_rng(0), 1000)
    counters = {cid: CameraSyncStats(frames=1000, matched=998, dropped=2, anchors=1) for cid in fs.camera_ids}
    request = ProcessFrameSet(fs, counters, "live", False)

    def new() -> None:
        PROCESSING.decode(PROCESSING.encode(request))

    def old() -> None:
        message = pickle.loads(
            pickle.dumps(("messages", (_pack(fs), counters, "live", False)), pickle.HIGHEST_PROTOCOL)
        )
        _unpack(message[1][0])

    back = PROCESSING.decode(PROCESSING.encode(request))
    assert back.counters == counters and all(
        np.array_equal(getattr(a, name), getattr(b, name))
        for a, b in zip(back.frame_set.centroids, fs.centroids)
        for name in _ARRAYS
    )
    new_s, old_s = medians_s([new, old], runs=args.runs, calls=args.calls, clock=time.thread_time)
    print(
        f"a frame set's request ({CAMERAS} cameras x {CENTROIDS} centroids) encoded and decoded: link "
        f"{new_s * 1e6:.1f} us, pack + pickle {old_s * 1e6:.1f} us; new/old {new_s / old_s:.2f} "
        f"(median of {args.runs} runs of {args.calls} calls, CPU time)"
    )


if __name__ == "__main__":
    main()
