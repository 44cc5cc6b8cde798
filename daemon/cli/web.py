"""mocapd web: the browser display, a process beside the daemon (docs/web.md). It subscribes to the daemon's
publishing socket and serves one page, with a WebSocket, at http://127.0.0.1:8080/ by default ([web] of the config
file). The page shows the 3-D view, the joint angles' strip charts, the biofeedback bar and the daemon's status;
its controls (record, static and wand calibration) need the operator token, which is printed at start (or read
from web.token_file): open the page with ?token=... to use them. Stop it with Ctrl-C or SIGTERM."""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging
import signal
from pathlib import Path

from aiohttp import web

from mocapd.daemon.bridges.web.server import Settings, application
from mocapd.daemon.client import token_paths
from mocapd.daemon.core import config
from mocapd.daemon.core.errors import ConfigError, MocapError
from mocapd.daemon.wire import token_file

from .options import renamed

log = logging.getLogger(__name__)

SHUTDOWN_S = 2.0
"""At a stop, requests under way are given this long to finish."""


def register(commands: argparse._SubParsersAction) -> None:
    p = commands.add_parser(
        "web",
        help="serve the browser display of a running daemon",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--config", type=Path, metavar="FILE", help="the daemon's TOML file, for its [web] section and endpoints"
    )
    p.add_argument("--bind", metavar="ADDRESS", help="the address to listen on, overriding web.bind")
    p.add_argument("--port", type=int, metavar="N", help="the HTTP port, overriding web.port (0: any free one)")
    renamed(p, "--rate-hz", "--rate", type=float, metavar="HZ", help="the display's rate, overriding web.rate_hz")
    p.add_argument(
        "--publish", metavar="ENDPOINT", help="the daemon's publishing endpoint, overriding publish.endpoint"
    )
    p.add_argument("--control", metavar="ENDPOINT", help="the daemon's control endpoint, overriding control.endpoint")
    p.add_argument(
        "--token-file",
        type=Path,
        metavar="PATH",
        help="the daemon's control token, which the relayed controls need (default: as mocapctl finds it)",
    )
    p.add_argument(
        "--operator-token-file",
        type=Path,
        metavar="PATH",
        help="the file holding the display's operator token, overriding web.token_file (default: a fresh token)",
    )
    p.add_argument(
        "--calibration",
        metavar="FILE",
        help="the calibration file whose cameras the 3-D view shows (default: web.calibration, capture.calibration)",
    )
    p.set_defaults(func=_web)


def settings(args: argparse.Namespace) -> tuple[config.WebConfig, Settings]:
    """The ``[web]`` section with the command line's overrides, and what the server is given; ConfigError for a bad
    file, an address that is not loopback without ``web.allow_remote``, or an operator token file that cannot be
    read."""
    cfg = config.load(config.DaemonConfig, args.config) if args.config else config.DaemonConfig()
    overrides = {"bind": args.bind, "port": args.port, "rate_hz": args.rate_hz}
    source = f"{args.config} and the command line" if args.config else "the command line"
    given = {k: v for k, v in dataclasses.asdict(cfg.web).items() if v is not None}
    given.update((k, v) for k, v in overrides.items() if v is not None)
    web_cfg = config.from_dict(config.WebConfig, given, source=source, path="web")
    operator_file = args.operator_token_file or web_cfg.token_file
    try:
        token = token_file.read(Path(operator_file)) if operator_file else token_file.new_token()
    except MocapError as e:
        raise ConfigError(f"web.token_file: {e}") from e
    return web_cfg, Settings(
        publish=args.publish or cfg.publish.endpoint,
        control=args.control or cfg.control.endpoint,
        daemon_token_files=token_paths(args.token_file, cfg.control.token_file),
        rate_hz=web_cfg.rate_hz,
        token=token,
        calibration=args.calibration or web_cfg.calibration or cfg.capture.calibration,
    )


async def serve(web_cfg: config.WebConfig, s: Settings, *, show_token: bool) -> None:
    """Serve until SIGINT or SIGTERM; the URLs go to stdout once the port is bound."""
    runner = web.AppRunner(application(s), access_log=None, shutdown_timeout=SHUTDOWN_S)
    await runner.setup()
    site = web.TCPSite(runner, web_cfg.bind, web_cfg.port)
    try:
        await site.start()
    except OSError as e:
        await runner.cleanup()
        raise ConfigError(f"web: cannot listen on {web_cfg.bind}:{web_cfg.port}: {e.strerror}") from e
    host, port = runner.addresses[0][:2]
    url = f"http://{f'[{host}]' if ':' in host else host}:{port}/"
    log.info("web serving %s (the daemon's stream from %s, at %g Hz)", url, s.publish, s.rate_hz)
    print(f"mocapd web: view at {url}", flush=True)
    if show_token:
        print(f"mocapd web: operator controls at {url}?token={s.token}", flush=True)
    else:
        print("mocapd web: operator controls with ?token= and the token of web.token_file", flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        await stop.wait()
    finally:
        await runner.cleanup()


def _web(args: argparse.Namespace) -> int:
    web_cfg, s = settings(args)
    asyncio.run(serve(web_cfg, s, show_token=not (args.operator_token_file or web_cfg.token_file)))
    return 0
