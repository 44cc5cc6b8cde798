"""Frame-set assembly: each camera's :class:`~mocapd.daemon.stages.detect.Centroids` → one :class:`FrameSet` per trigger
pulse (hardware sync) or per instant (software sync). A plain stage (DESIGN.md, "Data flow"): the runtime feeds it
pulses and centroids from its threads through :meth:`HardwareAssembler.process` and asks for the sets that are due
with :meth:`~_Assembler.poll`; it holds no thread, queue or socket, and reads no clock (``now_ns`` is passed in).

Hardware sync (:class:`HardwareAssembler`). The trigger board reports every pulse ``(run, index, t_board_us,
t_host_ns)``; each camera exposes once per pulse, but most cameras (GigE, and the simulator's by default) do not
say which pulse a frame belongs to. The assembler keeps, per camera, a map from the camera's clock to the board's
clock, ``t_board ≈ board_ref + (t_device − device_ref) / rate``, and puts each frame on the pulse whose board time
is nearest its mapped device time:

- A camera is *anchored* by its first frame, in one of three ways:

  1. By the frame's ``trigger_index``, when the camera knows it.
  2. At the start of a run (docs/trigger-protocol.md: the cameras are armed before START): a camera that was idle
     (no frame since it was opened before the run began, or a pause of the trigger) and whose frame arrives within
     the run's first ``ANCHOR_FRAMES`` pulses puts that frame on pulse 0, however long the host took to deliver
     it. This assumes the camera exposed and delivered pulse 0; one that lost it is placed a pulse early, as with
     any count of frames from the start.
  3. Otherwise (a camera opened mid-run) by host time, once ``ANCHOR_FRAMES`` frames have come (or fewer before a
     pause of the trigger). Each is brought back to the first frame's pulse by the periods between them (from
     device time), and the earliest of these arrivals, less the shortest latency, is put on the pulse nearest in
     host time. The shortest latency (arrival − pulse host time) is the camera's own over its last placed frames
     (kept across re-opens), else the median of the other cameras', else ``sync.latency_ms``; it must be right to
     within half a period for the fastest of those frames, so one slow frame does not misplace the camera. The last
     of them must have come at the pace of the pulses, not in a burst after a stall (until the camera has caught
     up, the oldest is discarded).

  Every later frame is placed by device time alone.
- After each placed frame the map's reference moves to that frame (so the offset follows the drift), and ``rate``
  (device ns per board µs) is measured over the time since the anchor, once that spans a second.
- A frame further than ``sync.tolerance_us`` from every pulse is *out of sync*: counted and discarded; three in a
  row drop the anchor, and the camera is anchored again. So is a camera whose device clock goes back (re-opened,
  power-cycled), one that :meth:`~_Assembler.camera_opened` is called for, and every camera when the board clock
  goes back (a board reset). A frame counter that goes back (a re-open that kept the clock, or a wrap the driver
  did not unwrap) re-anchors only the counter.
- Between two frames of a camera, the pulses skipped are classified with its frame counter: a counter step with no
  frame is a frame the camera took but lost (``counter_gaps``), a pulse with no counter step one it never exposed
  (``missed_triggers``). Pulses are ordered by board time (exact), never by host time, so runs that restart their
  index at 0 follow each other without a special case.
- A camera contributes at most one frame to a set, and a frame goes to exactly one pulse: a set never mixes pulses.

Software sync (:class:`SoftwareAssembler`), for cameras without a trigger input: each camera's device time is
mapped to the host clock by the lower envelope of ``t_host_ns − t_device_ns`` over its last frames (the one-sided
transport delay is noise; its minimum is a constant of the camera). A set starts at the earliest waiting frame and
takes, per camera, its oldest frame within ``sync.software_tolerance_ms``; the spread of their times is the set's
``skew_ns``.

Index sync (:class:`IndexAssembler`), for recordings (``file://`` cameras), whose frames carry their index in the
recording as ``trigger_index``: set k holds every camera's frame of index k, whenever each camera was opened or
read. It goes out once every camera that is not lost has delivered index k or a later one (a camera's frames come
in order), with no deadline: a recording loses nothing by being waited for, and a camera at its end is lost.

In hardware and software sync a set goes out, in order, as soon as every camera that is not lost
(:meth:`~_Assembler.camera_lost`) has its frame, or at its deadline (``sync.deadline_ms`` after its trigger) with the
cameras that made it. In hardware sync a set also goes out as soon as each camera it lacks has a frame on a later pulse
(a camera's frames come in order: the frame it lacks was lost), so that a dropped frame costs one trigger period, not
the deadline. A frame for a set already gone out is counted ``late``. Every set a camera misses counts in its
``dropped``.
"""

