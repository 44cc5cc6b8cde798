"""The control server over a real loopback REQ/REP pair: the commands, every kind of bad request answered with its
error code, and a fuzz test after which the server still answers."""

from __future__ import annotations

import json
import threading

import pytest
import zmq
from hypothesis import HealthCheck, given, settings, strategies as st

from message_support import MARKERSET, FakeDaemon, validate
from mocapd.daemon import messages
from mocapd.daemon.config import ControlConfig
from mocapd.daemon.control import COMMANDS, CommandError, ControlServer, attach
from zmq_support import LOOPBACK_ANY


@pytest.fixture(scope="module")
def served():
    """A control server answering in its own thread, with the fake daemon attached; and a REQ socket connected to
    it."""
    ctx = zmq.Context()
    server = ControlServer(ControlConfig(endpoint=LOOPBACK_ANY, max_request_bytes=1024), context=ctx)
    daemon = FakeDaemon()
    attach(server, daemon)
    stop = threading.Event()
    thread = threading.Thread(target=server.serve, args=(stop,), kwargs={"poll_timeout_s": 0.05}, daemon=True)
    thread.start()
    client = ctx.socket(zmq.REQ)
    client.setsockopt(zmq.LINGER, 0)
    client.connect(server.endpoint)
    yield server, daemon, client
    stop.set()
    thread.join(timeout=2)
    client.close()
    server.close()
    ctx.term()


def ask(client: zmq.Socket, *frames: bytes) -> messages.Reply:
    client.send_multipart(list(frames))
    assert client.poll(2000), "no reply"
    body = client.recv()
    validate("reply", json.loads(body))
    return messages.parse_reply(body)


def test_status_description_and_shutdown(served):
    server, daemon, client = served
    reply = ask(client, messages.request("status"))
    assert reply.ok
    validate("status", {"schema_version": messages.SCHEMA_VERSION, **reply.result})
    assert reply.result["cameras"]["cam2"]["connected"] is False
    reply = ask(client, messages.request("description"))
    validate("description", {"schema_version": messages.SCHEMA_VERSION, **reply.result})
    assert reply.result["markers"] == list(MARKERSET.names)
    assert ask(client, messages.request("shutdown")).result == {"stopping": True} and daemon.stopping.is_set()


def test_the_other_commands_reach_the_daemon_with_their_arguments(served):
    _, _, client = served
    assert ask(client, messages.request("load-calibration", {"path": "/c.toml"})).result == {"loaded": "/c.toml"}
    assert ask(client, messages.request("load-subject", {"path": "/s.toml"})).result == {"loaded": "/s.toml"}
    assert ask(client, messages.request("calibrate-subject", {"frames": 50})).result == {"frames": 50}
    assert ask(client, messages.request("calibrate-subject")).result == {"frames": 200}
    assert ask(client, messages.request("record-start", {"name": "walk-3"})).result == {"directory": "/sessions/walk-3"}
    assert ask(client, messages.request("record-stop")).result == {"state": "stopped"}


def test_commands_without_a_handler_are_not_available():
    with ControlServer(ControlConfig(endpoint=LOOPBACK_ANY)) as server:
        reply = messages.parse_reply(server.handle(messages.request("record-start")))
    assert not reply.ok and reply.code == "not-available" and "record-start is not available" in reply.message


@pytest.mark.parametrize("request_, code, message", [
    (messages.request("record-start", {"path": "/tmp/x"}), "bad-args", "unknown argument 'path'"),
    (messages.request("record-stop"), "failed", "record-stop: not recording"),
    (messages.request("load-subject"), "bad-args", "argument 'path' is required"),
    (messages.request("load-subject", {"path": 3}), "bad-args", "path: expected a string, got int"),
    (messages.request("calibrate-subject", {"frames": "ten"}), "bad-args", "frames: expected an integer"),
    (messages.request("calibrate-subject", {"frames": True}), "bad-args", "frames: expected an integer, got bool"),
    (messages.request("status", {"verbose": True}), "bad-args", "unknown argument 'verbose'"),
    (messages.request("reboot"), "unknown-command", "unknown command 'reboot'"),
    (messages.request("load-subject", {"path": "/bad"}), "failed", "/bad: no such subject"),
    (messages.request("load-subject", {"path": "/bug"}), "internal", "RuntimeError: a bug"),
    (b"{", "bad-json", "not valid JSON"),
    (b'{"cmd": "status", "args": "all"}', "bad-request", "must be an object"),
    (b'{"cmd": "status", "pad": "' + b"x" * 1100 + b'"}', "too-large", "more than 1024"),
])
def test_bad_requests_get_error_replies(served, request_, code, message):
    _, _, client = served
    reply = ask(client, request_)
    assert not reply.ok and reply.code == code and message in reply.message


def test_multi_frame_requests_get_one_reply(served):
    _, _, client = served
    reply = ask(client, messages.request("status"), b"more")
    assert (reply.ok, reply.code) == (False, "bad-request")
    assert ask(client, messages.request("calibrate-subject", {"frames": 20})).result == {"frames": 20}


def test_only_protocol_commands_and_codes_can_be_registered():
    with ControlServer(ControlConfig(endpoint="inproc://register-test")) as server:
        with pytest.raises(ValueError, match="'reboot' is not a command"):
            server.register("reboot", lambda args: None)
    with pytest.raises(ValueError, match="unknown error code"):
        CommandError("sorry", "")
    assert set(COMMANDS) == {"status", "description", "calibrate-subject", "load-subject", "load-calibration",
                             "calibrate-wand", "record-start", "record-stop", "shutdown"}


json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(),
                           lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                                        max_size=4),
                           max_leaves=12)
requests = st.one_of(
    st.binary(max_size=1500),
    json_values.map(lambda v: json.dumps(v).encode()),
    st.fixed_dictionaries({"cmd": st.sampled_from(sorted(COMMANDS)) | st.text(max_size=12)},
                          optional={"args": st.dictionaries(st.sampled_from(["path", "frames", "x"]), json_values,
                                                            max_size=3),
                                    "schema_version": st.sampled_from(["1.0", "2.0", "x"])}
                          ).filter(lambda r: r.get("cmd") != "shutdown").map(lambda r: json.dumps(r).encode()),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frames=st.lists(requests, min_size=1, max_size=3))
def test_fuzzed_requests_always_get_a_reply_and_the_server_stays_up(served, frames):
    server, _, client = served
    reply = ask(client, *frames)
    assert isinstance(reply, messages.Reply)
    if not reply.ok:
        assert reply.code in messages.ERROR_CODES and reply.code != "internal"
    assert ask(client, messages.request("description")).ok
