"""Every key of the daemon's config reaches the daemon. ``mocapd run --sim`` runs on a config that sets every key to
a value other than its default, and each of its processes (the daemon, its processing worker) records the keys whose
value mocapd's own code reads (not the config loader, nor ``dataclasses``) where it is not the default: a key that
nothing reads fails, as ``[log] level`` once did (validated, documented, and never applied), and so does one whose
stage is handed a default instead of the config's. And a config that cannot work (a camera's mask of another size)
stops the daemon as it is built, before any device is opened."""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import zmq.auth
from config_support import leaves, values
from conftest import ROOT
from daemon_support import SMALL, DaemonProcess

from mocapd.daemon.cli import run
from mocapd.daemon.core import config, worker
from mocapd.daemon.core.config import DaemonConfig
from mocapd.daemon.core.errors import ConfigError
from mocapd.sim import rig
from mocapd.sim import world as sim_world

UNREACHED = {
    "sync.mode": "mocapd run --sim runs hardware sync, whatever the file says (run.sim_config); "
    "tests/stages/test_assemble.py and tests/service/test_lab_cameras.py (a lab's config, software sync) run the "
    "other modes",
    "sync.software_tolerance_ms": "read by the software-sync assembler only (see sync.mode)",
    "capture.calibration": "mocapd run --sim uses the simulator's calibration instead (run.sim_config); "
    "tests/service/test_lab_cameras.py runs a lab's calibration file",
    **{
        f"{section}.{key}": "read by the bridge (mocapd qtm-rt, mocapd lsl), which this run does not start: two more "
        "processes starting beside the daemon delay the simulator's idle render workers past the standing start on "
        "a 2-core machine; tests/bridges/ run them from these sections (test_qtm_rt_run.py starts them from mocapd run)"
        for section, keys in (
            ("qtm_rt", ("enabled", "address", "port", "allow_remote", "max_clients", "send_buffer_kib")),
            ("lsl", ("enabled", "name", "source_id", "allow_remote", "events")),
        )
        for key in keys
    },
    **{
        f"nodes.{key}": "the nodes' socket is bound only when a camera is a node's (node://); "
        "tests/service/test_nodes_e2e.py and test_nodes_netns.py run them, with CURVE"
        for key in ("endpoint", "allow_remote", "insecure_remote", "curve_secret_key", "curve_clients")
    },
    **{
        f"web.{key}": "read by mocapd web, the browser display, not the daemon (tests/bridges/test_web.py)"
        for key in ("bind", "port", "rate_hz", "allow_remote", "token_file", "calibration")
    },
}
"""Keys the run below cannot reach, and why."""

READS = "MOCAPD_TEST_CONFIG_READS"
HOOK = f'''"""Installed by tests/core/test_config_reach.py: record in {READS} the config keys whose value mocapd's code
reads where it is not the key's default (so that a default object handed on instead of the config's is not taken
for it)."""
import os
import sys

if os.environ.get("{READS}"):
    import dataclasses
    from pathlib import Path

    from config_support import tables
    from mocapd.daemon.core import config

    _code = tuple(str(Path(config.__file__).parents[2] / d) + os.sep for d in ("daemon", "drivers", "sim"))
    _loader = config.__file__
    _seen = set()
    _out = open(Path(os.environ["{READS}"]) / f"{{os.getpid()}}.reads", "a", buffering=1)

    def _default(field):
        if field.default_factory is not dataclasses.MISSING:
            return field.default_factory()
        return field.default                        # (MISSING for a required key: any value is another)

    def _tracer(cls):
        defaults = {{f.name: _default(f) for f in dataclasses.fields(cls)}}

        def traced(self, name, _get=object.__getattribute__):
            value = _get(self, name)
            if name in defaults and (cls.__qualname__, name) not in _seen and value != defaults[name]:
                caller = sys._getframe(1).f_code.co_filename
                if caller.startswith(_code) and caller != _loader:
                    _seen.add((cls.__qualname__, name))
                    _out.write(f"{{cls.__qualname__}} {{name}}\\n")
            return value
        return traced

    for _cls in tables(config.DaemonConfig):
        _cls.__getattribute__ = _tracer(_cls)
'''

