"""The wire messages: built from the stages' outputs, valid against docs/schema, round-tripped over a real ZeroMQ
socket, and every malformed, truncated or oversized input refused with a clear ProtocolError."""

from __future__ import annotations

import collections
import dataclasses
import json
import re

import jsonschema
import numpy as np
import pytest
import zmq
from conftest import ROOT
from message_support import (
    CAMERAS,
    MARKERSET,
    calibration_progress,
    frame_set,
    kinematics,
    labelled_markers,
    stats,
    status,
    validate,
)

from mocapd.daemon.core.errors import ProtocolError
from mocapd.daemon.stages.process import IdentificationStatus
from mocapd.daemon.wire import messages


def test_the_spec_and_the_code_have_the_same_schema_version():
    doc = (ROOT / "docs" / "protocol.md").read_text()
    (version,) = re.findall(r"^schema_version: (\S+)$", doc, re.M)
    assert version == messages.SCHEMA_VERSION
    common = json.loads((ROOT / "docs" / "schema" / "common.json").read_text())
    assert re.fullmatch(common["$defs"]["version"]["pattern"], messages.SCHEMA_VERSION)


def every_message() -> list[list[bytes]]:
    k, _ = kinematics()
    fs = frame_set()
    return [
        messages.pose(fs, k, stats(), t_publish_ns=fs.t_complete_ns + 400_000, recording=True),
        messages.markers(fs, labelled_markers(), t_publish_ns=fs.t_complete_ns + 500_000),
        messages.status(status(), t_publish_ns=10**12),
        messages.description(messages.Description(MARKERSET, CAMERAS)),
        messages.status(status(calibration=calibration_progress("done")), t_publish_ns=10**12),
        messages.status(status(identification=identification()), t_publish_ns=10**12),
        *(
            messages.calibration(calibration_progress(phase), t_publish_ns=10**12)
            for phase in ("capturing", "solving", "done", "failed")
        ),
    ]


@pytest.mark.parametrize("index", range(10))
def test_every_message_fits_its_schema_and_parses_back(index):
    frames = every_message()[index]
    topic, message = messages.parse(frames)
    assert topic == frames[0] and message["schema_version"] == messages.SCHEMA_VERSION
    validate(topic.decode(), message)


def test_pose_carries_timing_counters_and_the_segments_in_the_documented_conventions():
    k, Rs = kinematics()
    fs = frame_set()
    _, m = messages.parse(messages.pose(fs, k, stats(), t_publish_ns=fs.t_complete_ns + 1))
    assert (m["frame"], m["run"], m["trigger_index"], m["t_board_us"]) == (7, 1, 107, 35_000)
    assert m["t_complete_ns"] - m["t_trigger_ns"] == 3_000_000 and m["t_publish_ns"] == fs.t_complete_ns + 1
    assert m["cameras"]["cam2"] == {"present": False, "dropped": 2, "out_of_sync": 4}
    assert m["cameras"]["cam0"]["present"] and m["mode"] == "live" and m["recording"] is False
    segs = {s["name"]: s for s in m["segments"]}
    assert set(segs) == set(MARKERSET.segments)
    assert segs["l_foot"] == {
        "name": "l_foot",
        "tracked": False,
        "origin_mm": None,
        "R": None,
        "quaternion_wxyz": None,
        "residual_mm": None,
        "markers_used": 1,
    }
    pelvis = segs["pelvis"]
    np.testing.assert_allclose(pelvis["R"], Rs["pelvis"])
    # The quaternion [w, x, y, z] rotates LCS vectors into the GCS: it is Rᵀ, with w >= 0.
    w, x, y, z = pelvis["quaternion_wxyz"]
    q = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    np.testing.assert_allclose(q, Rs["pelvis"].T, atol=1e-12)
    assert w >= 0 and pelvis["residual_mm"] == 0.4 and pelvis["markers_used"] == 4
    assert m["joint_angles_deg"]["r_knee"] == [10.0, -2.5, 3.0]
    assert m["joint_angles_deg"]["l_ankle"] == [10.0, -2.5, None]


def test_markers_carry_residuals_cameras_flags_sources_confidence_and_the_unlabelled():
    _, m = messages.parse(messages.markers(frame_set(), labelled_markers(), t_publish_ns=1))
    first, second, third = m["labelled"][:3]
    assert first == {
        "name": MARKERSET.names[0],
        "xyz_mm": [1.0, 2.0, 3.0],
        "residual_mm": 0.5,
        "cameras": ["cam0", "cam1"],
        "flags": [],
        "source": "subject",
    }
    assert second["cameras"] == ["cam0", "cam2"] and second["flags"] == ["predicted", "reidentified"]
    assert second["source"] == "tracked"
    assert third == {
        "name": MARKERSET.names[2],
        "xyz_mm": None,
        "residual_mm": None,
        "cameras": [],
        "flags": ["occluded"],
        "source": None,
    }
    assert m["confidence"] == {"pelvis": 0.977, "r_thigh": 0.0}
    assert m["identification_age"] == 4
    _, tracked = messages.parse(
        messages.markers(frame_set(), dataclasses.replace(labelled_markers(), identification_age=None), t_publish_ns=1)
    )
    assert tracked["identification_age"] is None
    assert len(m["labelled"]) == len(MARKERSET.names)
    assert m["unlabelled"] == [{"xyz_mm": [7.0, 8.0, 9.0], "residual_mm": 0.7, "cameras": ["cam1", "cam2"]}]


