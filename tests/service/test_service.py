"""The systemd side: sd_notify messages on a real NOTIFY_SOCKET datagram socket, the unit file verified by
systemd-analyze, what its hardening takes away tried on the daemon (no writable executable memory, a private user
namespace), the sysusers file and the udev rules."""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import uuid

import pytest
from conftest import ROOT

from mocapd.daemon.core.config import DaemonConfig, NodeConfig, load
from mocapd.daemon.service.notify import Notifier, status_line

SYSTEMD = ROOT / "systemd"


@pytest.fixture
def notify_socket(tmp_path):
    """A datagram socket like systemd's, and its path."""
    path = str(tmp_path / "notify")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(5)
    yield sock, path
    sock.close()


def test_ready_status_watchdog_and_stopping_arrive(notify_socket):
    sock, path = notify_socket
    n = Notifier(socket_path=path, watchdog_usec=2_000_000)
    assert n.enabled and n.watchdog_interval_s == 2.0
    assert n.ready(status_line(rate_hz=199.96, dropped_sets=0, lost_cameras=0))
    assert sock.recv(4096) == b"READY=1\nSTATUS=200.0 Hz, 0 frame sets dropped\n"
    assert n.status(status_line(rate_hz=150.0, dropped_sets=3, lost_cameras=1))
    assert sock.recv(4096) == b"STATUS=150.0 Hz, 3 frame sets dropped, 1 camera lost\n"
    # The watchdog is pinged at most twice per interval, however often the loop calls alive().
    sent = [n.alive(now_s=t / 10) for t in range(0, 25)]  # 0.0 .. 2.4 s
    assert [t / 10 for t, ok in enumerate(sent) if ok] == [0.0, 1.0, 2.0]
    assert [sock.recv(4096) for _ in range(3)] == [b"WATCHDOG=1\n"] * 3
    assert n.stopping() and sock.recv(4096) == b"STOPPING=1\n"
    n.close()


def test_the_abstract_namespace_and_the_environment(monkeypatch):
    name = f"mocapd-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(5)
    with sock:
        monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
        monkeypatch.setenv("WATCHDOG_USEC", "4000000")
        monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
        n = Notifier()
        assert n.watchdog_interval_s == 4.0 and n.ready()
        assert sock.recv(4096) == b"READY=1\n"
        monkeypatch.setenv("WATCHDOG_PID", "1")  # the watchdog is another process's
        assert Notifier().watchdog_interval_s is None


def test_a_daemon_process_notifies_the_socket_it_was_given(notify_socket):
    sock, path = notify_socket
    code = (
        "from mocapd.daemon.service.notify import Notifier; import time; n = Notifier(); n.ready('up'); "
        "n.alive(now_s=time.monotonic())"
    )
    env = {**os.environ, "NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000"}
    env.pop("WATCHDOG_PID", None)
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=30)
    assert sock.recv(4096) == b"READY=1\nSTATUS=up\n" and sock.recv(4096) == b"WATCHDOG=1\n"


def test_without_notify_socket_nothing_is_sent(monkeypatch, tmp_path):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    n = Notifier()
    assert not n.enabled and not n.ready() and not n.alive(now_s=0.0) and not n.status("x")
    gone = Notifier(socket_path=str(tmp_path / "gone"))  # a socket that is not there: logged, not raised
    assert not gone.ready() and not gone.ready()


def unit_text() -> str:
    return (SYSTEMD / "mocapd.service").read_text()


def unit_settings(text: str) -> dict[str, list[str]]:
    """Every ``Key=value`` of a unit file or drop-in, by key, in order."""
    settings: dict[str, list[str]] = {}
    for line in text.splitlines():
        if "=" in line and not line.startswith("#"):
            key, value = line.split("=", 1)
            settings.setdefault(key, []).append(value)
    return settings


