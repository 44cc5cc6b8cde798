"""mocapd devices: the cameras (per backend) and trigger boards that are present, with their URLs, and, for a
backend that cannot look, why (a library that is not installed, an error while looking).

Each camera backend of mocapd.drivers.registry that has a discover() function is asked in turn (Aravis's GigE
Vision discovery takes about a second; depthai looks for DEPTHAI_SEARCH_TIMEOUT ms). Trigger boards are the serial
ports whose USB vendor is one of the Arduino boards' (Arduino, and the CH340, FTDI and CP210x USB-serial chips of
the clones): the trigger driver has no discovery of its own yet. The cameras of camera nodes (docs/nodes.md) are
what the running central daemon says its nodes report (its ``status``, asked on its control socket): each as its
``node://NODE/CAMID`` URL, whether its node is connected and the camera delivering.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from pathlib import Path

from serial.tools import list_ports

from mocapd.daemon.client import Control, MocapError
from mocapd.daemon.core import config
from mocapd.drivers import registry
from mocapd.drivers.backend import Found

log = logging.getLogger(__name__)

KINDS = {
    "aravis": "GenICam cameras (GigE Vision, USB3 Vision), through Aravis",
    "oak": "Luxonis OAK cameras, through depthai",
    "v4l2": "V4L2 cameras (UVC webcams, USB cameras), through linuxpy",
}
INSTALL = {
    "aravis": "pip install 'mocapd[aravis]' and Debian's gir1.2-aravis-0.8",
    "oak": "pip install 'mocapd[oak]'",
    "v4l2": "pip install 'mocapd[v4l2]'",
}
ARDUINO_USB_VENDORS = {0x2341: "Arduino", 0x2A03: "Arduino", 0x1A86: "CH340", 0x0403: "FTDI", 0x10C4: "CP210x"}


@dataclasses.dataclass(frozen=True)
class Section:
    """One backend's answer: what it found, or why it could not look."""

    name: str
    kind: str
    found: tuple[Found, ...] = ()
    unavailable: str = ""


def camera_sections() -> list[Section]:
    """One section per camera backend with a ``discover()``, in the registry's order."""
    sections = []
    for scheme, backend in registry.registered(registry.CAMERAS).items():
        kind = KINDS.get(scheme, backend.value)
        try:
            module = backend.load()
        except ImportError as e:
            hint = f" ({INSTALL[scheme]})" if scheme in INSTALL else ""
            sections.append(Section(scheme, kind, unavailable=f"missing library: {e}{hint}"))
            continue
        if not hasattr(module, "discover"):
            continue  # the simulator: nothing to look for
        try:
            sections.append(Section(scheme, kind, tuple(module.discover())))
        except Exception as e:  # noqa: BLE001 -- any library's failure to look is reported, not raised
            log.debug("%s discovery failed", scheme, exc_info=True)
            sections.append(Section(scheme, kind, unavailable=f"discovery failed: {type(e).__name__}: {e}"))
    return sections


def _stable_path(device: str) -> str:
    """The ``/dev/serial/by-id`` link to ``device``, which survives re-plugging, or ``device`` itself."""
    by_id = Path("/dev/serial/by-id")
    links = sorted(p for p in by_id.iterdir() if p.resolve() == Path(device).resolve()) if by_id.is_dir() else []
    return str(links[0]) if links else device


def trigger_section() -> Section:
    """Serial ports that look like the trigger board (an Arduino Uno or Nano, or a clone)."""
    found = []
    for port in sorted(list_ports.comports(), key=lambda p: p.device):
        chip = ARDUINO_USB_VENDORS.get(port.vid)
        if chip is None:
            continue
        details = ", ".join(
            x for x in (port.manufacturer, port.product, port.serial_number and f"serial {port.serial_number}") if x
        )
        found.append(
            Found(
                f"serial://{_stable_path(port.device)}",
                f"{chip} USB serial {port.vid:04x}:{port.pid:04x} on {port.device}"
                + (f" ({details})" if details else ""),
            )
        )
    return Section("serial", "trigger boards (ATmega328P: Arduino Uno, Nano)", tuple(found))


NODE_KIND = "camera nodes' cameras, as the running central daemon reports them"


def node_section(status: dict) -> Section:
    """The cameras of the camera nodes a central daemon's ``status`` (its result, docs/protocol.md) reports."""
    found = []
    for name, node in status["nodes"].items():
        for node_id, camera_id in node["cameras"].items():
            camera = status["cameras"].get(camera_id, {})
            frames = status["stages"].get(f"capture.{camera_id}", {}).get("frames")
            state = "delivering" if camera.get("connected") else "not delivering"
            found.append(
                Found(
                    f"node://{name}/{node_id}",
                    f"camera {camera_id} of the central daemon, node {name} "
                    f"{'connected' if node['connected'] else 'not connected'}, {state}"
                    + (f", {frames} frames" if frames is not None else ""),
                )
            )
    return Section("node", NODE_KIND, tuple(found))


def daemon_node_section(endpoint: str, *, timeout_s: float) -> Section:
    """:func:`node_section` of the daemon whose control socket is ``endpoint``; unavailable when none answers
    within ``timeout_s`` or it answers otherwise."""
    try:
        with Control(endpoint, timeout_s=timeout_s) as control:
            return node_section(control.call("status"))
    except MocapError as e:
        return Section("node", NODE_KIND, unavailable=f"no status from the daemon at {endpoint}: {e}")


def report(sections: list[Section]) -> str:
    """The listing for a person: one block per section, one line per device with its URL."""
    lines = []
    for s in sections:
        if s.unavailable:
            lines.append(f"{s.name}: {s.kind}: unavailable: {s.unavailable}")
        elif not s.found:
            lines.append(f"{s.name}: {s.kind}: no device found")
        else:
            lines.append(f"{s.name}: {s.kind}:")
            width = max(len(f.url) for f in s.found)
            lines += [f"  {f.url:{width}s}  {f.description}" for f in s.found]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    cfg = config.load(config.DaemonConfig, args.config) if args.config else config.DaemonConfig()
    nodes = daemon_node_section(args.control or cfg.control.endpoint, timeout_s=args.timeout_s)
    print(report(camera_sections() + [trigger_section(), nodes]))
    return 0


def register(commands: argparse._SubParsersAction) -> None:
    p = commands.add_parser(
        "devices",
        help="list the cameras and trigger boards present, and the camera nodes' cameras, with their URLs",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--config", help="the central daemon's config file, for its control endpoint")
    p.add_argument(
        "--control", help=f"the central daemon's control endpoint (default {config.DaemonConfig().control.endpoint})"
    )
    p.add_argument("--timeout-s", type=float, default=1.0, help="how long to wait for its status (s, default 1)")
    p.set_defaults(func=run)