def test_status_and_description():
    _, s = messages.parse(messages.status(status(), t_publish_ns=5))
    assert s["cameras"]["cam2"]["connected"] is False and s["cameras"]["cam0"]["connected"] is True
    assert s["cameras"]["cam1"]["out_of_sync"] == 2 and s["latency_ms"] == {"p50": 0.8, "p99": 2.5, "max": 3.1}
    assert s["stages"]["publish"] == {"dropped": 3, "sent": 99} and s["trigger"]["stalled"] is False
    assert s["trigger"]["missed_exposures"] == [0, 1, 0, 0] and s["trigger"]["garbled"] == 2
    _, d = messages.parse(messages.description(messages.Description(MARKERSET, CAMERAS)))
    parents = {seg["name"]: seg["parent"] for seg in d["segments"]}
    assert parents["pelvis"] is None and parents["r_shank"] == "r_thigh" and parents["l_foot"] == "l_shank"
    assert d["markers"] == list(MARKERSET.names) and d["cameras"] == list(CAMERAS)


def identification() -> IdentificationStatus:
    """A subject identified from its geometry twice (once after a loss), a segment found again, a marker in doubt,
    three swaps (two corrected), two answers of the identification worker late (one by 5 frame sets)."""
    return IdentificationStatus(True, "subject", 2, 1, 1, ("R.Thigh Front",), 3, 2, 1, 2, 5)


def test_status_says_how_the_subject_is_identified():
    _, s = messages.parse(messages.status(status(identification=identification()), t_publish_ns=9))
    assert s["identification"] == {
        "identified": True,
        "source": "subject",
        "acquisitions": 2,
        "reacquisitions": 1,
        "segments_reacquired": 1,
        "in_doubt": ["R.Thigh Front"],
        "swaps": {"detected": 3, "corrected": 2, "dropped": 1},
        "late": {"answers": 2, "longest_frame_sets": 5},
    }
    _, s = messages.parse(messages.status(status(), t_publish_ns=9))
    assert s["identification"] is None


def test_calibration_progress_carries_coverage_time_left_and_the_outcome():
    _, m = messages.parse(messages.calibration(calibration_progress(), t_publish_ns=7))
    assert (m["run"], m["method"], m["phase"], m["t_publish_ns"]) == (1, "wand", "capturing", 7)
    assert (m["seconds"], m["elapsed_s"], m["seconds_left"], m["frames"], m["grid"]) == (10.0, 4.5, 5.5, 405, [8, 6])
    cam0 = m["cameras"]["cam0"]
    assert (cam0["samples"], cam0["lframe"], cam0["coverage"]) == (140, 30, 13 / 48)
    assert cam0["cells"][2] == [0, 12, 12, 12, 12, 12, 12, 0] and cam0["cells"][0][0] == 3 and len(cam0["cells"]) == 6
    assert m["cameras"]["cam2"]["coverage"] == 0.0 and m["result"] is None and m["error"] is None
    _, done = messages.parse(messages.calibration(calibration_progress("done"), t_publish_ns=8))
    assert done["seconds_left"] == 0.0 and done["result"]["loaded"] is True and done["error"] is None
    _, s = messages.parse(messages.status(status(calibration=calibration_progress("failed")), t_publish_ns=9))
    assert s["calibration"]["error"].startswith("too few wand samples") and "t_publish_ns" not in s["calibration"]
    _, s = messages.parse(messages.status(status(), t_publish_ns=9))
    assert s["calibration"] is None


def test_the_schemas_have_teeth():
    _, m = messages.parse(every_message()[0])
    tracked = next(s for s in m["segments"] if s["tracked"])
    for broken in ({**tracked, "R": None}, {**tracked, "quaternion_wxyz": [1, 0, 0]}, {**tracked, "tracked": "yes"}):
        with pytest.raises(jsonschema.ValidationError):
            validate("pose", {**m, "segments": [broken]})
    with pytest.raises(jsonschema.ValidationError):
        validate("pose", {**m, "mode": "archive"})
    with pytest.raises(jsonschema.ValidationError):
        validate("reply", {"schema_version": "1.0", "ok": False, "error": {"code": "oops", "message": ""}})
    _, done = messages.parse(messages.calibration(calibration_progress("done"), t_publish_ns=1))
    _, failed = messages.parse(messages.calibration(calibration_progress("failed"), t_publish_ns=1))
    for broken in (
        {**done, "result": None},
        {**failed, "error": None},
        {**done, "phase": "finished"},
        {**done, "result": {k: v for k, v in done["result"].items() if k != "loaded"}},
        {**failed, "cameras": {"cam0": {**failed["cameras"]["cam0"], "coverage": 1.5}}},
    ):
        with pytest.raises(jsonschema.ValidationError):
            validate("calibration", broken)


