"""The PUB sink over real loopback sockets: messages arrive valid, the description is repeated and sent on change,
a subscriber that never reads costs nothing, binding is loopback unless allowed, and CURVE keeps strangers out."""

from __future__ import annotations

import time

import pytest
import zmq
import zmq.auth
from message_support import CAMERAS, MARKERSET, frame_set, kinematics, stats, validate
from zmq_support import LOOPBACK_ANY, subscriber, until_subscribed

from mocapd.daemon.core.config import PublishConfig, is_local
from mocapd.daemon.core.errors import ConfigError
from mocapd.daemon.service.publish import Publisher
from mocapd.daemon.wire import messages

DESCRIPTION = messages.Description(MARKERSET, CAMERAS)


@pytest.fixture
def ctx():
    context = zmq.Context()
    yield context
    context.destroy(linger=0)


def pose_frames(frame: int) -> list[bytes]:
    k, _ = kinematics()
    return messages.pose(frame_set(frame), k, stats(), t_publish_ns=time.monotonic_ns())


def test_poses_arrive_and_fit_the_schema(ctx):
    with Publisher(PublishConfig(endpoint=LOOPBACK_ANY), context=ctx) as pub:
        assert pub.endpoint.startswith("tcp://127.0.0.1:") and not pub.endpoint.endswith(":*")
        sub = subscriber(ctx, pub.endpoint, messages.POSE)
        first = until_subscribed(lambda: pub.publish(pose_frames(0)), sub, timeout_s=5)
        for n in range(1, 50):
            assert pub.publish(pose_frames(n))
        got = [messages.parse(first)[1]] + [messages.parse(sub.recv_multipart())[1] for _ in range(49)]
        frames = [m["frame"] for m in got]
        assert frames[-49:] == list(range(1, 50))
        for m in got:
            validate("pose", m)
        assert pub.dropped == 0 and pub.sent >= 50


def test_description_is_sent_on_change_and_every_interval(ctx):
    with Publisher(PublishConfig(endpoint=LOOPBACK_ANY, description_interval_s=1.0), context=ctx) as pub:
        sub = subscriber(ctx, pub.endpoint, messages.DESCRIPTION)
        until_subscribed(lambda: pub.publish(messages.description(DESCRIPTION)), sub, timeout_s=5)
        while sub.poll(50):
            sub.recv_multipart()
        sent = pub.sent
        pub.describe(DESCRIPTION, now_s=100.0)  # new: sent at once
        pub.tick(now_s=100.5)  # not due
        pub.describe(DESCRIPTION, now_s=100.6)  # unchanged: not sent
        assert pub.sent == sent + 1
        pub.tick(now_s=101.0)  # due
        assert pub.sent == sent + 2
        pub.describe(messages.Description(MARKERSET, CAMERAS[:2]), now_s=101.2)  # changed: sent at once
        pub.tick(now_s=101.9)
        assert pub.sent == sent + 3
        got = [messages.parse(sub.recv_multipart())[1] for _ in range(3)]
        assert [len(m["cameras"]) for m in got] == [3, 3, 2]
        assert not sub.poll(50)
        validate("description", got[0])


def test_a_subscriber_that_never_reads_blocks_nothing_and_costs_the_others_nothing(ctx):
    with Publisher(PublishConfig(endpoint=LOOPBACK_ANY), context=ctx) as pub:
        stuck = subscriber(ctx, pub.endpoint, RCVHWM=1)
        reader = subscriber(ctx, pub.endpoint)
        until_subscribed(lambda: pub.publish([messages.STATUS, b"ping"]), stuck, timeout_s=5)
        until_subscribed(lambda: pub.publish([messages.STATUS, b"ping"]), reader, timeout_s=5)
        while reader.poll(100):
            reader.recv_multipart()  # the other pings
        body = b"x" * 100_000
        start = time.monotonic()
        got = []
        for n in range(500):  # 50 MB for the stuck subscriber: far beyond its queues
            pub.publish([messages.POSE, n.to_bytes(4, "big") + body])
            assert reader.poll(2000), f"the reader got nothing after message {n}"
            got.append(int.from_bytes(reader.recv_multipart()[1][:4], "big"))
        elapsed = time.monotonic() - start
        assert got == list(range(500))  # the reader lost nothing because of the stuck one
        assert elapsed < 5.0, f"publishing took {elapsed:.1f} s"
        assert pub.dropped == 0


@pytest.mark.parametrize(
    "endpoint, local",
    [
        ("tcp://127.0.0.1:5570", True),
        ("tcp://127.1.2.3:*", True),
        ("tcp://localhost:5570", True),
        ("tcp://[::1]:5570", True),
        ("ipc:///run/mocapd/pub", True),
        ("inproc://x", True),
        ("tcp://0.0.0.0:5570", False),
        ("tcp://*:5570", False),
        ("tcp://192.168.1.2:5570", False),
        ("tcp://eth0:5570", False),
    ],
)
def test_which_endpoints_are_local(endpoint, local):
    assert is_local(endpoint) is local


def test_non_loopback_needs_allow_remote_and_binding_errors_name_the_key(ctx):
    with pytest.raises(ConfigError, match=r"publish.endpoint: tcp://0.0.0.0:\* is not loopback.*allow_remote"):
        Publisher(PublishConfig(endpoint="tcp://0.0.0.0:*"), context=ctx)
    with Publisher(PublishConfig(endpoint=LOOPBACK_ANY), context=ctx) as pub:
        with pytest.raises(ConfigError, match="publish.endpoint: cannot bind"):
            Publisher(PublishConfig(endpoint=pub.endpoint), context=ctx)
    with pytest.raises(ConfigError, match="curve_clients needs publish.curve_secret_key"):
        Publisher(PublishConfig(endpoint=LOOPBACK_ANY, curve_clients="/nowhere"), context=ctx)


def test_curve_encrypts_and_admits_only_known_clients(ctx, tmp_path):
    server_dir, clients_dir, strangers = tmp_path / "server", tmp_path / "clients", tmp_path / "strangers"
    for d in (server_dir, clients_dir, strangers):
        d.mkdir()
    _, server_secret = zmq.auth.create_certificates(server_dir, "server")
    _, client_secret = zmq.auth.create_certificates(clients_dir, "display")
    _, stranger_secret = zmq.auth.create_certificates(strangers, "stranger")
    server_public, _ = zmq.auth.load_certificate(server_secret)
    settings = PublishConfig(endpoint=LOOPBACK_ANY, curve_secret_key=str(server_secret), curve_clients=str(clients_dir))

    def curve_subscriber(secret_file) -> zmq.Socket:
        sub = ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.LINGER, 0)
        sub.curve_publickey, sub.curve_secretkey = zmq.auth.load_certificate(secret_file)
        sub.curve_serverkey = server_public
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        sub.connect(pub.endpoint)
        return sub

    with Publisher(settings, context=ctx) as pub:
        friend, stranger, plain = (
            curve_subscriber(client_secret),
            curve_subscriber(stranger_secret),
            subscriber(ctx, pub.endpoint),
        )
        until_subscribed(lambda: pub.publish(pose_frames(1)), friend, timeout_s=5)
        for _ in range(20):
            pub.publish(pose_frames(2))
        assert friend.poll(1000)
        assert not stranger.poll(300) and not plain.poll(10)
    with pytest.raises(ConfigError, match="holds no secret key"):
        Publisher(PublishConfig(endpoint=LOOPBACK_ANY, curve_secret_key=str(clients_dir / "display.key")), context=ctx)
