"""Camera nodes on a network of their own: the central daemon and three nodes each in a network namespace this test
creates (``ip netns``), the nodes' veth pairs on a bridge in the central daemon's, addresses of their own
(10.77.0.0/24), the link encrypted and its nodes allowed by key (CURVE, as any link off loopback must be). The test
reaches the central daemon's publish and control sockets by ``ipc://`` (a socket file, which network namespaces do
not separate), as the simulated trigger cable does; CLOCK_MONOTONIC is shared too, so that the simulated cameras
of the nodes expose on the central daemon's pulses. Skipped where network namespaces cannot be made (not root, a
container without CAP_NET_ADMIN); the impaired link (``tc netem``) where the kernel has no netem queueing
discipline."""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import pytest
import zmq
import zmq.auth
from daemon_support import RATE_HZ, DaemonProcess, collect
from node_support import NODE_SCENARIO, NodeProcess, central_extra

from mocapd.daemon.io.record.session import SessionReader

pytestmark = pytest.mark.slow

SPLIT = {
    "a": (("cam0", "east0"), ("cam1", "east1"), ("cam2", "east2")),
    "b": (("cam3", "west0"), ("cam4", "west1"), ("cam5", "west2")),
    "c": (("cam6", "north"),),
}
"""Each node's cameras: (the central daemon's id, the node's own). The central daemon's cam7 is its own (a local
simulated camera beside the nodes')."""
CENTRAL_ADDRESS = "10.77.0.1"
PORT = 5572
READMITTED_S = 1.0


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


NETEM = ("delay", "2ms", "1ms", "loss", "1%")
"""Node a's link, impaired: 2 ms ± 1 ms more on the way to the central daemon, and 1 % of its packets lost."""


@pytest.mark.parametrize("impaired", [False, True], ids=["clean", "netem"])
def test_nodes_in_namespaces_of_their_own_serve_the_rig_over_curve(tmp_path, network, impaired):
    """Three nodes (3/3/1, their cameras named otherwise than the central daemon names them) and a camera of the
    central daemon's own. Clean: the rig runs, and a node with a key not allowed (in node c's place) is refused at
    its handshake and counted. Impaired (``tc netem`` on node a's veth): no set mixes pulses, node a's clock
    estimate stays within its stated bound though its delays are not symmetric, and node a killed and started
    again is re-admitted within 1 s of its link's start."""
    central_ns, node_ns = network
    if impaired:
        try:
            _command("tc", "-n", node_ns["a"], "qdisc", "add", "dev", "eth0", "root", "netem", *NETEM)
        except RuntimeError as e:
            pytest.skip(f"no netem queueing discipline in this kernel (sch_netem): {e}")
    keys = _keys(tmp_path / "keys")
    endpoint, cable = f"tcp://{CENTRAL_ADDRESS}:{PORT}", f"ipc://{tmp_path}/cable"
    scenario = tmp_path / "node-scenario.toml"
    scenario.write_text(NODE_SCENARIO)
    secure = (
        f'allow_remote = true\ncurve_secret_key = "{keys["central_secret"]}"\ncurve_clients = "{keys["allowed"]}"\n'
    )
    daemon = DaemonProcess(
        tmp_path,
        scenario=NODE_SCENARIO,
        extra=central_extra(SPLIT, endpoint=endpoint, cable=cable, secure=secure)
        + f'[record]\ndirectory = "{tmp_path / "sessions"}"\n',
        publish=f"ipc://{tmp_path}/publish",
        control=f"ipc://{tmp_path}/control",
    )
    daemon.args += ["--record", "netns"]
    _in(central_ns, daemon.args)

    def node(name: str, key: str) -> NodeProcess:
        p = NodeProcess(
            tmp_path,
            name,
            [(own, central_id) for central_id, own in SPLIT[name]],
            endpoint=endpoint,
            cable=cable,
            scenario=scenario,
            rate_hz=RATE_HZ,
            extra=f'curve_server_key = "{keys["central"]}"\ncurve_secret_key = "{keys[key]}"\n',
        )
        _in(node_ns[name], p.args)
        return p

    nodes = [node(name, f"{name}_secret") for name in SPLIT]
    ctx = zmq.Context()
    try:
        for p in nodes:
            p.start()
        daemon.start()
        got = collect(ctx, daemon.endpoints["publish"], until=lambda g: len(g[b"pose"]) >= 4 * RATE_HZ, timeout_s=90)
        reports = daemon.request(ctx, "status").result["nodes"]
        assert all(reports[name]["connected"] for name in SPLIT), reports
        if impaired:
            a = reports["a"]
            assert abs(a["clock_offset_us"]) <= a["clock_uncertainty_us"] + 1, a
            nodes[0].kill()
            nodes[0] = node("a", "a_secret").start()
            linked = nodes[0].wait_for("sending to", timeout_s=60)
            while not daemon.request(ctx, "status").result["nodes"]["a"]["connected"]:
                assert time.monotonic() - linked < READMITTED_S + 0.2, "node a was not re-admitted within 1 s"
                time.sleep(0.05)
        else:
            nodes[2].kill()  # node c, and a rogue in its place: its key is not allowed
            rogue = node("c", "rogue_secret")
            nodes[2] = rogue.start()
            rogue.wait_for("sending to", timeout_s=60)
            time.sleep(1.5)
        status = daemon.request(ctx, "status").result
        if not impaired:
            assert status["stages"]["nodes"]["auth_failed"] >= 1 and not status["nodes"]["c"]["connected"], status
        latency = {name: (n["latency_p50_us"], n["latency_p99_us"]) for name, n in status["nodes"].items()}
        print(f"\nnode → central latency over veth (p50, p99 µs): {latency}")
        assert daemon.request(ctx, "shutdown").ok
        assert daemon.process.wait(30) == 0, daemon.log()
    finally:
        ctx.destroy(linger=0)
        for p in nodes:
            p.__exit__()
        daemon.__exit__()
        if impaired:
            _command("tc", "-n", node_ns["a"], "qdisc", "del", "dev", "eth0", "root")
    assert len(got[b"pose"]) >= 4 * RATE_HZ
    reader = SessionReader(tmp_path / "sessions" / "netns")
    distance: dict[str, int] = {}
    last_frame: dict[str, int] = {}
    for fs, _ in reader.frame_sets():
        for c in fs.centroids:
            if c is None:
                continue
            if c.frame_id < last_frame.get(c.camera_id, -1):  # its node started again: its frames count anew
                distance.pop(c.camera_id)
            last_frame[c.camera_id] = c.frame_id
            # no set mixes pulses: a camera's frames keep their distance to the pulses' index
            assert distance.setdefault(c.camera_id, fs.index - c.frame_id) == fs.index - c.frame_id, (fs.index, c)
    assert set(last_frame) == {f"cam{i}" for i in range(8)}
