"""mocapctl against our own publisher and control server on loopback: every control command, tail as JSON lines,
the watch view (a pure function of the latest messages), the exit codes, and the installed script."""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zmq
from message_support import MARKERSET, FakeDaemon, calibration_progress, frame_set, kinematics, stats, status, validate
from zmq_support import LOOPBACK_ANY

from mocapd.daemon.cli.mocapctl import (
    CLEAR,
    EXIT_ERROR,
    EXIT_INTERRUPTED,
    EXIT_TIMEOUT,
    WatchState,
    main,
    progress_line,
    render,
    render_calibration,
)
from mocapd.daemon.client import TOKEN_FILE_ENV, FrameGaps, parse
from mocapd.daemon.core.config import ControlConfig, PublishConfig
from mocapd.daemon.service.control import ControlServer, attach
from mocapd.daemon.service.publish import Publisher
from mocapd.daemon.wire import messages, token_file
from mocapd.daemon.wire.commands import COMMANDS


@pytest.fixture(scope="module")
def control(tmp_path_factory):
    """A control server with the fake daemon, its token in a file that ``$MOCAPD_TOKEN_FILE`` names (the tests of the
    other ways to find it unset it)."""
    folder = tmp_path_factory.mktemp("control")
    server = ControlServer(ControlConfig(endpoint=LOOPBACK_ANY, token_file=str(folder / "fake-daemon.token")))
    token_file.create(server.token_file, server.token)
    daemon = FakeDaemon()
    attach(server, daemon)
    stop = threading.Event()
    thread = threading.Thread(target=server.serve, args=(stop,), kwargs={"poll_timeout_s": 0.05}, daemon=True)
    thread.start()
    with pytest.MonkeyPatch.context() as env:
        env.setenv(TOKEN_FILE_ENV, str(server.token_file))
        yield server.endpoint, daemon
    stop.set()
    thread.join(timeout=2)
    server.close()


@pytest.fixture
def publishing():
    """A publisher sending a pose every 5 ms and a status every 50 ms from its own thread (a stand-in for the
    daemon's loop), until the test ends."""
    pub = Publisher(PublishConfig(endpoint=LOOPBACK_ANY))
    stop = threading.Event()
    k, _ = kinematics()

    def loop():
        frame = 0
        while not stop.wait(0.005):
            fs = frame_set(frame)
            pub.publish(messages.pose(fs, k, stats(), t_publish_ns=time.monotonic_ns()))
            if frame % 10 == 0:
                pub.publish(messages.status(status(), t_publish_ns=time.monotonic_ns()))
                pub.tick(now_s=time.monotonic())
            frame += 1

    pub.describe(messages.Description(MARKERSET, ("cam0", "cam1", "cam2")), now_s=time.monotonic())
    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    yield pub.endpoint
    stop.set()
    thread.join(timeout=2)
    pub.close()


def run(argv: list[str]) -> tuple[int, str]:
    out = io.StringIO()
    code = main(argv, out=out)
    return code, out.getvalue()


def test_status_and_description_print_the_results(control):
    endpoint, _ = control
    code, out = run(["--control", endpoint, "status"])
    assert code == 0
    result = json.loads(out)
    validate("status", {"schema_version": messages.SCHEMA_VERSION, **result})
    code, out = run(["--control", endpoint, "description"])
    assert code == 0 and json.loads(out)["cameras"] == ["cam0", "cam1", "cam2"]


def test_one_subcommand_per_control_command_with_typed_arguments(control, capsys, tmp_path):
    endpoint, daemon = control
    subject, calibration = tmp_path / "s.toml", tmp_path / "c.toml"
    subject.write_text("")
    calibration.write_text("")
    assert run(["--control", endpoint, "load", "subject", str(subject)]) == (
        0,
        json.dumps({"loaded": str(subject)}, indent=2) + "\n",
    )
    code, out = run(["--control", endpoint, "calibrate", "subject", "--frames", "50"])
    assert code == 0 and json.loads(out) == {"frames": 50}
    assert run(["--control", endpoint, "record", "stop"])[0] == EXIT_ERROR
    assert "mocapctl record stop: failed: record-stop: not recording" in capsys.readouterr().err
    assert run(["--control", endpoint, "record", "start", "walk-3"]) == (
        0,
        json.dumps({"directory": "/sessions/walk-3"}, indent=2) + "\n",
    )
    assert run(["--control", endpoint, "record", "stop"])[0] == 0 and daemon.recording is None
    assert run(["--control", endpoint, "load", "calibration", str(calibration)]) == (
        0,
        json.dumps({"loaded": str(calibration)}, indent=2) + "\n",
    )
    assert run(["--control", endpoint, "shutdown"])[0] == 0 and daemon.stopping.is_set()
    with pytest.raises(SystemExit) as e:
        main(["--control", endpoint, "calibrate", "subject", "--frames", "many"])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        main(["--control", endpoint, "record", "stop", "walk-4"])  # stop takes no name
    assert e.value.code == 2


