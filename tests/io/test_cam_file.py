"""The recorded-file camera, ``file://``: a session's raw frames (with their recorded ids, trigger indices, times
and status), a lossless FFV1 video and an image sequence, through the registry; looping, pacing, the end of a
recording and bad URLs."""

from __future__ import annotations

import time

import numpy as np
import pytest
from camera_conformance import TIMEOUT_S, read
from file_camera_support import SESSION_RATE_HZ, images, picture, session, video
from record_support import centroids

from mocapd.daemon.core.errors import ConfigError, DeviceError
from mocapd.drivers.camera import FrameStatus, TriggerMode
from mocapd.drivers.registry import camera_for_url


def test_a_session_camera_gives_the_recorded_frames_ids_and_timing(tmp_path):
    cam = camera_for_url(f"file://{session(tmp_path / 's')}/cam1")
    with cam:
        assert cam.camera_id == cam.info.device_id == "cam1" and cam.info.resolution == (32, 24)
        frames = read(cam, 5)
    assert [f.frame_id for f in frames] == [100, 102, 104, 106, 108]
    assert cam.stats.dropped == 4  # the frames the session did not keep
    for f in frames:
        assert np.array_equal(f.pixels, picture(f.frame_id))
        c = centroids("cam1", f.frame_id)
        assert f.t_device_ns == c.t_device_ns and f.trigger_index == f.frame_id - 100
    assert [f.status for f in frames] == [FrameStatus.OK] * 2 + [FrameStatus.INCOMPLETE] + [FrameStatus.OK] * 2


def test_an_image_sequence_and_a_video_are_lossless_in_name_and_frame_order(tmp_path):
    for url, dtype in (
        (f"file://{images(tmp_path / 'seq16', dtype=np.uint16)}", np.uint16),
        (f"file://{video(tmp_path / 'clip.avi')}", np.uint8),
    ):
        cam = camera_for_url(url)
        with cam:
            frames = read(cam, 6)
        assert [f.frame_id for f in frames] == list(range(6))
        for f in frames:
            assert f.pixels.dtype == dtype and np.array_equal(f.pixels, picture(f.frame_id, dtype))
    assert cam.info.device_id == "clip" and frames[1].t_device_ns == 20_000_000  # 50 frames/s


def test_a_recording_ends_its_frames_at_its_end_and_loop_goes_on_with_growing_ids(tmp_path):
    path = images(tmp_path / "seq", n=3)
    cam = camera_for_url(f"file://{path}", camera_id="side")
    assert cam.finite
    with cam:
        frames = list(cam.frames(timeout_s=TIMEOUT_S))  # ends, without waiting for the timeout
        assert [(f.camera_id, f.frame_id, f.trigger_index) for f in frames] == [("side", i, i) for i in range(3)]
        assert list(cam.frames(timeout_s=TIMEOUT_S)) == []
    assert cam.camera_id == "side" and cam.info.device_id == "seq"
    looping = camera_for_url(f"file://{path}?loop=1")
    assert not looping.finite
    with looping:
        frames = read(looping, 7)
    assert [f.frame_id for f in frames] == [0, 1, 2, 3, 4, 5, 6]
    assert np.array_equal(frames[4].pixels, picture(1))


def test_the_rate_is_the_recordings_own(tmp_path):
    """A video's rate is its own, a session's the recorded one, images' the URL's ``rate_hz`` (else the
    configured rate); device times follow it, and the rate is known before the camera is opened."""
    clip = camera_for_url(f"file://{video(tmp_path / 'clip.avi')}")
    assert clip.rate_hz == 50.0
    recorded = camera_for_url(f"file://{session(tmp_path / 's')}/cam1")
    assert recorded.rate_hz == SESSION_RATE_HZ
    given = camera_for_url(f"file://{images(tmp_path / 'seq', n=3)}?rate_hz=250")
    assert given.rate_hz == 250.0
    with given:
        assert [f.t_device_ns for f in given.frames(timeout_s=TIMEOUT_S)] == [0, 4_000_000, 8_000_000]
    configured = camera_for_url(f"file://{tmp_path / 'seq'}")
    configured.configure(rate_hz=40.0)
    assert configured.rate_hz == 40.0
    with pytest.raises(ConfigError, match="rate_hz='0': expected a positive number"):
        camera_for_url(f"file://{tmp_path / 'seq'}?rate_hz=0")


def test_realtime_paces_free_run_frames_at_the_rate(tmp_path):
    cam = camera_for_url(f"file://{images(tmp_path / 'seq', n=12)}?realtime=1")
    cam.configure(rate_hz=50.0)
    with cam:
        start = time.monotonic()
        read(cam, 11)
        elapsed = time.monotonic() - start
    assert elapsed >= 10 / 50 * 0.95


def test_bad_urls_and_recordings_are_device_errors_naming_them(tmp_path):
    with pytest.raises(DeviceError, match="is neither a video, an image directory nor a camera"):
        camera_for_url(f"file://{tmp_path}/nothing/cam0").open()
    s = session(tmp_path / "s", n=2)
    with pytest.raises(DeviceError, match="frames/cam0.mcr: no raw frames of camera 'cam0'"):
        camera_for_url(f"file://{s}/cam0").open()
    (tmp_path / "empty").mkdir()
    with pytest.raises(DeviceError, match="empty: no images"):
        camera_for_url(f"file://{tmp_path / 'empty'}").open()
    (tmp_path / "bad.avi").write_bytes(b"not a video")
    with pytest.raises(DeviceError, match="cannot open this video|holds no frames"):
        camera_for_url(f"file://{tmp_path / 'bad.avi'}").open()
    with pytest.raises(ConfigError, match="unknown parameter 'speed'"):
        camera_for_url(f"file://{s}/cam1?speed=2")
    cam = camera_for_url(f"file://{s}/cam1")
    with cam, pytest.raises(ValueError, match="trigger mode external is not supported"):
        cam.configure(trigger_mode=TriggerMode.EXTERNAL)


def test_an_unreadable_image_in_a_sequence_is_an_incomplete_frame_and_the_sequence_goes_on(tmp_path, caplog):
    path = images(tmp_path / "seq", n=5)
    (path / "img0002.png").write_bytes(b"\x89PNG cut short")
    with camera_for_url(f"file://{path}") as cam:
        frames = list(cam.frames(timeout_s=TIMEOUT_S))
        assert [(f.frame_id, f.status) for f in frames] == [
            (0, FrameStatus.OK),
            (1, FrameStatus.OK),
            (2, FrameStatus.INCOMPLETE),
            (3, FrameStatus.OK),
            (4, FrameStatus.OK),
        ]
        assert cam.stats.incomplete == 1 and np.array_equal(frames[3].pixels, picture(3))
    assert "img0002.png: OpenCV cannot read this image: frame 2 is incomplete" in caplog.text
    (path / "img0000.png").write_bytes(b"")
    with pytest.raises(DeviceError, match="img0000.png: OpenCV cannot read this image"):
        camera_for_url(f"file://{path}").open()
