"""The control server over a real loopback REQ/REP pair: the commands, every kind of bad request answered with its
error code, the token that act commands need, the folders they may write in, and a fuzz test after which the server
still answers."""

from __future__ import annotations

import json
import os
import stat
import threading
from pathlib import Path

import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from message_support import MARKERSET, FakeDaemon, job_outcome, request, validate
from zmq_support import LOOPBACK_ANY

from mocapd.daemon.core.config import ControlConfig
from mocapd.daemon.service.control import COMMANDS, MAX_FILE_BYTES, MAX_FRAME_BYTES, CommandError, ControlServer, attach
from mocapd.daemon.wire import messages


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
    assert ask(client, request("shutdown", token=server.token)).result == {"stopping": True}
    assert daemon.stopping.is_set()


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A folder of the (regular, empty) files the control commands are asked to read."""
    folder = tmp_path_factory.mktemp("files")
    for name in ("c.toml", "s.toml", "bad", "bug"):
        (folder / name).write_text("")
    return folder


def outcome(client: zmq.Socket, token: str, cmd: str, args: dict | None = None) -> dict:
    """The job that ``cmd`` started (sent with ``token``), once it has ended."""
    return job_outcome(
        lambda c, a: ask(client, request(c, a, token=token)), ask(client, request(cmd, args, token=token))
    )


def test_the_other_commands_reach_the_daemon_with_their_arguments(served, files):
    server, daemon, client = served
    token = server.token
    for cmd, name in (("load-calibration", "c.toml"), ("load-subject", "s.toml")):
        path = str(files / name)
        job = outcome(client, token, cmd, {"path": path})
        assert (job["kind"], job["state"], job["result"]) == (cmd, "done", {"loaded": path})
        assert job["args"] == {"path": path}
    assert outcome(client, token, "calibrate-subject", {"frames": 50})["result"] == {"frames": 50}
    assert outcome(client, token, "calibrate-subject")["result"] == {"frames": 200}
    assert ask(client, request("record-start", {"name": "walk-3"}, token=token)).result == {
        "directory": "/sessions/walk-3"
    }
    assert ask(client, request("record-stop", token=token)).result == {"state": "stopped"}
    event = {"label": "heel strike, left", "t_ns": 12_345, "source": "EMG box"}
    assert ask(client, request("event", event, token=token)).result == {"t_ns": 12_345, "recorded": False}
    assert not ask(client, messages.request("event", {"label": "x"})).ok  # it acts: the token is needed
    assert daemon.events == [("heel strike, left", 12_345, "EMG box")]


def test_commands_without_a_handler_are_not_available():
    with ControlServer(ControlConfig(endpoint=LOOPBACK_ANY)) as server:
        reply = messages.parse_reply(server.handle(request("record-start", token=server.token)))
    assert not reply.ok and reply.code == "not-available" and "record-start is not available" in reply.message


def signed(cmd: str, args: dict | None = None) -> bytes:
    """A request with the token of whichever server gets it (:func:`test_bad_requests_get_error_replies`)."""
    return request(cmd, args, token="{token}")


@pytest.mark.parametrize(
    "request_, code, message",
    [
        (signed("record-start", {"path": "/tmp/x"}), "bad-args", "unknown argument 'path'"),
        (signed("record-stop"), "failed", "record-stop: not recording"),
        (signed("load-subject"), "bad-args", "argument 'path' is required"),
        (signed("load-subject", {"path": 3}), "bad-args", "path: expected a string of 1 to 4096 characters, got int"),
        (
            signed("calibrate-subject", {"frames": "ten"}),
            "bad-args",
            "frames: expected an integer from 1 to 2000, got str",
        ),
        (
            signed("calibrate-subject", {"frames": True}),
            "bad-args",
            "frames: expected an integer from 1 to 2000, got bool",
        ),
        (signed("status", {"verbose": True}), "bad-args", "unknown argument 'verbose'"),
        (messages.request("reboot"), "unknown-command", "unknown command 'reboot'"),
        (
            signed("load-subject", {"path": "{files}/none"}),
            "failed",
            "/none: cannot open the subject file: No such file or directory",
        ),
        (
            signed("load-calibration", {"path": "{files}"}),
            "failed",
            "the calibration file is a folder, not a regular file",
        ),
        (
            b'{"cmd": "load-subject", "args": {"path": "\\udbff"}, "token": "{token}"}',
            "failed",
            "'\\udbff': not a file name",
        ),
        (
            b'{"cmd": "load-calibration", "args": {"path": "a\\u0000b"}, "token": "{token}"}',
            "failed",
            "'a\\x00b': not a file name",
        ),
        (b'{"cmd": "status", "token": 7}', "bad-request", '"token" must be a string, got int'),
        (b"{", "bad-json", "not valid JSON"),
        (b'{"cmd": "status", "args": "all"}', "bad-request", "must be an object"),
        (b'{"cmd": "status", "pad": "' + b"x" * 1100 + b'"}', "too-large", "more than 1024"),
    ],
)
def test_bad_requests_get_error_replies(served, files, request_, code, message):
    server, _, client = served
    reply = ask(client, request_.replace(b"{files}", str(files).encode()).replace(b"{token}", server.token.encode()))
    assert not reply.ok and reply.code == code and message in reply.message


def test_multi_frame_requests_get_one_reply(served):
    server, _, client = served
    reply = ask(client, messages.request("status"), b"more")
    assert (reply.ok, reply.code) == (False, "bad-request")
    assert outcome(client, server.token, "calibrate-subject", {"frames": 20})["result"] == {"frames": 20}


def test_only_protocol_commands_and_codes_can_be_registered():
    with ControlServer(ControlConfig(endpoint="inproc://register-test")) as server:
        with pytest.raises(ValueError, match="'reboot' is not a command"):
            server.register("reboot", lambda args: None)
    with pytest.raises(ValueError, match="unknown error code"):
        CommandError("sorry", "")
    assert set(COMMANDS) == {
        "status",
        "description",
        "calibrate-subject",
        "load-subject",
        "load-calibration",
        "calibrate-wand",
        "job",
        "cancel",
        "record-start",
        "record-stop",
        "event",
        "shutdown",
    }


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)
requests = st.one_of(
    st.binary(max_size=1500),
    json_values.map(lambda v: json.dumps(v).encode()),
    st.fixed_dictionaries(
        {"cmd": st.sampled_from(sorted(COMMANDS)) | st.text(max_size=12)},
        optional={
            "args": st.dictionaries(st.sampled_from(["path", "frames", "x"]), json_values, max_size=3),
            "schema_version": st.sampled_from(["1.0", "2.0", "x"]),
            "token": st.sampled_from(["{token}", "wrong"]) | json_values,
        },
    )
    .filter(lambda r: r.get("cmd") != "shutdown")
    .map(lambda r: json.dumps(r).encode()),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frames=st.lists(requests, min_size=1, max_size=3))
def test_fuzzed_requests_always_get_a_reply_and_the_server_stays_up(served, frames):
    server, _, client = served
    reply = ask(client, *(f.replace(b"{token}", server.token.encode()) for f in frames))
    assert isinstance(reply, messages.Reply)
    if not reply.ok:
        assert reply.code in messages.ERROR_CODES and reply.code != "internal"
    assert ask(client, messages.request("description")).ok


class _Spy(FakeDaemon):
    """The fake daemon, counting the calls that reach it."""

    def __init__(self, folder: Path = Path(".")):
        super().__init__(folder)
        self.calls: list[str] = []

    def __getattribute__(self, name):
        value = object.__getattribute__(self, name)
        if callable(value) and not name.startswith("_") and name not in ("status", "description"):
            object.__getattribute__(self, "calls").append(name)
        return value


@pytest.mark.parametrize(
    "cmd, name, value, limits",
    [
        ("calibrate-subject", "frames", -5, "an integer from 1 to 2000, got -5"),
        ("calibrate-subject", "frames", 0, "an integer from 1 to 2000, got 0"),
        ("calibrate-subject", "frames", 10**9, "an integer from 1 to 2000, got 1000000000"),
        ("calibrate-subject", "frames", 99999999999999999999999, "from 1 to 2000, got 99999999999999999999999"),
        ("calibrate-subject", "frames", 10**100, "from 1 to 2000, got 1000000000000000000"),
        ("calibrate-subject", "frames", 1e9, "an integer from 1 to 2000, got float"),
        ("calibrate-subject", "path", "", "a string of 1 to 4096 characters, got a string of 0 characters"),
        ("load-subject", "path", "x" * 5000, "a string of 1 to 4096 characters, got a string of 5000 characters"),
        ("load-calibration", "path", "", "a string of 1 to 4096 characters"),
        ("record-start", "name", "", "a string of 1 to 255 characters, got a string of 0 characters"),
        ("record-start", "name", "n" * 256, "a string of 1 to 255 characters"),
        ("calibrate-wand", "seconds", 0, "a number more than 0 and at most 600, got 0"),
        ("calibrate-wand", "seconds", 1e9, "a number more than 0 and at most 600, got 1000000000.0"),
        ("calibrate-wand", "seconds", 10**400, "more than 0 and at most 600, got 100000000000000000000"),
        ("calibrate-wand", "warn_px", -1, "a number more than 0 and at most 1000, got -1"),
        ("calibrate-wand", "wand_mm", "0," * 600, "a string of 1 to 1000 characters"),
        ("calibrate-wand", "job_timeout_s", 0, "a number more than 0 and at most 3600, got 0"),
        ("load-subject", "job_timeout_s", 1e6, "a number more than 0 and at most 3600, got 1000000.0"),
        ("calibrate-subject", "job_timeout_s", "5", "a number more than 0 and at most 3600, got str"),
        ("job", "id", 0, "an integer from 1 to 1e+15, got 0"),
        ("cancel", "id", 1.5, "an integer from 1 to 1e+15, got float"),
        ("cancel", "id", 10**20, "an integer from 1 to 1e+15, got 100000000000000000000"),
    ],
)
def test_out_of_range_arguments_are_refused_naming_the_argument_and_its_limits_and_nothing_starts(
    cmd, name, value, limits
):
    daemon = _Spy()
    with ControlServer(ControlConfig(endpoint="inproc://limits")) as server:
        attach(server, daemon)
        args = (
            {"seconds": 5.0, name: value}
            if cmd == "calibrate-wand"
            else {"path": "/etc/hostname", name: value}
            if cmd == "load-subject" and name != "path"
            else {name: value}
        )
        body = json.dumps({"cmd": cmd, "args": args, "token": server.token}).encode()
        reply = messages.parse_reply(server.handle(body))
    assert (reply.ok, reply.code) == (False, "bad-args")
    assert reply.message.startswith(f"{cmd}: {name}: expected ") and limits in reply.message, reply.message
    assert daemon.calls == [] and daemon.recording is None and daemon.wand_args is None and not daemon.jobs.jobs()


def test_a_job_is_answered_at_once_then_asked_for_and_its_failure_named(served, files):
    server, daemon, client = served
    reply = ask(client, request("load-subject", {"path": f"{files}/bad"}, token=server.token))
    started = reply.result["job"]
    validate("job", started)
    assert (started["kind"], started["state"], started["result"], started["error"]) == (
        "load-subject",
        "running",
        None,
        None,
    )
    assert started["t_deadline_ns"] - started["t_start_ns"] == 60 * 10**9  # the fake daemon's default timeout
    job = job_outcome(lambda c, a: ask(client, request(c, a, token=server.token)), reply)
    assert (job["id"], job["state"]) == (started["id"], "failed") and job["t_end_ns"] >= job["t_start_ns"]
    assert job["error"] == {"code": "failed", "message": f"{files}/bad: no such subject"}
    job = outcome(client, server.token, "load-subject", {"path": f"{files}/bug"})
    assert job["state"] == "failed" and job["error"] == {
        "code": "internal",
        "message": "internal error: RuntimeError: a bug",
    }
    listed = ask(client, request("status", token=server.token)).result["jobs"]
    assert [j["id"] for j in listed][-2:] == [started["id"], job["id"]] and listed[-1] == job


def test_cancel_releases_a_running_job_once_and_a_job_that_is_over_or_unknown_is_a_clear_error(served):
    server, daemon, client = served
    running = ask(client, request("calibrate-subject", {"frames": 1500}, token=server.token)).result["job"]
    assert ask(client, request("job", {"id": running["id"]}, token=server.token)).result["job"]["state"] == "running"
    assert running in ask(client, request("status", token=server.token)).result["jobs"]
    cancelled = ask(client, request("cancel", {"id": running["id"]}, token=server.token)).result["job"]
    validate("job", cancelled)
    assert (cancelled["state"], cancelled["error"]["code"]) == ("cancelled", "cancelled")
    assert daemon.released.count(running["id"]) == 1
    again = ask(client, request("cancel", {"id": running["id"]}, token=server.token))
    assert (again.ok, again.code) == (
        False,
        "failed",
    ) and again.message == f"cancel: job {running['id']} (calibrate-subject) is over: cancelled (cancelled)", (
        again.message
    )
    done = outcome(client, server.token, "load-calibration", {"path": "/etc/hostname"})
    reply = ask(client, request("cancel", {"id": done["id"]}, token=server.token))
    assert (reply.ok, reply.code) == (False, "failed") and "(load-calibration) is over: done" in reply.message
    assert done["id"] not in daemon.released
    unknown = done["id"] + 100
    for cmd in ("cancel", "job"):
        reply = ask(client, request(cmd, {"id": unknown}, token=server.token))
        assert (reply.ok, reply.code) == (
            False,
            "failed",
        ) and reply.message == f"{cmd}: no job {unknown}: the last one started is job {done['id']}", reply.message


def test_a_job_past_its_timeout_is_failed_with_timeout_and_released(served):
    server, daemon, client = served
    reply = ask(client, request("calibrate-subject", {"frames": 1200, "job_timeout_s": 0.2}, token=server.token))
    job = job_outcome(lambda c, a: ask(client, request(c, a, token=server.token)), reply)
    assert job["state"] == "failed" and job["error"] == {
        "code": "timeout",
        "message": "calibrate-subject: not over within its timeout of 0.2 s",
    }
    assert job["t_deadline_ns"] - job["t_start_ns"] == 200_000_000 and job["t_end_ns"] >= job["t_deadline_ns"]
    assert daemon.released.count(job["id"]) == 1
    reply = ask(client, request("cancel", {"id": job["id"]}, token=server.token))
    assert not reply.ok and "is over: failed (timeout)" in reply.message


def test_the_spec_gives_the_limits_of_every_argument():
    doc = (Path(__file__).parents[2] / "docs" / "protocol.md").read_text()
    table = doc[doc.index("### Limits") : doc.index("### Errors")]
    for command in COMMANDS.values():
        for name, arg in command.args.items():
            assert f"| `{command.name}.{name}` | {arg.describe()} |" in table, (command.name, name)
    assert f"objects more than {messages.MAX_REQUEST_DEPTH} deep" in doc and f"({MAX_FILE_BYTES} bytes)" in doc
    assert f"a frame longer than {MAX_FRAME_BYTES >> 20} MiB" in doc


@pytest.mark.parametrize(
    "body, message",
    [
        (b'{"cmd": "status", "args": {"x": ' + b"[" * 15 + b"]" * 15 + b"}}", "17 deep, more than 16"),
        (b"[" * 2000 + b"]" * 2000, "deeper than 16"),
        (b'{"cmd": "calibrate-subject", "args": {"frames": ' + b"[" * 30000 + b"}}", "deeper than 16"),
        (b'{"cmd": "calibrate-wand", "args": {"seconds": NaN}}', "NaN is not JSON"),
        (b'{"cmd": "calibrate-wand", "args": {"seconds": -Infinity}}', "-Infinity is not JSON"),
        (b'{"cmd": "calibrate-subject", "args": {"frames": ' + b"9" * 5000 + b"}}", "Exceeds the limit (4300 digits)"),
    ],
)
def test_deep_non_finite_and_enormous_json_is_bad_json(body, message):
    daemon = _Spy()
    with ControlServer(ControlConfig(endpoint="inproc://deep", max_request_bytes=65536)) as server:
        attach(server, daemon)
        reply = messages.parse_reply(server.handle(body))
    assert (reply.ok, reply.code) == (False, "bad-json") and message in reply.message, reply.message
    assert daemon.calls == []
    assert (
        messages.parse_request(b'{"cmd": "status", "args": {"x": ' + b"[" * 14 + b"]" * 14 + b"}}", max_bytes=1024).cmd
        == "status"
    )


def test_files_to_load_must_be_regular_files_under_the_limit_and_a_named_pipe_is_refused_at_once(served, tmp_path):
    """A named pipe with no writer would block a plain open() for ever; /dev/zero would be read for ever."""
    import time

    server, daemon, client = served
    os.mkfifo(tmp_path / "pipe")
    with open(tmp_path / "huge.toml", "wb") as f:
        f.truncate(MAX_FILE_BYTES + 1)  # sparse: no disk used
    for cmd, path, message in [
        ("load-subject", tmp_path / "pipe", "the subject file is a named pipe, not a regular file"),
        ("load-calibration", tmp_path / "pipe", "the calibration file is a named pipe, not a regular file"),
        ("load-subject", "/dev/zero", "the subject file is a device, not a regular file"),
        ("load-calibration", tmp_path / "huge.toml", f"is {MAX_FILE_BYTES + 1} bytes, more than {MAX_FILE_BYTES}"),
    ]:
        start = time.monotonic()
        reply = ask(client, request(cmd, {"path": str(path)}, token=server.token))
        assert time.monotonic() - start < 0.5
        assert (
            (reply.ok, reply.code) == (False, "failed")
            and reply.message.startswith(f"{path}: ")
            and message in reply.message
        ), reply.message
    assert ask(client, messages.request("status")).ok


def test_a_dealer_without_the_empty_delimiter_and_a_17_mb_request_get_their_error_replies(served):
    server, _, _ = served
    ctx = zmq.Context.instance()
    with ctx.socket(zmq.DEALER) as dealer:
        dealer.setsockopt(zmq.LINGER, 0)
        dealer.connect(server.endpoint)
        dealer.send(messages.request("status"))  # no empty frame first
        assert dealer.poll(2000), "no reply"
        reply = dealer.recv_multipart()
        assert len(reply) == 1
        reply = messages.parse_reply(reply[0])
        assert (reply.ok, reply.code) == (False, "bad-request") and "no empty delimiter frame" in reply.message
        dealer.send_multipart([b"", messages.request("status")])  # as a REQ sends it
        assert dealer.poll(2000)
        empty, body = dealer.recv_multipart()
        assert empty == b"" and messages.parse_reply(body).ok
        dealer.send_multipart([b"", b"{", b"x"])
        assert dealer.poll(2000)
        assert messages.parse_reply(dealer.recv_multipart()[1]).code == "bad-request"
    with ctx.socket(zmq.REQ) as req:
        req.setsockopt(zmq.LINGER, 0)
        req.connect(server.endpoint)
        req.send(b'{"cmd": "status", "pad": "' + b"x" * (17 << 20) + b'"}')
        assert req.poll(5000), "no reply to a 17 MB request"
        reply = messages.parse_reply(req.recv())
        assert (reply.ok, reply.code) == (False, "too-large") and "more than 1024" in reply.message


def test_a_lone_surrogate_echoed_in_an_error_is_answered_and_the_server_stays_up(tmp_path):
    """JSON may carry a lone surrogate ("\\udbff") that UTF-8 cannot: the live calibration's own check of ``output``
    echoes it, and the reply used to raise in the control thread, which then stopped answering."""
    from mocapd.daemon.service import wand_capture as live

    with ControlServer(ControlConfig(endpoint="inproc://surrogate")) as server:
        server.register("calibrate-wand", lambda args: live.request(args, directory=tmp_path))
        body = b'{"cmd": "calibrate-wand", "args": {"seconds": 5, "output": "\\udbff/c.toml"}, "token": "%s"}'
        reply = messages.parse_reply(server.handle(body % server.token.encode()))
    assert (reply.ok, reply.code) == (False, "bad-args") and "the folder \\udbff does not exist" in reply.message


def test_paths_to_write_are_confined_and_nothing_is_overwritten_unless_asked(tmp_path):
    """The issue's probes: calibrate-subject path over an existing file, ../elsewhere/trav.toml, and a
    calibrate-wand report that would create elsewhere/any/deep/report/."""
    (tmp_path / "existing.toml").write_text("kept")
    (tmp_path / "reports").mkdir()
    (tmp_path / "target").write_text("")
    (tmp_path / "link.toml").symlink_to(tmp_path / "target")
    daemon = _Spy(tmp_path)
    bad = [
        ("calibrate-subject", {"path": f"{tmp_path}/existing.toml"}, "existing.toml exists: give overwrite: true"),
        ("calibrate-subject", {"path": f"{tmp_path}/sub/../../elsewhere/trav.toml"}, "goes up a folder ('..')"),
        ("calibrate-subject", {"path": f"{tmp_path}/link.toml", "overwrite": True}, "is not a regular file"),
        ("calibrate-subject", {"path": f"{tmp_path}/reports", "overwrite": True}, "is not a regular file"),
        (
            "calibrate-wand",
            {"seconds": 5, "report": f"{tmp_path}/elsewhere/any/deep/report"},
            f"report: the folder {tmp_path}/elsewhere/any/deep does not exist",
        ),
        ("calibrate-wand", {"seconds": 5, "output": f"{tmp_path}/existing.toml"}, "output: "),
        ("calibrate-wand", {"seconds": 5, "report": f"{tmp_path}/reports"}, "reports exists: give overwrite"),
        ("calibrate-wand", {"seconds": 5, "report": f"{tmp_path}/existing.toml", "overwrite": True}, "is not a folder"),
    ]
    with ControlServer(ControlConfig(endpoint="inproc://paths")) as server:
        attach(server, daemon)
        for cmd, args, message in bad:
            reply = messages.parse_reply(server.handle(request(cmd, args, token=server.token)))
            assert (reply.ok, reply.code) == (False, "bad-args") and message in reply.message, (args, reply)
            assert reply.message.startswith(f"{cmd}: ")
        assert daemon.calls == [] and daemon.wand_args is None
        assert (tmp_path / "existing.toml").read_text() == "kept" and not (tmp_path / "elsewhere").exists()
        ok = [
            ("calibrate-subject", {"path": f"{tmp_path}/new.toml"}),
            ("calibrate-subject", {"path": f"{tmp_path}/existing.toml", "overwrite": True}),
            (
                "calibrate-wand",
                {
                    "seconds": 5,
                    "output": f"{tmp_path}/existing.toml",
                    "report": f"{tmp_path}/reports",
                    "overwrite": True,
                },
            ),
            ("calibrate-wand", {"seconds": 5, "output": f"{tmp_path}/w.toml", "report": f"{tmp_path}/new-report"}),
        ]
        for cmd, args in ok:
            assert messages.parse_reply(server.handle(request(cmd, args, token=server.token))).ok, (cmd, args)
    assert daemon.calls == ["calibrate_subject"] * 2 + ["calibrate_wand"] * 2
    assert "overwrite" not in daemon.wand_args


def test_paths_outside_their_folder_are_refused_naming_it_and_relative_ones_are_taken_inside(tmp_path):
    """A path given to write is inside its configured folder (model.subjects, capture.calibrations) once every
    symbolic link is followed: an absolute path elsewhere, a folder inside that links out, and a link to the folder
    itself from outside are told apart."""
    lab, elsewhere = tmp_path / "lab-7", tmp_path / "elsewhere"
    for folder in (lab, elsewhere, lab / "day2"):
        folder.mkdir()
    (lab / "out").symlink_to(elsewhere)  # inside the folder, pointing out of it
    (tmp_path / "into-lab").symlink_to(lab)  # outside the folder, pointing into it
    daemon = _Spy(lab)
    with ControlServer(ControlConfig(endpoint="inproc://confined")) as server:
        attach(server, daemon)

        def send(cmd: str, args: dict) -> messages.Reply:
            return messages.parse_reply(server.handle(request(cmd, args, token=server.token)))

        for cmd, args, name in [
            ("calibrate-subject", {"path": f"{elsewhere}/anna.toml"}, "path"),
            ("calibrate-subject", {"path": "out/anna.toml"}, "path"),
            ("calibrate-subject", {"path": f"{lab}/out/anna.toml"}, "path"),
            ("calibrate-wand", {"seconds": 5, "output": f"{elsewhere}/rig.toml"}, "output"),
            ("calibrate-wand", {"seconds": 5, "output": "day2/rig.toml", "report": "out/report"}, "report"),
            ("calibrate-wand", {"seconds": 5, "output": f"{tmp_path}/rig.toml"}, "output"),
        ]:
            reply = send(cmd, args)
            assert (reply.ok, reply.code) == (False, "bad-args"), (args, reply)
            assert reply.message.startswith(f"{cmd}: {name}: ") and f"is outside {lab.resolve()} (" in reply.message
            assert ("model.subjects" if cmd == "calibrate-subject" else "capture.calibrations") in reply.message
        assert daemon.calls == [] and list(elsewhere.iterdir()) == []

        assert send("calibrate-subject", {"path": "day2/anna.toml"}).ok
        assert daemon.subject_path == str(lab / "day2" / "anna.toml")
        assert send("calibrate-subject", {"path": f"{tmp_path}/into-lab/ben.toml"}).ok  # resolves inside
        assert send("calibrate-wand", {"seconds": 5, "output": "rig.toml", "report": "day2/rig-report"}).ok
        assert daemon.wand_args == {
            "seconds": 5,
            "output": str(lab / "rig.toml"),
            "report": str(lab / "day2" / "rig-report"),
        }


def test_act_commands_need_the_token_and_read_commands_do_not(tmp_path):
    """Without the token, or with another, a command that acts gets ``unauthorized`` naming the command and the token
    file, and nothing of it runs (shutdown included); the refusals are counted."""
    where = tmp_path / "run" / "ctl-4.token"
    daemon = _Spy(tmp_path)
    with (
        ControlServer(ControlConfig(endpoint="inproc://auth", token_file=str(where))) as server,
        ControlServer(ControlConfig(endpoint="inproc://auth-other")) as other,
    ):
        attach(server, daemon)
        assert server.token_file == where and server.token != other.token and len(server.token) >= 43
        acts = [c for c in COMMANDS.values() if c.act]
        assert {c.name for c in COMMANDS.values() if not c.act} == {"status", "description", "job"}
        for command in acts:
            args = (
                {"seconds": 5.0}
                if command.name == "calibrate-wand"
                else {"path": str(tmp_path)}
                if command.required
                else {}
            )
            for token, held in (
                (None, "has no token"),
                (other.token, "has another token"),
                ("", "another"),
                (server.token[:-1], "another"),
                ("\udbff", "another"),
            ):
                body = json.dumps(
                    {"cmd": command.name, "args": args, **({} if token is None else {"token": token})}
                ).encode()
                reply = messages.parse_reply(server.handle(body))
                assert (reply.ok, reply.code) == (False, "unauthorized"), (command.name, token, reply)
                assert reply.message.startswith(f"{command.name} acts on the daemon and needs its token: ")
                assert held in reply.message and str(where) in reply.message
        assert daemon.calls == [] and not daemon.stopping.is_set() and daemon.recording is None
        assert server.unauthorized == 5 * len(acts) and server.errors == server.unauthorized
        for cmd in ("status", "description"):  # no token, or any: answered
            assert messages.parse_reply(server.handle(messages.request(cmd))).ok
            assert messages.parse_reply(server.handle(messages.request(cmd, token="nonsense"))).ok
        reply = messages.parse_reply(server.handle(messages.request("job", {"id": 1})))
        assert (reply.ok, reply.code) == (False, "failed") and "no job 1" in reply.message  # answered, not refused
        assert messages.parse_reply(server.handle(request("shutdown", token=server.token))).ok
        assert daemon.stopping.is_set() and server.unauthorized == 5 * len(acts)


def test_the_token_file_is_written_atomically_group_readable_and_removed_only_while_it_is_ours(tmp_path):
    from mocapd.daemon.core.errors import ConfigError
    from mocapd.daemon.wire import token_file

    path = tmp_path / "ctl.secret"
    target = tmp_path / "not-the-token"
    target.write_text("kept")
    path.symlink_to(target)  # replaced, not followed
    old = os.umask(0o002)  # a umask that would leave it world-readable
    try:
        token_file.create(path, "first-token")
    finally:
        os.umask(old)
    assert not path.is_symlink() and target.read_text() == "kept"
    assert stat.S_IMODE(path.stat().st_mode) == 0o640 and token_file.read(path) == "first-token"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ctl.secret", "not-the-token"]  # no temporary left
    token_file.create(path, "second-token")  # another daemon's, since
    token_file.remove(path, "first-token")
    assert token_file.read(path) == "second-token"
    token_file.remove(path, "second-token")
    assert not path.exists()
    token_file.remove(path, "second-token")  # gone already: nothing to do
    with pytest.raises(ConfigError, match=f"control.token_file: cannot write {tmp_path}/no-such-folder/t: "):
        token_file.create(tmp_path / "no-such-folder" / "t", "x")


def test_the_default_token_file_is_systemds_runtime_directory_or_the_users():
    import tempfile

    from mocapd.daemon.wire import token_file

    assert token_file.default_path({"RUNTIME_DIRECTORY": "/run/lab", "XDG_RUNTIME_DIR": "/run/user/7"}) == Path(
        "/run/lab/control.token"
    )
    assert token_file.default_path({"XDG_RUNTIME_DIR": "/run/user/7"}) == Path("/run/user/7/mocapd-control.token")
    alone = Path(tempfile.gettempdir()) / f"mocapd-control-{os.getuid()}.token"
    assert token_file.default_path({}) == alone
    assert token_file.default_paths({"XDG_RUNTIME_DIR": "/run/user/7"}) == (
        Path("/run/user/7/mocapd-control.token"),
        Path("/run/mocapd/control.token"),
    )
    assert token_file.default_paths({}) == (alone, token_file.SERVICE_PATH)
