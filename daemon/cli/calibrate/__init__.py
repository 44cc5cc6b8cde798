"""``mocapd calibrate``: from control points or another tool's file (:mod:`.command`: ``dlt``, ``import``), intrinsics
from a ChArUco board (:mod:`.charuco`) and extrinsics from a wand (:mod:`.wand`). Each adds its subcommands to
``calibrate``; another method is one more module in :data:`METHODS`."""

from __future__ import annotations

import argparse

from . import charuco, command, wand

METHODS = (command.add, charuco.add, wand.add)
"""The functions that add each method's ``calibrate`` subcommands."""


def register(commands: argparse._SubParsersAction) -> None:
    """Add ``calibrate`` and its methods to the ``mocapd`` command line."""
    p = commands.add_parser(
        "calibrate",
        help="make or import a camera calibration file",
        description="Make a camera calibration file (docs/calibration.md) from control points, "
        "or import one made by another tool.",
    )
    methods = p.add_subparsers(dest="calibration", required=True, metavar="METHOD")
    for add in METHODS:
        add(methods)
