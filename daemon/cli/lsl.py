"""mocapd lsl: Lab Streaming Layer outlets of the daemon's stream (docs/lsl.md): NAME-markers (the labelled
markers, x/y/z each) and NAME-segments (each segment's origin and quaternion, then each joint's angles), both of
type MoCap with the XDF MoCap channel metadata, every sample stamped with its trigger time on LSL's clock. Without
[lsl] allow_remote, liblsl answers discovery on this host only. It stops on SIGTERM or SIGINT.
"""

from __future__ import annotations

import argparse

from mocapd.daemon.bridges import lsl

from . import bridges


def _run(args: argparse.Namespace) -> int:
    cfg, publish, rate_hz = bridges.settings(args)
    return lsl.run(
        publish=publish,
        name=cfg.lsl.name,
        source_id=cfg.lsl.source_id,
        rate_hz=rate_hz,
        allow_remote=cfg.lsl.allow_remote,
    )


def register(commands: argparse._SubParsersAction) -> None:
    p = commands.add_parser(
        "lsl",
        help="push the daemon's stream into Lab Streaming Layer outlets",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    bridges.add_options(p)
    p.set_defaults(func=_run)
