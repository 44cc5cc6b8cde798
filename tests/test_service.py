"""The systemd side: sd_notify messages on a real NOTIFY_SOCKET datagram socket, the unit file verified by
systemd-analyze, the sysusers file and the udev rules."""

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
from mocapd.daemon.config import DaemonConfig, load
from mocapd.daemon.notify import Notifier, status_line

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
    sent = [n.alive(now_s=t / 10) for t in range(0, 25)]           # 0.0 .. 2.4 s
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
        monkeypatch.setenv("WATCHDOG_PID", "1")                      # the watchdog is another process's
        assert Notifier().watchdog_interval_s is None


def test_a_daemon_process_notifies_the_socket_it_was_given(notify_socket):
    sock, path = notify_socket
    code = "from mocapd.daemon.notify import Notifier; import time; n = Notifier(); n.ready('up'); " \
           "n.alive(now_s=time.monotonic())"
    env = {**os.environ, "NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000"}
    env.pop("WATCHDOG_PID", None)
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=30)
    assert sock.recv(4096) == b"READY=1\nSTATUS=up\n" and sock.recv(4096) == b"WATCHDOG=1\n"


def test_without_notify_socket_nothing_is_sent(monkeypatch, tmp_path):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    n = Notifier()
    assert not n.enabled and not n.ready() and not n.alive(now_s=0.0) and not n.status("x")
    gone = Notifier(socket_path=str(tmp_path / "gone"))             # a socket that is not there: logged, not raised
    assert not gone.ready() and not gone.ready()


def unit_text() -> str:
    return (SYSTEMD / "mocapd.service").read_text()


@pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                    reason="systemd-analyze is not installed (Debian package systemd; .ci/setup installs it)")
def test_the_unit_passes_systemd_analyze_verify(tmp_path):
    # verify checks that ExecStart exists: point it at this checkout's mocapd, everything else as shipped.
    mocapd = shutil.which("mocapd", path=os.path.dirname(sys.executable))
    assert mocapd, "mocapd is not installed in this environment"
    text = unit_text()
    assert "/opt/mocapd/bin/mocapd run" in text
    unit = tmp_path / "mocapd.service"
    unit.write_text(text.replace("/opt/mocapd/bin/mocapd", mocapd))
    result = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    complaints = [line for line in (result.stdout + result.stderr).splitlines() if "mocapd" in line]
    assert result.returncode == 0 and not complaints, result.stdout + result.stderr


def test_the_unit_is_a_hardened_notify_service_with_a_watchdog():
    settings: dict[str, list[str]] = {}
    for line in unit_text().splitlines():
        if "=" in line and not line.startswith("#"):
            key, value = line.split("=", 1)
            settings.setdefault(key, []).append(value)
    expected = {"Type": "notify", "Restart": "on-failure", "User": "mocapd", "ProtectSystem": "strict",
                "NoNewPrivileges": "true", "ReadWritePaths": "/var/lib/mocapd", "StateDirectory": "mocapd",
                "DevicePolicy": "closed"}
    for key, value in expected.items():
        assert settings.get(key) == [value], key
    assert float(settings["WatchdogSec"][0]) > 0
    example = load(DaemonConfig, SYSTEMD / "mocapd.toml")                  # the real-time priority it may take
    assert int(settings["LimitRTPRIO"][0]) >= example.pipeline.realtime_priority > 0
    assert "RestrictRealtime" not in settings
    assert set(settings["SupplementaryGroups"][0].split()) == {"video", "dialout"}
    assert {"char-video4linux rw", "char-ttyACM rw"} <= set(settings["DeviceAllow"])
    assert example.pipeline.cpu_latency_us == 0 and "/dev/cpu_dma_latency w" in settings["DeviceAllow"]
    sysusers = (SYSTEMD / "mocapd.sysusers").read_text()
    assert re.search(r"^u mocapd ", sysusers, re.M)
    assert {m.group(1) for m in re.finditer(r"^m mocapd (\w+)$", sysusers, re.M)} == {"video", "dialout"}


def test_the_ip_allow_list_holds_every_host_of_the_example_config():
    """IPAddressDeny=any: the sockets' endpoints and the GigE cameras' addresses of mocapd.toml must be allowed."""
    import ipaddress
    from urllib.parse import urlsplit

    settings = [line.split("=", 1)[1] for line in unit_text().splitlines() if line.startswith("IPAddress")]
    assert settings[0] == "any"
    allowed = [ipaddress.ip_network("127.0.0.0/8"), ipaddress.ip_network("::1/128")] + [
        ipaddress.ip_network(a) for a in settings[1].split() if a != "localhost"]
    example = load(DaemonConfig, SYSTEMD / "mocapd.toml")
    hosts = [urlsplit(example.publish.endpoint).hostname, urlsplit(example.control.endpoint).hostname] + [
        urlsplit(c.url).netloc for c in example.capture.cameras if c.url.startswith("aravis://")]
    assert len(hosts) > 2
    for host in hosts:
        assert any(ipaddress.ip_address(host) in net for net in allowed), host


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_the_unit_exposure_is_at_most_1_6():
    result = subprocess.run(["systemd-analyze", "security", "--offline=yes", str(SYSTEMD / "mocapd.service")],
                            capture_output=True, text=True, timeout=60)
    level = re.search(r"Overall exposure level for mocapd.service: ([0-9.]+)", result.stdout)
    assert level and float(level.group(1)) <= 1.6, result.stdout[-2000:]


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
        assert keys <= {"SUBSYSTEM", "KERNEL", "ATTR", "ATTRS", "ENV", "SYMLINK", "GROUP", "MODE", "IMPORT",
                        "ACTION", "TAG"}, f"line {n}: {keys}"
        assert any(p["op"] in ("==", "!=") for p in parsed) and any(p["op"] in ("=", "+=", ":=") for p in parsed)
        rules.append({(p["key"], p["attr"]): (p["op"], p["value"]) for p in parsed})
    trigger = [r for r in rules if r.get(("SYMLINK", None)) == ("+=", "mocapd/trigger")]
    assert len(trigger) >= 2 and all(r[("ENV", "ID_MM_DEVICE_IGNORE")] == ("=", "1") and
                                     r[("GROUP", None)] == ("=", "dialout") for r in trigger)
    assert any(r.get(("SUBSYSTEM", None)) == ("==", "video4linux") and
               r[("SYMLINK", None)][1].startswith("mocapd/v4l2-$env{ID_SERIAL_SHORT}") for r in rules)
    cameras = [r for r in rules if r.get(("GROUP", None)) == ("=", "video")]
    assert len(cameras) >= 3 and all(r[("MODE", None)] == ("=", "0660") for r in cameras)
    assert {"KERNEL": ("==", "cpu_dma_latency"), "SUBSYSTEM": ("==", "misc"), "GROUP": ("=", "mocapd"),
            "MODE": ("=", "0660")} in [{key: value for (key, _), value in r.items()} for r in rules]
