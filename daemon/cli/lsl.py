"""mocapd lsl: Lab Streaming Layer outlets of the daemon's stream (docs/lsl.md): NAME-markers (the labelled
markers, x/y/z each) and NAME-segments (each segment's origin and quaternion, then each joint's angles), both of
type MoCap with the XDF MoCap channel metadata, every sample stamped with its trigger time on LSL's clock. With
[lsl] events (the default), each marker of another program's LSL stream of type Markers goes to the daemon as an
event, at its LSL time. Without [lsl] allow_remote, liblsl answers discovery on this host only. It stops on SIGTERM
or SIGINT.
"""

from __future__ import annotations

import argparse

from mocapd.daemon.bridges import lsl
from mocapd.daemon.client import Control, token_paths
from mocapd.daemon.core.errors import ConfigError

from . import bridges


def _run(args: argparse.Namespace) -> int:
    cfg, publish, rate_hz = bridges.settings(args)
    control = None
    if cfg.lsl.events:
        if cfg.control.curve_secret_key is not None and not args.control:
            raise ConfigError(
                f"{args.config}: control.curve_secret_key: the daemon's control socket is CURVE, which the bridges "
                "do not speak; give --control an endpoint without it, or set lsl.events = false"
            )
        control = Control(
            args.control or cfg.control.endpoint, token_files=token_paths(args.token_file, cfg.control.token_file)
        )
    try:
        return lsl.run(
            publish=publish,
            name=cfg.lsl.name,
            source_id=cfg.lsl.source_id,
            rate_hz=rate_hz,
            allow_remote=cfg.lsl.allow_remote,
            control=control,
        )
    finally:
        if control is not None:
            control.close()


def register(commands: argparse._SubParsersAction) -> None:
    p = commands.add_parser(
        "lsl",
        help="push the daemon's stream into Lab Streaming Layer outlets",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    bridges.add_options(p)
    p.add_argument(
        "--control",
        metavar="ENDPOINT",
        help="the daemon's control endpoint, for the events (default: [control] endpoint)",
    )
    p.add_argument(
        "--token-file",
        metavar="FILE",
        help="the daemon's control token, for the events (default: [control] token_file, else the daemon's default)",
    )
    p.set_defaults(func=_run)