from __future__ import annotations

import bisect
import dataclasses
import itertools
import logging
import statistics
from collections import deque
from collections.abc import Iterable, Sequence

import numpy as np

from mocapd.daemon.core.config import SyncConfig
from mocapd.drivers.trigger import Pulse

from .detect import Centroids

log = logging.getLogger(__name__)

LATENCY_FRAMES = 32
"""A camera's latency is measured over this many of its last placed frames."""
ANCHOR_FRAMES = 8
"""A camera without a trigger index is anchored on this many of its frames."""
ANCHOR_GAP_PERIODS = 10
"""Frames this many trigger periods apart or more are not used together to anchor a camera."""
MISFITS_TO_REANCHOR = 3
"""This many out-of-sync frames in a row drop a camera's anchor."""
RATE_BASELINE_US = 1_000_000
"""A camera's clock rate is measured once its anchored frames span this much board time."""
HISTORY_PULSES = 4096
"""Pulses kept for placing frames (20 s at 200 Hz); a frame older than that is late anyway."""
ENVELOPE_FRAMES = 256
"""Software sync: the device → host offset is the minimum over this many of a camera's last frames."""


@dataclasses.dataclass(frozen=True, eq=False)
class FrameSet:
    """The frames of all cameras for one trigger pulse (or one instant, in software sync).

    ``frame`` counts the sets from 0, with no gap (a pulse that no camera made still gives a set). ``run`` and
    ``index`` are the trigger pulse ``(run, k)``, ``t_board_us`` its board time (None in software sync).
    ``t_trigger_ns`` (host monotonic ns) is the pulse's host time, or in software sync the earliest exposure of the
    set mapped to the host clock. ``t_complete_ns`` is when the set was final: its last frame's arrival, or its
    deadline. ``centroids`` has one entry per camera of ``camera_ids``, None where the camera is missing.
    ``skew_ns`` is the spread of the members' exposure times (software sync; None in hardware sync)."""

    frame: int
    run: int | None
    index: int | None
    t_board_us: int | None
    t_trigger_ns: int
    t_complete_ns: int
    camera_ids: tuple[str, ...]
    centroids: tuple[Centroids | None, ...]
    skew_ns: int | None = None

    @property
    def complete(self) -> bool:
        """Every camera is present."""
        return all(c is not None for c in self.centroids)

    @property
    def present(self) -> tuple[str, ...]:
        return tuple(cid for cid, c in zip(self.camera_ids, self.centroids) if c is not None)

    def uv_px(self) -> list[np.ndarray]:
        """Per camera, ``(N_c, 2)`` undistorted px; ``(0, 2)`` for a missing camera (the reconstructor's input)."""
        return [np.zeros((0, 2)) if c is None else c.uv_px for c in self.centroids]


@dataclasses.dataclass
class CameraSyncStats:
    """Counters of one camera, from the assembler's start."""

    frames: int = 0
    """Frames received."""
    matched: int = 0
    """Frames that went out in a set."""
    dropped: int = 0
    """Sets that went out without this camera."""
    counter_gaps: int = 0
    """Frames the camera's counter says it took but never delivered."""
    missed_triggers: int = 0
    """Pulses the camera did not expose on (no counter step)."""
    out_of_sync: int = 0
    """Frames that fit no pulse (or a pulse the camera already had a frame for), discarded."""
    late: int = 0
    """Frames that arrived after their set went out."""
    unmatched: int = 0
    """Frames discarded unplaced: their pulse did not come within a second (or the deadline, if longer), too many
    waited, or the camera was re-opened while they waited to anchor it."""
    anchors: int = 0
    """Times the camera's clock was anchored to the pulses (1 + re-anchors)."""


