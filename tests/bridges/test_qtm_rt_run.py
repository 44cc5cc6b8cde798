"""The QTM RT server beside a daemon that comes and goes: run on its own, it follows the daemon through a restart
with the protocol's events while a client streams; started by ``mocapd run`` from its config, it stops with it."""

from __future__ import annotations

import asyncio
import re
import time

import pytest
import qtm_rt
from bridge_support import BridgeProcess
from daemon_support import SMALL, SYNC, DaemonProcess

READY = r"qtm-rt bound to (\S+):(\d+)"


def _bound_port(daemon: DaemonProcess, timeout_s: float = 30.0) -> int:
    """The port of the QTM RT server the daemon started, from its log (the bridge logs to the daemon's stderr)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for line in daemon.log_lines:
            if m := re.search(READY, line):
                return int(m.group(2))
        time.sleep(0.1)
    raise TimeoutError("the daemon started no QTM RT server:\n" + daemon.log())


async def _one_frame(port: int):
    connection = await qtm_rt.connect("127.0.0.1", port=port)
    assert connection is not None
    for _ in range(50):
        try:
            return await connection.get_current_frame(["6d"])
        except qtm_rt.QRTCommandException:  # no frame yet
            await asyncio.sleep(0.2)
    raise AssertionError("no frame")


async def _through_a_restart(port: int, restart) -> tuple[list, list]:
    events, frames = [], []
    connection = await qtm_rt.connect("127.0.0.1", port=port, on_event=events.append)
    await connection.stream_frames(components=["3d"], on_packet=lambda p: frames.append(p.framenumber))
    await asyncio.get_running_loop().run_in_executor(None, restart)
    await connection.await_event(qtm_rt.QRTEvent.EventConnected, timeout=60)
    await asyncio.sleep(1.0)
    connection.disconnect()
    return events, frames


@pytest.mark.slow
def test_a_restart_of_the_daemon_is_connection_closed_then_connected_and_mocapd_run_starts_its_own_server(tmp_path):
    """A server on its own follows the daemon through a restart while a client streams; the daemon that comes
    back starts a server of its own from its config ([qtm_rt] enabled), which it stops when it stops."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    first = DaemonProcess(tmp_path / "a", scenario=SMALL, extra=SYNC).start()
    second = DaemonProcess(tmp_path / "b", scenario=SMALL, extra=SYNC + "[qtm_rt]\nenabled = true\nport = 0\n")
    try:
        endpoint = first.endpoints["publish"]
        text = second.config_path.read_text()
        second.config_path.write_text(text.replace("tcp://127.0.0.1:*", endpoint, 1))  # the same publish endpoint
        with BridgeProcess("qtm-rt", first, "--port", "0", ready=READY) as bridge:
            bridge.wait_for("event CONNECTED")  # the description came, then a frame

            def restart():
                assert first.stop() == 0
                bridge.wait_for("no frame from the daemon", timeout_s=10)
                second.start()

            events, frames = asyncio.run(_through_a_restart(int(bridge.ready.group(2)), restart))
        port = _bound_port(second)
        frame = asyncio.run(_one_frame(port))
        assert frame.get_6d()[0].body_count > 0
        assert second.stop() == 0, second.log()
        with pytest.raises(OSError):
            asyncio.run(asyncio.open_connection("127.0.0.1", port))
    finally:
        first.__exit__()
        second.__exit__()
    E = qtm_rt.QRTEvent
    assert events[:2] == [E.EventConnectionClosed, E.EventConnected], events
    drop = next(i for i in range(1, len(frames)) if frames[i] < frames[i - 1])
    assert frames[:drop] == list(range(frames[0], frames[0] + drop))  # the first daemon's, without a gap
    assert len(frames) - drop >= 10  # and the second's, from its start
