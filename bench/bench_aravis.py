"""Frame rate through the Aravis backend with Aravis's two fakes: the in-process ``Fake_1`` and the GigE Vision fake
camera on 127.0.0.1 (real GVCP/GVSP over the loopback interface). One line per case.

    .venv/bin/python bench/bench_aravis.py [--seconds 2]
"""

from __future__ import annotations

import argparse
import time

import gi

gi.require_version("Aravis", "0.8")
from gi.repository import Aravis  # noqa: E402

from mocapd.daemon.core.errors import DeviceTimeout  # noqa: E402
from mocapd.drivers.aravis import AravisCamera  # noqa: E402
from mocapd.drivers.camera import TriggerMode  # noqa: E402


def run_for(camera: AravisCamera, seconds: float) -> float:
    """Take frames for ``seconds`` (triggering each in software mode); returns the time taken, s."""
    software = camera.settings.trigger_mode is TriggerMode.SOFTWARE
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        if software:
            camera.software_trigger()
        try:
            for frame in camera.frames(timeout_s=1.0):
                frame.release()
                if software or time.monotonic() - t0 >= seconds:
                    break
        except DeviceTimeout:
            pass
    return time.monotonic() - t0


def measure(url: str, seconds: float, *, rate_hz: float, mode: TriggerMode, trigger_hz: float | None) -> str:
    camera = AravisCamera(url)
    camera.configure(exposure_us=100.0, gain_db=1.0, rate_hz=rate_hz, trigger_mode=mode)
    with camera:
        if trigger_hz is not None:
            camera.aravis_camera.get_device().get_fake_camera().set_trigger_frequency(trigger_hz)
        run_for(camera, 0.2)  # warm up
        stats = camera.stats
        start = stats.frames, stats.dropped, stats.incomplete
        elapsed = run_for(camera, seconds)
        frames, dropped, incomplete = (
            now - then for now, then in zip((stats.frames, stats.dropped, stats.incomplete), start)
        )
        width, height = camera.info.resolution
    asked = (
        "software trigger round trips"
        if mode is TriggerMode.SOFTWARE
        else f"external line at {trigger_hz:g} Hz"
        if mode is TriggerMode.EXTERNAL
        else f"free run at {rate_hz:g} Hz"
    )
    return (
        f"{url:44s} {width}x{height} Mono8, {asked}: {frames / elapsed:7.1f} frames/s "
        f"({frames} in {elapsed:.1f} s, {dropped} dropped, {incomplete} incomplete)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=2.0)
    seconds = parser.parse_args().seconds
    gv_fake = Aravis.GvFakeCamera.new("127.0.0.1", "GV01")
    if not gv_fake.is_running():
        raise SystemExit("the GigE Vision fake could not bind 127.0.0.1:3956 (is another one running?)")
    gv_fake.get_fake_camera().set_trigger_frequency(5000.0)
    full, small = "?roi=0,0,512,512", "?roi=0,0,128,128"  # the fakes keep the last region they were given
    cases = [
        ("aravis://Fake_1" + full, 1000.0, TriggerMode.FREE_RUN, None),
        ("aravis://Fake_1" + small, 1000.0, TriggerMode.FREE_RUN, None),
        ("aravis://Fake_1" + full, 1000.0, TriggerMode.EXTERNAL, 1000.0),
        ("aravis://127.0.0.1" + full, 1000.0, TriggerMode.FREE_RUN, None),
        ("aravis://127.0.0.1" + small, 1000.0, TriggerMode.FREE_RUN, None),
        ("aravis://127.0.0.1" + full, 200.0, TriggerMode.FREE_RUN, None),
        ("aravis://127.0.0.1" + full, 1000.0, TriggerMode.SOFTWARE, None),
    ]
    for url, rate_hz, mode, trigger_hz in cases:
        print(measure(url, seconds, rate_hz=rate_hz, mode=mode, trigger_hz=trigger_hz), flush=True)


if __name__ == "__main__":
    main()
