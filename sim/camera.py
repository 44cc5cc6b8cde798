"""A simulated camera, ``sim://camN``: the camera interface of ``mocapd.drivers.camera`` over a :class:`SimWorld`.

In external-trigger mode the camera exposes on every pulse of the world's trigger line; in free-run mode on its own
clock; in software mode on :meth:`software_trigger`. Its clock has its own offset and drift. ``t_device_ns`` is the
camera clock at mid-exposure. Faults come from the world's spec, deterministic given the seed: each exposure draws
the same random numbers whatever the timing of the consumer.

With ``SimSpec.frame_buffers``, the camera lends the buffers of its pool (rendered in this process or by a render
worker) until its frames are released, as :mod:`mocapd.drivers.camera` says: while its frames hold all of them but
one, each frame comes as a copy. Without, each frame is a new array of its own.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterator
from urllib.parse import urlsplit

import numpy as np

from mocapd.daemon.errors import DeviceError, DeviceLost, DeviceTimeout
from mocapd.drivers.camera import Camera, CameraInfo, CameraSettings, Frame, FrameStatus, TriggerMode

from .pulses import Tap
from .render import Lending
from .world import SimWorld, Truth, default_world

log = logging.getLogger(__name__)

INCOMPLETE_FRACTION = 0.4
"""An incomplete frame lacks this lower fraction of its rows."""
_NO_FAULT = [1.0] * 4
"""The fault draws of a camera with no random fault: none is below its probability (0)."""


@dataclasses.dataclass(frozen=True)
class Exposure:
    """What the simulator knows of one frame: its session time and the pulse that fired it (None in free run)."""
    t_s: float
    pulse: int | None


class SimCamera(Camera):
    def __init__(self, world: SimWorld, index: int):
        model = world.cameras[index]
        super().__init__(f"sim://{model.id}")
        self.world = world
        self.index = index
        self.model = model
        seed = [world.spec.seed, index]
        clock = np.random.default_rng(seed + [1])
        self.clock_offset_ns = int(clock.integers(0, 10**12))
        self.clock_drift = float(clock.uniform(-1, 1) * world.spec.clock_drift_ppm * 1e-6)
        self._faults = world.faults(model.id)
        f = self._faults
        self._fault_rng = np.random.default_rng(seed + [2]) if f.drop or f.incomplete or f.late or f.miss_trigger \
            else None
        """The random numbers of the faults (None: the camera has no random fault, so they would change nothing)."""
        self._fault_numbers: list[list[float]] = []
        self._lending = _lending(world, index)
        self._dry = False
        """Whether the last frame came as a copy, its frames holding all of the pool's buffers but one."""
        self._pulses: Tap | None = None
        self._software: queue.SimpleQueue[float] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._frame_id = 0
        self._started_ns = 0
        self._free_run_n = 0
        self.exposures: collections.OrderedDict[int, Exposure] = collections.OrderedDict()
        """frame_id → :class:`Exposure` of the latest 10 000 frames exposed (for ground-truth look-ups)."""

    @property
    def info(self) -> CameraInfo:
        return CameraInfo(self.model.id, self.url, self.model.resolution, "Mono8",
                          (TriggerMode.FREE_RUN, TriggerMode.EXTERNAL, TriggerMode.SOFTWARE),
                          vendor="mocapd", model="simulated camera", serial=self.model.id)

    # --- lifecycle -----------------------------------------------------------------------------------------------

    def _vanished(self, t_s: float) -> bool:
        f = self._faults
        return f.vanish_at_s is not None and f.vanish_at_s <= t_s < f.vanish_at_s + f.vanish_for_s

    def _open(self) -> None:
        if self._vanished(self.world.now_s):
            raise DeviceError(f"{self.url}: no such camera (it vanished at {self._faults.vanish_at_s} s)")
        self._stop.clear()
        self._started_ns = time.monotonic_ns()
        self._free_run_n = 0

    def _close(self) -> None:
        self._stop.set()
        if self._pulses is not None:
            self.world.line.untap(self._pulses)
            self._pulses = None

    def _apply(self, settings: CameraSettings) -> None:
        wired = settings.trigger_mode is TriggerMode.EXTERNAL
        if wired and self._pulses is None:
            self._pulses = self.world.line.tap(self.world.spec.frame_buffers)
        elif not wired and self._pulses is not None:
            self.world.line.untap(self._pulses)
            self._pulses = None

    def truth(self, frame: Frame) -> Truth:
        """The ground truth of the world when ``frame`` (one of this camera's latest 10 000) was exposed."""
        return self.world.truth(self.exposures[frame.frame_id].t_s)

    def software_trigger(self) -> None:
        self._software.put((time.monotonic_ns() - self._started_ns) / 1e9)

    # --- frames --------------------------------------------------------------------------------------------------

    def _next_exposure(self, timeout_s: float) -> tuple[float, int | None, bool]:
        """The next exposure's session time, pulse (None in free run) and whether a buffer was free for it
        (:class:`~mocapd.sim.pulses.Tap`)."""
        mode = self.settings.trigger_mode
        try:
            if mode is TriggerMode.EXTERNAL:
                pulse, kept = self._pulses.get(timeout=timeout_s)
                return pulse.t_board_us / 1e6, pulse.index, kept
            if mode is TriggerMode.SOFTWARE:
                return self._software.get(timeout=timeout_s), None, True
        except queue.Empty:
            raise DeviceTimeout(f"{self.url}: no trigger within {timeout_s} s") from None
        # Free run: exposure n at n periods of the camera's own (drifting) clock.
        t_s = self._free_run_n / (self.settings.rate_hz * (1 + self.clock_drift))
        self._free_run_n += 1
        if self.world.realtime:
            due = self._started_ns + int(t_s * 1e9)
            wait = (due - time.monotonic_ns()) / 1e9
            if wait > timeout_s:
                raise DeviceTimeout(f"{self.url}: next frame due in {wait:.3f} s, beyond {timeout_s} s")
            if wait > 0 and self._stop.wait(wait):
                raise DeviceLost(f"{self.url}: closed")
        return t_s, None, True

    def _fault_draws(self) -> list[float]:
        """The exposure's four random numbers for the faults (drop, incomplete, late, missed trigger): the next
        four of the camera's generator, drawn 256 exposures at a time (the same numbers as four at a time), or
        ones when it has no random fault."""
        if self._fault_rng is None:
            return _NO_FAULT
        if not self._fault_numbers:
            self._fault_numbers = self._fault_rng.random((256, 4)).tolist()[::-1]
        return self._fault_numbers.pop()

    def _frames(self, timeout_s: float) -> Iterator[Frame]:
        # The next exposure, taken while the consumer reads this one: a camera whose consumer is behind exposes and
        # reads out its next frame meanwhile, as a real one does, instead of after the consumer asks for it.
        ahead: _Shot | None = None
        try:
            while self.is_open:
                shot, ahead = ahead or self._shoot(timeout_s), None
                if shot.vanished:
                    self.world.now_s = max(self.world.now_s, shot.mid_s)
                    self.stats.lost += 1
                    self.close()
                    raise DeviceLost(f"{self.url}: camera vanished at {shot.mid_s:.3f} s")
                if shot.develop is None:
                    continue                       # exposed but lost: the counter shows the gap
                pixels, give_back = self._lend(shot.develop(), shot.incomplete)
                handed = False
                try:                                # lent first: the next exposure is rendered into another buffer
                    if self._pulses is not None and self._pulses.waiting():
                        ahead = self._shoot(timeout_s)
                    if shot.late and self._stop.wait(self._faults.late_ms / 1e3):
                        return
                    handed = True
                finally:
                    if not handed and give_back is not None:
                        give_back()
                status = FrameStatus.INCOMPLETE if shot.incomplete else FrameStatus.OK
                t_device_ns = self.clock_offset_ns + int(round(shot.mid_s * (1 + self.clock_drift) * 1e9))
                trigger = shot.pulse if self.world.spec.knows_trigger_index else None
                yield Frame(self.camera_id, shot.frame_id, trigger, t_device_ns, time.monotonic_ns(), status, pixels,
                            give_back)
        finally:
            if ahead is not None and ahead.develop is not None:
                try:
                    ahead.develop()                 # its render's answer, so that the next one is the next frame's
                except DeviceError:
                    pass

    def _lend(self, pixels: np.ndarray, incomplete: bool) -> tuple[np.ndarray, Callable[[], None] | None]:
        """The pixels a developed frame gets, and what gives their buffer back when it is released (None: they are
        its own, a copy or a new array). A buffer is lent while another stays free for the next frame."""
        lending = self._lending
        if incomplete:
            pixels = pixels.copy()                  # not in the pool's buffer, whose background must stay whole
            pixels[int(len(pixels) * (1 - INCOMPLETE_FRACTION)):] = 0
            return pixels, None
        if lending is None:
            return pixels, None
        if len(lending.held) < lending.size - 1:
            self._dry = False
            lending.held.add(lending.latest)
            return pixels, functools.partial(lending.held.discard, lending.latest)
        if not self._dry:
            log.warning("%s: its frames hold %d of its %d buffers: the next ones come as copies until frames are "
                        "released", self.url, len(lending.held), lending.size)
        self._dry = True
        self.stats.dry_copies += 1
        return pixels.copy(), None

    def _shoot(self, timeout_s: float) -> _Shot:
        """The next exposure (the first that is not a missed trigger), its frame rendering unless it is lost."""
        while True:
            t_s, pulse, kept = self._next_exposure(timeout_s)
            mid_s = t_s + self.settings.exposure_us / 2e6
            if self._vanished(mid_s):
                return _Shot(mid_s, pulse, 0, vanished=True)
            drop, incomplete, late, miss = self._fault_draws()
            f = self._faults
            if pulse is not None and miss < f.miss_trigger:
                continue
            self._frame_id += 1
            self.exposures[self._frame_id] = Exposure(mid_s, pulse)
            while len(self.exposures) > 10_000:
                self.exposures.popitem(last=False)
            if drop < f.drop or not kept:
                return _Shot(mid_s, pulse, self._frame_id)
            develop = self.world.expose(self.index, mid_s, exposure_us=self.settings.exposure_us,
                                        gain_db=self.settings.gain_db)
            return _Shot(mid_s, pulse, self._frame_id, develop, incomplete < f.incomplete, late < f.late)


