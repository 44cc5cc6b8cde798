"""mocapd replay SESSION: a recorded session (docs/recording.md) through the same processing and onto the same
sockets as a live run, with mode "replay" in every message. At the recorded pace (--speed 1, the default), another
(--speed 4) or as fast as it goes (--speed max); with the session's own calibration, subject and configuration, or
another calibration or subject (--calibration, --subject); from the recorded centroids, or (--frames) from the
recorded raw frames where there are any, detected again. The publishing and control sockets are those of --config
(or the defaults), not the recorded ones. It stops at the end of the session.

A session recorded from the start of a run (mocapd run --record NAME) replays to the same poses and markers, bit for
bit, from its centroids or its raw frames (they are lossless): the frame sets are rebuilt exactly and go through the
same stages in the same order, from the same start (the static calibration included).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from mocapd.daemon.core import config
from mocapd.daemon.core.config import DaemonConfig
from mocapd.daemon.core.errors import SessionError
from mocapd.daemon.io.record.records import FrameSetRecord
from mocapd.daemon.io.record.session import DATA, SessionReader
from mocapd.daemon.rig import calfile
from mocapd.daemon.service.runtime import Runtime
from mocapd.daemon.stages.model.markerset import load_markerset, loads_markerset
from mocapd.daemon.stages.model.subject import load_subject, loads_subject

from .run import serve


def build(args: argparse.Namespace) -> Runtime:
    """The runtime replaying ``args.session``. SessionError when the session cannot be read or holds no frame set
    (as ``mocapd export`` refuses one with no results): nothing would be replayed."""
    reader = SessionReader(args.session)
    records = SessionReader(args.session).records()
    if not any(isinstance(r, FrameSetRecord) for r in records):
        raise SessionError(f"{reader.directory / DATA}: no frame set was recorded (nothing to replay)")
    records.close()
    m = reader.manifest
    where = f"{args.session}/manifest.json"
    recorded = config.loads(DaemonConfig, m.config, source=f"{where}: config")
    base = config.load(DaemonConfig, args.config) if args.config else DaemonConfig()
    cfg = dataclasses.replace(
        recorded,
        log=base.log,
        publish=base.publish,
        control=base.control,
        pipeline=dataclasses.replace(recorded.pipeline, realtime_priority=base.pipeline.realtime_priority),
    )
    if args.calibration:
        calibration = calfile.load(args.calibration)
    elif m.calibration:
        calibration = calfile.loads(m.calibration, source=f"{where}: calibration")
    else:
        raise SessionError(f"{where}: the session holds no calibration; give one with --calibration")
    calibration = calibration.running(m.cameras, args.calibration or where)
    markerset = (
        loads_markerset(m.markerset, source=f"{where}: markerset")
        if m.markerset
        else load_markerset(cfg.model.markerset)
    )
    subject = None
    if args.subject:
        subject = load_subject(args.subject, markerset)
        cfg = dataclasses.replace(cfg, pipeline=dataclasses.replace(cfg.pipeline, calibrate_subject=False))
    elif m.subject and not cfg.pipeline.calibrate_subject:
        subject = loads_subject(m.subject, markerset, source=f"{where}: subject")
    speed = None if args.speed == "max" else float(args.speed)
    return Runtime(
        cfg,
        calibration,
        (),
        markerset,
        subject=subject,
        replay=reader,
        speed=speed,
        redetect=args.frames,
        as_recorded=not (args.calibration or args.subject),
    )


def _replay(args: argparse.Namespace) -> int:
    return serve(build(args))


def _speed(text: str) -> str:
    if text != "max":
        try:
            if float(text) > 0:
                return text
        except ValueError:
            pass
        raise argparse.ArgumentTypeError(f"expected a positive number or 'max', got {text!r}")
    return text


def register(commands: argparse._SubParsersAction) -> None:
    p = commands.add_parser(
        "replay",
        help="replay a recorded session through the pipeline and publish it",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("session", type=Path, help="the session directory")
    p.add_argument("--speed", type=_speed, default="1", help="times the recorded pace, or 'max' (default 1)")
    p.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="where to publish and listen (its [publish] and [control]; the rest comes from the session)",
    )
    p.add_argument("--calibration", type=Path, metavar="FILE", help="process with this calibration instead")
    p.add_argument("--subject", type=Path, metavar="FILE", help="process with this subject instead")
    p.add_argument(
        "--frames",
        action="store_true",
        help="detect the markers in the recorded raw frames again, where there are any, instead of "
        "taking the recorded centroids",
    )
    p.set_defaults(func=_replay)
