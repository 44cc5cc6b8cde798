"""Shared test helpers: where the real public data lives, and skipping cleanly when it does not."""

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"
TEST_DATA = Path(__file__).resolve().parent / "data"


def shared_file(relative: str) -> Path:
    """A file of ``shared/data`` (see its SOURCES.md); the test is skipped when the folder is absent."""
    path = SHARED_DATA / relative
    if not path.exists():
        pytest.skip(f"shared data not present: {path}")
    return path