def test_round_trip_over_a_real_socket():
    ctx = zmq.Context.instance()
    with ctx.socket(zmq.PAIR) as a, ctx.socket(zmq.PAIR) as b:
        a.bind("inproc://messages-round-trip")
        b.connect("inproc://messages-round-trip")
        for frames in every_message():
            a.send_multipart(frames)
            assert b.poll(1000)
            topic, message = messages.parse(b.recv_multipart())
            assert topic == frames[0] and message == json.loads(frames[1])


@pytest.mark.parametrize(
    "frames, error",
    [
        ([b"pose"], "2 frames"),
        ([b"pose", b"{}", b"{}"], "2 frames"),
        ([b"posture", b"{}"], "unknown topic"),
        ([b"pose", b'{"schema_version": "1.0", "frame": 1'], "not valid JSON.*truncated"),
        ([b"pose", b"\xff\xfe"], "not UTF-8"),
        ([b"pose", b"[1, 2]"], "not a JSON object"),
        ([b"pose", b'{"schema_version": "2.0"}'], "schema_version '2.0' is not compatible"),
        ([b"pose", b'{"frame": 1}'], "schema_version None"),
        ([b"status", b'{"schema_version": "1.4", "mode": "live"}'], "status message lacks t_publish_ns"),
        ([b"pose", b" " * (messages.MAX_MESSAGE_BYTES + 1)], "more than"),
    ],
)
def test_malformed_truncated_and_oversized_messages_are_protocol_errors(frames, error):
    with pytest.raises(ProtocolError, match=error):
        messages.parse(frames)


@pytest.mark.parametrize(
    "args",
    [
        b'{"name": "\\ud800"}',  # a lone surrogate, which orjson refuses
        b'{"xyz_mm": [1.5e300, -0.0, 5e-324], "n": 18446744073709551615}',
    ],
)
def test_what_json_allows_is_parsed_as_the_standard_library_parses_it(args):
    request = messages.parse_request(b'{"cmd": "status", "args": ' + args + b"}", max_bytes=1024)
    assert request.args == json.loads(args)


@pytest.mark.parametrize("n", [123456789012345678901234567890, 18446744073709551616, -9223372036854775809])
def test_an_integer_beyond_64_bits_stays_exact(n):
    # (orjson, which reads the messages, would make each the nearest float)
    request = messages.parse_request(b'{"cmd": "status", "args": {"n": %d}}' % n, max_bytes=99)
    assert type(request.args["n"]) is int and request.args["n"] == n


@pytest.mark.parametrize("constant", [b"NaN", b"Infinity", b"-Infinity"])
def test_a_number_that_is_not_finite_is_refused_by_name(constant):
    with pytest.raises(messages.RequestError, match=f"{constant.decode()} is not JSON"):
        messages.parse_request(b'{"cmd": "status", "args": {"n": ' + constant + b"}}", max_bytes=99)


def test_a_newer_minor_version_with_more_keys_is_accepted():
    frames = messages.description(messages.Description(MARKERSET, CAMERAS))
    body = json.loads(frames[1])
    body.update(schema_version="1.9", colour="blue")
    assert messages.parse([frames[0], json.dumps(body).encode()])[1]["colour"] == "blue"


@pytest.mark.parametrize(
    "body, code",
    [
        (b"x" * 300, "too-large"),
        (b"{not json", "bad-json"),
        (b'"status"', "bad-json"),
        (b'{"args": {}}', "bad-request"),
        (b'{"cmd": 3}', "bad-request"),
        (b'{"cmd": "status", "args": [1]}', "bad-request"),
        (b'{"cmd": "status", "extra": 1}', "bad-request"),
        (b'{"cmd": "status", "schema_version": "0.1"}', "bad-request"),
    ],
)
def test_bad_requests_get_their_error_codes(body, code):
    with pytest.raises(messages.RequestError) as e:
        messages.parse_request(body, max_bytes=256)
    assert e.value.code == code and isinstance(e.value, ProtocolError)


