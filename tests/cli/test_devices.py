"""``mocapd devices``: the real backends' discovery (Aravis's in-process fake camera is enabled, so that there is a
camera to find), a backend whose library is missing, one whose discovery fails, and serial ports.

The serial ports come from pyserial's ``comports()``, replaced here by pyserial's own ``ListPortInfo`` records:
this machine has no USB serial device."""

from __future__ import annotations

import argparse
import json
import os
import sys
from importlib.metadata import EntryPoint

os.environ.setdefault("DEPTHAI_SEARCH_TIMEOUT", "500")  # ms: a missing OAK fails fast (depthai reads it once)

import pytest  # noqa: E402
from message_support import stats, status, validate  # noqa: E402
from serial.tools import list_ports  # noqa: E402
from serial.tools.list_ports_common import ListPortInfo  # noqa: E402

from mocapd.daemon.cli import devices  # noqa: E402
from mocapd.daemon.wire import messages  # noqa: E402


@pytest.fixture(scope="module")
def sections():
    """The camera backends' answers, once (GigE Vision discovery takes a second)."""
    from mocapd.drivers import aravis

    aravis.Aravis.enable_interface("Fake")
    return {s.name: s for s in devices.camera_sections()}


def test_each_real_backend_answers_and_the_fake_camera_is_found(sections):
    assert set(sections) == {"aravis", "oak", "v4l2"}  # sim:// has nothing to discover
    assert all(not s.unavailable for s in sections.values()), sections
    fake = next(f for f in sections["aravis"].found if f.url == "aravis://Fake_1")
    assert fake.description.startswith("Aravis Fake, serial 1")


def test_the_listing_names_urls_and_says_where_nothing_was_found(sections):
    text = devices.report(list(sections.values()))
    assert "aravis: GenICam cameras (GigE Vision, USB3 Vision), through Aravis:\n  aravis://Fake_1 " in text
    if not sections["oak"].found:
        assert "oak: Luxonis OAK cameras, through depthai: no device found" in text


def backend(scheme: str, module: str) -> EntryPoint:
    """A camera backend's entry point, as the registry lists them."""
    return EntryPoint(scheme, module, devices.registry.CAMERAS)


def test_a_backend_without_its_library_is_unavailable_and_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "depthai", None)  # as if depthai were not installed
    monkeypatch.delitem(sys.modules, "mocapd.drivers.oak", raising=False)
    monkeypatch.setattr(devices.registry, "registered", lambda group: {"oak": backend("oak", "mocapd.drivers.oak")})
    (section,) = devices.camera_sections()
    assert section.unavailable.startswith("missing library: import of depthai halted")
    assert devices.report([section]).endswith("(pip install 'mocapd[oak]')")


def test_a_discovery_that_fails_is_reported_not_raised(monkeypatch, tmp_path):
    from mocapd.drivers import v4l2

    def broken(root="/dev"):
        raise PermissionError(13, "Permission denied", "/dev/video0")

    monkeypatch.setattr(v4l2, "discover", broken)
    monkeypatch.setattr(devices.registry, "registered", lambda group: {"v4l2": backend("v4l2", "mocapd.drivers.v4l2")})
    (section,) = devices.camera_sections()
    assert section.unavailable == "discovery failed: PermissionError: [Errno 13] Permission denied: '/dev/video0'"


def port(device: str, vid: int | None, pid: int | None, **fields) -> ListPortInfo:
    info = ListPortInfo(device)
    info.vid, info.pid = vid, pid
    for name, value in fields.items():
        setattr(info, name, value)
    return info


def test_arduino_like_serial_ports_are_listed_as_trigger_boards(monkeypatch):
    monkeypatch.setattr(
        list_ports,
        "comports",
        lambda: [
            port("/dev/ttyUSB0", 0x1A86, 0x7523, product="USB Serial"),
            port("/dev/ttyACM0", 0x2341, 0x0043, manufacturer="Arduino (www.arduino.cc)", serial_number="8573"),
            port("/dev/ttyS0", None, None),
            port("/dev/ttyUSB1", 0x067B, 0x2303),
        ],
    )  # a Prolific cable: not a board
    section = devices.trigger_section()
    assert [f.url for f in section.found] == ["serial:///dev/ttyACM0", "serial:///dev/ttyUSB0"]
    assert section.found[0].description == (
        "Arduino USB serial 2341:0043 on /dev/ttyACM0 (Arduino (www.arduino.cc), serial 8573)"
    )
    assert section.found[1].description == "CH340 USB serial 1a86:7523 on /dev/ttyUSB0 (USB Serial)"


def test_the_command_registers_and_prints_the_listing(monkeypatch, capsys, sections, tmp_path):
    monkeypatch.setattr(devices, "camera_sections", lambda: list(sections.values()))
    monkeypatch.setattr(list_ports, "comports", lambda: [])
    parser = argparse.ArgumentParser(prog="mocapd")
    devices.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["devices", "--control", f"ipc://{tmp_path}/control", "--timeout-s", "0.2"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "  aravis://Fake_1 " in out
    assert "\nserial: trigger boards (ATmega328P: Arduino Uno, Nano): no device found\n" in out
    assert out.rstrip().endswith(
        f"node: {devices.NODE_KIND}: unavailable: no status from the daemon at ipc://{tmp_path}/control: no reply "
        f"from ipc://{tmp_path}/control within 0.2 s (is mocapd running?)"
    )


def _report(name: str, cameras: dict[str, str], *, connected: bool) -> messages.NodeReport:
    return messages.NodeReport(
        connected, cameras, 37e3, 0.4e3, 100.0, 40, 650.0, 4100.0, 3, 64, 1000, 2, 0, 998, 0, 1, 0
    )  # fmt: skip


def test_the_nodes_cameras_are_listed_by_their_node_urls_as_the_central_daemon_reports_them():
    """Node ``gait-a`` connected, its ``east0`` the daemon's ``left`` (delivering) and ``east1`` its ``right`` (lost);
    node ``b`` not connected, its ``c0`` the daemon's ``far``; the daemon's own ``cam0`` is no node's."""
    cameras = {cid: stats()["cam0"] for cid in ("left", "right", "far", "cam0")}
    nodes = {"gait-a": _report("gait-a", {"east0": "left", "east1": "right"}, connected=True),
             "b": _report("b", {"c0": "far"}, connected=False)}  # fmt: skip
    body = messages.status_body(
        status(cameras=cameras, lost=frozenset({"right", "far"}), nodes=nodes,
               stages={"capture.left": {"dropped": 0, "frames": 998}}),
        t_publish_ns=1,
    )  # fmt: skip
    validate("status", {"schema_version": messages.SCHEMA_VERSION, **json.loads(json.dumps(body))})
    section = devices.node_section(body)
    assert [(f.url, f.description) for f in section.found] == [
        ("node://gait-a/east0", "camera left of the central daemon, node gait-a connected, delivering, 998 frames"),
        ("node://gait-a/east1", "camera right of the central daemon, node gait-a connected, not delivering"),
        ("node://b/c0", "camera far of the central daemon, node b not connected, not delivering"),
    ]