@pytest.mark.skipif(
    shutil.which("systemd-analyze") is None,
    reason="systemd-analyze is not installed (Debian package systemd; .ci/setup installs it)",
)
@pytest.mark.parametrize(
    ("name", "command"),
    [
        ("mocapd.service", "run --config /etc/mocapd/mocapd.toml"),
        ("mocapd-node.service", "node --config /etc/mocapd/node.toml"),
    ],
)
def test_the_unit_passes_systemd_analyze_verify(tmp_path, name, command):
    # verify checks that ExecStart exists: point it at this checkout's mocapd, everything else as shipped.
    mocapd = shutil.which("mocapd", path=os.path.dirname(sys.executable))
    assert mocapd, "mocapd is not installed in this environment"
    text = (SYSTEMD / name).read_text()
    assert f"/opt/mocapd/bin/mocapd {command}" in text
    unit = tmp_path / name
    unit.write_text(text.replace("/opt/mocapd/bin/mocapd", mocapd))
    result = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    complaints = [line for line in (result.stdout + result.stderr).splitlines() if "mocapd" in line]
    assert result.returncode == 0 and not complaints, result.stdout + result.stderr


def test_the_unit_is_a_hardened_notify_service_with_a_watchdog():
    settings = unit_settings(unit_text())
    expected = {
        "Type": "notify",
        "Restart": "on-failure",
        "User": "mocapd",
        "ProtectSystem": "strict",
        "NoNewPrivileges": "true",
        "ReadWritePaths": "/var/lib/mocapd",
        "StateDirectory": "mocapd",
        "DevicePolicy": "closed",
        "PrivateUsers": "true",
        "MemoryDenyWriteExecute": "true",
        "RuntimeDirectory": "mocapd",
        "RuntimeDirectoryMode": "0750",
    }
    for key, value in expected.items():
        assert settings.get(key) == [value], key
    assert float(settings["WatchdogSec"][0]) > 0
    example = load(DaemonConfig, SYSTEMD / "mocapd.toml")  # the real-time priority it may take
    assert int(settings["LimitRTPRIO"][0]) >= example.pipeline.realtime_priority > 0
    assert "RestrictRealtime" not in settings
    assert set(settings["SupplementaryGroups"][0].split()) == {"video", "dialout"}
    assert settings["DeviceAllow"] == [
        "char-video4linux rw",
        "char-ttyACM rw",
        "char-ttyUSB rw",
        "char-usb_device rw",
        "/dev/cpu_dma_latency w",
    ]  # cameras, trigger, libusb cameras, QoS
    assert example.pipeline.cpu_latency_us == 0
    from mocapd.daemon.wire import token_file

    assert token_file.default_path({"RUNTIME_DIRECTORY": "/run/mocapd"}) == token_file.SERVICE_PATH
    assert example.control.token_file in (None, str(token_file.SERVICE_PATH))
    sysusers = (SYSTEMD / "mocapd.sysusers").read_text()
    assert re.search(r"^u mocapd ", sysusers, re.M)
    assert {m.group(1) for m in re.finditer(r"^m mocapd (\w+)$", sysusers, re.M)} == {"video", "dialout"}


def _allowed(settings: list[str]) -> list:
    import ipaddress

    loopback = [ipaddress.ip_network("127.0.0.0/8"), ipaddress.ip_network("::1/128")]
    return [
        net
        for line in settings
        for a in line.split()
        for net in (loopback if a == "localhost" else [ipaddress.ip_network(a)])
    ]