def test_the_dashed_spellings_still_work_and_are_not_listed(control, capsys, tmp_path):
    """The protocol's names (``record-start``...) are hidden aliases of the grouped spellings for one release: they
    do the same, and --help lists only the grouped ones."""
    endpoint, daemon = control
    subject = tmp_path / "s.toml"
    subject.write_text("")
    assert run(["--control", endpoint, "record-start", "--name", "walk-5"])[0] == 0 and daemon.recording == "walk-5"
    assert run(["--control", endpoint, "record-stop"])[0] == 0 and daemon.recording is None
    assert run(["--control", endpoint, "load-subject", str(subject)]) == (
        0,
        json.dumps({"loaded": str(subject)}, indent=2) + "\n",
    )
    code, out = run(["--control", endpoint, "calibrate-subject", "--frames", "50", "--no-wait"])
    assert code == 0 and json.loads(out)["job"]["kind"] == "calibrate-subject"
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["--help"])
    listed = capsys.readouterr().out
    for group in ("record", "calibrate", "load", "status", "job", "cancel", "shutdown", "tail", "watch"):
        assert re.search(rf"^    {group} ", listed, re.M), listed
    for name in COMMANDS:
        if "-" in name:
            assert name not in listed
    assert "``" not in listed and ":mod:" not in listed
    for group, words in (("record", ("start", "stop")), ("calibrate", ("subject", "wand")), ("load", ("subject",))):
        with pytest.raises(SystemExit):
            main([group, "--help"])
        text = capsys.readouterr().out
        assert all(re.search(rf"^    {word} ", text, re.M) for word in words), text


def test_a_job_is_waited_for_or_not_and_its_failure_names_the_file(control, capsys, tmp_path):
    endpoint, daemon = control
    bad = tmp_path / "lab" / "bad"
    bad.parent.mkdir()
    bad.write_text("")
    assert run(["--control", endpoint, "load", "subject", str(bad)])[0] == EXIT_ERROR
    err = capsys.readouterr().err
    assert re.search(r"job (\d+) started; waiting for it to end", err), err
    assert (
        err.splitlines()[-1] == f"mocapctl load subject: job {daemon.jobs.jobs()[-1].id} failed: failed: {bad}: "
        "no such subject"
    )
    code, out = run(["--control", endpoint, "calibrate", "subject", "--frames", "1200", "--no-wait"])
    started = json.loads(out)["job"]
    assert code == 0 and (started["kind"], started["state"], started["args"]["frames"]) == (
        "calibrate-subject",
        "running",
        1200,
    )
    code, out = run(["--control", endpoint, "job", str(started["id"])])
    assert code == 0 and json.loads(out)["job"]["state"] == "running"
    code, out = run(["--control", endpoint, "cancel", str(started["id"])])
    assert code == 0 and json.loads(out)["job"]["state"] == "cancelled" and started["id"] in daemon.released
    assert run(["--control", endpoint, "cancel", str(started["id"])])[0] == EXIT_ERROR
    assert f"cancel: job {started['id']} (calibrate-subject) is over: cancelled" in capsys.readouterr().err
    code, out = run(["--control", endpoint, "calibrate", "subject", "--frames", "1100", "--job-timeout-s", "0.3"])
    assert code == EXIT_ERROR and out == ""
    assert "failed: timeout: calibrate-subject: not over within its timeout of 0.3 s" in capsys.readouterr().err


