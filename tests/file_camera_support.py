"""Recordings for the tests of ``file://`` cameras: a session with raw frames, an image sequence and an FFV1 video,
each of small deterministic pictures."""

from __future__ import annotations

import cv2
import numpy as np
from record_support import centroids, manifest

from mocapd.daemon.io.record.session import SessionWriter
from mocapd.drivers.camera import FrameStatus

N = 40
SESSION_RATE_HZ = 120.0


def picture(i: int, dtype=np.uint8) -> np.ndarray:
    rng = np.random.default_rng(i)
    return rng.integers(0, np.iinfo(dtype).max, (24, 32), dtype=dtype)


def session(path, *, n: int = N, every: int = 2):
    """A session whose cam1 kept every ``every``-th frame (ids 100, 100 + every, ...), frame 104 incomplete."""
    w = SessionWriter(path, manifest(rate_hz=SESSION_RATE_HZ))
    for i in range(n):
        fid = 100 + every * i
        w.write_centroids(
            centroids("cam1", fid, trigger_index=fid - 100), FrameStatus.INCOMPLETE if fid == 104 else FrameStatus.OK
        )
        w.write_raw("cam1", fid, picture(fid))
    w.close()
    return path


def images(path, n: int = N, dtype=np.uint8):
    path.mkdir()
    for i in range(n):
        assert cv2.imwrite(str(path / f"img{i:04d}.png"), picture(i, dtype))
    (path / "notes.txt").write_text("not an image")
    return path


def video(path, n: int = N):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 50, (32, 24), isColor=False)
    assert w.isOpened()
    for i in range(n):
        w.write(picture(i))
    w.release()
    return path
