"""A recorded session end to end: ``mocapd run --sim --record`` for ``--seconds`` (8 cameras, 1280×1024, at the rate
the daemon keeps up with here, the walk slowed to match), then the replay at ``--speed max`` (frame sets per
second, and against the recorded pace), the export to C3D, TRC and CSV (seconds per 1000 frame sets), and the
exported C3D's markers against the simulator's ground truth (RMS mm).

    .venv/bin/python bench/bench_session.py [--seconds 30] [--rate-hz 20]

The writer's own speed and share of the CPU, at 8 cameras × 40 markers × 250 Hz with and without raw frames, is
bench/bench_record.py's.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from timing import median_s

from mocapd.daemon.cli import export, replay
from mocapd.daemon.cli.options import renamed
from mocapd.daemon.io.record.session import SessionReader
from mocapd.daemon.io.trials import read_trial
from mocapd.sim.world import SimWorld, load_spec

SCENARIO = "walk_speed = {speed}\nframe_buffers = 4\n"
CONFIG = (
    '[publish]\nendpoint = "tcp://127.0.0.1:*"\n[control]\nendpoint = "tcp://127.0.0.1:*"\n'
    '[capture]\nsim = "{scenario}"\n[sync]\ndeadline_ms = 500.0\n[record]\ndirectory = "{sessions}"\n'
)


def record(tmp: Path, *, seconds: float, rate_hz: float) -> tuple[Path, Path, Path]:
    scenario, cfg = tmp / "scenario.toml", tmp / "mocapd.toml"
    scenario.write_text(SCENARIO.format(speed=rate_hz / 50.0))
    cfg.write_text(CONFIG.format(scenario=scenario, sessions=tmp / "sessions"))
    daemon = subprocess.Popen(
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
            "--record",
            "bench",
        ],
        stderr=subprocess.PIPE,
        text=True,
    )
    for line in daemon.stderr:
        if re.search("running:", line):
            break
    threading.Thread(target=lambda: [None for _ in daemon.stderr], daemon=True).start()
    time.sleep(seconds)
    daemon.terminate()
    daemon.wait(30)
    return tmp / "sessions" / "bench", cfg, scenario


def replay_s(session: Path, cfg: Path) -> float:
    args = argparse.Namespace(session=session, speed="max", config=cfg, calibration=None, subject=None, frames=False)
    runtime = replay.build(args)
    start = time.monotonic()
    runtime.start()
    runtime.wait()
    return time.monotonic() - start


def marker_rms_mm(c3d: Path, reader: SessionReader, scenario: Path) -> tuple[float, float]:
    """The exported markers against the truth at each frame's exposure: RMS (mm) and the share of them seen."""
    trial = read_trial(c3d)
    world = SimWorld(load_spec(scenario))
    board_us = [fs.t_board_us for fs, _ in reader.frame_sets()]
    names = list(world.markerset.names)
    columns = [trial.labels.index(n) for n in names]
    errors, seen = [], 0
    for frame, t_us in enumerate(board_us):
        truth = world.truth(t_us / 1e6 + 250e-6).markers_mm
        x = trial.markers[frame, columns]
        ok = np.isfinite(x).all(axis=1)
        seen += ok.sum()
        errors += list(np.linalg.norm(x[ok] - truth[ok], axis=1))
    return float(np.sqrt(np.mean(np.square(errors)))), seen / (len(board_us) * len(names))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=30.0)
    renamed(p, "--rate-hz", "--rate", type=float, default=20.0, help="the trigger rate (default 20 Hz)")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        session, cfg, scenario = record(Path(tmp), seconds=args.seconds, rate_hz=args.rate_hz)
        reader = SessionReader(session)
        sets = sum(1 for _ in reader.frame_sets())
        size = sum(f.stat().st_size for f in session.rglob("*") if f.is_file())
        print(
            f"recorded {sets} frame sets of 8 cameras at {args.rate_hz:g} Hz: {size / 1e6:.1f} MB "
            f"({size / sets / 1e3:.1f} kB per frame set, {size / sets * 250 / 1e6:.2f} MB/s at 250 Hz)"
        )
        elapsed = replay_s(session, cfg)
        print(
            f"replay --speed max: {sets / elapsed:.0f} frame sets/s ({sets / elapsed / args.rate_hz:.1f}x the "
            f"recorded pace; a 10-minute 250 Hz session would take {150_000 / (sets / elapsed) / 60:.1f} min)"
        )
        results = export.read_results(SessionReader(session))
        out = Path(tmp)
        times = {
            kind: median_s(lambda: write(results, out / f"bench.{kind}"), runs=3, calls=1)
            for kind, write in (
                ("c3d", lambda r, o: export.write_c3d(r, o, source=session)),
                ("trc", lambda r, o: export.write_trc(r, o, source=session)),
                ("csv", export.write_csv),
            )
        }
        read_s = median_s(lambda: export.read_results(SessionReader(session)), runs=3, calls=1)
        print(
            "export per 1000 frame sets: reading "
            + f"{read_s / sets * 1e3:.2f} s, "
            + ", ".join(f"{k} {t / sets * 1e3:.2f} s" for k, t in times.items())
        )
        rms, seen = marker_rms_mm(out / "bench.c3d", SessionReader(session), scenario)
        print(
            f"exported C3D against the simulator's truth: marker RMS {rms:.3f} mm over the {seen:.1%} of markers "
            f"labelled"
        )


if __name__ == "__main__":
    main()
