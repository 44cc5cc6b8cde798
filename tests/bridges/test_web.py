"""``mocapd web``, the browser display: its server through aiohttp's test client against a real ``mocapd run --sim``
(every WebSocket message valid by the schemas, the pacing, a browser that never reads, the operator token), then
the page in Debian's chromium driven by Playwright, against the real ``mocapd web`` process (skipped without
/usr/bin/chromium; .ci/setup installs it). One daemon serves the whole module; the last test kills and restarts it."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import cv2
import numpy as np
import pytest
import zmq
from aiohttp import WSMsgType
from aiohttp.test_utils import TestClient, TestServer
from browser_support import CHROMIUM, launch
from daemon_support import SMALL, SYNC, DaemonProcess
from message_support import validate
from zmq_support import LOOPBACK_ANY

from mocapd.daemon.bridges.web.browsers import Waiting
from mocapd.daemon.bridges.web.pacing import Pacer
from mocapd.daemon.bridges.web.relay import TOPICS
from mocapd.daemon.bridges.web.server import BROWSERS, Settings, application
from mocapd.daemon.cli import main as mocapd_main
from mocapd.daemon.cli import web as web_cli
from mocapd.daemon.core import config
from mocapd.daemon.core.errors import ConfigError
from mocapd.daemon.rig import calfile

OPERATOR = "operator-token-of-the-tests"
RECORD = '[record]\ndirectory = "{}"\n'


def topic_of(message: dict) -> str:
    """The topic of a WebSocket message by the key only its topic has (docs/web.md, as the page tells them)."""
    for key, topic in (("markerset", "description"), ("joint_angles_deg", "pose"), ("labelled", "markers")):
        if key in message:
            return topic
    return "status" if "rate_hz" in message else "reply" if "ok" in message else "calibration"


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("web")
    (tmp / "sessions").mkdir()
    d = DaemonProcess(tmp, scenario=SMALL, extra=SYNC + RECORD.format(tmp / "sessions")).start()
    calfile.save(d.world().calibration(), tmp / "calibration.toml")
    yield d
    if d.process.poll() is None:
        d.stop()


def settings_of(d: DaemonProcess, **overrides) -> Settings:
    return Settings(
        publish=d.endpoints["publish"],
        control=d.endpoints["control"],
        daemon_token_files=(d.token_path,),
        **{"token": OPERATOR, **overrides},
    )


def serve(settings: Settings, body):
    """Run ``await body(client)`` against the application of ``settings`` on aiohttp's test server."""

    async def run():
        async with TestClient(TestServer(application(settings))) as client:
            return await body(client)

    return asyncio.run(run())


async def receive_for(ws, seconds: float) -> list[dict]:
    out, deadline = [], time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        try:
            message = await ws.receive(timeout=left)
        except asyncio.TimeoutError:
            break
        assert message.type == WSMsgType.TEXT, message
        out.append(json.loads(message.data))
    return out


# --- the server ---------------------------------------------------------------------------------------------------


def received(settings: Settings, seconds: float) -> list[dict]:
    """What a browser connected to the application of ``settings`` receives in ``seconds``."""

    async def body(client):
        ws = await client.ws_connect("/ws")
        got = await receive_for(ws, seconds)
        await ws.close()
        return got

    return serve(settings, body)


def test_every_websocket_message_is_the_protocols_and_valid(daemon):
    got = received(settings_of(daemon), 2.5)
    topics = [topic_of(m) for m in got]
    for message, topic in zip(got, topics):
        validate(topic, message)
    assert topics.index("description") < topics.index("pose"), "the names come before the frame sets"
    assert topics.count("description") == 1, "the daemon re-sends an unchanged description; the display does not"
    assert topics.count("status") >= 2
    poses = [m["frame"] for m in got if topic_of(m) == "pose"]
    markers = [m["frame"] for m in got if topic_of(m) == "markers"]
    # At 20 Hz, below the display's 60 Hz, the frame sets go out as they come (but one that the daemon dropped, or
    # that a processor taken away delayed until the next replaced it: latest wins), each pose with its markers. (Of
    # the frame sets between the first and the last received, not of the window's 50: a loaded machine's daemon
    # made 29 in it, once.)
    assert len(poses) >= 10 and poses == sorted(set(poses))
    assert len(poses) >= 0.8 * (poses[-1] - poses[0] + 1), poses
    assert set(poses) - {poses[-1]} <= set(markers)  # the last pose's markers may come after the window


