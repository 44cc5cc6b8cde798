"""The typed, versioned link between mocapd's processes (daemon/core/link.py): every message type of the processing,
identification and render links round-trips; a message of another version, of an unknown type, truncated or garbled
is refused with a clear error, by a real worker too, which goes on serving."""

from __future__ import annotations

import dataclasses
import socket
import struct
from multiprocessing.connection import Connection

import numpy as np
import pytest

from mocapd.daemon.core import link, worker
from mocapd.daemon.core.config import CorrespondConfig, LabellingConfig, PublishConfig, TrackingConfig
from mocapd.daemon.core.errors import CalibrationError, ConfigError
from mocapd.daemon.rig.calfile import Calibration
from mocapd.daemon.service import process_worker as pw
from mocapd.daemon.stages.assemble import CameraSyncStats, FrameSet
from mocapd.daemon.stages.detect import Centroids
from mocapd.daemon.stages.identify import background as bg
from mocapd.daemon.stages.model.markerset import load_markerset
from mocapd.daemon.stages.model.subject import Subject
from mocapd.daemon.stages.process import IdentificationStatus
from mocapd.daemon.wire import messages
from mocapd.drivers.camera import FrameStatus
from mocapd.sim import render_workers as rw
from mocapd.sim import rig
from mocapd.sim.spec import SimSpec

MARKERSET = load_markerset("lower-extremity")
CALIBRATION = Calibration(tuple(rig.build(rig.RigSpec(cameras=2))))


def centroids(camera_id: str, n: int, *, trigger: int | None = 7, seed: int = 0) -> Centroids:
    rng = np.random.default_rng(seed)
    raw = rng.uniform(0, 1000, (n, 2))
    return Centroids(
        camera_id,
        41,
        trigger,
        123_456_789_012,
        987_654_321_098,
        raw + 0.5,
        raw,
        rng.uniform(5, 50, n),
        rng.uniform(2, 8, n),
        rng.uniform(0, 1, n),
        rng.integers(0, 4, n).astype(np.uint8),
    )


FRAME_SET = FrameSet(
    12,
    3,
    12,
    60_000,
    10**12,
    10**12 + 5,
    ("cam0", "cam1", "cam2", "cam3"),
    (centroids("cam0", 40), None, centroids("cam2", 0), centroids("cam3", 3, trigger=None, seed=1)),
    skew_ns=None,
)
STATE = pw.WorkerState(
    17, pw.Published(5, 1), IdentificationStatus(True, "static", 2, 1, 3, ("RASIS", "LASIS"), 4, 3, 1, 2, 5)
)


