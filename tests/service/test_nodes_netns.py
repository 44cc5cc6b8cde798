"""Camera nodes on a network of their own: the central daemon and three nodes each in a network namespace this test
creates (``ip netns``), the nodes' veth pairs on a bridge in the central daemon's, addresses of their own
(10.77.0.0/24), the link encrypted and its nodes allowed by key (CURVE, as any link off loopback must be): 7 of the 8
cameras split 3/3/1 beside one of the central daemon's own, then 24 centroid-only cameras split 8/8/8. The tests
reach the central daemon's publish and control sockets by ``ipc://`` (a socket file, which network namespaces do
not separate), as the simulated trigger cable does; CLOCK_MONOTONIC is shared too, so that the simulated cameras
of the nodes expose on the central daemon's pulses. Skipped where network namespaces cannot be made (not root, a
container without CAP_NET_ADMIN); the impaired link (``tc netem``) where the kernel has no netem queueing
discipline."""

from __future__ import annotations

import contextlib
import os
import re
import subprocess
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np
import pytest
import zmq
import zmq.auth
from daemon_support import RATE_HZ, DaemonProcess, collect
from node_support import NODE_SCENARIO, NodeProcess, central_extra, pulses_kept
from replay_support import content, replayed
from zmq_support import LOOPBACK_ANY

from mocapd.daemon.core.config import CaptureConfig
from mocapd.daemon.io.record.session import SessionReader
from mocapd.daemon.wire import messages
from mocapd.sim.world import SimWorld, load_spec

pytestmark = pytest.mark.slow

SPLIT = {
    "a": (("cam0", "east0"), ("cam1", "east1"), ("cam2", "east2")),
    "b": (("cam3", "west0"), ("cam4", "west1"), ("cam5", "west2")),
    "c": (("cam6", "north"),),
}
"""Each node's cameras: (the central daemon's id, the node's own). The central daemon's cam7 is its own (a local
simulated camera beside the nodes')."""
CENTRAL_ADDRESS = "10.77.0.1"
ENDPOINT = f"tcp://{CENTRAL_ADDRESS}:5572"
READMITTED_S = 1.0
SESSION = "netns"


