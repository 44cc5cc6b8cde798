"""Jobs: the job table on its own, and the long commands of a running daemon (the runtime of ``mocapd run --sim`` in
this process, on a rig of cameras named for where they stand) over its real control socket: the control thread
answers while a job runs, ``cancel`` releases what the job holds (the worker's static capture stops keeping frame
sets, a wand capture is dropped and said so on the ``calibration`` topic), a job past its timeout fails with
``timeout`` and is released the same way, and a file that does not load fails its job naming the file."""

from __future__ import annotations

import json
import threading
import time

import pytest
import zmq
from daemon_support import RATE_HZ, SMALL, SYNC
from message_support import job_outcome, request, validate
from zmq_support import LOOPBACK_ANY, subscriber

from mocapd.daemon.cli import run
from mocapd.daemon.core import config
from mocapd.daemon.core.config import DaemonConfig
from mocapd.daemon.rig import calfile
from mocapd.daemon.service.control import CommandError
from mocapd.daemon.service.jobs import HISTORY, Jobs
from mocapd.daemon.wire import messages
from mocapd.sim import world as sim_world
from mocapd.sim.rig import RigSpec, ring

NAMES = ("south", "south-east", "east", "north-east", "north", "north-west", "west", "south-west")
"""The rig's cameras, where they stand around the volume: not the simulator's default ids (cam0...)."""


# --- the job table ---------------------------------------------------------------------------------------------------


def test_the_table_keeps_the_last_finished_jobs_only_and_says_so():
    jobs = Jobs()
    ids = [jobs.start("load-subject", {"path": f"/lab/s{n}.toml"}, timeout_s=5).id for n in range(HISTORY + 3)]
    assert ids == list(range(1, HISTORY + 4))
    for job_id in ids:
        assert jobs.settle(job_id, lambda: {"ok": True}).state == "done"
    assert jobs.settle(ids[0], lambda: 1 / 0) is None  # over: its outcome is not even run
    assert [j.id for j in jobs.jobs()] == ids[3:]
    with pytest.raises(CommandError, match=f"job {ids[0]} ended long ago: only the last {HISTORY} finished jobs"):
        jobs.get(ids[0])
    with pytest.raises(CommandError, match=f"job: no job 99: the last one started is job {ids[-1]}"):
        jobs.get(99)
    first = jobs.start("calibrate-wand", {}, timeout_s=5, exclusive=True)
    with pytest.raises(
        CommandError,
        match=f"calibrate-wand: job {first.id} is running already: wait for it to end, "
        rf"or cancel it \(cancel id={first.id}\)",
    ):
        jobs.start("calibrate-wand", {}, timeout_s=5, exclusive=True)
    assert jobs.start("load-calibration", {}, timeout_s=5, exclusive=True).id == first.id + 1


def test_a_job_being_finished_cannot_be_cancelled_and_one_cancelled_meanwhile_keeps_no_outcome():
    jobs = Jobs()
    released: list[messages.Job] = []
    job = jobs.start("load-calibration", {"path": "/lab/rig-b.toml"}, timeout_s=5, release=released.append)
    applying, applied = threading.Event(), threading.Event()

    def apply():
        applying.set()
        applied.wait(5)
        return {"cameras": list(NAMES)}

    settling = threading.Thread(target=lambda: jobs.settle(job.id, apply))
    settling.start()
    assert applying.wait(5)
    with pytest.raises(CommandError, match=f"cancel: job {job.id} \\(load-calibration\\) is being finished"):
        jobs.cancel(job.id)
    applied.set()
    settling.join(5)
    assert jobs.get(job.id).state == "done" and jobs.get(job.id).result == {"cameras": list(NAMES)}
    other = jobs.start("load-calibration", {"path": "/lab/rig-c.toml"}, timeout_s=5, release=released.append)
    assert jobs.cancel(other.id).state == "cancelled"
    assert jobs.settle(other.id, lambda: {"cameras": []}) is None and jobs.fail(other.id, RuntimeError()) is None
    assert [j.id for j in released] == [other.id] and jobs.get(other.id).error == (
        "cancelled",
        "cancelled by the cancel command",
    )


def test_many_threads_starting_and_ending_jobs_get_distinct_ids_and_a_bounded_history():
    jobs = Jobs()
    ids: list[int] = []

    def work():
        for _ in range(50):
            job = jobs.start("load-subject", {}, timeout_s=5)
            ids.append(job.id)
            jobs.settle(job.id, lambda: None)

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert sorted(ids) == list(range(1, 201))
    listed = jobs.jobs()
    assert len(listed) == HISTORY and all(j.state == "done" for j in listed)


# --- the daemon ------------------------------------------------------------------------------------------------------


