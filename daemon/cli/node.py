"""mocapd node: a camera node. It captures and detects with the cameras its config names (--config NODE.toml:
[capture] cameras, rate and exposure, [detect] settings and masks) and sends their centroids, never their pixels,
to the central daemon ([central] endpoint and CURVE keys), which assembles, reconstructs and publishes them as
cameras of its own (url = "node://NAME/CAMID" in its config). It reconnects by itself (docs/nodes.md).

sim:// cameras live in the simulated world of [capture] sim (a scenario file, as the central daemon's); in hardware
sync they are wired to the central daemon's simulated board by [capture] sim_cable (one host only).

Signals: SIGTERM and SIGINT stop cleanly. Exit codes: 0 after a clean stop, 1 when the node cannot start (a bad
config, a camera that is not there: the message names it), 2 for bad command-line usage.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from pathlib import Path
from urllib.parse import urlsplit

import zmq

from mocapd.daemon.core import config
from mocapd.daemon.core.config import NodeConfig
from mocapd.daemon.service.node import Node
from mocapd.daemon.service.node_clock import NodeClock
from mocapd.drivers.registry import camera_for_url

from .run import SIM_FRAME_BUFFERS, SIM_RENDER_PROCESSES

log = logging.getLogger(__name__)


def _run(args: argparse.Namespace) -> int:
    cfg = config.load(NodeConfig, args.config)
    world = cable = None
    context = zmq.Context()
    if any(urlsplit(c.url).scheme == "sim" for c in cfg.capture.cameras):
        from mocapd.sim.trigger_cable import CableIn
        from mocapd.sim.world import SimSpec, SimWorld, install, load_spec

        spec = (
            load_spec(cfg.capture.sim)
            if cfg.capture.sim
            else SimSpec(frame_buffers=SIM_FRAME_BUFFERS, render_processes=SIM_RENDER_PROCESSES)
        )
        world = SimWorld(spec, realtime=True)
        install(world)
        if cfg.capture.sim_cable and cfg.sync == "hardware":
            cable = CableIn(world, cfg.capture.sim_cable, context=context)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGTERM, signal.SIGINT)}
    clock = NodeClock(offset_ns=round(args.clock_offset_ms * 1e6), drift_ppm=args.clock_drift_ppm)
    if clock.offset_ns or clock.drift_ppm:
        log.warning(
            "the node's clock is CLOCK_MONOTONIC %+d ns and %+g ppm from CLOCK_MONOTONIC %d ns on (--clock-*)",
            clock.offset_ns,
            clock.drift_ppm,
            clock.origin_ns,
        )
    node = None
    try:
        cameras = [camera_for_url(c.url, camera_id=c.id) for c in cfg.capture.cameras]
        node = Node(cfg, cameras, clock=clock, context=context)
        node.start()
        stop.wait()
    finally:
        if node is not None:
            node.close()
        if cable is not None:
            cable.close()
        context.term()
        if world is not None:
            world.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    log.info("stopped")
    return 0


def register(commands: argparse._SubParsersAction) -> None:
    p = commands.add_parser(
        "node",
        help="run a camera node: capture and detect, send the centroids to the central daemon",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--config", type=Path, metavar="FILE", required=True, help="the node's TOML file (docs/nodes.md)")
    p.add_argument(
        "--clock-offset-ms",
        type=float,
        default=0.0,
        metavar="MS",
        help="for tests: the node's clock runs this far ahead of this host's (it stands for another host's)",
    )
    p.add_argument(
        "--clock-drift-ppm",
        type=float,
        default=0.0,
        metavar="PPM",
        help="for tests: the node's clock runs this much fast (ppm) from the node's start",
    )
    p.set_defaults(func=_run, config_type=NodeConfig)