class _Assembler:
    """What both modes share: the cameras, their counters, the lost cameras and the release of sets."""

    def __init__(self, camera_ids: Sequence[str], settings: SyncConfig):
        if not camera_ids or len(set(camera_ids)) != len(camera_ids):
            raise ValueError(f"assembler: camera ids must be unique and not empty, got {list(camera_ids)}")
        self.camera_ids = tuple(camera_ids)
        self.settings = settings
        self.stats = {cid: CameraSyncStats() for cid in self.camera_ids}
        self.released = 0
        """Sets gone out (the next set's ``frame``)."""
        self._lost: set[str] = set()
        self._deadline_ns = int(settings.deadline_ms * 1e6)

    @property
    def expected(self) -> frozenset[str]:
        """The cameras a set waits for (all but the lost ones)."""
        return frozenset(self.camera_ids) - self._lost

    def camera_lost(self, camera_id: str) -> None:
        """The camera vanished: sets stop waiting for it (until :meth:`camera_opened`)."""
        self._check(camera_id)
        self._lost.add(camera_id)

    def camera_opened(self, camera_id: str) -> None:
        """The camera was (re)opened: sets wait for it again, and its clock is anchored afresh."""
        self._check(camera_id)
        self._lost.discard(camera_id)

    def process(self, item: Centroids | None, *, now_ns: int) -> list[FrameSet]:
        """Take a camera's centroids (or nothing), and return the sets due at ``now_ns``."""
        if item is not None:
            self._add_frame(item)
        return self.poll(now_ns=now_ns)

    def _wait(self, queue: deque, item: object, stats: CameraSyncStats) -> None:
        """Put a camera's frame ``item`` at the end of its ``queue``; beyond ``sync.max_pending`` the oldest is
        dropped and counted ``unmatched``."""
        queue.append(item)
        if len(queue) > self.settings.max_pending:
            queue.popleft()
            stats.unmatched += 1

    def _check(self, camera_id: str) -> None:
        if camera_id not in self.stats:
            raise ValueError(f"assembler: unknown camera {camera_id!r} (cameras: {', '.join(self.camera_ids)})")

    def _frame_set(
        self,
        members: dict[str, Centroids],
        *,
        run: int | None,
        index: int | None,
        t_board_us: int | None,
        t_trigger_ns: int,
        by_deadline: bool,
        skew_ns: int | None = None,
        t_final_ns: int | None = None,
    ) -> FrameSet:
        """The set of ``members``, final at its deadline (``by_deadline``), at ``t_final_ns`` (when it was known
        that the missing cameras' frames would not come: given for a set with no member that is not final by its
        deadline), or else at its last member's arrival."""
        for cid, stats in self.stats.items():
            if cid in members:
                stats.matched += 1
            else:
                stats.dropped += 1
        if by_deadline:
            t_complete = t_trigger_ns + self._deadline_ns
        elif t_final_ns is not None:
            t_complete = t_final_ns
        else:  # (a set with no member is final by its deadline or at a time)
            t_complete = max(c.t_host_ns for c in members.values())
        fs = FrameSet(
            self.released,
            run,
            index,
            t_board_us,
            t_trigger_ns,
            t_complete,
            self.camera_ids,
            tuple(members.get(cid) for cid in self.camera_ids),
            skew_ns,
        )
        self.released += 1
        return fs

    def _has_all(self, members: Iterable[str]) -> bool:
        return self.expected <= set(members)


# --- hardware sync ------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Slot:
    """An open frame set: its pulse and the frames so far."""

    pulse: Pulse
    deadline_ns: int
    members: dict[str, Centroids]


