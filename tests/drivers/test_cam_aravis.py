"""The Aravis backend against Aravis's own fakes: the in-process ``Fake_1`` and the GigE Vision fake camera served
over 127.0.0.1, which speaks the real GVCP/GVSP protocol. ``MOCAPD_TEST_ARAVIS=aravis://ID`` also runs the
conformance check on a real camera (give it a free-running camera with no trigger wired)."""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Iterator

import numpy as np
import pytest

pytest.importorskip("gi", reason="PyGObject is not installed (pip install 'mocapd[aravis]')")
aravis = pytest.importorskip("mocapd.drivers.aravis", reason="Aravis 0.8 is not installed (gir1.2-aravis-0.8)")

from aravis_support import GV_URL, gv_fake  # noqa: E402,F401 -- gv_fake is a fixture
from camera_conformance import check_camera, external_trigger  # noqa: E402
from gi.repository import Aravis  # noqa: E402

from mocapd.daemon.core.errors import ConfigError, DeviceError, DeviceLost, DeviceTimeout  # noqa: E402
from mocapd.drivers.camera import FrameStatus, TriggerMode  # noqa: E402
from mocapd.drivers.registry import camera_for_url  # noqa: E402


def fake_1(query: str = "") -> aravis.AravisCamera:
    camera = camera_for_url(f"aravis://Fake_1{query}")
    assert isinstance(camera, aravis.AravisCamera)
    return camera


def fake_device(camera: aravis.AravisCamera) -> Aravis.FakeCamera:
    return camera.aravis_camera.get_device().get_fake_camera()


# --- the interface, on both fakes and on a real camera ---------------------------------------------------------


@contextlib.contextmanager
def slow_fake_line(camera: aravis.AravisCamera) -> Iterator[None]:
    """External trigger from the fake's line, pulsed at 2 Hz: no frame for 0.5 s. (The fake sleeps a whole
    period between pulses, so a slower line would make closing the camera wait as long.)"""
    with external_trigger(camera):
        fake_device(camera).set_trigger_frequency(2.0)
        yield


def test_in_process_fake_passes_the_conformance_check():
    camera = fake_1("?roi=0,0,256,192&buffers=2")  # a small pool, which the check goes round
    camera.configure(gain_db=2.0)
    check_camera(camera, quiet=slow_fake_line)


def test_gige_vision_fake_passes_the_conformance_check(gv_fake):
    check_camera(camera_for_url(f"{GV_URL}?buffers=2"), quiet=external_trigger)


@pytest.mark.skipif(
    "MOCAPD_TEST_ARAVIS" not in os.environ,
    reason="no real GenICam camera: set MOCAPD_TEST_ARAVIS=aravis://ID to test one",
)
def test_real_camera_passes_the_conformance_check():
    check_camera(camera_for_url(os.environ["MOCAPD_TEST_ARAVIS"]), quiet=external_trigger)


# --- settings --------------------------------------------------------------------------------------------------


def test_exposure_gain_and_rate_reach_the_camera_and_the_image_shows_the_gain():
    camera = fake_1()
    with camera:
        black = next(camera.frames(timeout_s=2.0))
        assert black.pixels.max() == 0  # the fake's image is black at 0 dB
        camera.configure(exposure_us=1234.0, gain_db=2.0, rate_hz=321.0)
        cam = camera.aravis_camera
        assert cam.get_exposure_time() == pytest.approx(1234.0)
        assert cam.get_gain() == pytest.approx(2.0)
        assert cam.get_frame_rate() == pytest.approx(321.0, rel=1e-3)  # a period in whole µs
        frames = [f for _, f in zip(range(20), camera.frames(timeout_s=2.0))]
        assert frames[-1].pixels.mean() > 50
        with pytest.raises(ValueError, match=r"exposure_us 1e\+09 out of the camera's range 10\.\.1e\+07"):
            camera.configure(exposure_us=1e9)
        with pytest.raises(ValueError, match="gain_db 99 out of"):
            camera.configure(exposure_us=1234.0, gain_db=99.0)


def test_trigger_modes_set_the_genicam_trigger_features():
    camera = fake_1()
    with camera:
        cam, fake = camera.aravis_camera, fake_device(camera)
        assert cam.get_string("TriggerMode") == "Off" and fake.is_in_free_running_mode()
        camera.configure(trigger_mode=TriggerMode.EXTERNAL)
        assert (cam.get_string("TriggerMode"), cam.get_trigger_source()) == ("On", "Line0")
        assert not fake.is_in_free_running_mode() and not fake.is_in_software_trigger_mode()
        camera.configure(trigger_mode=TriggerMode.SOFTWARE)
        assert fake.is_in_software_trigger_mode()
        camera.configure(trigger_mode=TriggerMode.FREE_RUN)
        assert fake.is_in_free_running_mode()