def test_the_ip_allow_list_is_this_host_and_the_network_drop_in_holds_the_example_configs_hosts():
    """IPAddressDeny=any and IPAddressAllow=localhost: the sockets' endpoints of mocapd.toml are reachable with the
    unit alone, its GigE cameras (and their discovery broadcast) with systemd/mocapd-network.conf."""
    import ipaddress
    from urllib.parse import urlsplit

    unit = unit_settings(unit_text())
    drop_in = unit_settings((SYSTEMD / "mocapd-network.conf").read_text())
    assert unit["IPAddressDeny"] == ["any"] and unit["IPAddressAllow"] == ["localhost"]
    assert set(drop_in) == {"IPAddressAllow"} and "[Service]" in (SYSTEMD / "mocapd-network.conf").read_text()
    example = load(DaemonConfig, SYSTEMD / "mocapd.toml")
    sockets = [urlsplit(example.publish.endpoint).hostname, urlsplit(example.control.endpoint).hostname]
    cameras = [urlsplit(c.url).netloc for c in example.capture.cameras if c.url.startswith("aravis://")]
    assert cameras
    for host in sockets:
        assert any(ipaddress.ip_address(host) in net for net in _allowed(unit["IPAddressAllow"])), host
    for host in cameras + ["255.255.255.255"]:
        assert not any(ipaddress.ip_address(host) in net for net in _allowed(unit["IPAddressAllow"])), host
        assert any(
            ipaddress.ip_address(host) in net for net in _allowed(unit["IPAddressAllow"] + drop_in["IPAddressAllow"])
        ), host


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
@pytest.mark.parametrize("name", ["mocapd.service", "mocapd-node.service"])
def test_the_unit_exposure_is_at_most_1_4(name):
    result = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes", str(SYSTEMD / name)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    level = re.search(rf"Overall exposure level for {name}: ([0-9.]+)", result.stdout)
    assert level and float(level.group(1)) <= 1.4, result.stdout[-2000:]


def test_the_node_unit_reaches_its_example_configs_central_daemon_and_cameras_and_no_serial_port():
    """systemd/mocapd-node.service runs systemd/mocapd-node.toml's node (it loads), as the mocapd user with the
    cameras' devices and not the trigger board's, and lets through the central daemon's endpoint and the cameras'
    hosts (and their discovery broadcast), not a public address."""
    import ipaddress
    from urllib.parse import urlsplit

    unit = unit_settings((SYSTEMD / "mocapd-node.service").read_text())
    expected = {"Type": "exec", "Restart": "on-failure", "User": "mocapd", "DevicePolicy": "closed",
                "SupplementaryGroups": "video", "PrivateUsers": "true", "IPAddressDeny": "any"}  # fmt: skip
    for key, value in expected.items():
        assert unit.get(key) == [value], key
    assert unit["DeviceAllow"] == ["char-video4linux rw", "char-usb_device rw"]
    example = load(NodeConfig, SYSTEMD / "mocapd-node.toml")
    hosts = [urlsplit(example.central.endpoint).hostname, "255.255.255.255"]
    hosts += [urlsplit(c.url).netloc for c in example.capture.cameras if c.url.startswith("aravis://")]
    allowed = _allowed(a for a in unit["IPAddressAllow"][0].split() if a != "link-local")
    assert len(hosts) == 4 and example.central.curve_secret_key is not None
    for host in hosts:
        assert any(ipaddress.ip_address(host) in net for net in allowed), host
    assert not any(ipaddress.ip_address("8.8.8.8") in net for net in allowed)


MDWE = """# Runs the rest of the command line with no writable executable memory (the kernel's PR_SET_MDWE, which
# MemoryDenyWriteExecute= does with seccomp), for this process and every one it starts.
import ctypes
import os
import sys

if ctypes.CDLL(None, use_errno=True).prctl(65, 1, 0, 0, 0) != 0:       # PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN
    sys.exit(f"PR_SET_MDWE: {os.strerror(ctypes.get_errno())}")
os.execv(sys.executable, [sys.executable, *sys.argv[1:]])
"""
"""A launcher (python MDWE script args...)."""