def test_the_display_rate_takes_the_latest_frame_sets():
    pacer, period = Pacer(60.0), 5_000_000  # frame sets at 200 Hz, 5 ms apart
    taken = [f for f in range(2000) if pacer.take(f, f * period) | pacer.take(f, f * period + 1000)]
    assert len(taken) == pytest.approx(2000 * 60 / 200, abs=1)  # 60 a second on average, each at once
    assert max(b - a for a, b in zip(taken, taken[1:])) == 4  # 16.7 ms: at most 4 periods of 5 ms apart
    # After a pause the next frame set goes at once, and the one after it waits: no burst to catch up.
    assert pacer.take(10_000, 2000 * period + 10**9) and not pacer.take(10_001, 2001 * period + 10**9)
    with pytest.raises(ValueError):
        Pacer(0)


def test_a_slow_display_rate_still_pairs_each_pose_with_its_markers(daemon):
    got = received(settings_of(daemon, rate_hz=5.0), 2.0)
    poses = [m["frame"] for m in got if topic_of(m) == "pose"]
    markers = [m["frame"] for m in got if topic_of(m) == "markers"]
    # At most one frame set a period (200 ms) of the 2 s, and one at either end; the daemon's others (20 Hz) were not
    # sent. (Which ones were taken depends on when they arrived: test_the_display_rate_takes_the_latest_frame_sets.)
    assert 2 <= len(poses) <= 2.0 * 5 + 2 and poses == sorted(set(poses)), poses
    # Each pose with its markers, however late the client reads (but the last pose's markers may come after the
    # window; a frame set may have markers and no pose: the daemon publishes none while no segment is known).
    assert set(poses) - {poses[-1]} <= set(markers)


def test_a_frame_set_begun_is_sent_whole_though_a_newer_one_comes():
    w = Waiting()
    w.offer("description", "d")
    w.offer("pose", "pose 7", 7)
    assert w.take() == ["d", "pose 7"]  # sending; the browser reads slowly
    w.offer("markers", "markers 7", 7)
    w.offer("pose", "pose 8", 8)
    w.offer("markers", "markers 8", 8)
    w.offer("status", "s1")
    w.offer("pose", "pose 9", 9)  # frame set 8, not begun, is replaced; 7's markers are not
    w.offer("status", "s2")
    assert (len(w), w.replaced) == (3, 3)
    assert w.take() == ["markers 7", "pose 9", "s2"]
    w.offer("markers", "markers 9", 9)
    w.offer("markers", "markers 10", 10)  # 10 came without its pose (no segment known yet)
    assert w.take() == ["markers 9", "markers 10"] and w.take() == []