class _Track:
    """One camera's clock map and its frames waiting for their pulse."""

    def __init__(self) -> None:
        self.pending: deque[Centroids] = deque()
        self.latencies_ns: deque[int] = deque(maxlen=LATENCY_FRAMES)
        self.opened(0)
        self.unanchor()

    def opened(self, seq: int) -> None:
        """The camera was opened when pulse ``seq`` was the next to come: no frame of it seen since."""
        self.opened_seq = seq
        self.seen_device_ns: int | None = None

    def unanchor(self) -> None:
        self.anchored = False
        self.device_ref_ns = self.board_ref_us = 0
        self.device_base_ns = self.board_base_us = 0
        self.ns_per_us = 1000.0
        self.last_seq: int | None = None
        self.last_frame_id: int | None = None
        self.misfits = 0

    def board_us(self, t_device_ns: int) -> float:
        """The board time of a device time, by the current map."""
        return self.board_ref_us + (t_device_ns - self.device_ref_ns) / self.ns_per_us

    def follow(self, c: Centroids, seq: int, pulse: Pulse) -> None:
        """Move the map to frame ``c`` placed on ``pulse`` (sequence number ``seq``)."""
        if not self.anchored:
            self.anchored = True
            self.device_base_ns, self.board_base_us = c.t_device_ns, pulse.t_board_us
        elif pulse.t_board_us - self.board_base_us >= RATE_BASELINE_US:
            self.ns_per_us = (c.t_device_ns - self.device_base_ns) / (pulse.t_board_us - self.board_base_us)
        self.device_ref_ns, self.board_ref_us = c.t_device_ns, pulse.t_board_us
        self.last_seq, self.last_frame_id = seq, c.frame_id
        self.latencies_ns.append(c.t_host_ns - pulse.t_host_ns)
        self.misfits = 0


_WAIT = object()
"""A frame's pulse has not arrived yet."""