SCENARIO = (
    SMALL
    + """
[[faults]]
camera = "cam2"
vanish_at_s = 4.0
vanish_for_s = 1.0
[[faults]]
camera = "cam3"
vanish_at_s = 4.0
vanish_for_s = 1.0
[[faults]]
camera = "cam4"
vanish_at_s = 4.0
vanish_for_s = 1.0
[[faults]]
camera = "cam5"
vanish_at_s = 4.0
vanish_for_s = 1.0
"""
)
"""The small simulated rig, with half its cameras gone for a second while the subject walks: a camera is opened
again (``capture.reopen_interval_s``), and segments lost are found again (``tracking.reacquire_mm``)."""


def full_config(tmp: Path, *, bridges: bool = True) -> str:
    """A config (TOML text) that sets every key to a valid value other than its default, for ``mocapd run --sim``
    in ``tmp`` (its files there); without ``bridges``, the QTM RT and LSL bridges are not enabled."""
    for side in ("publish", "control"):
        (tmp / side / "clients").mkdir(parents=True)
        zmq.auth.create_certificates(tmp / side, "server")
        zmq.auth.create_certificates(tmp / side / "clients", "display")
    mask = np.zeros((512, 640), np.uint8)
    mask[:16, :16] = 255
    cv2.imwrite(str(tmp / "cam1.png"), mask)
    sockets = {
        side: f'endpoint = "tcp://0.0.0.0:*"\nallow_remote = true\ninsecure_remote = true\n'
        f'curve_secret_key = "{tmp / side / "server.key_secret"}"\ncurve_clients = "{tmp / side / "clients"}"'
        for side in ("publish", "control")
    }
    return f"""
[log]
level = "DEBUG"
[model]
markerset = "{ROOT / "daemon" / "stages" / "model" / "markersets" / "lower-extremity.toml"}"
subject = "{tmp / "subject.toml"}"
subjects = "{tmp / "subjects"}"
min_tracking_markers = 4
template = true
[sync]
mode = "software"
deadline_ms = 400.0
tolerance_us = 600.0
latency_ms = 3.0
software_tolerance_ms = 5.0
max_pending = 300
[publish]
{sockets["publish"]}
send_hwm = 300
description_interval_s = 0.5
[control]
{sockets["control"]}
max_request_bytes = 4096
token_file = "{tmp / "reach.token"}"
[capture]
calibration = "{tmp / "calibration.toml"}"
calibrations = "{tmp / "calibrations"}"
cameras = [{{ id = "cam0", url = "sim://cam0" }}, {{ id = "cam1", url = "sim://cam1" }}]
trigger = "sim-trigger://?seed=5"
rate_hz = 20.0
exposure_us = 400.0
gain_db = 1.0
frame_timeout_s = 2.0
reopen_interval_s = 0.3
sim = "{tmp / "scenario.toml"}"
sim_cable = "ipc://{tmp / "cable"}"
[pipeline]
inbox = 2048
frame_sets = 128
static_frames = 20
calibrate_subject = true
realtime_priority = 2
cpu_latency_us = 100
[record]
directory = "{tmp / "sessions"}"
fsync_interval_ms = 200.0
raw_cameras = ["cam0"]
raw_every = 5
[detect]
threshold_dn = 45
min_diameter_px = 2.2
max_diameter_px = 38.0
min_roundness = 0.68
min_split_roundness = 0.32
[detect.cameras.cam1]
threshold_dn = 43
min_diameter_px = 2.1
max_diameter_px = 39.0
min_roundness = 0.69
min_split_roundness = 0.31
mask = "{tmp / "cam1.png"}"
[correspond]
epipolar_px = 2.5
reprojection_px = 2.5
prediction_px = 12.0
separation_mm = 9.0
outlier_factor = 8.0
border_px = 3.0
refine_steps = 2
[labelling]
gate_mm = 160.0
gate_sigmas = 3.5
cluster_mm = 9.0
doubt_sigmas = 1.4
[tracking]
gate_mm = 27.0
coast_gate_mm = 42.0
coast_growth_mm = 4.0
coast_frames = 12
rigid_mm = 11.0
reacquire_mm = 420.0
track_frames = 12
[nodes]
endpoint = "tcp://0.0.0.0:*"
allow_remote = true
insecure_remote = true
curve_secret_key = "{tmp / "publish" / "server.key_secret"}"
curve_clients = "{tmp / "publish" / "clients"}"
[qtm_rt]
enabled = {str(bridges).lower()}
address = "127.0.0.2"
port = 0
allow_remote = true
max_clients = 8
send_buffer_kib = 512
[lsl]
enabled = {str(bridges).lower()}
name = "reach"
source_id = "reach"
allow_remote = true
events = false
[web]
bind = "0.0.0.0"
port = 8081
rate_hz = 30.0
allow_remote = true
token_file = "{tmp / "web.token"}"
calibration = "{tmp / "web-calibration.toml"}"
"""


