"""What the ``calibrate`` commands read from their command line: CSV files of points, and positive numbers."""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

import numpy as np

from mocapd.daemon.core.errors import CalibrationError


def read_points(path: str | Path, columns: tuple[str, ...], *, missing_ok: bool) -> dict[str, np.ndarray]:
    """Point id → coordinates from a CSV file with the header ``id`` + ``columns``. Empty (or NaN) coordinates mean
    an unseen point when ``missing_ok``: the point is left out; otherwise they are an error."""
    path = Path(path)
    header = ("id",) + columns
    points: dict[str, np.ndarray] = {}
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = [
                (n, row)
                for n, row in enumerate(csv.reader(f), 1)
                if row and any(c.strip() for c in row) and not row[0].lstrip().startswith("#")
            ]
    except (OSError, UnicodeDecodeError) as e:
        raise CalibrationError(f"{path}: cannot read: {e}") from e
    if not rows or tuple(c.strip().lower() for c in rows[0][1]) != header:
        got = ",".join(rows[0][1]) if rows else "an empty file"
        raise CalibrationError(f"{path}: expected the header {','.join(header)}, got {got}")
    for n, row in rows[1:]:
        cells = [c.strip() for c in row]
        if len(cells) != len(header) or not cells[0]:
            raise CalibrationError(f"{path}: line {n}: expected {len(header)} values {','.join(header)}, got {row}")
        if cells[0] in points:
            raise CalibrationError(f"{path}: line {n}: point {cells[0]!r} is listed twice")
        try:
            values = np.array([float(c) if c else math.nan for c in cells[1:]])
        except ValueError as e:
            raise CalibrationError(f"{path}: line {n}: expected numbers for {','.join(columns)} ({e})") from e
        if not np.all(np.isfinite(values)):
            if missing_ok and np.all(np.isnan(values)):
                continue
            raise CalibrationError(f"{path}: line {n}: point {cells[0]!r} has missing or infinite coordinates")
        points[cells[0]] = values
    return points


def positive(text: str) -> float:
    """An argparse type: a number > 0."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value