class HardwareAssembler(_Assembler):
    """Hardware sync (module docstring). ``process(pulse_or_centroids, now_ns=...) -> [FrameSet, ...]``: feed it
    every :class:`~mocapd.drivers.trigger.Pulse` of the board's stream, in the stream's order, and every camera's
    centroids, each camera's in its own order; it returns the sets that are due."""

    def __init__(self, camera_ids: Sequence[str], settings: SyncConfig = SyncConfig()):
        super().__init__(camera_ids, settings)
        self._tracks = {cid: _Track() for cid in self.camera_ids}
        self._pulses: list[Pulse] = []
        self._board_us: list[int] = []
        self._host_ns: list[int] = []
        self._first_seq = 0  # sequence number of self._pulses[0]
        self._slots: deque[_Slot] = deque()  # open sets, oldest first; the first is sequence self.released
        self._tolerance_us = settings.tolerance_us
        self._latency_ns = int(settings.latency_ms * 1e6)
        self._max_wait_ns = int(max(settings.deadline_ms * 1e6, 1e9))
        self._period_ns: float | None = None  # the trigger period, from the last run with two pulses

    @property
    def next_deadline_ns(self) -> int | None:
        """When the oldest open set goes out at the latest (host ns); None when none is open."""
        return self._slots[0].deadline_ns if self._slots else None

    def latency_ns(self, camera_id: str) -> int | None:
        """Median delay from pulse (host time) to the camera's frame arriving, over its last frames."""
        lat = self._tracks[camera_id].latencies_ns
        return int(statistics.median(lat)) if lat else None

    def camera_opened(self, camera_id: str) -> None:
        super().camera_opened(camera_id)
        track = self._tracks[camera_id]
        track.unanchor()
        track.opened(self._first_seq + len(self._pulses))
        self.stats[camera_id].unmatched += len(track.pending)
        track.pending.clear()

    def process(self, item: Pulse | Centroids | None, *, now_ns: int) -> list[FrameSet]:
        """Take a pulse or a camera's centroids (or nothing), and return the sets due at ``now_ns``."""
        if isinstance(item, Pulse):
            self._add_pulse(item)
        elif item is not None:
            self._add_frame(item)
        return self.poll(now_ns=now_ns)

    def poll(self, *, now_ns: int) -> list[FrameSet]:
        """The sets due at ``now_ns`` (host monotonic ns), oldest first."""
        for cid, track in self._tracks.items():
            while track.pending and now_ns - track.pending[0].t_host_ns > self._max_wait_ns:
                track.pending.popleft()
                self.stats[cid].unmatched += 1
        out = []
        while self._slots:
            slot = self._slots[0]
            missing = self.expected - slot.members.keys()
            waiting = {cid for cid in missing if not self._past(cid, self.released)}
            if waiting and now_ns < slot.deadline_ns:
                break
            self._slots.popleft()
            p = slot.pulse
            out.append(
                self._frame_set(
                    slot.members,
                    run=p.run,
                    index=p.index,
                    t_board_us=p.t_board_us,
                    t_trigger_ns=p.t_host_ns,
                    by_deadline=bool(waiting),
                    t_final_ns=now_ns if missing or not slot.members else None,  # (every camera lost: now)
                )
            )
        return out

    def _past(self, camera_id: str, seq: int) -> bool:
        """Whether the camera has a frame on a later pulse than ``seq``: its frame for ``seq`` will never come
        (a camera's frames come in order), and the set need not wait for it."""
        last = self._tracks[camera_id].last_seq
        return last is not None and last > seq

    # --- pulses ----------------------------------------------------------------------------------------------------

    def _add_pulse(self, p: Pulse) -> None:
        if self._pulses:
            last = self._pulses[-1]
            if p.run == last.run and p.index <= last.index:
                log.debug("pulse %d of run %d again: ignored", p.index, p.run)
                return
            if p.t_board_us <= last.t_board_us:
                log.info(
                    "trigger board clock went back (%d → %d µs): every camera is anchored again",
                    last.t_board_us,
                    p.t_board_us,
                )
                for cid, track in self._tracks.items():
                    track.unanchor()
                    self.stats[cid].unmatched += len(track.pending)
                    track.pending.clear()
                self._first_seq += len(self._pulses)
                self._pulses, self._board_us, self._host_ns = [], [], []
        self._pulses.append(p)
        self._board_us.append(p.t_board_us)
        self._host_ns.append(p.t_host_ns)
        if len(self._pulses) > 2 * HISTORY_PULSES:
            del self._pulses[:HISTORY_PULSES], self._board_us[:HISTORY_PULSES], self._host_ns[:HISTORY_PULSES]
            self._first_seq += HISTORY_PULSES
        if len(self._pulses) >= 2 and self._pulses[-2].run == p.run:
            before = self._pulses[-2]
            self._period_ns = 1000.0 * (p.t_board_us - before.t_board_us) / (p.index - before.index)
        self._slots.append(_Slot(p, p.t_host_ns + self._deadline_ns, {}))
        for cid in self.camera_ids:
            self._resolve(cid)

    # --- frames ----------------------------------------------------------------------------------------------------

    def _add_frame(self, c: Centroids) -> None:
        self._check(c.camera_id)
        self.stats[c.camera_id].frames += 1
        self._wait(self._tracks[c.camera_id].pending, c, self.stats[c.camera_id])
        self._resolve(c.camera_id)

    def _resolve(self, cid: str) -> None:
        track = self._tracks[cid]
        while track.pending:
            if self._place(cid, track, track.pending[0]) is _WAIT:
                break
            track.seen_device_ns = track.pending.popleft().t_device_ns

    def _place(self, cid: str, track: _Track, c: Centroids) -> object:
        """Put frame ``c`` on its pulse; returns _WAIT when that pulse is not known yet."""
        stats = self.stats[cid]
        if track.seen_device_ns is not None and c.t_device_ns <= track.seen_device_ns:
            log.info("%s: device clock went back (re-opened): anchored again", cid)
            track.unanchor()
            track.opened(self._first_seq + len(self._pulses))
        elif track.last_frame_id is not None and c.frame_id <= track.last_frame_id:
            log.info(
                "%s: frame counter went back (%d → %d): counter anchored again", cid, track.last_frame_id, c.frame_id
            )
            track.last_frame_id = None
        i = self._find(track, c)
        if i is _WAIT:
            return _WAIT
        if i is None:
            if not track.anchored:
                stats.unmatched += 1
                return None
            return self._misfit(cid, track)
        seq, pulse = self._first_seq + i, self._pulses[i]
        if track.last_seq is not None:
            if seq <= track.last_seq:
                return self._misfit(cid, track)  # a pulse the camera already had a frame for
            if track.last_frame_id is not None:
                pulses_step, counter_step = seq - track.last_seq, c.frame_id - track.last_frame_id
                if counter_step > pulses_step:
                    log.warning(
                        "%s: frame counter stepped %d over %d pulses: anchored again", cid, counter_step, pulses_step
                    )
                    stats.out_of_sync += 1
                    track.unanchor()
                    return None
                stats.counter_gaps += counter_step - 1
                stats.missed_triggers += pulses_step - counter_step
        if not track.anchored:
            stats.anchors += 1
        track.follow(c, seq, pulse)
        if seq < self.released:
            stats.late += 1
            return None
        self._slots[seq - self.released].members[cid] = c
        return None

    def _misfit(self, cid: str, track: _Track) -> None:
        """Count an out-of-sync frame; the third in a row drops the camera's anchor."""
        self.stats[cid].out_of_sync += 1
        track.misfits += 1
        if track.misfits >= MISFITS_TO_REANCHOR:
            log.warning("%s: %d frames out of sync: anchored again", cid, track.misfits)
            track.unanchor()

    def _find(self, track: _Track, c: Centroids) -> int | None | object:
        """Index in the pulse history of the pulse of ``c``; None when no pulse fits; _WAIT when it may come."""
        if not self._pulses:
            return _WAIT
        if c.trigger_index is not None:
            last = self._pulses[-1]
            if c.trigger_index > last.index:
                return _WAIT
            i = len(self._pulses) - 1 - (last.index - c.trigger_index)
            if i < 0 or self._pulses[i].run != last.run:
                return None
            # An index of the last run's distant past is more likely pulse k of a run not heard of yet.
            return _WAIT if c.t_host_ns - self._pulses[i].t_host_ns > self._max_wait_ns else i
        if track.anchored:
            return _nearest(self._board_us, track.board_us(c.t_device_ns), self._tolerance_us)
        start = self._run_start(track, c)
        if start is not None:
            return start
        period_ns = self._period_ns
        if period_ns is None:
            return _WAIT
        # The earliest arrival among the first frames, each brought back to the first frame's pulse by the
        # pulses between them (from device time): one slow frame (a busy start) does not move it.
        earliest, last, used, paced = c.t_host_ns, c, 1, True
        for later in itertools.islice(track.pending, 1, ANCHOR_FRAMES):
            gap_ns = later.t_device_ns - last.t_device_ns
            if not 0 < gap_ns <= ANCHOR_GAP_PERIODS * period_ns:
                break  # the trigger paused (or the clock reset): not in phase
            paced = later.t_host_ns - last.t_host_ns >= gap_ns - period_ns / 2
            last, used = later, used + 1
            step = round((later.t_device_ns - c.t_device_ns) / period_ns)
            earliest = min(earliest, later.t_host_ns - step * period_ns)
        else:
            if used < ANCHOR_FRAMES:
                return _WAIT  # more frames in phase may come
            if not paced:
                return None  # still a burst after a stall: not yet caught up
        return _nearest(self._host_ns, earliest - self._shortest_latency_ns(track), period_ns / 2)

    def _run_start(self, track: _Track, c: Centroids) -> int | None:
        """Index in the history of pulse 0 of the run that ``c`` is the first frame of, when the camera was idle
        before ``c`` (no frame since it was opened, or a pause of the trigger), the run began after the camera
        was opened, and ``c`` arrived within the run's first ``ANCHOR_FRAMES`` pulses; None otherwise."""
        period_ns = self._period_ns or 0.0
        idle = track.seen_device_ns is None or (
            period_ns and c.t_device_ns - track.seen_device_ns >= ANCHOR_GAP_PERIODS * period_ns
        )
        if not idle:
            return None
        for i in range(len(self._pulses) - 1, -1, -1):
            p = self._pulses[i]
            if self._first_seq + i < track.opened_seq:
                return None  # the run began before the camera was opened
            if p.t_host_ns > c.t_host_ns + period_ns / 2:
                continue  # a pulse after the frame arrived
            if p.index == 0:
                return i
            if p.index >= ANCHOR_FRAMES:
                return None  # the run was well under way when the frame arrived
        return None

    def _shortest_latency_ns(self, track: _Track) -> float:
        """The camera's shortest delay from pulse to arrival: its own, else the median of the other cameras',
        else the configured one."""
        if track.latencies_ns:
            return min(track.latencies_ns)
        others = [min(t.latencies_ns) for t in self._tracks.values() if t.anchored and t.latencies_ns]
        return statistics.median(others) if others else self._latency_ns


