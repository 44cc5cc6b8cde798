"""The simulated trigger cable between processes: the pulses of one simulated world's trigger line fired on the
lines of the worlds of other processes, so that camera nodes' ``sim://`` cameras expose on the central daemon's
``sim-trigger://`` board as cameras wired to one board do (docs/nodes.md).

:class:`CableOut` taps a world's line and publishes each pulse on a ZeroMQ PUB socket; :class:`CableIn`, in another
process, subscribes to it and fires each pulse on its own world's line, with the pulse's board time and its edge's
host time as they were. That host time is CLOCK_MONOTONIC of the sending process, which is the receiving one's only
on the same host (network namespaces share it): the cable is a stand-in for a wire in tests on one machine, not a
way to trigger cameras across hosts. A pulse is one :class:`CablePulse` of :data:`CABLE`, a link of its own
(:mod:`mocapd.daemon.core.link`).
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading

import zmq

from mocapd.daemon.core import link

from .world import SimWorld

log = logging.getLogger(__name__)

CABLE = link.Protocol("the simulated trigger cable", b"MSTC", 1)
TICK_S = 0.1


@CABLE.message(16)
@dataclasses.dataclass(frozen=True)
class CablePulse:
    """Pulse ``index``, its edge at board time ``t_board_us`` and host time ``t_host_ns`` (CLOCK_MONOTONIC)."""

    index: int
    t_board_us: int
    t_host_ns: int


class CableOut:
    """``world``'s pulses, published on ``endpoint`` (bound; :attr:`endpoint` has the port chosen for ``:*``)
    from a thread of their own, until :meth:`close`."""

    def __init__(self, world: SimWorld, endpoint: str, *, context: zmq.Context):
        self.socket = context.socket(zmq.PUB)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.bind(endpoint)
        self.endpoint = self.socket.getsockopt_string(zmq.LAST_ENDPOINT)
        log.info("simulated trigger cable bound to %s", self.endpoint)
        self._world, self._tap = world, world.line.tap()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sim-cable-out", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                pulse, _ = self._tap.get(timeout=TICK_S)
            except queue.Empty:
                continue
            self.socket.send(CABLE.encode(CablePulse(pulse.index, pulse.t_board_us, pulse.t_host_ns)))

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self._world.line.untap(self._tap)
        self.socket.close(linger=0)


class CableIn:
    """The pulses published on ``endpoint`` (a :class:`CableOut`'s), fired on ``world``'s line from a thread of
    their own, until :meth:`close`. A message that is not a pulse is logged and skipped."""

    def __init__(self, world: SimWorld, endpoint: str, *, context: zmq.Context):
        self.socket = context.socket(zmq.SUB)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.setsockopt(zmq.SUBSCRIBE, b"")
        self.socket.connect(endpoint)
        self._world = world
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sim-cable-in", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self.socket.poll(TICK_S * 1000):
                continue
            try:
                pulse = CABLE.decode(self.socket.recv())
            except link.LinkError as e:
                log.warning("simulated trigger cable: %s", e)
                continue
            self._world.line.fire(pulse.index, pulse.t_board_us, pulse.t_host_ns)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.socket.close(linger=0)
