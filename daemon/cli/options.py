"""Options renamed across the ``mocapd`` commands: the new spelling, and the former one kept as a hidden alias.

The rule the names follow (README.md, "The two commands"): a rate is ``--rate-hz``, a length or a threshold names
its unit (``--square-mm``, ``--warn-px``), and an option that writes a file is named by the file's format
(``--c3d``, ``--trc``, ``--csv``); the calibrate commands, which always write a calibration file, name it ``--out``.
"""

from __future__ import annotations

import argparse
from typing import Any


def renamed(parser: argparse.ArgumentParser, new: str, old: str, *, required: bool = False, **kwargs: Any) -> None:
    """Add the option ``new`` (``kwargs`` as for ``add_argument``) and its former spelling ``old``, which sets the
    same value and is shown neither in ``--help`` nor in the usage. The two exclude each other; with ``required``,
    one of them must be given (the usage error names ``new`` alone)."""
    group = parser.add_mutually_exclusive_group(required=required)
    action = group.add_argument(new, **kwargs)
    hidden = {k: v for k, v in kwargs.items() if k not in ("help", "default")}
    group.add_argument(old, dest=action.dest, help=argparse.SUPPRESS, **hidden)
