"""Trials bundled with the simulator as package data (``sim/trials/``), so that ``--sim`` and the README's example
work from a bare install. ``walk1``: BMC overground walking, CC-BY-4.0 (``sim/trials/walk1-ATTRIBUTION.txt``)."""

from __future__ import annotations

import importlib.resources
from pathlib import Path

from mocapd.daemon.io.trials import Trial, read_trial


def bundled_trial(name: str) -> Path | None:
    """The path of the bundled trial ``name`` (``walk1``), or None."""
    path = importlib.resources.files("mocapd.sim") / "trials" / f"{name}.trc"
    return Path(str(path)) if path.is_file() else None


def open_trial(spec: str) -> Trial:
    """A trial by path (TRC or C3D), or by the name of a bundled trial."""
    path = Path(spec)
    if not path.exists() and (bundled := bundled_trial(spec)) is not None:
        path = bundled
    return read_trial(path)