def test_external_trigger_gives_one_frame_per_pulse_of_the_fake_line():
    camera = fake_1("?roi=0,0,64,64")
    with camera:
        camera.configure(trigger_mode=TriggerMode.EXTERNAL)
        fake_device(camera).set_trigger_frequency(400.0)
        frames = [f for _, f in zip(range(5), camera.frames(timeout_s=1.0))]  # settle
        start = time.monotonic()
        frames = [f for _, f in zip(range(100), camera.frames(timeout_s=1.0))]
        rate_hz = 99 / (time.monotonic() - start)
    assert 200 < rate_hz < 600
    period_ms = np.median(np.diff([f.t_device_ns for f in frames])) / 1e6
    assert period_ms == pytest.approx(2.5, abs=0.5)


def test_roi_and_16_bit_pixels():
    camera = fake_1("?roi=8,16,320,240&pixel_format=Mono16")
    camera.configure(gain_db=2.0)
    with camera:
        assert camera.info.resolution == (320, 240) and camera.info.pixel_format == "Mono16"
        region = camera.aravis_camera.get_region()
        assert (region.x, region.y, region.width, region.height) == (8, 16, 320, 240)
        frame = next(camera.frames(timeout_s=2.0))
    assert frame.pixels.shape == (240, 320) and frame.pixels.dtype == np.uint16
    assert frame.pixels.max() > 255


def test_frame_id_wraps_from_65535_to_1_and_keeps_growing():
    camera = fake_1("?roi=0,0,64,64")  # the fake's block ids start at 65401
    camera.configure(rate_hz=1000.0)
    with camera:
        frames = [f for _, f in zip(range(300), camera.frames(timeout_s=2.0))]
    ids = [f.frame_id for f in frames]
    assert ids[0] < 65535 < ids[-1]
    assert all(b > a for a, b in zip(ids, ids[1:]))
    assert ids[-1] - ids[0] + 1 == len(ids) + camera.stats.dropped


# --- GigE Vision: buffer statuses, timestamps, loss ------------------------------------------------------------


def test_buffers_with_missing_packets_are_counted_yielded_incomplete_and_requeued(gv_fake):
    # A receive buffer far smaller than a frame makes the kernel drop the fake's packets: real GVSP losses.
    camera = camera_for_url(f"{GV_URL}?buffers=2&socket_buffer_bytes=4096")
    camera.configure(rate_hz=100.0)
    with camera:
        statuses = []
        deadline = time.monotonic() + 5
        while len(statuses) < 12 and time.monotonic() < deadline:
            try:
                for frame in camera.frames(timeout_s=0.5):
                    statuses.append(frame.status)
                    break  # abandon the iterator each time: nothing leaks
            except DeviceTimeout:
                pass
    assert len(statuses) == 12, "a pool of 2 buffers ran dry: some path did not give its buffer back"
    assert FrameStatus.INCOMPLETE in statuses
    assert camera.buffer_errors["missing-packets"] > 0
    assert sum(camera.buffer_errors.values()) >= statuses.count(FrameStatus.INCOMPLETE) > 0
    assert camera.stats.incomplete == statuses.count(FrameStatus.INCOMPLETE)


def test_device_time_is_mid_exposure_and_host_time_is_monotonic_arrival(gv_fake):
    camera = camera_for_url(GV_URL)
    camera.configure(exposure_us=100_000.0, trigger_mode=TriggerMode.SOFTWARE)
    delays_ns = []
    with camera:
        camera.software_trigger()  # the fake's first frame after a start comes late
        next(camera.frames(timeout_s=2.0))
        for _ in range(4):
            before_real_ns, before_ns = time.time_ns(), time.monotonic_ns()
            camera.software_trigger()
            frame = next(camera.frames(timeout_s=2.0))
            after_ns = time.monotonic_ns()
            delays_ns.append(frame.t_device_ns - before_real_ns)
            assert before_ns <= frame.t_host_ns <= after_ns
    # The fake stamps a frame with the real-time clock when it takes it, about 1 ms after the trigger (some
    # frames later, when its thread is late): the device time is half the exposure on from there.
    assert 50e6 <= min(delays_ns) <= 50e6 + 10e6


def wait_for_loss(camera, *, within_s: float) -> None:
    deadline = time.monotonic() + within_s
    with pytest.raises(DeviceLost, match="control lost"):
        while time.monotonic() < deadline:
            try:
                for _ in camera.frames(timeout_s=0.5):
                    pass
            except DeviceTimeout:
                continue
    assert camera.stats.lost == 1 and not camera.is_open