def _rig() -> str:
    """The small scenario, its cameras named :data:`NAMES`, where the ring puts them, and the subject
    standing still all along (so that every static capture can be labelled)."""
    tables = "".join(
        f'[[rig.camera]]\nid = "{name}"\nposition_mm = {list(p.position_mm)}\nlook_at_mm = {list(p.look_at_mm)}\n'
        for name, p in zip(NAMES, ring(RigSpec()))
    )
    return "static_s = 3600.0\n" + SMALL + tables


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    """The runtime of ``mocapd run --sim`` on that rig, started, with its subject calibrated at start;
    a function that sends one control request and returns its reply; and its folder."""
    tmp = tmp_path_factory.mktemp("jobs")
    (tmp / "scenario.toml").write_text(_rig())
    cfg = config.loads(
        DaemonConfig,
        f'[publish]\nendpoint = "{LOOPBACK_ANY}"\n[control]\nendpoint = "{LOOPBACK_ANY}"\n'
        f'[capture]\nsim = "{tmp / "scenario.toml"}"\ncalibrations = "{tmp}"\n'
        f'[model]\nsubjects = "{tmp}"\n'
        f'[record]\ndirectory = "{tmp / "sessions"}"\n' + SYNC,
        source="test",
    )
    cfg, world = run.sim_config(cfg, rate_hz=RATE_HZ)
    calfile.save(world.calibration(), tmp / "rig.toml")
    runtime = run.build(cfg, calibration=world.calibration())
    ctx = zmq.Context()

    def ask(cmd: str, args: dict | None = None) -> messages.Reply:
        with ctx.socket(zmq.REQ) as req:
            req.setsockopt(zmq.LINGER, 0)
            req.connect(runtime.control.endpoint)
            req.send(request(cmd, args, token=runtime.control.token))
            assert req.poll(10_000), f"no reply to {cmd} within 10 s"
            return messages.parse_reply(req.recv())

    runtime.start()
    try:
        _until(lambda: ask("status").result["stages"]["processing"]["labelled"] == 1, what="the subject labelled")
        yield runtime, ask, tmp, ctx
    finally:
        runtime.shutdown()
        runtime.close()
        ctx.destroy(linger=0)
        world.close()
        sim_world.install(None)


