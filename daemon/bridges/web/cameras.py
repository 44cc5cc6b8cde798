"""The cameras the 3-D view draws, from a calibration file: ``GET /cameras`` (docs/web.md)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from mocapd.daemon.core.errors import MocapError
from mocapd.daemon.rig import calfile

log = logging.getLogger(__name__)


def cameras_json(path: str | Path | None) -> dict[str, Any]:
    """``{"source": path, "cameras": [{"id", "position_mm" [x, y, z], "direction" [x, y, z], "up" [x, y, z]}],
    "error": None}`` for the calibration file ``path``: each camera's centre of projection in the GCS (mm), its
    optical axis and the image's up (unit vectors in the GCS). No cameras when ``path`` is None, and the error
    naming the file when it cannot be read (logged; the display goes on without cameras)."""
    if path is None:
        return {"source": None, "cameras": [], "error": None}
    try:
        calibration = calfile.load(path)
    except (MocapError, OSError) as e:
        log.warning("the 3-D view shows no cameras: %s", e)
        return {"source": str(path), "cameras": [], "error": str(e)}
    return {
        "source": str(path),
        "cameras": [
            {
                "id": c.id,
                "position_mm": [round(float(v), 1) for v in c.center_mm],
                "direction": [round(float(v), 4) for v in c.R[2]],
                "up": [round(-float(v), 4) for v in c.R[1]],
            }
            for c in calibration.cameras
        ],
        "error": None,
    }
