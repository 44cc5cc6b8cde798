"""The ``sim://`` camera scheme (the ``mocapd.cameras`` entry point ``sim``, ``drivers/registry.py``): ``sim://camN``
is camera N of the installed world (:func:`mocapd.sim.world.install`; the default world when none is), a
:class:`~mocapd.sim.device.SimCamera`."""

from __future__ import annotations

from urllib.parse import urlsplit

from mocapd.daemon.core.errors import DeviceError

from .device import SimCamera
from .world import default_world


def from_url(url: str) -> SimCamera:
    """``sim://camN``: camera N of the installed world; DeviceError when its rig has no camera of that id."""
    parts = urlsplit(url)
    world = default_world()
    name = parts.netloc or parts.path.lstrip("/")
    try:
        return world.camera(name)
    except ValueError:
        raise DeviceError(
            f"{url}: no camera {name!r} in the simulated rig ({', '.join(c.id for c in world.cameras)})"
        ) from None
