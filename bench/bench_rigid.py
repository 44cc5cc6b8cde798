"""The batched rigid fit (``model.rigid.fit``, in C) against the NumPy version it replaced, loaded from git in the
same run, on one core:

    .venv/bin/python bench/bench_rigid.py [--before 226198a8f756c75d29d879dee1262c29d24ce806]

Two cases: the daemon's (each frame set fits 8 segments of 4–7 markers as the 8 "frames" of one call, every frame
seeing only its own segment's rows of a 44-row reference, as ``GroupFit`` and ``SegmentModel`` stack them), and a
long batch (10 000 frames of 6 markers, a third unseen). Each time is the median of 9 runs, the two versions taking
turns; the machine is shared, so read the ratios.
"""

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse  # noqa: E402
import pathlib  # noqa: E402
import subprocess  # noqa: E402
import types  # noqa: E402

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402
from timing import medians_s  # noqa: E402

from mocapd.daemon.stages.model import rigid  # noqa: E402

BEFORE = "226198a8f756c75d29d879dee1262c29d24ce806"
"""The last commit of the NumPy version of ``rigid.fit``."""
RUNS = 9


def module_at(rev: str) -> types.ModuleType:
    """daemon/stages/model/rigid.py as it was at ``rev``."""
    root = pathlib.Path(__file__).resolve().parent.parent
    shown = subprocess.run(
        ["git", "show", f"{rev}:daemon/stages/model/rigid.py"], cwd=root, capture_output=True, text=True
    )
    if shown.returncode:
        raise SystemExit(
            f"bench_rigid: git cannot show daemon/stages/model/rigid.py at {rev} ({shown.stderr.strip()}); "
            "it needs the repository's history: in a shallow clone, `git fetch --unshallow` first"
        )
    source = shown.stdout
    module = types.ModuleType(f"rigid_at_{rev[:8]}")
    exec(compile(source, module.__name__, "exec"), module.__dict__)
    return module


def segments_case(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """8 segments of 4–7 markers: the reference (44, 3) and one frame set's measured rows as 8 frames (8, 44, 3)."""
    sizes = [4, 5, 6, 7, 4, 5, 6, 7]
    reference = rng.uniform(-120, 120, (sum(sizes), 3))
    group = np.repeat(np.arange(len(sizes)), sizes)
    R = Rotation.random(len(sizes), random_state=rng).as_matrix()[group]  # (44, 3, 3) each row's segment
    placed = np.einsum("ni,nij->nj", reference, R) + rng.uniform(-1500, 1500, (len(sizes), 3))[group]
    measured = np.where(group[None, :, None] == np.arange(len(sizes))[:, None, None], placed[None], np.nan)
    return reference, measured + rng.normal(0, 0.5, measured.shape)


def batch_case(rng: np.random.Generator, frames: int = 10_000, n: int = 6) -> tuple[np.ndarray, np.ndarray]:
    reference = rng.uniform(-150, 150, (n, 3))
    R = Rotation.random(frames, random_state=rng).as_matrix()
    measured = reference @ R + rng.uniform(-2000, 2000, (frames, 1, 3)) + rng.normal(0, 1.0, (frames, n, 3))
    measured[rng.random((frames, n)) < 1 / 3] = np.nan
    return reference, measured


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--before", default=BEFORE, help="the git revision of the NumPy version")
    args = parser.parse_args()
    before = module_at(args.before)
    rng = np.random.default_rng(0)
    for name, (reference, measured), calls in (
        ("8 segments of 4-7 markers (F = 8)", segments_case(rng), 2000),
        ("10 000 frames of 6 markers", batch_case(rng), 3),
    ):
        old_s, new_s = medians_s(
            [lambda: before.fit(reference, measured), lambda: rigid.fit(reference, measured)], runs=RUNS, calls=calls
        )
        print(f"{name}: NumPy {old_s * 1e6:.1f} µs, C {new_s * 1e6:.1f} µs per call: {old_s / new_s:.1f}× faster")


if __name__ == "__main__":
    main()