def test_a_browser_that_never_reads_holds_one_message_per_topic():
    """A WebSocket that is opened and never read (a raw socket: nothing reads its end) is offered 100 MB; the
    server keeps at most one message per topic for it, and a browser beside it still gets the latest."""
    text = json.dumps({"labelled": [], "pad": "x" * 20_000})
    offers = 5000

    async def body(client):
        browsers = client.server.app[BROWSERS]
        reader, writer = await asyncio.open_connection(client.host, client.port)
        writer.write(
            f"GET /ws HTTP/1.1\r\nHost: {client.host}:{client.port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n".encode()
        )
        assert (await reader.readuntil(b"\r\n\r\n")).startswith(b"HTTP/1.1 101")
        while not browsers.connected:
            await asyncio.sleep(0.01)
        (stalled,) = browsers.connected
        reading = await client.ws_connect("/ws")
        tracemalloc.start()
        before = tracemalloc.get_traced_memory()[0]
        browsers.deliver("description", "{}", {})
        for i in range(offers):
            browsers.deliver("markers", text.replace('"pad"', f'"n": {i}, "pad"'), {"frame": i})
            await asyncio.sleep(0)
        grown = tracemalloc.get_traced_memory()[0] - before
        tracemalloc.stop()
        last = -1
        while last < offers - 1:
            last = json.loads((await reading.receive(timeout=10)).data).get("n", -1)
        waiting, replaced = stalled.waiting, stalled.replaced
        writer.close()
        await reading.close()
        return grown, waiting, replaced

    grown, waiting, replaced = serve(Settings("tcp://127.0.0.1:1", "tcp://127.0.0.1:1", (Path("/nonexistent"),)), body)
    assert waiting <= len(TOPICS)
    assert replaced > offers * 0.9  # its socket's buffers took the first few, then it fell behind for good
    # What the server holds for each: its slots and its transport's buffer (aiohttp's 64 KiB high-water mark), and
    # the reading client's bounded buffer, not the 100 MB offered.
    assert grown < 2 * 2**20, grown


def control_requests(d: DaemonProcess) -> int:
    """The requests the daemon has answered so far (this one included)."""
    with zmq.Context() as ctx:
        return d.request(ctx, "status").result["stages"]["control"]["requests"]


def test_control_needs_the_operator_token(daemon):
    async def body(client):
        ws = await client.ws_connect("/ws")
        replies = []

        async def ask(request) -> dict:
            await ws.send_str(request if isinstance(request, str) else json.dumps(request))
            while True:
                message = json.loads((await ws.receive(timeout=30)).data)
                if topic_of(message) == "reply":
                    validate("reply", message)
                    replies.append(message)
                    return message

        s0 = control_requests(daemon)
        no_token = await ask({"cmd": "record-start", "args": {"name": "refused"}})
        wrong = await ask({"cmd": "record-start", "args": {"name": "refused"}, "token": "guess"})
        s1 = control_requests(daemon)
        shutdown = await ask({"cmd": "shutdown", "token": OPERATOR})
        garbled = await ask("{not json")
        too_large = await ask(json.dumps({"cmd": "record-start", "args": {"name": "x" * 100_000}}))
        unknown = await ask({"cmd": "dance"})
        started = await ask({"cmd": "record-start", "args": {"name": "with-token"}, "token": OPERATOR})
        stopped = await ask({"cmd": "record-stop", "token": OPERATOR})
        job = await ask({"cmd": "job", "args": {"id": 10**6}})
        static = (await ask({"cmd": "calibrate-subject", "args": {"frames": 5}, "token": OPERATOR}))["result"]["job"]
        while static["state"] == "running":
            await asyncio.sleep(0.1)
            static = (await ask({"cmd": "job", "args": {"id": static["id"]}}))["result"]["job"]
        await ws.close()
        return no_token, wrong, s0, s1, shutdown, garbled, too_large, unknown, started, stopped, job, static

    no_token, wrong, s0, s1, shutdown, garbled, too_large, unknown, started, stopped, job, static = serve(
        settings_of(daemon), body
    )
    assert no_token["error"]["code"] == wrong["error"]["code"] == "unauthorized"
    assert "operator token" in no_token["error"]["message"]
    assert s1 - s0 == 1, "only the status request after them reached the daemon"
    assert shutdown["error"]["code"] == "not-available" and "record-start" in shutdown["error"]["message"]
    assert garbled["error"]["code"] == "bad-json"
    assert too_large["error"]["code"] == "too-large"
    assert unknown["error"]["code"] == "unknown-command"
    assert started["ok"] and started["result"]["directory"].endswith("with-token")
    assert stopped["ok"] and stopped["result"]["state"]
    assert job["error"]["code"] == "failed"  # a read command needs no token; the daemon knows no such job
    validate("job", static)  # the daemon's job, followed to its end (done, unless the walking subject fails it)
    assert static["kind"] == "calibrate-subject" and static["args"]["frames"] == 5 and static["t_end_ns"], static


