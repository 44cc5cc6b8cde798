"""The ``mocapd`` command line. Each subcommand lives in its own module, which registers its parser.

Exit codes: 0 success, 1 a mocapd error (bad input, named in the message), 2 bad command-line usage.
"""

from __future__ import annotations

import argparse
import logging
import sys
import typing
from importlib.metadata import version

from mocapd.daemon.core import config, log
from mocapd.daemon.core.errors import ConfigError, MocapError
from mocapd.daemon.stages.model.markerset import load_markerset

from . import calibrate, devices, kinematics, node, replay, run, web
from . import export as export_command
from . import lsl as lsl_command
from . import process as process_cmd
from . import qtm_rt as qtm_rt_command
from . import reconstruct as reconstruct_cmd

COMMANDS = (
    run,
    node,
    replay,
    process_cmd,
    kinematics,
    calibrate,
    devices,
    reconstruct_cmd,
    export_command,
    qtm_rt_command,
    lsl_command,
    web,
)

_log = logging.getLogger(__name__)


def _check_config(args: argparse.Namespace) -> int:
    """What ``run`` refuses before it opens anything, refused here too: the file's keys and values, an endpoint
    that is not loopback without ``allow_remote`` (and without CURVE or ``insecure_remote``: refused as the file is
    loaded), CURVE clients without a server key, and a marker set that does not exist. The calibration, the subject
    and the devices are not opened (they may live on another host)."""
    cfg = config.load(config.DaemonConfig, args.file)
    for section, settings in (("publish", cfg.publish), ("control", cfg.control)):
        if not config.is_local(settings.endpoint) and not settings.allow_remote:
            raise ConfigError(
                f"{args.file}: {section}.endpoint: {settings.endpoint} is not loopback; set "
                f"{section}.allow_remote = true to expose it (and use CURVE: docs/configuration.md)"
            )
        if settings.curve_clients is not None and settings.curve_secret_key is None:
            raise ConfigError(f"{args.file}: {section}.curve_clients needs {section}.curve_secret_key")
    try:
        load_markerset(cfg.model.markerset)
    except ConfigError as e:
        raise ConfigError(f"{args.file}: model.markerset: {e}") from e
    print(f"# {args.file}: valid; the effective configuration is:")
    print(config.dumps(cfg), end="")
    return 0


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mocapd", description="Live marker-based motion capture (mocapd).")
    p.add_argument("--version", action="version", version=f"mocapd {version('mocapd')}")
    p.add_argument(
        "--log-level",
        choices=typing.get_args(typing.get_type_hints(config.LogConfig)["level"]),
        help="the log level (default: the [log] level of the config file, else INFO)",
    )
    commands = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS:
        module.register(commands)
    check = commands.add_parser("check-config", help="validate a daemon config file and print it")
    check.add_argument("file")
    check.set_defaults(func=_check_config)
    return p


def log_level(args: argparse.Namespace) -> str:
    """The level of the log handler: ``--log-level`` if given, else the ``[log] level`` of the daemon's config file
    when the command reads one (``--config FILE``: run, replay, process; a node's file for node, whose parser sets
    ``config_type``), else that section's default."""
    if args.log_level is not None:
        return args.log_level
    path = getattr(args, "config", None)
    kind = getattr(args, "config_type", config.DaemonConfig)
    return config.load(kind, path).log.level if path else config.LogConfig().level


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        log.configure(log_level(args))
        return args.func(args)
    except MocapError as e:
        _log.debug("failed", exc_info=True)
        print(f"mocapd {args.command}: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
