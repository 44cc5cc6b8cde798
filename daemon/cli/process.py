"""mocapd process --config FILE: a lab's recordings (the config's file:// cameras: image sequences, videos, a
session's raw frames) through the daemon's whole pipeline, as fast as the machine goes, into a session
(record.directory/--session) and, if asked, C3D, TRC and CSV files, as Anipose or freemocap users process their
footage offline.

The frames of the recordings are grouped by their index in them (index sync), at the recordings' own rate, and
nothing is dropped: the cameras' threads wait for the pipeline. So two runs give the same session results and the
same files, whatever order the cameras happened to be read in. The config's publishing and control sockets are not
used (a daemon may be running): this run binds loopback ports the system chooses. Exit codes as mocapd run's.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

from mocapd.daemon.core import config
from mocapd.daemon.core.config import DaemonConfig
from mocapd.daemon.core.errors import ConfigError

from . import export
from .run import build, serve

PRIVATE = "tcp://127.0.0.1:*"


def process(
    cfg: DaemonConfig, session: str, *, c3d: Path | None = None, trc: Path | None = None, csv: Path | None = None
) -> int:
    """Process the recordings of ``cfg`` into session ``session`` (and the files named); the exit code."""
    cfg = dataclasses.replace(
        cfg,
        publish=dataclasses.replace(cfg.publish, endpoint=PRIVATE),
        control=dataclasses.replace(cfg.control, endpoint=PRIVATE),
    )
    runtime = build(cfg)
    if not runtime.recorded:
        runtime.close()
        raise ConfigError("mocapd process takes recordings only: every camera's url must be file:// (without loop)")
    code = serve(runtime, record=session)
    if code == 0 and (c3d or trc or csv):
        export.export(Path(cfg.record.directory) / session, c3d=c3d, trc=trc, csv=csv)
    return code


def _run(args: argparse.Namespace) -> int:
    return process(
        config.load(DaemonConfig, args.config),
        args.session or time.strftime("%Y%m%d-%H%M%S"),
        c3d=args.c3d,
        trc=args.trc,
        csv=args.csv,
    )


def register(commands: argparse._SubParsersAction) -> None:
    p = commands.add_parser(
        "process",
        help="process recorded images or videos offline into a session, C3D, TRC, CSV",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        required=True,
        help="the daemon's TOML file, whose cameras are recordings (file://...)",
    )
    p.add_argument("--session", metavar="NAME", help="the session to record into (default: the date and time)")
    p.add_argument("--c3d", type=Path, help="then write markers, segments and joint angles to this C3D file")
    p.add_argument("--trc", type=Path, help="then write the markers to this TRC file (OpenSim)")
    p.add_argument("--csv", type=Path, help="then write the poses and joint angles to this CSV file")
    p.set_defaults(func=_run)