def _command(*args: str) -> None:
    done = subprocess.run(args, capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(f"{' '.join(args)}: {done.stderr.strip()}")


def _ip(*args: str) -> None:
    _command("ip", *args)


@pytest.fixture(scope="module")
def network():
    """The namespaces: the central daemon's (a bridge at 10.77.0.1/24) and one per node (its veth ``eth0`` at
    10.77.0.(10+i)/24, its peer on the bridge); their names; deleted after."""
    tag = f"mc{os.getpid() % 100000}"
    central = f"{tag}-central"
    try:
        _ip("netns", "add", central)
    except (RuntimeError, FileNotFoundError) as e:
        pytest.skip(f"network namespaces cannot be made here (ip netns add: {e})")
    made = [central]
    try:
        _ip("-n", central, "link", "set", "lo", "up")
        _ip("-n", central, "link", "add", "br0", "type", "bridge")
        _ip("-n", central, "addr", "add", f"{CENTRAL_ADDRESS}/24", "dev", "br0")
        _ip("-n", central, "link", "set", "br0", "up")
        nodes = {}
        for i, name in enumerate(SPLIT):
            ns = f"{tag}-{name}"
            _ip("netns", "add", ns)
            made.append(ns)
            _ip("link", "add", f"{tag}{name}0", "netns", central, "type", "veth", "peer", "name", "eth0", "netns", ns)
            _ip("-n", central, "link", "set", f"{tag}{name}0", "master", "br0", "up")
            _ip("-n", ns, "addr", "add", f"10.77.0.{10 + i}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            _ip("-n", ns, "link", "set", "lo", "up")
            nodes[name] = ns
        yield central, nodes
    finally:
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def _keys(folder: Path) -> dict[str, str]:
    """CURVE key files: the central daemon's, each node's (in the allow-list ``folder/allowed``), and a rogue's."""
    allowed = folder / "allowed"
    allowed.mkdir(parents=True)
    files = {}
    for name in ("central", *SPLIT, "rogue"):
        public, secret = zmq.auth.create_certificates(folder, name)
        files[name], files[f"{name}_secret"] = public, secret
        if name in SPLIT:
            (allowed / f"{name}.key").write_bytes(Path(public).read_bytes())
    files["allowed"] = str(allowed)
    return files


def _in(ns: str, args: list[str]) -> None:
    args[:0] = ["ip", "netns", "exec", ns]


def _daemon(
    tmp_path: Path, central_ns: str, keys: dict[str, str], split: Mapping[str, Sequence[tuple[str, str]]], scenario: str
) -> DaemonProcess:
    """The central daemon in its namespace, simulating ``scenario`` (TOML text): the nodes' cameras as ``split``
    names them, its nodes' socket at :data:`ENDPOINT` over CURVE (the nodes allowed by key), its board's pulses on
    the simulated cable, its publish and control sockets on ``ipc://``, recording session :data:`SESSION`."""
    secure = (
        f'allow_remote = true\ncurve_secret_key = "{keys["central_secret"]}"\ncurve_clients = "{keys["allowed"]}"\n'
    )
    daemon = DaemonProcess(
        tmp_path,
        scenario=scenario,
        extra=central_extra(split, endpoint=ENDPOINT, cable=f"ipc://{tmp_path}/cable", secure=secure)
        + f'[record]\ndirectory = "{tmp_path / "sessions"}"\n',
        publish=f"ipc://{tmp_path}/publish",
        control=f"ipc://{tmp_path}/control",
    )
    daemon.args += ["--record", SESSION]
    _in(central_ns, daemon.args)
    return daemon


def _node(
    tmp_path: Path, ns: str, keys: dict[str, str], name: str, cameras: Sequence[tuple[str, str]], *, key: str
) -> NodeProcess:
    """Node ``name`` in namespace ``ns``, serving ``cameras`` ((the central daemon's id, its own)) of the world of
    the central daemon's scenario, its CURVE secret key ``keys[key]``."""
    p = NodeProcess(
        tmp_path,
        name,
        [(own, central_id) for central_id, own in cameras],
        endpoint=ENDPOINT,
        cable=f"ipc://{tmp_path}/cable",
        scenario=tmp_path / "scenario.toml",  # (the central daemon's, which DaemonProcess writes)
        rate_hz=RATE_HZ,
        extra=f'curve_server_key = "{keys["central"]}"\ncurve_secret_key = "{keys[key]}"\n',
    )
    _in(ns, p.args)
    return p


@contextlib.contextmanager
def _running(daemon: DaemonProcess, nodes: list[NodeProcess]) -> Iterator[zmq.Context]:
    """The nodes started, then the central daemon; a context for the test's sockets; all of them killed after
    (``nodes`` as it is then: a node the test started again in its place included)."""
    ctx = zmq.Context()
    try:
        for p in nodes:
            p.start()
        daemon.start()
        yield ctx
    finally:
        ctx.destroy(linger=0)
        for p in nodes:
            p.__exit__()
        daemon.__exit__()


def _print_latency(status: dict) -> None:
    latency = {name: (round(n["latency_p50_us"]), round(n["latency_p99_us"])) for name, n in status["nodes"].items()}
    print(f"\nnode → central latency over veth (p50, p99 µs): {latency}")


NETEM = ("delay", "2ms", "1ms", "loss", "1%")
"""Node a's link, impaired: 2 ms ± 1 ms more on the way to the central daemon, and 1 % of its packets lost."""
SENT = ("oifname", "eth0", "counter")
LOSS = ("oifname", "eth0", "numgen", "inc", "mod", "100", "<", "1", "counter", "drop")
"""Where the kernel has no netem: 1 % of the packets node a sends lost, by nftables rules (no delay added): one of
each 100 (by a count, not at random: a slow run's 300 packets lost none at random one time in 20), after a rule that
counts them all (:data:`SENT`)."""


@contextlib.contextmanager
def _impaired(ns: str) -> Iterator[None]:
    """:data:`NETEM` on the veth of namespace ``ns``, or where the kernel has no netem queueing discipline (as on
    the firecracker kernels this project's machines have), its loss alone by nftables (:data:`LOSS`, checked to
    have lost its share of the packets); the test skipped where neither can be had; off after."""
    nft = None
    try:
        _command("tc", "-n", ns, "qdisc", "add", "dev", "eth0", "root", "netem", *NETEM)
    except RuntimeError as netem:
        nft = ("ip", "netns", "exec", ns, "nft")
        try:
            _command(*nft, "add", "table", "inet", "impair")
            _command(*nft, "add", "chain", "inet", "impair", "out", "{ type filter hook output priority 0 ; }")
            _command(*nft, "add", "rule", "inet", "impair", "out", *SENT)
            _command(*nft, "add", "rule", "inet", "impair", "out", *LOSS)
        except (RuntimeError, FileNotFoundError) as e:
            pytest.skip(f"no netem queueing discipline in this kernel ({netem}), and no nftables either ({e})")
    try:
        yield
        if nft is not None:
            rules = subprocess.run([*nft, "list", "table", "inet", "impair"], capture_output=True, text=True).stdout
            sent, lost = (int(n) for n in re.findall(r"counter packets (\d+)", rules))
            print(f"\nnode a's link: {lost} of {sent} packets lost by nftables")
            assert sent > 0 and lost >= max(1, sent // 100), rules
    finally:
        if nft is None:
            _command("tc", "-n", ns, "qdisc", "del", "dev", "eth0", "root")
        else:
            _command(*nft, "delete", "table", "inet", "impair")


@pytest.mark.parametrize("impaired", [False, True], ids=["clean", "netem"])
def test_nodes_in_namespaces_of_their_own_serve_the_rig_over_curve(tmp_path, network, impaired):
    """Three nodes (3/3/1, their cameras named otherwise than the central daemon names them) and a camera of the
    central daemon's own. Clean: the rig runs, and a node with a key not allowed (in node c's place) is refused at
    its handshake and counted. Impaired (``tc netem`` on node a's veth, or its loss alone: :func:`_impaired`): no
    set mixes pulses, node a's clock estimate stays within its stated bound though its delays are not symmetric,
    and node a killed and started again is re-admitted within 1 s of its link's start, the sets without its
    cameras counted meanwhile."""
    central_ns, node_ns = network
    keys = _keys(tmp_path / "keys")
    daemon = _daemon(tmp_path, central_ns, keys, SPLIT, NODE_SCENARIO)

    def node(name: str, key: str) -> NodeProcess:
        return _node(tmp_path, node_ns[name], keys, name, SPLIT[name], key=key)

    nodes = [node(name, f"{name}_secret") for name in SPLIT]
    with _impaired(node_ns["a"]) if impaired else contextlib.nullcontext(), _running(daemon, nodes) as ctx:
        got = collect(ctx, daemon.endpoints["publish"], until=lambda g: len(g[b"pose"]) >= 4 * RATE_HZ, timeout_s=90)
        reports = daemon.request(ctx, "status").result["nodes"]
        assert all(reports[name]["connected"] for name in SPLIT), reports
        if impaired:
            a = reports["a"]
            assert abs(a["clock_offset_us"]) <= a["clock_uncertainty_us"] + 1, a
            before = daemon.request(ctx, "status").result["cameras"]
            nodes[0].kill()
            nodes[0] = node("a", "a_secret").start()
            linked = nodes[0].wait_for("sending to", timeout_s=60)
            while not daemon.request(ctx, "status").result["nodes"]["a"]["connected"]:
                assert time.monotonic() - linked < READMITTED_S + 0.2, "node a was not re-admitted within 1 s"
                time.sleep(0.05)
            after = daemon.request(ctx, "status").result["cameras"]
            missed = {cid: after[cid]["dropped"] - before[cid]["dropped"] for cid, _ in SPLIT["a"]}
            assert all(m > 0 for m in missed.values()), missed  # the sets while node a was away: without its cameras
        else:
            nodes[2].kill()  # node c, and a rogue in its place: its key is not allowed
            rogue = node("c", "rogue_secret")
            nodes[2] = rogue.start()
            rogue.wait_for("sending to", timeout_s=60)
            time.sleep(1.5)
        status = daemon.request(ctx, "status").result
        if not impaired:
            assert status["stages"]["nodes"]["auth_failed"] >= 1 and not status["nodes"]["c"]["connected"], status
        _print_latency(status)
        assert daemon.request(ctx, "shutdown").ok
        assert daemon.process.wait(30) == 0, daemon.log()
    assert len(got[b"pose"]) >= 4 * RATE_HZ
    assert set(pulses_kept(SessionReader(tmp_path / "sessions" / SESSION))) == {f"cam{i}" for i in range(8)}


WIDE = {name: tuple((f"cam{8 * i + j}", f"{name}{j}") for j in range(8)) for i, name in enumerate(SPLIT)}
"""24 cameras, 8/8/8: node a serves the central daemon's cam0–cam7 as a0–a7, and so on."""
CENTROIDS_ONLY = NODE_SCENARIO.replace("render_processes = 1", "centroids_only = true") + "cameras = 24\n"
"""The nodes' small world with 24 cameras on its ring that render nothing: they deliver the centroids it projects
(docs/simulator.md, "Centroids only")."""


def test_24_centroids_only_cameras_on_three_nodes_give_the_poses_of_one_host_frame_for_frame(tmp_path, network):
    """24 centroid-only simulated cameras, 8/8/8 on the three nodes under names of their own, and none of the
    central daemon's own: from the first frame set that has them all, every set has every camera, each with the
    centroids that the world of the same scenario gives for the set's pulse on this host, bit for bit
    (``SimWorld.centroids``; undistorted as the calibration undistorts them); no set mixes pulses; and the session
    replays, on this host, to the poses published from the nodes, frame for frame."""
    central_ns, node_ns = network
    keys = _keys(tmp_path / "keys")
    daemon = _daemon(tmp_path, central_ns, keys, WIDE, CENTROIDS_ONLY)
    nodes = [_node(tmp_path, node_ns[name], keys, name, WIDE[name], key=f"{name}_secret") for name in WIDE]
    with _running(daemon, nodes) as ctx:
        got = collect(ctx, daemon.endpoints["publish"], until=lambda g: len(g[b"pose"]) >= 4 * RATE_HZ, timeout_s=90)
        status = daemon.request(ctx, "status").result
        assert all(status["nodes"][name]["connected"] for name in WIDE), status["nodes"]
        _print_latency(status)
        assert daemon.request(ctx, "shutdown").ok
        assert daemon.process.wait(30) == 0, daemon.log()
    reader = SessionReader(tmp_path / "sessions" / SESSION)
    assert set(pulses_kept(reader)) == {f"cam{i}" for i in range(24)}

    world = SimWorld(load_spec(daemon.scenario_path))  # (this host's: it renders nothing)
    calibration, exposure_s = world.calibration(), CaptureConfig().exposure_us / 1e6
    sets = [fs for fs, _ in reader.frame_sets()]
    whole = next(i for i, fs in enumerate(sets) if fs.complete)
    assert whole < len(sets) - 4 * RATE_HZ and all(fs.complete for fs in sets[whole:]), [fs.present for fs in sets]
    for fs in sets[whole:]:
        for c in fs.centroids:
            raw = world.centroids(world.index(c.camera_id), fs.t_board_us / 1e6 + exposure_s / 2)[0]
            assert np.array_equal(c.raw_px, raw), (fs.index, c.camera_id)
            assert np.array_equal(c.uv_px, calibration.camera(c.camera_id).undistort(raw)), (fs.index, c.camera_id)

    live = [m for _, r in reader.frame_sets() for m in r.published]
    assert sum(m[0] == messages.POSE for m in live) >= 4 * RATE_HZ and len(got[b"pose"]) >= 4 * RATE_HZ
    config = tmp_path / "replay.toml"
    config.write_text(
        f'[publish]\nendpoint = "{LOOPBACK_ANY}"\n[control]\nendpoint = "{LOOPBACK_ANY}"\n'
        f'token_file = "{tmp_path / "replay.token"}"\n'
    )
    again, _ = replayed(reader.directory, config)
    assert [content(m) for m in again] == [content(m) for m in live]
    print(f"\n24 cameras: {len(sets)} frame sets, {len(sets) - whole} with every camera, {len(live)} messages replayed")