def test_a_live_wand_calibration_reaches_the_browser_as_it_runs(daemon):
    """The wand calibration started through the display: its reply, then its ``calibration`` messages to the end
    (the simulated subject is no wand: it fails, naming why, after its capture)."""

    async def body(client):
        ws = await client.ws_connect("/ws")
        await ws.send_str(json.dumps({"cmd": "calibrate-wand", "args": {"seconds": 0.5}, "token": OPERATOR}))
        reply, progress, deadline = None, [], time.monotonic() + 30
        while not (progress and progress[-1]["phase"] in ("done", "failed")) and time.monotonic() < deadline:
            message = json.loads((await ws.receive(timeout=30)).data)
            if topic_of(message) == "reply":
                reply = message
            elif topic_of(message) == "calibration":
                progress.append(message)
        await ws.close()
        return reply, progress

    reply, progress = serve(settings_of(daemon), body)
    validate("reply", reply)
    assert reply["ok"] and reply["result"]["job"]["kind"] == "calibrate-wand", reply
    for message in progress:
        validate("calibration", message)
        assert message["run"] == reply["result"]["run"]
    assert progress[0]["phase"] == "capturing" and progress[-1]["phase"] in ("done", "failed")
    assert progress[-1]["phase"] == "done" or progress[-1]["error"]


def test_a_display_without_a_token_is_view_only(daemon):
    async def body(client):
        ws = await client.ws_connect("/ws")
        await ws.send_str(json.dumps({"cmd": "record-start", "token": ""}))
        while topic_of(reply := json.loads((await ws.receive(timeout=30)).data)) != "reply":
            pass
        await ws.close()
        return reply

    assert serve(settings_of(daemon, token=None), body)["error"]["code"] == "unauthorized"


def test_a_page_of_another_site_may_not_open_the_websocket(daemon):
    async def body(client):
        other = await client.get("/ws", headers={"Origin": "http://elsewhere.example", "Upgrade": "websocket"})
        page = await client.get("/")
        cameras = await (await client.get("/cameras")).json()
        return other.status, page.status, cameras

    calibration = str(daemon.token_path.parent / "calibration.toml")
    status, page, cameras = serve(settings_of(daemon, calibration=calibration), body)
    assert (status, page) == (403, 200)
    world = daemon.world().calibration()
    assert [c["id"] for c in cameras["cameras"]] == list(world.ids)
    for c, truth in zip(cameras["cameras"], world.cameras):
        assert c["position_mm"] == pytest.approx(truth.center_mm, abs=0.05)


def test_the_web_section_and_the_command_line(tmp_path, capsys):
    with pytest.raises(ConfigError, match="web: bind: 0.0.0.0 is not loopback; set allow_remote"):
        config.loads(config.DaemonConfig, '[web]\nbind = "0.0.0.0"\n', source="mocapd.toml")
    assert config.loads(config.DaemonConfig, '[web]\nbind = "0.0.0.0"\nallow_remote = true\n', source="x").web.port
    assert mocapd_main.main(["web", "--bind", "192.168.1.20", "--port", "0"]) == 1
    assert "not loopback" in capsys.readouterr().err
    (tmp_path / "mocapd.toml").write_text("[web]\nport = 8091\nrate_hz = 30.0\n")
    file_only = web_cli.settings(mocapd_main.parser().parse_args(["web", "--config", str(tmp_path / "mocapd.toml")]))
    both = web_cli.settings(
        mocapd_main.parser().parse_args(["web", "--config", str(tmp_path / "mocapd.toml"), "--rate-hz", "10"])
    )
    assert (file_only[0].port, file_only[1].rate_hz, both[0].port, both[1].rate_hz) == (8091, 30.0, 8091, 10.0)
    assert mocapd_main.main(["web", "--port", "70000"]) == 1
    assert "web.port: expected an integer >= 0 and <= 65535, got 70000" in capsys.readouterr().err
    assert mocapd_main.main(["web", "--operator-token-file", str(tmp_path / "none")]) == 1
    assert f"cannot read the control token from {tmp_path / 'none'}" in capsys.readouterr().err