def test_requests_and_replies_fit_their_schemas_and_round_trip():
    body = messages.request("load-subject", {"path": "/tmp/s.toml"})
    validate("request", json.loads(body))
    assert messages.parse_request(body, max_bytes=1024) == messages.Request("load-subject", {"path": "/tmp/s.toml"})
    assert messages.parse_request(b'{"cmd": "status"}', max_bytes=1024).args == {}
    ok, err = messages.reply_ok({"a": [1, None]}), messages.reply_error("bad-args", "path: expected a string")
    for body in (ok, err):
        validate("reply", json.loads(body))
    assert messages.parse_reply(ok) == messages.Reply(True, {"a": [1, None]})
    assert messages.parse_reply(err) == messages.Reply(False, code="bad-args", message="path: expected a string")
    with pytest.raises(ProtocolError, match="neither"):
        messages.parse_reply(b'{"schema_version": "1.0", "ok": "yes"}')
    with pytest.raises(ValueError, match="unknown error code"):
        messages.reply_error("oops", "")


def test_the_spec_lists_the_commands_and_error_codes_of_the_code():
    from mocapd.daemon.service.control import COMMANDS

    doc = (ROOT / "docs" / "protocol.md").read_text()
    commands = doc[doc.index("### Commands") : doc.index("### Errors")]
    errors = doc[doc.index("### Errors") : doc.index("## Security")]
    assert re.findall(r"^\| `([a-z-]+)` \|", commands, re.M) == list(COMMANDS)
    assert re.findall(r"^\| `([a-z-]+)` \|", errors, re.M) == list(messages.ERROR_CODES)
    for name, command in COMMANDS.items():
        row = next(line for line in commands.splitlines() if line.startswith(f"| `{name}` |"))
        assert all(f"`{arg}`" in row for arg in command.args), row
        assert row.split(" | ")[1] == ("act" if command.act else "read"), row


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf"), np.float64("nan")])
@pytest.mark.parametrize(
    "where",
    [
        lambda v: {"a": v},
        lambda v: {"a": [1.0, [2.0, v]]},
        lambda v: {"a": ({"b": v},)},
        lambda v: {"a": [{"b": [None, "x", v]}]},
    ],
)
def test_a_float_that_json_cannot_carry_is_refused_wherever_it_is(value, where):
    with pytest.raises(ValueError, match="which JSON cannot carry"):
        messages.reply_ok(where(value))


def test_a_pose_whose_builder_let_a_nan_through_is_refused():
    k, _ = kinematics()
    fs = frame_set()
    ok = messages.pose(fs, k, stats(), t_publish_ns=1)
    broken = dataclasses.replace(fs, t_trigger_ns=float("nan"))  # no builder checks an int field
    with pytest.raises(ValueError, match="which JSON cannot carry"):
        messages.pose(broken, k, stats(), t_publish_ns=1)
    assert messages.parse(ok)[1]["t_trigger_ns"] == fs.t_trigger_ns


def test_values_are_written_as_the_json_module_writes_them():
    Point = collections.namedtuple("Point", "x y")
    result = {
        "numpy": np.float64(0.25),
        "named": Point(1, 2.5),
        "tuple": (1, None),
        3: "int key",
        "text": "µs ±",
        "tiny": 1e-5,
        "huge": 1e300,
        "negative zero": -0.0,
    }
    body = messages.reply_ok(result)
    assert json.loads(body) == json.loads(
        json.dumps({"schema_version": messages.SCHEMA_VERSION, "ok": True, "result": result})
    )
    with pytest.raises(TypeError, match="int64 is not JSON serializable"):
        messages.reply_ok({"count": np.int64(3)})


def test_a_job_fits_its_schema_in_every_state_and_the_spec_names_its_keys():
    doc = (ROOT / "docs" / "protocol.md").read_text()
    jobs = doc[doc.index("### Jobs") : doc.index("### Limits")]
    started = messages.Job(7, "load-calibration", {"path": "/lab/rig-b.toml"}, 10**12, 10**12 + 30 * 10**9)
    ended = [
        dataclasses.replace(started, state="done", t_end_ns=10**12 + 5, result={"cameras": ["north", "east"]}),
        dataclasses.replace(started, state="failed", t_end_ns=10**12 + 5, error=("timeout", "not over")),
        dataclasses.replace(started, state="cancelled", t_end_ns=10**12 + 5, error=("cancelled", "cancelled")),
    ]
    for job in (started, *ended):
        body = messages.job_body(job)
        validate("job", body)
        assert all(f"`{key}`" in jobs for key in body)
    assert messages.job_body(ended[1])["error"] == {"code": "timeout", "message": "not over"}
    assert all(f"`{code}`" in jobs for code in messages.JOB_ERROR_CODES)
    with pytest.raises(jsonschema.ValidationError):  # a running job has no outcome yet
        validate("job", messages.job_body(dataclasses.replace(started, result={"cameras": []})))
    validate("status", json.loads(messages.status(status(jobs=(started, *ended)), t_publish_ns=1)[1]))
