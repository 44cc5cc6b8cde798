"""Device URLs → camera backends, as pyserial's ``serial_for_url`` does for ports (DESIGN.md, "Conventions").

``camera_for_url("aravis://Fake_1", camera_id="left")`` returns an unopened :class:`~.camera.Camera` whose frames
are named ``left``. Backends are imported only when
their scheme is used, so that a machine without depthai or Aravis can still run the simulator. A backend module
provides a ``from_url(url)`` function.
"""

from __future__ import annotations

import importlib
from urllib.parse import urlsplit

from mocapd.daemon.errors import DeviceError

from .camera import Camera

CAMERA_BACKENDS: dict[str, str] = {
    "sim": "mocapd.sim.camera",
    "aravis": "mocapd.drivers.aravis",
    "oak": "mocapd.drivers.oak",
    "v4l2": "mocapd.drivers.v4l2",
    "file": "mocapd.drivers.file",
}
"""URL scheme → module with ``from_url``. Backends add themselves here as they are written."""


def camera_for_url(url: str, *, camera_id: str | None = None) -> Camera:
    """An unopened camera for ``url`` whose frames carry ``camera_id`` (the configuration's name for it; None: the
    device's own). Raises DeviceError for an unknown scheme or a backend that cannot load."""
    scheme = urlsplit(url).scheme
    if scheme not in CAMERA_BACKENDS:
        raise DeviceError(f"{url}: unknown camera scheme {scheme!r} (known: {', '.join(sorted(CAMERA_BACKENDS))})")
    try:
        module = importlib.import_module(CAMERA_BACKENDS[scheme])
    except ImportError as e:
        raise DeviceError(f"{url}: the {scheme} backend is not available: {e}") from e
    camera = module.from_url(url)
    if camera_id is not None:
        camera.configured_id = camera_id
    return camera
