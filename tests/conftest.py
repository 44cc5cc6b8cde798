"""Shared test helpers: where the real public data lives, and skipping cleanly when it does not."""

import logging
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


@pytest.fixture(autouse=True)
def _root_logger_restored():
    """A test that runs an entry point in this process (``cli.main``) points the root logger at the stderr pytest
    captured for that test: put the root logger back afterwards, so that later tests do not log into a closed
    stream."""
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)
