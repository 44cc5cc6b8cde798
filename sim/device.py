"""A simulated camera: the camera interface of ``mocapd.drivers.camera`` over a world (:class:`World`: what it needs of
a :class:`~mocapd.sim.world.SimWorld`); ``sim://camN`` URLs name them (:mod:`~mocapd.sim.camera`).

In external-trigger mode the camera exposes on every pulse of the world's trigger line; in free-run mode on its own
clock; in software mode on :meth:`software_trigger`. Its clock has its own offset and drift. ``t_device_ns`` is the
camera clock at mid-exposure. Faults come from the world's spec, deterministic given the seed: each exposure draws
the same random numbers whatever the timing of the consumer.

With ``SimSpec.frame_buffers``, the camera lends the buffers of its pool (rendered in this process or by a render
worker) until its frames are released, as :mod:`mocapd.drivers.camera` says: while its frames hold all of them but
one, each frame comes as a copy. Without, each frame is a new array of its own.

With ``SimSpec.centroids_only`` the camera renders nothing: each frame carries the centroids its world projects for
the instant (``Frame.blobs``, :meth:`~mocapd.sim.world.SimWorld.centroids`) and a blank image, as a camera that
detects on board sends them; its faults and timing are the same, and render workers compute them (ahead of the
pulses, as they render frames) when there are any.

A frame is delivered when a real camera would deliver it (:mod:`~mocapd.sim.timing`): from the host time of its
exposure (the pulse's edge; in free run, the camera's own schedule, in real time), whatever the renderer is doing,
and taken from the renderer halfway through its readout (:meth:`~mocapd.sim.timing.CameraTiming.taken_us`), when a
real camera's frame reaches the host, not on the pulse.
With render workers, a triggered camera in step with its pulses asks for the frames of the next ones as soon as it
has handed one on (:data:`RENDER_AHEAD`: the pulses come at the board's period, and the subject's motion is known
ahead), so that each is rendered by the time its pulse comes. A pulse that is not the one foreseen (the first of a run,
another rate, a frame pushed out) throws that render away: its noise draws go with it, so the frames after differ from
those of a camera that did not look ahead. A frame rendered after its delivery time is counted late (``stats.late``) and
delivered at once.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import NamedTuple, Protocol

import numpy as np

from mocapd.daemon.core.errors import DeviceError, DeviceLost, DeviceTimeout
from mocapd.daemon.rig.cameras import Camera as CameraModel
from mocapd.drivers.camera import Camera, CameraInfo, CameraSettings, Frame, FrameStatus, TriggerMode

from .pulses import RUN_GAP_US, Pulse, PulseLine, Tap
from .render import Lending
from .spec import FaultSpec, SimSpec, Truth

log = logging.getLogger(__name__)

RENDER_AHEAD = 3
"""A triggered camera with render workers asks for the frames of this many pulses ahead of them (three periods for
the renderer to meet each frame's time, 15 ms at 200 Hz), fewer when its pool has no room for them
(:meth:`SimCamera._foresee`)."""
CENTROIDS_AHEAD = 40
"""A triggered camera with ``centroids_only`` and render workers asks for the centroids of this many pulses ahead
(200 ms at 200 Hz): they take no buffer, and a worker kept from the CPU for a while still meets each frame's time."""
INCOMPLETE_FRACTION = 0.4
"""An incomplete frame lacks this lower fraction of its rows."""
_NO_FAULT = [1.0] * 4
"""The fault draws of a camera with no random fault: none is below its probability (0)."""


class World(Protocol):
    """What a simulated camera needs of its world (:class:`~mocapd.sim.world.SimWorld` has it): the spec, the rig's
    camera models, the trigger line, the latest session time reached, whether free-running cameras keep real time,
    and whether render workers render the frames; a camera's faults, the truth of an instant, a frame exposed (or,
    ``centroids_only``, the centroids a camera sees at an instant), when the last one given was painted, and how a
    camera's buffers are lent (None: each frame a new array)."""

    spec: SimSpec
    cameras: Sequence[CameraModel]
    line: PulseLine
    now_s: float
    realtime: bool

    @property
    def in_workers(self) -> bool: ...

    def faults(self, camera_id: str) -> FaultSpec: ...

    def truth(self, t_s: float) -> Truth: ...

    def expose(self, camera: int, t_s: float, *, exposure_us: float, gain_db: float) -> Callable[[], np.ndarray]: ...

    def sense(self, camera: int, t_s: float) -> Callable[[], tuple[np.ndarray, ...]]: ...

    def painted_ns(self, camera: int) -> int: ...

    def lending(self, camera: int) -> Lending | None: ...


class Exposure(NamedTuple):
    """What the simulator knows of one frame: its session time and the pulse that fired it (None in free run)."""

    t_s: float
    pulse: int | None


KEPT_EXPOSURES = 10_000


class Exposures(collections.OrderedDict):
    """frame_id → :class:`Exposure` of a camera's latest :data:`KEPT_EXPOSURES` frames. Each is kept as a plain
    tuple of numbers, which the collector of reference cycles stops tracking (a named tuple it tracks for ever), so
    that eight cameras' worth of them do not lengthen each full collection, which holds the daemon's threads."""

    def add(self, frame_id: int, t_s: float, pulse: int | None) -> None:
        self[frame_id] = (t_s, pulse)
        while len(self) > KEPT_EXPOSURES:
            self.popitem(last=False)

    def __getitem__(self, frame_id: int) -> Exposure:
        return Exposure(*super().__getitem__(frame_id))

    def values(self) -> Iterator[Exposure]:
        return (Exposure(*v) for v in super().values())


class SimCamera(Camera):
    """Camera ``index`` of ``world``'s rig, ``sim://`` and its id."""

    def __init__(self, world: World, index: int):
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
        self._fault_rng = (
            np.random.default_rng(seed + [2]) if f.drop or f.incomplete or f.late or f.miss_trigger else None
        )
        """The random numbers of the faults (None: the camera has no random fault, so they would change nothing)."""
        self._fault_numbers: list[list[float]] = []
        self._lending = world.lending(index)
        w, h = model.resolution
        self._blank = np.broadcast_to(np.uint8(0), (h, w))
        """The image of a frame with ``centroids_only``: dark, and no memory of its own."""
        self._dry = False
        """Whether the last frame came as a copy, its frames holding all of the pool's buffers but one."""
        self._pulses: Tap | None = None
        self._software: queue.SimpleQueue[tuple[float, int]] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._delays = np.random.default_rng(seed + [3])
        """The random numbers of the delivery's jitter."""
        self._last_pulse: Pulse | None = None
        self._period_us: int | None = None
        """The time between the last two pulses (µs; None: they were not of one run)."""
        self._foreseen: collections.deque[_Render] = collections.deque()
        """The frames asked for ahead, of the pulses foreseen, in their order (not taken yet)."""
        self._frame_id = 0
        self._started_ns = 0
        self._free_run_n = 0
        self.exposures = Exposures()
        """Of the latest frames exposed, for ground-truth look-ups."""

    @property
    def info(self) -> CameraInfo:
        return CameraInfo(
            self.model.id,
            self.url,
            self.model.resolution,
            "Mono8",
            (TriggerMode.FREE_RUN, TriggerMode.EXTERNAL, TriggerMode.SOFTWARE),
            vendor="mocapd",
            model="simulated camera",
            serial=self.model.id,
        )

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
        """The ground truth of the world when ``frame`` (one of this camera's latest :data:`KEPT_EXPOSURES`) was
        exposed."""
        return self.world.truth(self.exposures[frame.frame_id].t_s)

    def software_trigger(self) -> None:
        now_ns = time.monotonic_ns()
        self._software.put(((now_ns - self._started_ns) / 1e9, now_ns))

    # --- frames --------------------------------------------------------------------------------------------------

    def _next_exposure(self, timeout_s: float) -> tuple[float, int | None, bool, int | None]:
        """The next exposure's session time, pulse (None in free run), whether a buffer was free for it
        (:class:`~mocapd.sim.pulses.Tap`), and its host time (ns; None in free run out of real time: as soon as the
        consumer asks)."""
        mode = self.settings.trigger_mode
        try:
            if mode is TriggerMode.EXTERNAL:
                pulse, kept = self._pulses.get(timeout=timeout_s)
                last, self._last_pulse = self._last_pulse, pulse
                gap = None if last is None else pulse.t_board_us - last.t_board_us
                self._period_us = gap if gap is not None and 0 < gap < RUN_GAP_US else None
                return pulse.t_board_us / 1e6, pulse.index, kept, pulse.t_host_ns
            if mode is TriggerMode.SOFTWARE:
                t_s, t_host_ns = self._software.get(timeout=timeout_s)
                return t_s, None, True, t_host_ns
        except queue.Empty:
            raise DeviceTimeout(f"{self.url}: no trigger within {timeout_s} s") from None
        # Free run: exposure n at n periods of the camera's own (drifting) clock.
        t_s = self._free_run_n / (self.settings.rate_hz * (1 + self.clock_drift))
        self._free_run_n += 1
        if not self.world.realtime:
            return t_s, None, True, None
        due = self._started_ns + int(t_s * 1e9)
        wait = (due - time.monotonic_ns()) / 1e9
        if wait > timeout_s:
            raise DeviceTimeout(f"{self.url}: next frame due in {wait:.3f} s, beyond {timeout_s} s")
        if wait > 0 and self._stop.wait(wait):
            raise DeviceLost(f"{self.url}: closed")
        return t_s, None, True, due

    def _fault_draws(self, *, peek: int | None = None) -> list[float]:
        """The exposure's four random numbers for the faults (drop, incomplete, late, missed trigger): the next
        four of the camera's generator, drawn 256 exposures at a time (the same numbers as four at a time), or
        ones when it has no random fault. ``peek``: those of the exposure ``peek`` after the next (0: the next),
        left for it."""
        if self._fault_rng is None:
            return _NO_FAULT
        while len(self._fault_numbers) <= (peek or 0):  # the next ones last, as pop() takes them
            self._fault_numbers[:0] = self._fault_rng.random((256, 4)).tolist()[::-1]
        return self._fault_numbers.pop() if peek is None else self._fault_numbers[-1 - peek]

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
                    continue  # exposed but lost: the counter shows the gap
                if shot.taken_ns is not None and self._stop.wait(max(0, shot.taken_ns - time.monotonic_ns()) / 1e9):
                    _drop(shot.develop)  # (the next answer on the link stays the next frame's)
                    return
                if self.world.spec.centroids_only:  # the camera's own blobs, and no image
                    blobs, pixels, give_back = shot.develop(), self._blank, None
                else:
                    blobs, (pixels, give_back) = None, self._lend(shot.develop(), shot.incomplete)
                if shot.due_ns is not None and self.world.painted_ns(self.index) > shot.due_ns:
                    self.stats.late += 1
                handed = False
                try:  # lent first: the next exposure is rendered into another buffer
                    if self._pulses is not None and self._pulses.waiting():
                        ahead = self._shoot(timeout_s)
                    else:  # behind, the frames foreseen would be pushed out unseen
                        self._foresee()
                    due_ns = shot.due_ns
                    if shot.late:
                        due_ns = (time.monotonic_ns() if due_ns is None else due_ns) + int(self._faults.late_ms * 1e6)
                    if due_ns is not None and self._stop.wait(max(0, due_ns - time.monotonic_ns()) / 1e9):
                        return
                    handed = True
                finally:
                    if not handed and give_back is not None:
                        give_back()
                status = FrameStatus.INCOMPLETE if shot.incomplete else FrameStatus.OK
                t_device_ns = self.clock_offset_ns + int(round(shot.mid_s * (1 + self.clock_drift) * 1e9))
                trigger = shot.pulse if self.world.spec.knows_trigger_index else None
                yield Frame(
                    self.camera_id,
                    shot.frame_id,
                    trigger,
                    t_device_ns,
                    time.monotonic_ns(),
                    status,
                    pixels,
                    give_back,
                    blobs=blobs,
                )
        finally:
            if ahead is not None and ahead.develop is not None:
                _drop(ahead.develop)
            self._forget()

    def _lend(self, pixels: np.ndarray, incomplete: bool) -> tuple[np.ndarray, Callable[[], None] | None]:
        """The pixels a developed frame gets, and what gives their buffer back when it is released (None: they are
        its own, a copy or a new array). A buffer is lent while another stays free for the next frame."""
        lending = self._lending
        if incomplete:
            pixels = pixels.copy()  # not in the pool's buffer, whose background must stay whole
            pixels[int(len(pixels) * (1 - INCOMPLETE_FRACTION)) :] = 0
            return pixels, None
        if lending is None:
            return pixels, None
        if len(lending.held) < lending.size - 1:
            self._dry = False
            lending.held.add(lending.latest)
            return pixels, functools.partial(lending.held.discard, lending.latest)
        if not self._dry:
            log.warning(
                "%s: its frames hold %d of its %d buffers: the next ones come as copies until frames are released",
                self.url,
                len(lending.held),
                lending.size,
            )
        self._dry = True
        self.stats.dry_copies += 1
        return pixels.copy(), None

    def _shoot(self, timeout_s: float) -> _Shot:
        """The next exposure (the first that is not a missed trigger), its frame rendering unless it is lost."""
        while True:
            t_s, pulse, kept, t_host_ns = self._next_exposure(timeout_s)
            mid_s = t_s + self.settings.exposure_us / 2e6
            if self._vanished(mid_s):
                return _Shot(mid_s, pulse, 0, vanished=True)
            drop, incomplete, late, miss = self._fault_draws()
            f = self._faults
            if pulse is not None and miss < f.miss_trigger:
                continue
            self._frame_id += 1
            self.exposures.add(self._frame_id, mid_s, pulse)
            exposure_us, timing, resolution = self.settings.exposure_us, self.world.spec.timing, self.model.resolution
            due_ns = taken_ns = None
            if t_host_ns is not None:
                due_ns = t_host_ns + round(exposure_us * 500) + timing.delay_ns(resolution, exposure_us, self._delays)
                taken_ns = t_host_ns + round(timing.taken_us(resolution, exposure_us) * 1000)
            if drop < f.drop or not kept:
                self._render(mid_s, wanted=False)
                return _Shot(mid_s, pulse, self._frame_id, due_ns)
            return _Shot(
                mid_s,
                pulse,
                self._frame_id,
                due_ns,
                self._render(mid_s),
                incomplete < f.incomplete,
                late < f.late,
                taken_ns=taken_ns,
            )

    def _render(self, mid_s: float, *, wanted: bool = True) -> Callable[[], np.ndarray] | None:
        """What gives the frame exposed at ``mid_s`` (session time): the first render asked for ahead, if it was of
        that instant at these settings, or a new one; the renders ahead of another instant are thrown away. Not
        ``wanted`` (a frame lost): None, and the render of that instant too."""
        instant = (mid_s, self.settings.exposure_us, self.settings.gain_db)
        if self._foreseen and self._foreseen[0].instant == instant:
            develop = self._foreseen.popleft().develop
            if wanted:
                return develop
            _drop(develop)
            return None
        self._forget()
        if not wanted:
            return None
        return self._ask(*instant)

    def _ask(self, mid_s: float, exposure_us: float, gain_db: float) -> Callable[[], np.ndarray | tuple]:
        """Start the frame of ``mid_s`` at these settings (with ``centroids_only``, its centroids), in process or
        in the render workers: what gives it."""
        if self.world.spec.centroids_only:
            return self.world.sense(self.index, mid_s)
        return self.world.expose(self.index, mid_s, exposure_us=exposure_us, gain_db=gain_db)

    def _forget(self) -> None:
        """Throw away the renders asked for ahead (their answers come first on the link: taken, and dropped)."""
        while self._foreseen:
            _drop(self._foreseen.popleft().develop)

    def _foresee(self) -> None:
        """Ask the render workers for the frames of the next :data:`RENDER_AHEAD` pulses that should come (the last
        one plus the board's period, and so on), as far as the faults' next draws would expose and keep them, and
        as the pool has room: a buffer for each, beside those its consumer's frames hold, and one free (with
        ``centroids_only``, for the centroids of the next :data:`CENTROIDS_AHEAD`, which take no buffer). None when no
        pulse is foreseen (none yet, or the last one began a run) or frames are rendered in this process (on the
        call that takes them)."""
        if self._period_us is None or self._pulses is None or not self.world.in_workers:
            return
        if self._lending is None:  # centroids, in no buffer
            ahead = CENTROIDS_AHEAD
        else:
            ahead = min(RENDER_AHEAD, self.world.spec.frame_buffers - len(self._lending.held) - 1)
        exposure_us, gain_db = self.settings.exposure_us, self.settings.gain_db
        while len(self._foreseen) < ahead:
            j = len(self._foreseen)
            drop, _, _, miss = self._fault_draws(peek=j)
            if drop < self._faults.drop or miss < self._faults.miss_trigger:
                return
            mid_s = (self._last_pulse.t_board_us + (j + 1) * self._period_us) / 1e6 + exposure_us / 2e6
            self._foreseen.append(_Render(mid_s, exposure_us, gain_db, self._ask(mid_s, exposure_us, gain_db)))


def _drop(develop: Callable[[], np.ndarray]) -> None:
    """Take a render's answer and drop its frame (so that the next answer on the link is the next frame's)."""
    try:
        develop()
    except DeviceError:
        pass


@dataclasses.dataclass(frozen=True)
class _Shot:
    """One exposure of a camera: at ``mid_s`` (session time), fired by ``pulse``, counted as ``frame_id``, due at
    the host at ``due_ns`` (None: when the consumer asks); ``develop`` gives its frame (None: exposed but lost),
    which is ``incomplete`` or ``late`` by the faults, and is taken from the renderer at ``taken_ns`` (None: at
    once; :meth:`~mocapd.sim.timing.CameraTiming.taken_us`); or the camera ``vanished`` before it."""

    mid_s: float
    pulse: int | None
    frame_id: int
    due_ns: int | None = None
    develop: Callable[[], np.ndarray] | None = None
    incomplete: bool = False
    late: bool = False
    vanished: bool = False
    taken_ns: int | None = None


@dataclasses.dataclass(frozen=True)
class _Render:
    """A frame asked of the renderer: of the instant ``mid_s`` (session time) at these settings; ``develop`` gives
    it."""

    mid_s: float
    exposure_us: float
    gain_db: float
    develop: Callable[[], np.ndarray]

    @property
    def instant(self) -> tuple[float, float, float]:
        return self.mid_s, self.exposure_us, self.gain_db
