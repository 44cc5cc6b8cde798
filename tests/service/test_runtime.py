"""The runtime in this process, on the simulator: frame sets checked against what really exposed each frame, while
the trigger line is garbled and stalls."""

from __future__ import annotations

import time

import pytest
from daemon_support import RATE_HZ, SMALL, SYNC, keep_frame_sets
from zmq_support import LOOPBACK_ANY

from mocapd.daemon.cli import run
from mocapd.daemon.core import config
from mocapd.daemon.core.config import DaemonConfig
from mocapd.sim import world as sim_world

pytestmark = pytest.mark.slow


@pytest.fixture
def sim_runtime(tmp_path):
    """A runtime of ``mocapd run --sim`` (the small rig) with a trigger line that garbles 5 % of its lines and
    stalls for 1.5 s after 60 pulses; every frame set it processes is kept."""
    (tmp_path / "scenario.toml").write_text(SMALL)
    cfg = config.loads(
        DaemonConfig,
        f'[publish]\nendpoint = "{LOOPBACK_ANY}"\n[control]\nendpoint = "{LOOPBACK_ANY}"\n'
        f'[capture]\nsim = "{tmp_path / "scenario.toml"}"\n'
        'trigger = "sim-trigger://?seed=2&garble=0.05&stall_after=60&stall_s=1.5"\n' + SYNC,
        source="test",
    )
    cfg, world = run.sim_config(cfg, rate_hz=RATE_HZ)
    runtime = run.build(cfg, calibration=world.calibration())
    sets = keep_frame_sets(runtime)
    yield runtime, world, sets
    runtime.close()
    world.close()
    sim_world.install(None)


def test_a_garbled_and_stalling_trigger_line_is_counted_and_never_mixes_frame_sets(sim_runtime):
    runtime, world, sets = sim_runtime
    runtime.start()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (runtime.board.stats.stalls and len(sets) > 8 * RATE_HZ):
        time.sleep(0.2)
    status = runtime.status()
    runtime.shutdown()
    runtime.close()
    trigger = status.trigger
    assert trigger.stalls == 1 and trigger.garbled > 0 and trigger.lost_reports > 0, trigger
    assert len(sets) > 8 * RATE_HZ and [fs.frame for fs in sets] == list(
        range(sets[0].frame, sets[0].frame + len(sets))
    )
    members = 0
    for fs in sets:
        for cid, c in zip(fs.camera_ids, fs.centroids):
            if c is not None:
                assert world.camera(cid).exposures[c.frame_id].pulse == fs.index, (cid, c.frame_id, fs.frame)
                members += 1
    assert members > 0.5 * len(sets) * len(runtime.camera_ids)
    assert sum(s.out_of_sync for s in status.cameras.values()) == 0


def test_a_processing_worker_that_dies_stops_the_daemon_as_a_failure(sim_runtime):
    runtime, _, sets = sim_runtime
    runtime.start()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(sets) < 5:
        time.sleep(0.1)
    assert len(sets) >= 5
    runtime.processor._process.kill()
    assert runtime.wait(timeout_s=30) and runtime.failed
