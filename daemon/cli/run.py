"""mocapd run: the daemon, with the cameras and trigger board a config file names (--config FILE), or with the
embedded simulator (--sim: 8 simulated 1280×1024 cameras on the emulated trigger board at 200 Hz, the bundled
walking trial looping, and the subject calibrated from its static pose at start; no hardware, no file).

Signals: SIGTERM and SIGINT stop cleanly (the trigger stops, the cameras close, the sockets close); SIGHUP loads the
calibration and subject files of the configuration again. Exit codes: 0 after a clean stop (a signal or the
shutdown command), 1 when the daemon cannot start (a bad config, a device that is not there: the message names
it), 2 for bad command-line usage, 3 when an internal error stopped it (systemd restarts it).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

import zmq

from mocapd.daemon.core import config, realtime, worker
from mocapd.daemon.core.config import CameraConfig, DaemonConfig
from mocapd.daemon.core.errors import ConfigError
from mocapd.daemon.rig import calfile
from mocapd.daemon.service.nodes import parse_node_url
from mocapd.daemon.service.runtime import Runtime
from mocapd.daemon.stages.model.markerset import load_markerset
from mocapd.daemon.stages.model.subject import load_subject
from mocapd.daemon.wire import token_file
from mocapd.drivers.camera import Camera
from mocapd.drivers.registry import camera_for_url
from mocapd.drivers.trigger import TriggerBoard, TriggerSettings

from . import bridges
from .options import renamed

log = logging.getLogger(__name__)

SWITCH_INTERVAL_S = 0.0005
"""How long a thread may hold the GIL while others wait (Python's default is 5 ms, which would let one busy
camera thread delay a frame set by more than a trigger period)."""
SIM_TRIGGER = "sim-trigger://"
SIM_STATIC_S = 0.5
"""The simulated subject stands still for its first 2 s; the static calibration takes this much of it."""
SIM_DEADLINE_MS = 250.0
"""The least frame-set deadline under the simulator, ms. Its frames of one pulse come one camera after another (one
process renders them all, on the host's cores, and the camera threads detect them there too), the last one well
after the 20 ms a set of real cameras waits for."""
SIM_WALK_RATE_HZ = 50.0
"""Below this rate the simulated subject walks proportionally slower (``SimSpec.walk_speed``), so that it moves no
further between two frames than at this rate: tracking a walk needs 50 Hz or more, and the simulator keeps up with
less on a small machine."""
SIM_FRAME_BUFFERS = 16
"""Each simulated camera renders into a pool of this many buffers (``SimSpec.frame_buffers``), as drivers do (the
Aravis driver's default is 16 too): a camera thread may fall 80 ms behind at 200 Hz without losing a frame
(docs/simulator.md)."""
SIM_RENDER_PROCESSES = 1
"""The simulated cameras' frames are rendered by this many worker processes (``SimSpec.render_processes``), as a
real camera's are made outside the daemon's interpreter. One computes each instant's truth once for all the cameras
and renders the requests waiting for it together, for less CPU than two (docs/simulator.md, "When a frame is
delivered")."""


def sim_config(base: DaemonConfig, *, rate_hz: float | None = None) -> tuple[DaemonConfig, object]:
    """``base`` with the simulator's cameras (but those ``capture.cameras`` names as camera nodes', which stay
    theirs: the nodes simulate them, wired to the board by ``capture.sim_cable``), board (``capture.trigger`` if it
    is a ``sim-trigger://`` URL, which may inject faults) and calibration (at ``rate_hz``, default
    ``capture.rate_hz``), a deadline of at least :data:`SIM_DEADLINE_MS`, and the subject calibrated at start (in
    the walk, and written to ``model.subject`` when it is set, unless ``model.subject`` is set without
    ``pipeline.calibrate_subject``: then it names the subject file to identify the subject by; nor with
    ``model.template``; the wand scene has no subject); without a scenario file (``capture.sim``), the default world
    with buffer pools, render processes and a walk slowed below :data:`SIM_WALK_RATE_HZ`; and the world (installed,
    so that ``sim://`` and ``sim-trigger://`` resolve to it; :meth:`~mocapd.sim.world.SimWorld.close` it after
    use), whose render workers run under ``SCHED_IDLE`` when the frame path is real-time
    (``pipeline.realtime_priority``, if it is permitted), and at nice 10 beside a daemon at normal priority, whose
    threads would starve them under ``SCHED_IDLE`` (docs/daemon.md)."""
    from mocapd.sim.world import SimSpec, SimWorld, install, load_spec

    rate_hz = rate_hz or base.capture.rate_hz
    trigger = base.capture.trigger if (base.capture.trigger or "").startswith(SIM_TRIGGER) else SIM_TRIGGER
    spec = (
        load_spec(base.capture.sim)
        if base.capture.sim
        else SimSpec(
            frame_buffers=SIM_FRAME_BUFFERS,
            render_processes=SIM_RENDER_PROCESSES,
            walk_speed=min(1.0, rate_hz / SIM_WALK_RATE_HZ),
        )
    )
    world = SimWorld(spec, realtime=True, beside_realtime=realtime.permitted(base.pipeline.realtime_priority))
    unknown = [cid for cid in base.detect.cameras if cid not in [c.id for c in world.cameras]]
    if unknown:
        world.close()
        raise ConfigError(
            f"detect.cameras.{unknown[0]}: the simulator has no camera {unknown[0]!r} (it has "
            f"{', '.join(c.id for c in world.cameras)})"
        )
    install(world)
    remote = {c.id: c.url for c in base.capture.cameras if parse_node_url(c.url) is not None}
    capture = dataclasses.replace(
        base.capture,
        cameras=tuple(CameraConfig(c.id, remote.get(c.id, f"sim://{c.id}")) for c in world.cameras),
        trigger=trigger,
        rate_hz=rate_hz,
        calibration=None,
    )
    static_frames = max(10, round(SIM_STATIC_S * rate_hz))
    calibrate = spec.scene == "walk" and (
        base.pipeline.calibrate_subject or not (base.model.subject or base.model.template)
    )
    pipeline = dataclasses.replace(base.pipeline, calibrate_subject=calibrate, static_frames=static_frames)
    sync = dataclasses.replace(base.sync, mode="hardware", deadline_ms=max(base.sync.deadline_ms, SIM_DEADLINE_MS))
    return dataclasses.replace(base, capture=capture, pipeline=pipeline, sync=sync), world


def build(cfg: DaemonConfig, *, calibration: calfile.Calibration | None = None) -> Runtime:
    """The runtime for ``cfg`` (nothing opened yet): its cameras opened by URL, but the camera nodes'
    (``node://NODE/CAMID``), which their nodes serve. ConfigError for a config that names no cameras or no
    calibration; the calibration, marker set and subject files are read here, so that their errors come first."""
    cap = cfg.capture
    if not cap.cameras:
        raise ConfigError("capture.cameras: no camera configured ([[capture.cameras]] with id and url)")
    if calibration is None:
        if cap.calibration is None:
            raise ConfigError("capture.calibration: no calibration file configured")
        calibration = calfile.load(cap.calibration)
    calibration = calibration.running([c.id for c in cap.cameras], cap.calibration or "the calibration")
    markerset = load_markerset(cfg.model.markerset)
    subject = None
    if cfg.model.subject and not cfg.pipeline.calibrate_subject:
        subject = load_subject(cfg.model.subject, markerset)
    remote = {c.id: node for c in cap.cameras if (node := parse_node_url(c.url)) is not None}
    cameras = [camera_for_url(c.url, camera_id=c.id) for c in cap.cameras if c.id not in remote]
    if any(c.finite for c in cameras):
        cfg = recorded_rig(cfg, cameras)
    board = None
    if cfg.sync.mode == "hardware":
        if cap.trigger is None:
            raise ConfigError("capture.trigger: hardware sync needs the trigger board's URL")
        board = TriggerBoard(cap.trigger, TriggerSettings(rate_hz=cap.rate_hz))
    return Runtime(cfg, calibration, cameras, markerset, board=board, subject=subject, remote=remote)


def recorded_rig(cfg: DaemonConfig, cameras: Sequence[Camera]) -> DaemonConfig:
    """``cfg`` for a rig of recordings (``file://`` cameras, none looping): frame sets by the frames' index in the
    recordings (``sync.mode = "index"``), at the recordings' own rate (``capture.rate_hz`` for image sequences that
    give none). ConfigError when live cameras are among them, or when the recordings' rates differ."""
    live = [c.url for c in cameras if not c.finite]
    if live:
        raise ConfigError(
            f"capture.cameras: recordings (file://, without loop) cannot run beside live cameras: {', '.join(live)}"
        )
    for c in cameras:
        c.configure(rate_hz=cfg.capture.rate_hz)
    rates = {c.camera_id: c.rate_hz for c in cameras}
    if len(set(rates.values())) > 1:
        raise ConfigError(
            "capture.cameras: the recordings' rates differ: "
            + ", ".join(f"{cid} {rate:g} Hz" for cid, rate in rates.items())
        )
    rate_hz = rates[cameras[0].camera_id]
    log.info('%d recordings at %g Hz: frame sets by their frames\' index (sync.mode = "index")', len(cameras), rate_hz)
    return dataclasses.replace(
        cfg, sync=dataclasses.replace(cfg.sync, mode="index"), capture=dataclasses.replace(cfg.capture, rate_hz=rate_hz)
    )


def _run(args: argparse.Namespace) -> int:
    if not args.sim and not args.config:
        raise ConfigError("mocapd run needs --config FILE or --sim")
    cfg = config.load(DaemonConfig, args.config) if args.config else DaemonConfig()
    if not args.sim:
        if args.rate_hz:
            cfg = dataclasses.replace(cfg, capture=dataclasses.replace(cfg.capture, rate_hz=args.rate_hz))
        return serve(build(cfg), record=args.record, config_path=args.config)
    from mocapd.sim.trigger_cable import CableOut

    cfg, world = sim_config(cfg, rate_hz=args.rate_hz)
    context = zmq.Context()
    cable = None
    try:
        if cfg.capture.sim_cable:
            cable = CableOut(world, cfg.capture.sim_cable, context=context)
        return serve(build(cfg, calibration=world.calibration()), record=args.record, config_path=args.config)
    finally:
        if cable is not None:
            cable.close()
        context.term()
        world.close()


def serve(runtime: Runtime, *, record: str | None = None, config_path: Path | None = None) -> int:
    """Start ``runtime`` (recording from the start into session ``record``, if given) and run it until a signal,
    the ``shutdown`` command or (a replay) its end; the exit code. SIGHUP reloads the calibration and subject
    files. The control token is in ``control.token_file`` from before the control socket answers until the daemon
    has stopped. The bridges the configuration enables run beside it, reading ``config_path``."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    hangup = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: runtime.shutdown()) for sig in (signal.SIGTERM, signal.SIGINT)}
    previous[signal.SIGHUP] = signal.signal(signal.SIGHUP, lambda *_: hangup.set())
    control = runtime.control
    children = []
    try:
        token_file.create(control.token_file, control.token)
        log.info("control token in %s", control.token_file)
        if record:
            runtime.commands.record_start(record)
        runtime.start()
        children = bridges.start(runtime.config, config_path, runtime.processor.endpoint, runtime.control.endpoint)
        worker.settled()
        while not runtime.wait(timeout_s=0.2):
            if hangup.is_set():
                hangup.clear()
                log.info("SIGHUP: loading the calibration and the subject again")
                runtime.loading.reload()
    finally:
        bridges.stop(children)
        runtime.close()
        token_file.remove(control.token_file, control.token)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if runtime.failed:
        log.error("stopped after an internal error")
        return 3
    log.info("stopped")
    return 0


def register(commands: argparse._SubParsersAction) -> None:
    p = commands.add_parser(
        "run",
        help="run the daemon: capture, reconstruct, publish",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--config", type=Path, metavar="FILE", help="the daemon's TOML file (docs/configuration.md)")
    p.add_argument(
        "--sim",
        action="store_true",
        help="run the embedded simulator instead of the cameras and board the config names",
    )
    renamed(p, "--rate-hz", "--rate", type=float, metavar="HZ", help="the trigger rate, overriding capture.rate_hz")
    p.add_argument(
        "--record",
        metavar="NAME",
        help="record from the start into record.directory/NAME (replays it exactly: docs/recording.md)",
    )
    p.set_defaults(func=_run)
