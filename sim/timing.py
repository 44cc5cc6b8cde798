"""When a simulated camera delivers a frame: the timing of a real GigE Vision camera, not of the renderer.

A triggered camera exposes from the trigger's edge for ``exposure_us``, then reads its sensor out row by row into
its frame memory, and streams the frame to the host as soon as a packet's worth is read (so the transfer overlaps
the readout and ends no sooner than it: Basler's pilot and racer manuals, "Frame Transmission Time"). The host's
network stack and driver hand the complete frame on a little later. So the frame of an exposure whose middle is at
``t_mid`` is delivered at

    t_mid + exposure/2 + max(readout, transfer) + host + jitter

where ``readout = rows × row_us`` and ``transfer = width × height × bytes/pixel ÷ link throughput``. The defaults
are those of a 1280×1024 Mono8 global-shutter camera of the CMV2000 class on 10GigE, the kind a lab needs at 200 Hz:
a row every 2.7 µs (1024 rows: 2.76 ms; such sensors give about 340 full frames a second), 1.31 MB a frame over a
link that carries 1.15 GB/s (1.14 ms, hidden under the readout), 100 µs in the host, and up to 50 µs of jitter
(half-normal). On 1 Gbit Ethernet (about 124 MB/s at full bandwidth, as Allied Vision's manuals measure it) the same
frame takes 10.6 ms to transfer: too long for 200 Hz, which is why ``link_mb_s`` is a parameter.

The simulator renders ahead to meet that time (:mod:`~mocapd.sim.camera`); a frame rendered after it is *late*,
counted by the camera (``CameraStats.late``) and delivered as soon as it is rendered.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mocapd.daemon.core import config


@dataclasses.dataclass(frozen=True)
class CameraTiming:
    """How long a simulated camera takes from its exposure to the host (``[timing]`` of a scenario)."""

    row_us: float = config.setting(2.7, ge=0)
    """Sensor readout, per row (µs)."""
    link_mb_s: float = config.setting(1150.0, gt=0)
    """What the camera's link carries (MB/s, 10⁶ bytes): 1150 for 10GigE, 124 for 1 GigE."""
    host_us: float = config.setting(100.0, ge=0)
    """From the frame's last packet to the frame handed to its consumer (µs)."""
    jitter_us: float = config.setting(50.0, ge=0)
    """The scale of the half-normal jitter added to each frame's delivery (µs)."""

    def readout_us(self, resolution: tuple[int, int]) -> float:
        """The sensor's readout (µs) at ``resolution`` (width, height px), and the transfer behind it, of Mono8."""
        w, h = resolution
        return max(h * self.row_us, w * h / self.link_mb_s)

    def mean_delay_us(self, resolution: tuple[int, int], exposure_us: float) -> float:
        """From the exposure's middle to the frame's delivery (µs), on average."""
        return exposure_us / 2 + self.readout_us(resolution) + self.host_us + self.jitter_us * np.sqrt(2 / np.pi)

    def taken_us(self, resolution: tuple[int, int], exposure_us: float) -> float:
        """From the exposure's start to when the simulated camera takes its frame from the renderer (µs): the
        readout's middle. The host receives a real camera's frame while the sensor is read out (the transfer
        overlaps the readout), so the simulator does its own work of handing the frame over then, and not on the
        pulse: at 200 Hz the pulse comes as the frame before's pose goes to the subscribers, whose processes would
        wait behind it."""
        return exposure_us + self.readout_us(resolution) / 2

    def delay_ns(self, resolution: tuple[int, int], exposure_us: float, rng: np.random.Generator) -> int:
        """From the exposure's middle to the frame's delivery (ns), one draw of ``rng`` for the jitter."""
        jitter = abs(rng.normal(0.0, self.jitter_us)) if self.jitter_us else 0.0
        return round((exposure_us / 2 + self.readout_us(resolution) + self.host_us + jitter) * 1000)