def same(a, b) -> bool:
    """Equal values, arrays compared as arrays (dtype and shape too), dataclasses field by field."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
        )
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        return type(a) is type(b) and all(same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if isinstance(a, (tuple, list)):
        return type(a) is type(b) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, Exception):
        return type(a) is type(b) and a.args == b.args
    if isinstance(a, MARKERSET.__class__):
        return a.name == b.name
    if isinstance(a, Calibration):
        return a.ids == b.ids and all(np.array_equal(x.P, y.P) for x, y in zip(a.cameras, b.cameras))
    return a == b


EXAMPLES = {
    pw.PROCESSING: [
        pw.Start(
            CALIBRATION,
            MARKERSET,
            None,
            3,
            CorrespondConfig(),
            LabellingConfig(),
            TrackingConfig(),
            True,
            False,
            False,
            PublishConfig(endpoint="tcp://127.0.0.1:*"),
            0,
            "INFO",
        ),
        pw.ProcessFrameSet(FRAME_SET, {"cam0": CameraSyncStats(1, 2, 3, 4, 5, 6, 7, 8, 9)}, "live", True, None),
        pw.ProcessFrameSet(
            dataclasses.replace(FRAME_SET, centroids=(None,) * 4, run=None, index=None), {}, "replay", False, 7
        ),
        pw.CaptureStatic(4, 100, True, False),
        pw.EndStatic(4),
        pw.Replace(CALIBRATION, None),
        pw.Publish([b"status", b'{"a": 1}']),
        pw.Describe(messages.Description(MARKERSET, ("cam0", "cam1"))),
        pw.AskEndpoint(),
        pw.FrameSetProcessed(12, [[b"pose", b"{}"], [b"markers", b"{}"]], None, 0, STATE),
        pw.FrameSetProcessed(13, [], pw.StaticOutcome(4, 1, 100, 100, CalibrationError("no pose")), 0, STATE),
        pw.Done(STATE),
        pw.EndpointIs("tcp://127.0.0.1:5555", STATE),
        pw.Failed(ConfigError("x: bad"), STATE),
        pw.Failed(RuntimeError("KeyError: 'x'"), None),
    ],
    bg.IDENTIFICATION: [
        bg.Start(MARKERSET, None),
        bg.Ask((3, 4), np.arange(12.0).reshape(4, 3)),
        bg.UseSubject(Subject("lower-extremity", {}, {"knee": (1.0, 2.0, 3.0)}, "a test", 2)),
        bg.Answer((3, 4), {"any": "labels"}, 0.012),
        bg.Failed("ValueError: x"),
    ],
    rw.RENDER: [
        rw.RenderSetup(SimSpec(), 5, {0: (0, 7), 2: (1, 8)}, True),
        rw.RenderSetup(SimSpec(centroids_only=True), None, {1: (0, 9)}, False),
        rw.RenderAsk(3.25, 500.0, -1.5, 0b101),
        rw.Rendered(1, 1234),
        rw.Sensed(
            5678,
            np.arange(6.0).reshape(3, 2),
            np.full(3, 12.5),
            np.full(3, 4.0),
            np.ones(3),
            np.array([0, 1, 2], np.uint8),
        ),
        rw.RenderFailed("IndexError: é"),
    ],
}


@pytest.mark.parametrize("protocol", EXAMPLES, ids=lambda p: p.name)
def test_every_message_type_round_trips(protocol: link.Protocol):
    examples = EXAMPLES[protocol] + [link.Ready(), link.Refused("x", ConfigError("y")), link.Refused("z"), link.Stop()]
    assert {type(m) for m in examples} == set(protocol.types.values())  # every type the protocol has
    for message in examples:
        data = protocol.encode(message)
        assert data[:8] == link.HEADER.pack(protocol.tag, protocol.version, _type_id(protocol, type(message)))
        back = protocol.decode(data)
        assert same(back, message), message


def _type_id(protocol: link.Protocol, cls: type) -> int:
    return next(k for k, v in protocol.types.items() if v is cls)


def test_a_frame_set_keeps_its_values_and_dtypes_and_none_where_a_camera_is_missing():
    back = pw.PROCESSING.decode(pw.PROCESSING.encode(pw.ProcessFrameSet(FRAME_SET, {}, "live", False, None))).frame_set
    assert same(back, FRAME_SET)
    assert back.centroids[1] is None and back.centroids[3].trigger_index is None and len(back.centroids[2]) == 0
    assert back.centroids[0].flags.dtype == np.uint8 and back.centroids[0].uv_px.shape == (40, 2)


def test_a_centroid_frame_as_a_camera_node_would_send_it_needs_no_pickle():
    """A message of plain fields (what a camera node on another host would send: a frame's identity, timing,
    status and centroids) is written by the link's own codecs."""
    node = link.Protocol("a camera node's link", b"TEST", 3)

    @node.message(16, uv_px=link.Array(np.float64, 2), diameter_px=link.Array(np.float64, 1))
    @dataclasses.dataclass(frozen=True, eq=False)
    class CentroidFrame:
        camera_id: str
        frame_id: int
        trigger_index: int | None
        t_device_ns: int
        t_host_ns: int
        status: str
        uv_px: np.ndarray
        diameter_px: np.ndarray

    c = centroids("cam1", 40)
    frame = CentroidFrame("cam1", 41, None, 5, 6, FrameStatus.INCOMPLETE.value, c.uv_px, c.diameter_px)
    data = node.encode(frame)
    assert b"\x80\x05" not in data  # no pickle in it
    assert same(node.decode(data), frame)
    with pytest.raises(ValueError, match="float32, not float64"):
        node.encode(dataclasses.replace(frame, uv_px=c.uv_px.astype(np.float32)))
    loose = link.Protocol(node.name, node.tag, node.version)  # a peer that writes any array there
    loose.message(16)(dataclasses.dataclass(frozen=True)(type("CentroidFrame", (), {"__annotations__": {}})))
    wrong = node.encode(frame)[:8] + loose.encode(loose.types[16]())[8:]
    with pytest.raises(link.LinkError, match="CentroidFrame of 8 bytes that does not read"):
        node.decode(wrong)
    flat = bytearray(data)
    at = data.index(b"<f8")  # uv_px's dtype, then its dimensions: 2 -> 1
    flat[at - 1] = 1
    with pytest.raises(link.LinkError, match="1 dimensions, not 2"):
        node.decode(bytes(flat))