def test_the_full_config_sets_every_key_to_another_value_than_its_default(tmp_path):
    cfg = config.loads(DaemonConfig, full_config(tmp_path), source="full")
    for path, owner, name in leaves(DaemonConfig):
        default = next(f.default for f in dataclasses.fields(owner) if f.name == name)
        found = values(cfg, path)
        assert found and default not in found, f"{path}: set it to another value than {default!r} above"
    assert set(UNREACHED) <= {path for path, _, _ in leaves(DaemonConfig)}


@pytest.mark.slow
def test_every_key_is_read_by_the_daemon_or_its_worker(tmp_path, monkeypatch):
    (tmp_path / "hook").mkdir()
    (tmp_path / "hook" / "sitecustomize.py").write_text(HOOK)
    (tmp_path / "reads").mkdir()
    monkeypatch.setenv(
        "PYTHONPATH",
        ":".join([str(tmp_path / "hook"), str(ROOT / "tests"), *filter(None, [os.environ.get("PYTHONPATH")])]),
    )
    monkeypatch.setenv(READS, str(tmp_path / "reads"))
    keys = {(owner.__qualname__, name): path for path, owner, name in leaves(DaemonConfig)}
    wanted = {key for key, path in keys.items() if path not in UNREACHED}
    daemon = DaemonProcess(tmp_path, scenario=SCENARIO)
    daemon.config_path.write_text(full_config(tmp_path, bridges=False))
    daemon.args = [*daemon.args[: daemon.args.index("--rate-hz")], "--record", "reach"]

    def read() -> set[tuple[str, str]]:
        return {
            tuple(line.split()) for f in (tmp_path / "reads").glob("*.reads") for line in f.read_text().splitlines()
        }

    with daemon:
        deadline = time.monotonic() + 90
        subject = tmp_path / "subject.toml"  # the automatic static capture's, once it is saved
        while not (wanted <= read() and subject.is_file()) and time.monotonic() < deadline:
            if daemon.process.poll() is not None:
                break
            time.sleep(0.5)
        assert daemon.stop() == 0, daemon.log()
    unread = sorted(keys[key] for key in wanted - read())
    assert not unread, f"keys nothing read: {', '.join(unread)}\n{daemon.log()}"
    assert subject.is_file(), daemon.log()  # the subject was calibrated, and saved


def test_a_mask_of_another_size_stops_the_daemon_at_build_before_any_device_or_worker(tmp_path, monkeypatch):
    cv2.imwrite(str(tmp_path / "cam1.png"), np.zeros((100, 100), np.uint8))
    world = sim_world.SimWorld(sim_world.SimSpec(rig=rig.RigSpec(cameras=2), render_processes=0))
    sim_world.install(world)
    cameras, made = [], run.camera_for_url

    def camera_for_url(url, **kwargs):
        cameras.append(made(url, **kwargs))
        return cameras[-1]

    monkeypatch.setattr(run, "camera_for_url", camera_for_url)
    monkeypatch.setattr(worker, "spawn", lambda *a, **kw: pytest.fail("a worker was started"))
    cfg = config.loads(
        DaemonConfig,
        '[sync]\nmode = "software"\n'
        '[[capture.cameras]]\nid = "cam0"\nurl = "sim://cam0"\n'
        '[[capture.cameras]]\nid = "cam1"\nurl = "sim://cam1"\n'
        f'[detect.cameras.cam1]\nmask = "{tmp_path / "cam1.png"}"\n',
        source="mocapd.toml",
    )
    try:
        with pytest.raises(
            ConfigError, match="^detect.cameras.cam1.mask: .*cam1.png is 100×100 px, expected the camera's 1280×1024$"
        ):
            run.build(cfg, calibration=world.calibration())
    finally:
        sim_world.install(None)
        world.close()
    assert len(cameras) == 2 and not any(c.is_open for c in cameras)