def test_a_vanished_gige_camera_raises_device_lost_and_can_be_opened_again(gv_fake):
    camera = camera_for_url(GV_URL)
    camera.open()
    next(camera.frames(timeout_s=2.0))
    device = camera.aravis_camera.get_device()
    gv_fake.stop()
    # Aravis's heartbeat takes 5 to 11 s to give up on the fake (the slow test below waits for it); here the
    # device object emits the signal it would then emit.
    device.emit("control-lost")
    wait_for_loss(camera, within_s=2)
    gv_fake.start()
    with camera:  # the fake's first frame after a start lacks its leader
        statuses = [f.status for _, f in zip(range(3), camera.frames(timeout_s=2.0))]
    assert statuses[-1] is FrameStatus.OK


@pytest.mark.slow  # Aravis's heartbeat takes 5-11 s to notice
def test_aravis_heartbeat_notices_a_vanished_gige_camera(gv_fake):
    camera = camera_for_url(GV_URL)
    camera.open()
    next(camera.frames(timeout_s=2.0))
    gv_fake.stop()
    wait_for_loss(camera, within_s=15)


def test_discovery_lists_both_fakes(gv_fake):
    Aravis.enable_interface("Fake")
    urls = {found.url: found.description for found in aravis.discover()}
    assert "aravis://Fake_1" in urls
    assert "GigEVision 127.0.0.1" in urls["aravis://Aravis-Fake-GV01"]
    with camera_for_url("aravis://Aravis-Fake-GV01?packet_socket=0") as camera:
        assert camera.info.serial == "GV01"
        assert next(camera.frames(timeout_s=2.0)).pixels.shape == (512, 512)


# --- URLs --------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "url, error, message",
    [
        ("aravis://", ConfigError, "expected aravis://ID"),
        ("aravis://Fake_1?exposure=3", ConfigError, "unknown parameter 'exposure'"),
        ("aravis://Fake_1?roi=0,0,64", ConfigError, "roi='0,0,64': expected X,Y,WIDTH,HEIGHT"),
        ("aravis://Fake_1?pixel_format=RGB8", ConfigError, "pixel_format='RGB8': expected one of Mono8"),
        ("aravis://Fake_1?buffers=0", ConfigError, "buffers='0': expected a positive integer"),
    ],
)
def test_bad_urls_are_config_errors(url, error, message):
    with pytest.raises(error, match=message):
        camera_for_url(url)


@pytest.mark.parametrize(
    "url, message",
    [
        ("aravis://No-Such-Camera", "cannot open camera 'No-Such-Camera'"),
        ("aravis://Fake_1?pixel_format=Mono12", "pixel format Mono12 not offered"),
        ("aravis://Fake_1?roi=0,0,9999,64", "roi width 9999 px: expected"),
        ("aravis://Fake_1?trigger_source=Line7", "no trigger source 'Line7'"),
    ],
)
def test_what_the_camera_cannot_do_is_an_error_at_open(url, message):
    with pytest.raises((ConfigError, DeviceError), match=message):
        camera_for_url(url).open()


# --- pixel formats -------------------------------------------------------------------------------------------------


def pack(values: np.ndarray, pixel_format: str) -> bytes:
    """Pack pixel values as the format's spec says, one pixel at a time (the slow, obvious way)."""
    bits = {"Mono10p": 10, "Mono12p": 12}.get(pixel_format)
    if bits:  # PFNC: a little-endian bit stream, least significant bit first
        stream = sum(int(v) << (bits * i) for i, v in enumerate(values.ravel()))
        return stream.to_bytes(-(-values.size * bits // 8), "little")
    out = bytearray()  # Mono12Packed (GigE Vision): per pair, high bytes around a nibble pair
    for a, b in values.reshape(-1, 2):
        out += bytes([a >> 4, (b & 0xF) << 4 | (a & 0xF), b >> 4])
    return bytes(out)


@pytest.mark.parametrize("pixel_format, bits", [("Mono10p", 10), ("Mono12p", 12), ("Mono12Packed", 12)])
def test_packed_formats_unpack_to_uint16(pixel_format, bits):
    rng = np.random.default_rng(bits)
    image = rng.integers(0, 2**bits, size=(6, 8), dtype=np.uint16)
    decoded = aravis.decode_pixels(pack(image, pixel_format), pixel_format, 8, 6)
    assert decoded.dtype == np.uint16
    np.testing.assert_array_equal(decoded, image)


def test_unpacked_formats_honour_row_padding():
    image = np.arange(12, dtype="<u2").reshape(3, 4) * 300
    padded = b"".join(row.tobytes() + b"\xff\xff" for row in image)
    np.testing.assert_array_equal(aravis.decode_pixels(padded, "Mono12", 4, 3, row_padding=2), image)