def _nearest(times: list[int], t: float, tolerance: float) -> int | None | object:
    """Index of the time in the sorted ``times`` nearest ``t`` if within ``tolerance``; _WAIT when ``t`` lies more
    than ``tolerance`` beyond the last (its pulse may still come); None when none fits."""
    if t > times[-1] + tolerance:
        return _WAIT
    j = bisect.bisect_left(times, t)
    best = min((k for k in (j - 1, j) if 0 <= k < len(times)), key=lambda k: abs(times[k] - t))
    return best if abs(times[best] - t) <= tolerance else None


# --- software sync ------------------------------------------------------------------------------------------------


class _Envelope:
    """A camera's device → host offset: the minimum of ``t_host − t_device`` over its last frames."""

    def __init__(self) -> None:
        self._window: deque[tuple[int, int]] = deque()  # (frame number, offset), offsets increasing
        self._n = 0

    def host_ns(self, c: Centroids) -> int:
        """The exposure of ``c`` on the host clock (late by the camera's minimum delay)."""
        offset = c.t_host_ns - c.t_device_ns
        while self._window and self._window[-1][1] >= offset:
            self._window.pop()
        self._window.append((self._n, offset))
        if self._window[0][0] <= self._n - ENVELOPE_FRAMES:
            self._window.popleft()
        self._n += 1
        return c.t_device_ns + self._window[0][1]


