"""A full identification from nothing (``identify.acquire.SubjectIdentifier``: any posture, from the subject's own
geometry) against today's static labeller (``identify.labelling.StaticLabeller``: the standing pose, from the
marker set's template) on the same frame, on one core:

    .venv/bin/python bench/bench_identify.py

The frame: the simulator's subject in ``tests/data/reconstruct/lower-extremity-40.toml`` (44 markers standing),
shuffled, turned and moved, with 0.2 mm of noise; the subject calibrated from its standing pose. The identifier is
also timed on a walking frame (40 markers worn, those seen by 2+ cameras), which the static labeller cannot label.
Each time is the median of 9 runs, the two taking turns; the machine is shared, so read the ratio. The issue's goal
is 20 ms for 40 markers.
"""

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import pathlib  # noqa: E402

import numpy as np  # noqa: E402
from timing import medians_s  # noqa: E402

from mocapd.daemon.stages.identify.acquire import SubjectIdentifier  # noqa: E402
from mocapd.daemon.stages.identify.labelling import StaticLabeller  # noqa: E402
from mocapd.daemon.stages.model.subject import calibrate  # noqa: E402
from mocapd.sim.world import SimSpec, SimWorld  # noqa: E402

MARKERSET = pathlib.Path(__file__).resolve().parents[1] / "tests" / "data" / "reconstruct" / "lower-extremity-40.toml"
RUNS = 9
CALLS = 5


def shuffled(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    seen = points[np.isfinite(points).all(axis=1)]
    h = rng.uniform(-np.pi, np.pi)
    turn = np.array([[np.cos(h), -np.sin(h), 0.0], [np.sin(h), np.cos(h), 0.0], [0.0, 0.0, 1.0]])
    return rng.permutation(seen) @ turn.T + np.append(rng.uniform(-800, 800, 2), 0.0) + rng.normal(0, 0.2, seen.shape)


def main() -> None:
    world = SimWorld(SimSpec(markerset=str(MARKERSET)))
    rng = np.random.default_rng(22)
    subject = calibrate(world.markerset, world.standing[None])
    identifier, labeller = SubjectIdentifier(world.markerset, subject), StaticLabeller(world.markerset)
    standing = shuffled(world.standing, rng)
    truth = world.truth(5.0)
    walking = shuffled(np.where((truth.visible.sum(axis=0) >= 2)[:, None], truth.markers_mm, np.nan), rng)
    found_standing = (identifier.process(standing).point >= 0).sum()
    found_walking = (identifier.process(walking).point >= 0).sum()
    found_static = (labeller.process(standing).point >= 0).sum()
    ident_s, static_s, walk_s = medians_s(
        [lambda: identifier.process(standing), lambda: labeller.process(standing), lambda: identifier.process(walking)],
        runs=RUNS,
        calls=CALLS,
    )
    print(
        f"identification from nothing, {len(standing)} markers standing: {1e3 * ident_s:.1f} ms "
        f"({found_standing} labelled) vs the static labeller {1e3 * static_s:.1f} ms ({found_static} labelled) on "
        f"the same frame: {ident_s / static_s:.2f}x; walking, {len(walking)} markers: {1e3 * walk_s:.1f} ms "
        f"({found_walking} labelled); median of {RUNS} runs"
    )


if __name__ == "__main__":
    main()