def test_ctrl_c_while_waiting_leaves_the_job_running_and_says_how_to_cancel_it(control):
    endpoint, daemon = control
    # (SIGINT as at a terminal: a test run in the background of a shell inherits it ignored, and so would mocapctl)
    waiting = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mocapd.daemon.cli.mocapctl",
            "--control",
            endpoint,
            "calibrate",
            "subject",
            "--frames",
            "1500",
        ],
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        first = waiting.stderr.readline()
        job_id = int(re.search(r"job (\d+) started; waiting", first).group(1))
        waiting.send_signal(signal.SIGINT)
        _, err = waiting.communicate(timeout=30)
    finally:
        waiting.kill()
    assert waiting.returncode == EXIT_INTERRUPTED, err
    assert (
        f"interrupted; job {job_id} goes on in the daemon (mocapctl job {job_id} shows it, mocapctl cancel "
        f"{job_id} stops it)" in err
    )
    assert daemon.jobs.get(job_id).state == "running"
    assert run(["--control", endpoint, "cancel", str(job_id)])[0] == 0 and daemon.jobs.get(job_id).state == "cancelled"


def test_no_daemon_is_a_timeout():
    with zmq.Context() as ctx, ctx.socket(zmq.REP) as s:
        s.bind(LOOPBACK_ANY)
        endpoint = s.getsockopt_string(zmq.LAST_ENDPOINT)  # a free port: nobody will answer there
        s.unbind(endpoint)
        assert run(["--control", endpoint, "--timeout-s", "0.2", "status"])[0] == EXIT_TIMEOUT


def test_tail_prints_json_lines(publishing):
    code, out = run(["--publish", publishing, "tail", "pose", "--count", "5"])
    lines = out.splitlines()
    assert code == 0 and len(lines) == 5
    poses = [json.loads(line) for line in lines]
    for p in poses:
        validate("pose", p)
    assert [p["frame"] for p in poses] == list(range(poses[0]["frame"], poses[0]["frame"] + 5))