class SoftwareAssembler(_Assembler):
    """Software sync (module docstring): ``process(centroids, now_ns=...) -> [FrameSet, ...]``."""

    def __init__(self, camera_ids: Sequence[str], settings: SyncConfig = SyncConfig()):
        super().__init__(camera_ids, settings)
        self._clocks = {cid: _Envelope() for cid in self.camera_ids}
        self._pending: dict[str, deque[tuple[int, Centroids]]] = {cid: deque() for cid in self.camera_ids}
        self._last_frame_id: dict[str, int] = {}
        self._tolerance_ns = int(settings.software_tolerance_ms * 1e6)
        self._released_until_ns: int | None = None

    @property
    def next_deadline_ns(self) -> int | None:
        heads = [q[0][0] for q in self._pending.values() if q]
        return min(heads) + self._deadline_ns if heads else None

    def camera_opened(self, camera_id: str) -> None:
        super().camera_opened(camera_id)
        self._clocks[camera_id] = _Envelope()
        self._last_frame_id.pop(camera_id, None)

    def _add_frame(self, c: Centroids) -> None:
        self._check(c.camera_id)
        stats = self.stats[c.camera_id]
        stats.frames += 1
        last = self._last_frame_id.get(c.camera_id)
        if last is not None and c.frame_id > last:
            stats.counter_gaps += c.frame_id - last - 1
        self._last_frame_id[c.camera_id] = c.frame_id
        t = self._clocks[c.camera_id].host_ns(c)
        if self._released_until_ns is not None and t <= self._released_until_ns:
            stats.late += 1
            return
        self._wait(self._pending[c.camera_id], (t, c), stats)

    def poll(self, *, now_ns: int) -> list[FrameSet]:
        out = []
        while True:
            heads = {cid: q[0] for cid, q in self._pending.items() if q}
            if not heads:
                return out
            t0 = min(t for t, _ in heads.values())
            members = {cid: (t, c) for cid, (t, c) in heads.items() if t - t0 <= self._tolerance_ns}
            decided = self.expected <= set(heads)  # a later head: that camera has no frame for this set
            by_deadline = now_ns >= t0 + self._deadline_ns
            if not (decided or by_deadline):
                return out
            for cid in members:
                self._pending[cid].popleft()
            times = [t for t, _ in members.values()]
            self._released_until_ns = t0 + self._tolerance_ns
            out.append(
                self._frame_set(
                    {cid: c for cid, (_, c) in members.items()},
                    run=None,
                    index=None,
                    t_board_us=None,
                    t_trigger_ns=t0,
                    by_deadline=not decided,
                    skew_ns=max(times) - min(times),
                )
            )