def _until(condition, *, what: str, timeout_s: float = 90.0):
    """Wait for ``condition()`` to be true (asked every 0.1 s); AssertionError naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not (value := condition()):
        assert time.monotonic() < deadline, f"not {what} within {timeout_s} s"
        time.sleep(0.1)
    return value


def _status(ask) -> dict:
    status = ask("status").result
    validate("status", {"schema_version": messages.SCHEMA_VERSION, **status})
    return status


def _listed(status: dict, job_id: int) -> dict:
    return next(j for j in status["jobs"] if j["id"] == job_id)


@pytest.mark.slow
def test_a_static_capture_job_ends_with_its_capture_and_its_subject_saved_where_asked(daemon):
    runtime, ask, tmp, _ = daemon
    subject = tmp / "subjects-a" / "lab-subject-a.toml"
    subject.parent.mkdir()
    job = job_outcome(ask, ask("calibrate-subject", {"frames": 30, "path": str(subject)}))
    assert job["state"] == "done", job
    result = job["result"]
    assert (result["frames"], result["calibrated"], result["path"], result["missing"]) == (30, True, str(subject), [])
    assert result["markers"] == len(runtime.markerset.names) and subject.exists()
    loaded = job_outcome(ask, ask("load-subject", {"path": str(subject)}))
    assert loaded["state"] == "done" and loaded["result"]["path"] == str(subject) and loaded["result"]["labelled"]
    assert _status(ask)["stages"]["processing"]["static_frames"] == 0


@pytest.mark.slow
def test_control_answers_while_a_static_capture_runs_and_cancel_stops_the_workers_capture(daemon):
    runtime, ask, tmp, _ = daemon
    subject = tmp / "subjects" / "lab-subject-b.toml"
    subject.parent.mkdir()
    frames = int(8 * RATE_HZ)  # 8 s standing still: far longer than what follows takes
    reply = ask("calibrate-subject", {"frames": frames, "path": str(subject)})
    assert reply.ok, reply
    job = reply.result["job"]
    assert (job["kind"], job["state"], job["args"]) == (
        "calibrate-subject",
        "running",
        {"frames": frames, "path": str(subject)},
    )
    again = ask("calibrate-subject", {"frames": 20})
    assert (again.ok, again.code) == (False, "failed") and f"job {job['id']} is running already" in again.message
    assert _listed(_status(ask), job["id"])["state"] == "running"
    recording = ask("record-start", {"name": "during-the-static-capture"})
    assert recording.ok, recording
    status = _status(ask)
    assert status["recording"] and _listed(status, job["id"])["state"] == "running"
    assert ask("record-stop").ok and not _status(ask)["recording"]
    held = _until(lambda: _status(ask)["stages"]["processing"]["static_frames"], what="the worker capturing")
    more = _until(
        lambda: (n := _status(ask)["stages"]["processing"]["static_frames"]) > held and n,
        what="the worker's capture growing",
    )
    assert ask("job", {"id": job["id"]}).result["job"]["state"] == "running"

    cancelled = ask("cancel", {"id": job["id"]}).result["job"]
    assert (cancelled["state"], cancelled["error"]["code"]) == ("cancelled", "cancelled")
    _until(lambda: _status(ask)["stages"]["processing"]["static_frames"] == 0, what="the worker's capture given up")
    after = _status(ask)["frames"]
    status = _until(
        lambda: (s := _status(ask))["frames"] >= after + 2 * RATE_HZ and s,  # 2 s of frame sets
        what="frame sets going on",
    )
    assert status["stages"]["processing"]["static_frames"] == 0, "the worker kept capturing after the cancel"
    assert _listed(status, job["id"])["state"] == "cancelled" and not subject.exists()
    print(
        f"\nthe worker held {held} then {more} frame sets of the capture; none after the cancel, over "
        f"{status['frames'] - after} frame sets"
    )


@pytest.mark.slow
def test_a_job_past_its_timeout_fails_with_timeout_and_its_capture_is_given_up(daemon):
    _, ask, _, _ = daemon
    reply = ask("calibrate-subject", {"frames": int(5 * RATE_HZ), "job_timeout_s": 1.5})
    job = job_outcome(ask, reply)
    assert job["state"] == "failed" and job["error"] == {
        "code": "timeout",
        "message": "calibrate-subject: not over within its timeout of 1.5 s",
    }
    _until(lambda: _status(ask)["stages"]["processing"]["static_frames"] == 0, what="the timed-out capture given up")
    reply = ask("cancel", {"id": job["id"]})
    assert (reply.ok, reply.code) == (
        False,
        "failed",
    ) and reply.message == f"cancel: job {job['id']} (calibrate-subject) is over: failed (timeout)"


@pytest.mark.slow
def test_files_load_as_jobs_and_a_bad_one_fails_its_job_naming_the_file(daemon):
    _, ask, tmp, _ = daemon
    job = job_outcome(ask, ask("load-calibration", {"path": str(tmp / "rig.toml")}))
    assert job["state"] == "done" and job["result"] == {"path": str(tmp / "rig.toml"), "cameras": list(NAMES)}
    broken = tmp / "lab-subject-c.toml"
    broken.write_text("[subject]\nmarkerset = \n")
    job = job_outcome(ask, ask("load-subject", {"path": str(broken)}))
    assert job["state"] == "failed" and job["error"]["code"] == "failed" and str(broken) in job["error"]["message"]
    missing = ask("load-subject", {"path": str(tmp / "nowhere.toml")})  # refused before any job starts
    assert (missing.ok, missing.code) == (False, "failed") and missing.message.startswith(f"{tmp / 'nowhere.toml'}: ")
    last = _status(ask)["jobs"][-1]["id"]
    for cmd in ("job", "cancel"):
        reply = ask(cmd, {"id": last + 5})
        assert (reply.ok, reply.code) == (
            False,
            "failed",
        ) and reply.message == f"{cmd}: no job {last + 5}: the last one started is job {last}", reply.message


@pytest.mark.slow
def test_a_cancelled_wand_calibration_drops_its_capture_and_says_so_on_the_calibration_topic(daemon):
    runtime, ask, tmp, ctx = daemon
    sub = subscriber(ctx, runtime.processor.endpoint, messages.CALIBRATION)
    try:
        reply = ask("calibrate-wand", {"seconds": 60, "output": str(tmp / "wand-b.toml")})
        assert reply.ok, reply
        job, run_ = reply.result["job"], reply.result["run"]
        assert reply.result["cameras"] == list(NAMES) and job["args"]["seconds"] == 60
        _until(lambda: (_status(ask)["calibration"] or {}).get("run") == run_, what="the wand capture's progress")
        cancelled = ask("cancel", {"id": job["id"]}).result["job"]
        assert cancelled["state"] == "cancelled"
        progress = _until(
            lambda: sub.poll(100) and (m := json.loads(sub.recv_multipart()[1]))["phase"] != "capturing" and m,
            what="the wand run's outcome",
        )
        assert (progress["run"], progress["phase"], progress["error"]) == (
            run_,
            "failed",
            f"job {job['id']} was cancelled",
        )
        assert _status(ask)["calibration"]["phase"] == "failed"
        follow = ask("calibrate-wand", {"seconds": 60, "output": str(tmp / "wand-c.toml")})  # nothing left running
        assert follow.ok, follow
        assert ask("cancel", {"id": follow.result["job"]["id"]}).result["job"]["state"] == "cancelled"
    finally:
        sub.close()
    assert not (tmp / "wand-b.toml").exists()