def test_another_version_an_unknown_type_a_truncated_or_garbled_message_is_refused():
    message = rw.RenderAsk(3.0, 500.0, 0.0, 1)
    data = rw.RENDER.encode(message)
    newer = link.Protocol(rw.RENDER.name, rw.RENDER.tag, rw.RENDER.version + 1)

    @newer.message(17)
    @dataclasses.dataclass(frozen=True)
    class RenderAsk:  # as a later version might have it
        t_s: float

    ours, theirs = rw.RENDER.version, newer.version
    with pytest.raises(
        link.VersionMismatch, match=rf"version {theirs} of the protocol, and this end speaks version {ours}"
    ):
        rw.RENDER.decode(newer.encode(RenderAsk(3.0)))
    with pytest.raises(
        link.VersionMismatch, match=rf"version {ours} of the protocol, and this end speaks version {theirs}"
    ):
        newer.decode(data)  # checked on both ends
    with pytest.raises(link.LinkError, match="no message of type 40"):
        rw.RENDER.decode(data[:6] + struct.pack("<H", 40) + data[8:])
    for cut in (0, 5, 8, 20, len(data) - 1):
        with pytest.raises(link.LinkError):
            rw.RENDER.decode(data[:cut])
    with pytest.raises(link.LinkError, match="8 bytes beyond its fields"):
        rw.RENDER.decode(data + bytes(8))
    with pytest.raises(link.LinkError, match="not one of its messages"):
        pw.PROCESSING.decode(data)  # another link's
    request = pw.PROCESSING.encode(pw.ProcessFrameSet(FRAME_SET, {}, "live", False, None))
    rng = np.random.default_rng(1)
    for _ in range(300):  # bytes changed anywhere after the header: refused, or read as some message, never a crash
        garbled = bytearray(request)
        for at in rng.integers(8, len(garbled), 4):
            garbled[at] = rng.integers(0, 256)
        try:
            pw.PROCESSING.decode(bytes(garbled))
        except link.LinkError:
            pass


def test_a_message_that_cannot_be_written_is_refused_when_its_class_is_registered_or_sent():
    protocol = link.Protocol("a test link", b"TEST", 1)
    with pytest.raises(TypeError, match="no codec for 'list'"):
        protocol.message(16)(dataclasses.dataclass(frozen=True)(type("M", (), {"__annotations__": {"x": "list"}})))
    with pytest.raises(TypeError, match="frozen dataclass"):
        protocol.message(16)(dataclasses.dataclass(type("N", (), {"__annotations__": {"x": "int"}})))
    with pytest.raises(ValueError, match="below 16 are the link's own"):
        protocol.message(3)(dataclasses.dataclass(frozen=True)(type("O", (), {"__annotations__": {"x": "int"}})))
    with pytest.raises(TypeError, match="not one of its messages"):
        protocol.encode(rw.RenderAsk(1.0, 1.0, 1.0, 0))
    with pytest.raises(ValueError, match="objects"):
        link.ARRAY.write(np.array([object()]), [])


def test_a_worker_refuses_to_start_from_a_message_of_another_version_and_says_which():
    process, end = worker.spawn(bg.__name__, bg.IDENTIFICATION)
    try:
        newer = link.Protocol(bg.IDENTIFICATION.name, bg.IDENTIFICATION.tag, bg.IDENTIFICATION.version + 1)
        end.send_bytes(newer.encode(link.Stop()))
        with pytest.raises(link.VersionMismatch, match="version 2 of the protocol, and this end speaks version 1"):
            worker.started(end, bg.NAME)  # the worker's error, raised again
        assert process.wait(10) == 0  # it ended, having said why
    finally:
        worker.stop(process, end)


def test_a_serving_worker_answers_what_it_cannot_read_with_its_error_and_goes_on():
    identifier = bg.InWorker(MARKERSET, None)
    try:
        assert identifier.ready()
        for garbage in (b"MIDN\x01\x00\x11\x00\xff", b"\x00" * 3, bg.IDENTIFICATION.encode(bg.Failed("a reply"))):
            identifier.link.send_bytes(garbage)
            identifier._out = True
            with pytest.raises(worker.WorkerLost, match="failed: the identification link: |is not a question"):
                identifier.answer(10.0)
        assert identifier.process.poll() is None  # still serving
    finally:
        identifier.close()
    assert identifier.process.poll() == 0


def test_a_link_on_a_real_socket_pair_carries_messages_both_ways():
    a, b = socket.socketpair()
    mine, theirs = link.Link(Connection(a.detach()), rw.RENDER), link.Link(Connection(b.detach()), rw.RENDER)
    try:
        mine.send(rw.RenderAsk(1.5, 2.0, 3.0, 4))
        assert theirs.poll(5) and theirs.recv() == rw.RenderAsk(1.5, 2.0, 3.0, 4)
        theirs.send_bytes(b"nonsense")
        with pytest.raises(link.LinkError):
            mine.recv()
        theirs.send(rw.Rendered(0, 9))
        assert mine.recv() == rw.Rendered(0, 9)  # the link went on
        theirs.close()
        with pytest.raises(EOFError):
            mine.recv()
    finally:
        mine.close()
