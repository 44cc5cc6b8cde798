"""What the bridges' commands (``mocapd qtm-rt``, ``mocapd lsl``) share: their options, the daemon's config they
read, and how ``mocapd run`` (and ``mocapd replay``) start the enabled ones as child processes beside the daemon."""

from __future__ import annotations

import argparse
import logging
import subprocess
import sys
from pathlib import Path

from mocapd.daemon.core import config
from mocapd.daemon.core.config import DaemonConfig
from mocapd.daemon.core.errors import ConfigError

log = logging.getLogger(__name__)

STOP_TIMEOUT_S = 5.0
"""A bridge that has not stopped this long after SIGTERM is killed."""


def add_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="the daemon's TOML file (its [publish] endpoint, "
        "its capture rate and this bridge's section; default: the defaults)",
    )
    p.add_argument(
        "--publish", metavar="ENDPOINT", help="the daemon's publishing endpoint (default: [publish] endpoint)"
    )
    p.add_argument("--rate-hz", type=float, metavar="HZ", help="the daemon's trigger rate (default: [capture] rate_hz)")


def settings(args: argparse.Namespace) -> tuple[DaemonConfig, str, float]:
    """The daemon's config of ``args.config`` (or the defaults), the publishing endpoint and the rate to use;
    ConfigError when the daemon publishes with CURVE, which the bridges do not speak (they would hear nothing)."""
    cfg = config.load(DaemonConfig, args.config) if args.config else DaemonConfig()
    if cfg.publish.curve_secret_key is not None and not args.publish:
        raise ConfigError(
            f"{args.config}: publish.curve_secret_key: the daemon publishes with CURVE, which the bridges do not "
            "speak; give --publish an endpoint without it"
        )
    return cfg, args.publish or cfg.publish.endpoint, args.rate_hz or cfg.capture.rate_hz


def start(cfg: DaemonConfig, config_path: Path | None, publish: str, control: str) -> list[subprocess.Popen]:
    """The bridges ``cfg`` enables (``[qtm_rt] enabled``, ``[lsl] enabled``), started as ``mocapd`` child processes
    reading ``config_path`` and the daemon's bound ``publish`` endpoint at its rate (the LSL bridge, which sends
    events, its bound ``control`` endpoint too)."""
    children = []
    for command, section in (("qtm-rt", cfg.qtm_rt), ("lsl", cfg.lsl)):
        if section.enabled:
            args = [
                sys.executable,
                "-m",
                "mocapd.daemon.cli.main",
                command,
                "--publish",
                publish,
                "--rate-hz",
                str(cfg.capture.rate_hz),
                *(["--control", control] if command == "lsl" else []),
                *(["--config", str(config_path)] if config_path else []),
            ]
            log.info("starting the %s bridge", command)
            children.append(subprocess.Popen(args))
    return children


def stop(children: list[subprocess.Popen]) -> None:
    """Stop the bridges :func:`start` started (SIGTERM, then SIGKILL after :data:`STOP_TIMEOUT_S`)."""
    for child in children:
        child.terminate()
    for child in children:
        try:
            child.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()