LIBRARIES = """
import ctypes, mmap
import numpy as np, scipy.optimize, cv2, zmq, orjson
from mocapd.daemon.stages import _blobscan
try:
    mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
    raise SystemExit("a writable executable mapping was allowed: no MDWE")
except PermissionError:
    pass
np.linalg.svd(np.random.default_rng(3).random((120, 90)))
scipy.optimize.least_squares(lambda x: x - 2.0, np.zeros(4))
image = (np.random.default_rng(4).random((240, 320)) * 255).astype(np.uint8)
cv2.connectedComponentsWithStats(cv2.threshold(cv2.GaussianBlur(image, (5, 5), 0), 128, 255, cv2.THRESH_BINARY)[1])
with zmq.Context() as ctx, ctx.socket(zmq.PAIR) as a, ctx.socket(zmq.PAIR) as b:
    a.bind("inproc://mdwe"); b.connect("inproc://mdwe"); a.send(orjson.dumps({"x": 1})); assert b.recv() == b'{"x":1}'
assert ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_int)(lambda x: x + 1)(41) == 42      # a libffi closure
found = []
try:
    from gi.repository import GLib, GObject                   # PyGObject, as the Aravis driver's callbacks
    class Emitter(GObject.Object):
        __gsignals__ = {"frame": (GObject.SignalFlags.RUN_FIRST, None, (int,))}
    emitter = Emitter()
    emitter.connect("frame", lambda _, n: found.append(n))
    emitter.emit("frame", 7)
    assert found == [7]
except ImportError:
    pass
try:
    import depthai
    depthai.Device.getAllAvailableDevices()
except ImportError:
    pass
print("ok", "gi" if found else "without gi")
"""


def _mdwe_launcher(tmp_path) -> list[str]:
    launcher = tmp_path / "mdwe.py"
    launcher.write_text(MDWE)
    probe = subprocess.run([sys.executable, str(launcher), "-c", "pass"], capture_output=True, text=True, timeout=30)
    if probe.returncode != 0:
        pytest.skip(f"this kernel cannot refuse writable executable memory: {probe.stderr.strip()}")
    return [sys.executable, str(launcher)]


def test_the_daemons_libraries_need_no_writable_executable_memory(tmp_path):
    """MemoryDenyWriteExecute=true: NumPy, SciPy, OpenCV, the C extension, ZeroMQ, orjson, libffi closures (ctypes,
    PyGObject's signals) and depthai, used under the kernel's refusal of writable executable memory."""
    result = subprocess.run([*_mdwe_launcher(tmp_path), "-c", LIBRARIES], capture_output=True, text=True, timeout=120)
    import importlib.util

    expected = "ok gi" if importlib.util.find_spec("gi") else "ok without gi"
    assert result.returncode == 0 and result.stdout.splitlines()[-1] == expected, result.stdout + result.stderr


@pytest.mark.slow
def test_the_sim_daemon_runs_without_writable_executable_memory(tmp_path):
    """The whole daemon (its processing worker and the simulator's render workers too) streams poses and answers
    its control socket with writable executable memory refused."""
    import zmq
    from daemon_support import RATE_HZ, SMALL, DaemonProcess, collect

    launcher = _mdwe_launcher(tmp_path)
    daemon = DaemonProcess(tmp_path, scenario=SMALL)
    daemon.args = [*launcher, *daemon.args[1:]]
    ctx = zmq.Context()
    try:
        with daemon:
            got = collect(
                ctx, daemon.endpoints["publish"], until=lambda g: len(g[b"pose"]) >= 2 * RATE_HZ, timeout_s=90
            )
            status = daemon.request(ctx, "status")
            assert daemon.request(ctx, "shutdown").ok
            assert daemon.process.wait(30) == 0, daemon.log()
    finally:
        ctx.destroy(linger=0)
    assert status.ok and status.result["stages"]["processing"]["errors"] == 0
    assert all(p["segments"] for p in got[b"pose"]) and "Traceback" not in "".join(daemon.log_lines)