def test_every_key_of_the_web_section_reaches_mocapd_web(tmp_path):
    """The counterpart, for ``[web]``, of tests/test_config_reach.py (whose daemon reads none of it): each key set to
    another value than its default shows in what ``mocapd web`` serves with."""
    (tmp_path / "web.token").write_text("from-the-file\n")
    (tmp_path / "mocapd.toml").write_text(
        '[web]\nbind = "0.0.0.0"\nport = 8081\nrate_hz = 30.0\nallow_remote = true\n'
        f'token_file = "{tmp_path / "web.token"}"\ncalibration = "{tmp_path / "cal.toml"}"\n'
    )
    web_cfg, served = web_cli.settings(
        mocapd_main.parser().parse_args(["web", "--config", str(tmp_path / "mocapd.toml")])
    )
    seen = {
        "bind": web_cfg.bind == "0.0.0.0",
        "port": web_cfg.port == 8081,
        "rate_hz": served.rate_hz == 30.0,
        "allow_remote": web_cfg.allow_remote,  # else the bind address would have been refused
        "token_file": served.token == "from-the-file",
        "calibration": served.calibration == str(tmp_path / "cal.toml"),
    }
    assert set(seen) == {f.name for f in dataclasses.fields(config.WebConfig)} and all(seen.values()), seen


@pytest.mark.skipif(
    shutil.which("systemd-analyze") is None,
    reason="systemd-analyze is not installed (Debian package systemd; .ci/setup installs it)",
)
def test_the_web_unit_passes_systemd_analyze_verify(tmp_path):
    mocapd = shutil.which("mocapd", path=os.path.dirname(sys.executable))
    assert mocapd, "mocapd is not installed in this environment"
    text = (Path(__file__).resolve().parents[2] / "systemd" / "mocapd-web.service").read_text()
    assert "/opt/mocapd/bin/mocapd web --config /etc/mocapd/mocapd.toml" in text
    unit = tmp_path / "mocapd-web.service"
    unit.write_text(text.replace("/opt/mocapd/bin/mocapd", mocapd))
    result = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    complaints = [line for line in (result.stdout + result.stderr).splitlines() if "mocapd" in line]
    assert result.returncode == 0 and not complaints, result.stdout + result.stderr


# --- the page in a real browser -----------------------------------------------------------------------------------

needs_chromium = pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium (/usr/bin/chromium) is absent")


@pytest.fixture(scope="module")
def web(daemon):
    """``mocapd web`` for the daemon, on a port the system chooses; its view-only URL."""
    tmp = daemon.token_path.parent
    (tmp / "operator.token").write_text(OPERATOR + "\n")
    process = subprocess.Popen(
        [sys.executable, "-m", "mocapd.daemon.cli.main", "web", "--config", str(daemon.config_path), "--port", "0"]
        + ["--publish", daemon.endpoints["publish"], "--control", daemon.endpoints["control"]]
        + ["--operator-token-file", str(tmp / "operator.token"), "--calibration", str(tmp / "calibration.toml")],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    url = re.search(r"view at (\S+)", process.stdout.readline()).group(1)
    yield url
    process.terminate()
    process.wait(10)


@pytest.fixture(scope="module")
def browser():
    if not CHROMIUM.exists():
        pytest.skip("Debian's chromium (/usr/bin/chromium) is absent")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = launch(p)
        yield b
        b.close()


@pytest.fixture
def shots(tmp_path) -> Path:
    """Where the browser tests save their screenshots: ``$MOCAPD_WEB_SHOTS`` (docs/img for the README's), else a
    temporary folder."""
    return Path(os.environ.get("MOCAPD_WEB_SHOTS", tmp_path))


def open_page(browser, url: str, query: str = "", *, size=(800, 500)):
    page = browser.new_page(viewport={"width": size[0], "height": size[1]})
    errors = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url + query)
    page.wait_for_function("window.mocapdDisplay && mocapdDisplay.state.pose && mocapdDisplay.state.markers")
    return page, errors