def test_tail_into_a_pipe_closed_early_ends_quietly(publishing):
    """``mocapctl tail pose | head -n 2``: the reader goes, mocapctl ends with 0 and no traceback."""
    tail = subprocess.Popen(
        [sys.executable, "-m", "mocapd.daemon.cli.mocapctl", "--publish", publishing, "tail", "pose"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert tail.stdout.readline() and tail.stdout.readline()
    tail.stdout.close()
    assert tail.wait(timeout=30) == 0
    assert tail.stderr.read() == b""


def test_watch_redraws_in_place(publishing):
    code, out = run(["--publish", publishing, "watch", "--count", "3"])
    views = out.split(CLEAR)
    assert code == 0 and views[0] == "" and len(views) == 4
    assert "pelvis" in views[-1] and "r_knee" in views[-1] and "flexion" in views[-1]


def test_the_view_is_a_function_of_the_latest_messages():
    k, _ = kinematics()
    state = WatchState()
    assert "waiting for poses" in render(state, endpoint="tcp://x")
    t0 = 10**12
    for n in range(11):  # 10 ms apart, frame 5 never arrives
        if n == 5:
            continue
        fs = frame_set(n)
        state.update(parse(messages.pose(fs, k, stats(), t_publish_ns=fs.t_complete_ns), fs.t_complete_ns + 1_250_000))
    state.update(parse(messages.status(status(), t_publish_ns=t0), t0))
    state.update(parse(messages.description(messages.Description(MARKERSET, ("cam0", "cam1", "cam2"))), t0))
    text = render(state, endpoint="tcp://127.0.0.1:5570")
    assert text == render(state, endpoint="tcp://127.0.0.1:5570")
    assert "frame 10" in text and "trigger 1:110" in text
    assert "missed here 1 poses in 1 gaps of 10 received, mocapd dropped" in text
    assert "rate 180.0 Hz here, 199.5 Hz in mocapd" in text and "latency 1.25 ms" in text  # 9 in 50 ms
    assert "p99 2.50" in text and "cam2 lost dropped 2 out-of-sync 4" in text and "cam0 ok" in text
    (l_foot,) = [line for line in text.splitlines() if line.startswith("l_foot")]
    assert l_foot.split() == ["l_foot", "no", "-", "-", "-", "-", "1"]
    (r_knee,) = [line for line in text.splitlines() if line.startswith("r_knee")]
    assert r_knee.split() == ["r_knee", "10.0", "-2.5", "3.0"]
    assert "publish dropped 3" in text


def test_the_installed_script(control):
    endpoint, _ = control
    script = shutil.which("mocapctl", path=os.path.dirname(sys.executable))
    assert script, "mocapctl is not installed (pip install -e .)"
    result = subprocess.run([script, "--control", endpoint, "description"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["markerset"] == MARKERSET.name


def test_curve_keys_reach_a_curve_control_server(tmp_path, capsys):
    import zmq.auth

    (tmp_path / "server").mkdir()
    (tmp_path / "clients").mkdir()
    server_public, server_secret = zmq.auth.create_certificates(tmp_path / "server", "server")
    _, client_secret = zmq.auth.create_certificates(tmp_path / "clients", "mocapctl")
    settings = ControlConfig(
        endpoint=LOOPBACK_ANY, curve_secret_key=server_secret, curve_clients=str(tmp_path / "clients")
    )
    with ControlServer(settings) as server:
        attach(server, FakeDaemon())
        stop = threading.Event()
        thread = threading.Thread(target=server.serve, args=(stop,), kwargs={"poll_timeout_s": 0.05}, daemon=True)
        thread.start()
        try:
            keys = ["--curve-server-key", server_public, "--curve-key", client_secret]
            code, out = run(["--control", server.endpoint, *keys, "description"])
            assert code == 0 and json.loads(out)["markerset"] == MARKERSET.name
            # Without keys the handshake never completes: no answer.
            assert run(["--control", server.endpoint, "--timeout-s", "0.3", "description"])[0] == EXIT_TIMEOUT
            assert run(["--control", server.endpoint, "--curve-key", client_secret, "status"])[0] == EXIT_ERROR
            assert "go together" in capsys.readouterr().err
        finally:
            stop.set()
            thread.join(timeout=2)


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _silent_publisher() -> str:
    """An endpoint where nothing publishes (calibrate wand then learns the outcome from the status alone)."""
    with zmq.Context() as ctx, ctx.socket(zmq.REP) as s:
        s.bind(LOOPBACK_ANY)
        endpoint = s.getsockopt_string(zmq.LAST_ENDPOINT)
        s.unbind(endpoint)
    return endpoint


def test_the_calibration_view_shows_samples_time_left_and_where_each_camera_saw_the_wand():
    _, progress = messages.parse(messages.calibration(calibration_progress(), t_publish_ns=1))
    text = render_calibration(progress)
    lines = text.splitlines()
    assert lines[0] == "mocapd calibrate wand  run 1  capturing: 4.5 of 10 s (5.5 s left), 405 frame sets"
    assert lines[3].split() == ["cam0", "140", "30", "27%"] and lines[5].split() == ["cam2", "0", "0", "0%"]
    grid = lines.index("cam0      cam1      cam2")
    assert lines[grid + 1] == "+.......  +.......  ........"  # 3 markers in the top left cell
    assert lines[grid + 3] == ".######.  .++++++.  ........"  # 12 (cam1: 6) in the middle
    assert len(lines) == grid + 7
    line = progress_line(progress)
    assert line.startswith("calibrate wand run 1: capturing 4.5/10 s, 5.5 s left, 405 frame sets")
    assert "cam0 140 (27 %), cam1 120 (27 %), cam2 0 (0 %)" in line and line.count("\n") == 1


def test_calibrate_wand_prints_the_summary_and_that_the_calibration_was_loaded(control, tmp_path, monkeypatch):
    endpoint, daemon = control
    daemon.calibration = calibration_progress("done")
    monkeypatch.chdir(tmp_path)
    try:
        code, out = run(
            [
                "--control",
                endpoint,
                "--publish",
                _silent_publisher(),
                "calibrate",
                "wand",
                "--seconds",
                "10",
                "--output",
                "wand.toml",
                "--lframe",
                "none",
                "--refine",
            ]
        )
    finally:
        daemon.calibration = None
    assert code == 0, out
    assert daemon.wand_args == {"seconds": 10.0, "output": "wand.toml", "lframe_mm": "none", "refine": True}
    lines = out.splitlines()
    assert lines[0].startswith("calibrate wand run 1: capturing for 10 s")
    assert lines[1].startswith("calibrate wand run 1: done, 900 frame sets")
    assert lines[3].split() == ["cam0", "140", "0.125", "27%"] and lines[5].split() == ["cam2", "0", "-", "0%"]
    assert "wand length 500.012 ± 0.241 mm (SD) over 700 frames, nominal 500 mm; noise σ 0.110 px" in out
    assert "L-frame found in 60 frame sets, fitted with an RMS of 0.42 mm: up +Z, anterior +Y" in out
    assert "camera cam1 has moved by 40.1 mm and 10.01° since the running calibration" in out
    assert "warning: camera cam2: only 0 wand samples" in out
    assert lines[-1] == (
        "calibration written to /cal/wand.toml and loaded by the daemon; the report is in "
        "/cal/wand-report (report.txt, coverage.png)"
    )


def test_calibrate_wand_on_a_terminal_redraws_in_place(control):
    endpoint, daemon = control
    daemon.calibration = calibration_progress("done")
    out = Terminal()
    try:
        code = main(
            ["--control", endpoint, "--publish", _silent_publisher(), "calibrate", "wand", "--seconds", "10"], out=out
        )
    finally:
        daemon.calibration = None
    views = out.getvalue().split(CLEAR)
    assert code == 0 and len(views) == 2
    assert views[1].startswith("mocapd calibrate wand  run 1  done after 900 frame sets")
    assert "calibration written to /cal/wand.toml and loaded by the daemon" in views[1]


def test_calibrate_wand_failures_and_bad_arguments_exit_1_naming_the_problem(control, capsys):
    endpoint, daemon = control
    daemon.calibration = calibration_progress("failed")
    try:
        code, out = run(
            ["--control", endpoint, "--publish", _silent_publisher(), "calibrate", "wand", "--seconds", "1"]
        )
    finally:
        daemon.calibration = None
    assert code == EXIT_ERROR and "summary" not in out
    assert capsys.readouterr().err == (
        "mocapctl calibrate wand: failed: too few wand samples in 20 frame sets: cam2 0 "
        "(the daemon keeps its calibration)\n"
    )
    code, _ = run(["--control", endpoint, "--publish", _silent_publisher(), "calibrate", "wand", "--seconds", "0"])
    assert code == EXIT_ERROR
    assert (
        "mocapctl calibrate wand: bad-args: calibrate-wand: seconds: expected a number more than 0 and at most 600"
        in capsys.readouterr().err
    )
    with pytest.raises(SystemExit) as e:
        main(["--control", endpoint, "calibrate", "wand"])
    assert e.value.code == 2
    # A daemon that never tells the outcome: given up on after the capture and --outcome-timeout-s.
    started = time.monotonic()
    code, _ = run(
        [
            "--control",
            endpoint,
            "--publish",
            _silent_publisher(),
            "calibrate",
            "wand",
            "--seconds",
            "0.5",
            "--outcome-timeout-s",
            "0.5",
        ]
    )
    assert code == EXIT_TIMEOUT and 1.0 <= time.monotonic() - started < 5
    assert "no outcome within 0.5 s after the capture" in capsys.readouterr().err


def test_the_client_starts_without_the_daemons_numerical_libraries():
    """mocapctl imports the wire's messages, not the stages behind them: a `mocapctl status` typed in a shell
    should not wait for SciPy and OpenCV to load (they took 0.9 s of its 1.1 s start-up here)."""
    code = "import sys, mocapd.daemon.cli.mocapctl; print(sorted({'scipy', 'cv2'} & set(sys.modules)))"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"


def test_frame_gaps_count_the_frames_missed_the_gaps_and_restarts():
    gaps = FrameGaps()
    assert [gaps.see(f) for f in (0, 1, 2, 5, 6, 10, 0, 1, 3)] == [0, 0, 0, 2, 0, 3, 0, 0, 1]
    assert gaps.summary() == {"received": 9, "missed": 6, "gaps": 3, "restarts": 1}
    assert gaps.line("pose") == "pose: 9 received here, 6 missed in 3 gaps, 1 restarts of the frame numbers"


class _SlowOut(io.StringIO):
    """A terminal that stops reading for ``stall_s`` after the first line: the subscriber falls behind."""

    def __init__(self, stall_s: float):
        super().__init__()
        self.stall_s = stall_s

    def write(self, text: str) -> int:
        if self.stall_s and self.tell():
            time.sleep(self.stall_s)
            self.stall_s = 0
        return super().write(text)


def test_a_subscriber_that_falls_behind_sees_its_losses_as_gaps_that_publish_dropped_does_not_count(capsys):
    """ZeroMQ's PUB drops for a subscriber that is send_hwm messages behind and says nothing: the publisher's
    ``dropped`` stays 0, and ``mocapctl tail`` reports the gaps it saw on stderr."""
    pub = Publisher(PublishConfig(endpoint=LOOPBACK_ANY, send_hwm=4))
    stop = threading.Event()
    k, _ = kinematics()

    def loop():
        frame = 0
        while not stop.is_set():
            pub.publish(messages.pose(frame_set(frame), k, stats(), t_publish_ns=time.monotonic_ns()))
            frame += 1
            time.sleep(0.0002)

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    try:
        out = _SlowOut(stall_s=1.5)
        assert main(["--publish", pub.endpoint, "tail", "pose", "--count", "3000"], out=out) == 0
    finally:
        stop.set()
        thread.join(timeout=2)
        sent, dropped = pub.sent, pub.dropped
        pub.close()
    frames = [json.loads(line)["frame"] for line in out.getvalue().splitlines()]
    missed = sum(b - a - 1 for a, b in zip(frames, frames[1:]))
    err = capsys.readouterr().err.splitlines()
    assert missed > 0 and dropped == 0 and sent > len(frames)
    assert err[-1] == f"mocapctl tail: pose: 3000 received here, {missed} missed in {len(err) - 1} gaps"
    assert all(" missed here (" in line for line in err[:-1])
    print(f"\n{sent} poses published, {len(frames)} received, {missed} missed here; publish.dropped {dropped}")


def test_status_can_say_what_a_subscriber_received_and_missed(control, publishing):
    endpoint, _ = control
    code, out = run(["--control", endpoint, "--publish", publishing, "status", "--listen-s", "0.5"])
    heard = json.loads(out)["subscriber"]
    assert code == 0 and heard["listened_s"] == 0.5 and heard["received"] > 20
    assert heard["missed"] == heard["gaps"] == 0
    code, out = run(["--control", endpoint, "status"])
    assert "subscriber" not in json.loads(out)


def test_act_commands_find_the_token_by_each_route_and_read_commands_need_none(control, monkeypatch, tmp_path, capsys):
    """--token-file, then the control.token_file of --config, then $MOCAPD_TOKEN_FILE, then the defaults
    ($XDG_RUNTIME_DIR/mocapd-control.token, /run/mocapd/control.token); a token file that is missing or holds
    another token is an error naming it, and nothing is done."""
    endpoint, daemon = control
    token = token_file.read(Path(os.environ[TOKEN_FILE_ENV]))
    right, wrong = tmp_path / "right.secret", tmp_path / "wrong.secret"
    right.write_text(token + "\n")
    wrong.write_text("not-the-daemons\n")
    config = tmp_path / "lab.toml"
    config.write_text(f'[control]\nendpoint = "{endpoint}"\ntoken_file = "{right}"\n')
    plain = tmp_path / "plain.toml"
    plain.write_text(f'[control]\nendpoint = "{endpoint}"\n')
    session = tmp_path / "xdg"
    session.mkdir()

    def record(*options: str) -> int:
        daemon.recording = None
        return run(["--control", endpoint, *options, "record", "start", "route-3"])[0]

    assert record("--token-file", str(right)) == 0 and daemon.recording == "route-3"
    assert record("--token-file", str(wrong), "--config", str(config)) == EXIT_ERROR  # the option comes first
    assert "record-start acts on the daemon and needs its token" in capsys.readouterr().err
    monkeypatch.setenv(TOKEN_FILE_ENV, str(wrong))
    assert record("--config", str(config)) == 0  # the config's comes before the variable
    assert record("--config", str(plain)) == EXIT_ERROR  # a config without one: the variable's
    assert daemon.recording is None and str(wrong) in capsys.readouterr().err
    monkeypatch.setenv(TOKEN_FILE_ENV, str(right))
    assert record() == 0
    monkeypatch.delenv(TOKEN_FILE_ENV)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(session))  # a daemon run by hand by this user
    monkeypatch.delenv("RUNTIME_DIRECTORY", raising=False)
    if not token_file.SERVICE_PATH.exists():
        assert record() == EXIT_ERROR
        err = capsys.readouterr().err
        assert err.startswith(
            "mocapctl record start: error: record-start needs the daemon's control token: cannot read "
            f"the control token from {session}/mocapd-control.token: No such file or directory"
        )
        assert f"(looked for {session}/mocapd-control.token, /run/mocapd/control.token)" in err
    (session / "mocapd-control.token").write_text(token)
    assert record() == 0 and daemon.recording == "route-3"
    (session / "mocapd-control.token").unlink()
    monkeypatch.setenv(TOKEN_FILE_ENV, str(tmp_path / "missing.token"))
    daemon.stopping.clear()
    assert run(["--control", endpoint, "status"])[0] == 0  # status needs none
    assert run(["--control", endpoint, "description"])[0] == 0
    assert run(["--control", endpoint, "shutdown"])[0] == EXIT_ERROR and not daemon.stopping.is_set()
    assert (
        f"shutdown needs the daemon's control token: cannot read the control token from {tmp_path}/missing.token"
        in capsys.readouterr().err
    )