# --- index sync ---------------------------------------------------------------------------------------------------


class IndexAssembler(_Assembler):
    """Index sync (module docstring): ``process(centroids, now_ns=...) -> [FrameSet, ...]``. A frame without a
    trigger index, or with one at or below the camera's last, is counted out of sync and discarded."""

    def __init__(self, camera_ids: Sequence[str], settings: SyncConfig = SyncConfig()):
        super().__init__(camera_ids, settings)
        self._pending: dict[str, deque[Centroids]] = {cid: deque() for cid in self.camera_ids}
        self._last: dict[str, int] = {}
        """Per camera, the last index it delivered."""
        self._next_index: int | None = None
        """The index of the next set to go out (None before the first frame)."""

    @property
    def next_deadline_ns(self) -> None:
        return None

    def _add_frame(self, c: Centroids) -> None:
        self._check(c.camera_id)
        stats = self.stats[c.camera_id]
        stats.frames += 1
        last = self._last.get(c.camera_id)
        if (
            c.trigger_index is None
            or (last is not None and c.trigger_index <= last)
            or (self._next_index is not None and c.trigger_index < self._next_index)
        ):
            stats.out_of_sync += 1
            return
        if last is not None:
            stats.counter_gaps += c.trigger_index - last - 1
        self._last[c.camera_id] = c.trigger_index
        self._wait(self._pending[c.camera_id], c, stats)

    def poll(self, *, now_ns: int) -> list[FrameSet]:
        out = []
        while True:
            heads = [q[0].trigger_index for q in self._pending.values() if q]
            if not heads:
                return out
            k = min(heads) if self._next_index is None else self._next_index  # an index no camera has: a set
            if any(self._last.get(cid, -1) < k for cid in self.expected):
                return out  # a camera has yet to deliver index k (or past it)
            members = {cid: q.popleft() for cid, q in self._pending.items() if q and q[0].trigger_index == k}
            self._next_index = k + 1
            t_trigger_ns = min((c.t_host_ns for c in members.values()), default=now_ns)
            out.append(
                self._frame_set(
                    members,
                    run=None,
                    index=k,
                    t_board_us=None,
                    t_trigger_ns=t_trigger_ns,
                    by_deadline=False,
                    t_final_ns=None if members else now_ns,
                )
            )


def make_assembler(
    camera_ids: Sequence[str], settings: SyncConfig
) -> HardwareAssembler | SoftwareAssembler | IndexAssembler:
    """The assembler of ``settings.mode`` (``[sync]`` of the daemon's config)."""
    cls = {"hardware": HardwareAssembler, "software": SoftwareAssembler, "index": IndexAssembler}[settings.mode]
    return cls(camera_ids, settings)