def drawn_per_second(page, seconds: float = 2.0, counter: str = "mocapdDisplay.state.drawn") -> float:
    d0, t0 = page.evaluate(counter), time.monotonic()
    time.sleep(seconds)
    return (page.evaluate(counter) - d0) / (time.monotonic() - t0)


@needs_chromium
@pytest.mark.slow
def test_the_page_keeps_drawing_the_markers_and_charts_the_latest_pose(browser, web, shots):
    # The page draws once per animation frame the browser gives it, and goes on drawing (a script error would end
    # its loop) in each of three 1 s windows. How many frames a second it reaches against a blank page's is a
    # benchmark's (bench/bench_web.py, part 2), not a test's: it is the machine's, as much as the page's.
    page, errors = open_page(browser, web, size=(640, 400))
    assert all(drawn_per_second(page, 1.0) > 0 for _ in range(3))
    page.set_viewport_size({"width": 1280, "height": 800})
    page.wait_for_timeout(500)
    page.check("#freeze")
    page.wait_for_timeout(200)
    page.screenshot(path=str(shots / "web-3d.png"))
    points = page.evaluate(
        "mocapdDisplay.state.markers.labelled.filter((m) => m.xyz_mm).map((m) => mocapdDisplay.view.project(m.xyz_mm))"
    )
    canvas = page.locator("#scene")
    shot = canvas.screenshot()
    image = cv2.cvtColor(cv2.imdecode(np.frombuffer(shot, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    box = canvas.bounding_box()
    scale = image.shape[1] / box["width"]
    marker = (0xFF, 0xD0, 0x00)

    is_marker = np.all(np.abs(image.astype(int) - marker) <= 8, axis=2)  # (H, W)

    def near_marker_colour(x: float, y: float) -> bool:
        col, row = round(x * scale), round(y * scale)
        return bool(is_marker[max(0, row - 3) : row + 4, max(0, col - 3) : col + 4].any())

    inside = [(x, y) for x, y in points if 3 < x < box["width"] - 3 and 3 < y < box["height"] - 3]
    hits = sum(near_marker_colour(x, y) for x, y in inside)
    assert len(inside) >= 20 and hits >= 0.8 * len(inside), (hits, len(inside))  # some are hidden by others
    # Elsewhere, no marker colour: the pixels of that colour are all within the markers' drawn radius of a point.
    rows, cols = np.nonzero(is_marker)
    projected = np.array(points) * scale  # a marker just outside the canvas may show a few of its pixels
    distance = np.min(np.hypot(cols[:, None] - projected[:, 0], rows[:, None] - projected[:, 1]), axis=1)
    assert rows.size and np.all(distance < 20 * scale), np.max(distance)
    page.uncheck("#freeze")
    frame = page.evaluate("mocapdDisplay.state.pose.frame")  # received while frozen: not charted
    page.wait_for_function(f"mocapdDisplay.state.pose.frame > {frame}")
    last = page.evaluate(
        "mocapdDisplay.charts.draw(), [mocapdDisplay.charts.last('knee', 'right'), "
        "mocapdDisplay.state.pose.joint_angles_deg.r_knee[0]]"
    )
    assert last[0] == pytest.approx(last[1], abs=0.1)
    assert not errors, errors
    page.close()


@needs_chromium
@pytest.mark.slow
def test_the_feedback_bar_turns_green_inside_the_band_and_amber_outside(browser, web, shots):
    lo, hi = 20.0, 45.0  # the simulated walk's right knee flexes from about 0 to 55 degrees
    page, errors = open_page(browser, web, f"?joint=r_knee&angle=0&lo={lo:g}&hi={hi:g}&full=1", size=(800, 500))
    seen = []
    for _ in range(80):
        seen.append(page.evaluate("[mocapdDisplay.feedback.shown, mocapdDisplay.feedback.colour()]"))
        page.wait_for_timeout(40)
    green, amber = "rgb(47, 191, 79)", "rgb(240, 160, 32)"
    for value, colour in seen:
        assert colour == (green if lo <= value <= hi else amber), (value, colour)
    assert {green, amber} <= {colour for _, colour in seen}
    page.screenshot(path=str(shots / "web-feedback.png"))
    assert page.evaluate("location.search").count("lo=20") == 1  # the settings stay in the URL
    assert not errors, errors
    page.close()


@needs_chromium
@pytest.mark.slow
def test_the_record_button_makes_a_session_that_export_reads(browser, web, daemon, tmp_path):
    viewer, _ = open_page(browser, web)
    assert viewer.locator("#controls").is_hidden()
    refused = viewer.evaluate("mocapdDisplay.stream.request('record-start', {name: 'viewer'})")
    assert refused["error"]["code"] == "unauthorized"
    viewer.close()
    page, errors = open_page(browser, web, f"?token={OPERATOR}")
    page.fill("#record-name", "from-the-page")
    page.click("#record-start")
    page.wait_for_function("mocapdDisplay.controls.last?.cmd === 'record-start'")
    assert page.evaluate("mocapdDisplay.controls.last.reply.ok"), page.evaluate("mocapdDisplay.controls.last")
    page.wait_for_timeout(1500)
    page.click("#record-stop")
    page.wait_for_function("mocapdDisplay.controls.last?.cmd === 'record-stop'")
    assert page.evaluate("mocapdDisplay.controls.last.reply.ok")
    session = daemon.token_path.parent / "sessions" / "from-the-page"
    out = tmp_path / "poses.csv"
    subprocess.run(
        [sys.executable, "-m", "mocapd.daemon.cli.main", "export", str(session), "--csv", str(out)], check=True
    )
    rows = out.read_text().splitlines()
    assert len(rows) > 1 + 20  # 1.5 s at 20 Hz
    assert not errors, errors
    page.close()


@needs_chromium
@pytest.mark.slow
def test_the_banner_shows_when_the_daemon_goes_and_the_page_reconnects_when_it_returns(browser, web, daemon):
    page, errors = open_page(browser, web)
    page.evaluate("window.notReloaded = true")
    daemon.stop()
    page.wait_for_function("!document.getElementById('banner').hidden", timeout=10_000)
    assert "daemon" in page.inner_text("#banner")
    tmp = daemon.token_path.parent
    again = DaemonProcess(tmp, scenario=SMALL, extra=SYNC + RECORD.format(tmp / "sessions"))
    text = again.config_path.read_text()
    for name in ("publish", "control"):  # the same endpoints as before: the display's subscriber reconnects
        text = text.replace(
            f'[{name}]\nendpoint = "{LOOPBACK_ANY}"', f'[{name}]\nendpoint = "{daemon.endpoints[name]}"'
        )
    again.config_path.write_text(text)
    daemon.process = again.start().process
    frame = page.evaluate("mocapdDisplay.state.pose.frame")
    page.wait_for_function(f"mocapdDisplay.state.pose.frame < {frame}", timeout=30_000)  # the new run's frames
    page.wait_for_function("document.getElementById('banner').hidden", timeout=10_000)
    assert page.evaluate("window.notReloaded === true")
    assert not errors, errors
    page.close()
