"""Device URLs → camera backends and trigger board port sources, as pyserial's ``serial_for_url`` does for ports
(DESIGN.md, "Conventions").

A URL's scheme names an entry point of the installed distributions (``pyproject.toml``): in the group
:data:`CAMERAS`, the module of a camera backend, which provides ``from_url(url)`` (and may provide ``discover()``,
for ``mocapd devices``); in the group :data:`TRIGGERS`, the function that makes a trigger board's port source from
the split URL (:mod:`.trigger.urls`). The simulator and the recorded-file reader declare their schemes there like any
other backend, so that nothing here names them, and another package can add a backend by declaring one. A backend is
imported only when its scheme is used, so that a machine without depthai or Aravis can still run the simulator.

``camera_for_url("aravis://Fake_1", camera_id="left")`` returns an unopened :class:`~.camera.Camera` whose frames
are named ``left``.
"""

from __future__ import annotations

from importlib.metadata import EntryPoint, entry_points
from urllib.parse import urlsplit

from mocapd.daemon.core.errors import DeviceError

from .camera import Camera

CAMERAS = "mocapd.cameras"
"""The entry-point group of the camera backends: scheme → module."""
TRIGGERS = "mocapd.triggers"
"""The entry-point group of the trigger board URLs: scheme → ``module:function`` making the port source."""


def registered(group: str) -> dict[str, EntryPoint]:
    """The schemes of ``group``, in the order of their names."""
    return {ep.name: ep for ep in sorted(entry_points(group=group), key=lambda ep: ep.name)}


def camera_for_url(url: str, *, camera_id: str | None = None) -> Camera:
    """An unopened camera for ``url`` whose frames carry ``camera_id`` (the configuration's name for it; None: the
    device's own). Raises DeviceError for an unknown scheme or a backend that cannot load."""
    scheme = urlsplit(url).scheme
    backends = registered(CAMERAS)
    if scheme not in backends:
        raise DeviceError(f"{url}: unknown camera scheme {scheme!r} (known: {', '.join(backends)})")
    try:
        module = backends[scheme].load()
    except ImportError as e:
        raise DeviceError(f"{url}: the {scheme} backend is not available: {e}") from e
    camera = module.from_url(url)
    if camera_id is not None:
        camera.configured_id = camera_id
    return camera
