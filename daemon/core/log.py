"""Logging set-up for the entry points only; every other module just calls ``logging.getLogger(__name__)``."""

import logging
import os
import sys


def configure(level: str = "INFO") -> None:
    """Send log records to stderr. Under systemd (``JOURNAL_STREAM`` set) the journal adds its own timestamps, so
    the records carry none; on a terminal they do."""
    under_journald = "JOURNAL_STREAM" in os.environ
    fmt = "%(levelname)s %(name)s: %(message)s" if under_journald else "%(asctime)s %(levelname)s %(name)s: %(message)s"
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(fmt))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