@pytest.mark.skipif(
    os.geteuid() != 0 or shutil.which("setpriv") is None or shutil.which("unshare") is None,
    reason="needs root, setpriv and unshare (util-linux) to make the service's user namespace",
)
def test_a_private_user_namespace_keeps_the_devices_of_the_supplementary_groups():
    """PrivateUsers=true: the daemon's user, in the groups of a device (video), in a user namespace that maps only
    its own user and group (as systemd makes it, after setting the groups), still opens the device's node (here a
    file of that group, mode 0660); without the group it does not."""
    import grp
    import pwd
    import tempfile
    from pathlib import Path

    nobody, nogroup = pwd.getpwnam("nobody").pw_uid, grp.getgrnam("nogroup").gr_gid
    device_group = grp.getgrnam("video").gr_gid
    folder = Path(tempfile.mkdtemp(prefix="mocapd-userns-"))  # pytest's own folder is root's alone
    folder.chmod(0o755)
    node = folder / "video-node"
    node.write_text("frame\n")
    os.chown(node, 0, device_group)
    node.chmod(0o660)

    def read(*groups: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [
                "setpriv",
                f"--reuid={nobody}",
                f"--regid={nogroup}",
                *groups,
                "unshare",
                "--user",
                f"--map-user={nobody}",
                f"--map-group={nogroup}",
                "cat",
                str(node),
            ],
            capture_output=True,
            text=True,
            timeout=30,
        )

    try:
        inside, without = read(f"--groups={device_group}"), read("--clear-groups")
    finally:
        shutil.rmtree(folder)
    assert inside.returncode == 0 and inside.stdout == "frame\n", inside.stderr
    assert without.returncode != 0 and "Permission denied" in without.stderr


RULE_ITEM = re.compile(r'(?P<key>[A-Z_]+)(\{(?P<attr>[^}]+)\})?(?P<op>==|!=|\+=|:=|=)"(?P<value>[^"]*)"')


def test_the_udev_rules_parse_and_name_the_trigger_board_and_the_cameras():
    rules = []
    for n, line in enumerate((SYSTEMD / "99-mocapd.rules").read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        items = line.split(", ")
        parsed = [RULE_ITEM.fullmatch(item) for item in items]
        assert all(parsed), f"line {n}: cannot parse {items[[p is None for p in parsed].index(True)]!r}"
        keys = {p["key"] for p in parsed}
        assert keys <= {
            "SUBSYSTEM",
            "KERNEL",
            "ATTR",
            "ATTRS",
            "ENV",
            "SYMLINK",
            "GROUP",
            "MODE",
            "IMPORT",
            "ACTION",
            "TAG",
        }, f"line {n}: {keys}"
        assert any(p["op"] in ("==", "!=") for p in parsed) and any(p["op"] in ("=", "+=", ":=") for p in parsed)
        rules.append({(p["key"], p["attr"]): (p["op"], p["value"]) for p in parsed})
    trigger = [r for r in rules if r.get(("SYMLINK", None)) == ("+=", "mocapd/trigger")]
    assert len(trigger) >= 2 and all(
        r[("ENV", "ID_MM_DEVICE_IGNORE")] == ("=", "1") and r[("GROUP", None)] == ("=", "dialout") for r in trigger
    )
    assert any(
        r.get(("SUBSYSTEM", None)) == ("==", "video4linux")
        and r[("SYMLINK", None)][1].startswith("mocapd/v4l2-$env{ID_SERIAL_SHORT}")
        for r in rules
    )
    cameras = [r for r in rules if r.get(("GROUP", None)) == ("=", "video")]
    assert len(cameras) >= 3 and all(r[("MODE", None)] == ("=", "0660") for r in cameras)
    assert {
        "KERNEL": ("==", "cpu_dma_latency"),
        "SUBSYSTEM": ("==", "misc"),
        "GROUP": ("=", "mocapd"),
        "MODE": ("=", "0660"),
    } in [{key: value for (key, _), value in r.items()} for r in rules]
