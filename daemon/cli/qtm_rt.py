"""mocapd qtm-rt: a server of the QTM real-time protocol (docs/qtm-rt.md) over the daemon's stream, for the clients
written for Qualisys Track Manager (QTM Connect for Unity, Unreal, MotionBuilder, Maya; the Qualisys SDKs; ROS 2
through libmotioncapture or mocap4r2). It serves the labelled markers (3D, 3DRes), the unlabelled ones (3DNoLabels,
3DNoLabelsRes) and the segments as 6DOF bodies (6D, 6DRes, 6DEuler, 6DEulerRes), over TCP or UDP, on [qtm_rt]
address and port (127.0.0.1:22223 by default). It stops on SIGTERM or SIGINT.
"""

from __future__ import annotations

import argparse

from mocapd.daemon.bridges import qtm_rt
from mocapd.daemon.core.config import is_loopback_host
from mocapd.daemon.core.errors import ConfigError

from . import bridges


def _run(args: argparse.Namespace) -> int:
    cfg, publish, rate_hz = bridges.settings(args)
    section = cfg.qtm_rt
    address = args.address or section.address
    if not section.allow_remote and not is_loopback_host(address):
        raise ConfigError(f"--address {address} is not loopback; set [qtm_rt] allow_remote = true to serve it")
    return qtm_rt.run(
        publish=publish,
        host=address,
        port=section.port if args.port is None else args.port,
        rate_hz=rate_hz,
        max_clients=section.max_clients,
        send_buffer_bytes=section.send_buffer_kib * 1024,
    )


def register(commands: argparse._SubParsersAction) -> None:
    p = commands.add_parser(
        "qtm-rt",
        help="serve the daemon's stream to QTM real-time protocol clients",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    bridges.add_options(p)
    p.add_argument("--address", help="the address to listen on (default: [qtm_rt] address)")
    p.add_argument("--port", type=int, help="the TCP port (default: [qtm_rt] port; 0: one the system chooses)")
    p.set_defaults(func=_run)