@dataclasses.dataclass(frozen=True)
class _Shot:
    """One exposure of a camera: at ``mid_s`` (session time), fired by ``pulse``, counted as ``frame_id``;
    ``develop`` gives its frame (None: exposed but lost), which is ``incomplete`` or ``late`` by the faults; or the
    camera ``vanished`` before it."""
    mid_s: float
    pulse: int | None
    frame_id: int
    develop: Callable[[], np.ndarray] | None = None
    incomplete: bool = False
    late: bool = False
    vanished: bool = False


def _lending(world: SimWorld, index: int) -> Lending | None:
    """How camera ``index`` of ``world`` lends its pool's buffers (in this process, or its render worker's), None
    when each of its frames is a new array."""
    if not (world.spec.frame_buffers and world.spec.noise):
        return None
    workers = world._workers
    return world.pools[index].lending if workers is None else workers.lending[index]


def from_url(url: str) -> SimCamera:
    """``sim://camN``: camera N of the installed world (``mocapd.sim.world.install``)."""
    parts = urlsplit(url)
    world = default_world()
    name = parts.netloc or parts.path.lstrip("/")
    try:
        return world.camera(name)
    except ValueError:
        raise DeviceError(f"{url}: no camera {name!r} in the simulated rig "
                          f"({', '.join(c.id for c in world.cameras)})") from None
