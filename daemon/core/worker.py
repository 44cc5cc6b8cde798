"""Worker processes: a module of mocapd run as ``python -m MODULE FD`` in a process of its own, linked to its parent
by a socket pair that carries the typed messages of one protocol (:class:`~.link.Link`, :mod:`.link`).

Work that is mostly Python and numpy, and that need not share the daemon's objects, runs in a process of its own,
with its own interpreter lock: the processing stage (:mod:`mocapd.daemon.service.process_worker`), the
identification from nothing (:mod:`mocapd.daemon.stages.identify.background`) and the simulator's rendering
(:mod:`mocapd.sim.render_workers`). A worker is started with a fresh interpreter (not forked from the daemon's
threads); the parent sends it the message it sets up from, and it answers :class:`~.link.Ready` once it is set up
(:func:`set_up`), or :class:`~.link.Refused` saying what stopped it (one of mocapd's errors, or the text of another).
It stops when it is sent :class:`~.link.Stop` or its link closes.
"""

from __future__ import annotations

import gc
import logging
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from typing import TypeVar

from .errors import MocapError
from .link import Link, LinkError, Protocol, Ready, Refused, Stop

log = logging.getLogger(__name__)

M = TypeVar("M")
T = TypeVar("T")

START_TIMEOUT_S = 60.0
"""How long a worker may take to start: a fresh interpreter that imports numpy, OpenCV and SciPy, on a loaded
machine."""
STOP_TIMEOUT_S = 2.0


class WorkerLost(MocapError):
    """A worker process has gone (it exited, was killed, or its link broke), or could not start."""


def spawn(module: str, protocol: Protocol, *, inherit: Sequence[int] = ()) -> tuple[subprocess.Popen, Link]:
    """Start ``python -m module FD``, FD being its end of a new link of ``protocol``, with the file descriptors
    ``inherit`` too (under the same numbers); the process and the parent's end of the link."""
    mine, theirs = socket.socketpair()
    try:
        process = subprocess.Popen(
            [sys.executable, "-m", module, str(theirs.fileno())], pass_fds=[theirs.fileno(), *inherit]
        )
    finally:
        theirs.close()
    return process, Link(Connection(mine.detach()), protocol)


def started(link: Link, name: str, *, timeout_s: float = START_TIMEOUT_S) -> None:
    """Wait for the worker ``name`` on ``link`` to say it is ready. What stopped it: one of mocapd's errors as
    raised there (a ConfigError, say), or WorkerLost naming the worker and saying why (a message it could not read,
    or that the parent could not, among them: of another version of the link's protocol)."""
    try:
        if not link.poll(timeout_s):
            raise WorkerLost(f"{name} did not start within {timeout_s:.0f} s")
        reply = link.recv()
    except (EOFError, OSError) as e:
        raise WorkerLost(f"{name} exited while starting") from e
    except LinkError as e:
        raise WorkerLost(f"{name} failed to start: {e}") from e
    if isinstance(reply, Refused):
        if reply.error is not None:
            raise reply.error
        raise WorkerLost(f"{name} failed to start: {reply.reason}")
    if not isinstance(reply, Ready):
        raise WorkerLost(f"{name} failed to start: it sent a {type(reply).__name__}, not Ready")


def stop(process: subprocess.Popen, link: Link, *, reader: threading.Thread | None = None) -> None:
    """Tell the worker to stop and wait for it (killing it after :data:`STOP_TIMEOUT_S`); then for ``reader``, a
    thread of the parent's reading the link, which the worker's end closing has ended; then close the link."""
    try:
        link.send(Stop())
    except OSError:
        pass
    try:
        process.wait(timeout=STOP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        log.warning("worker %d did not stop within %.0f s: killed", process.pid, STOP_TIMEOUT_S)
        process.kill()
        process.wait()
    if reader is not None:
        reader.join()
    link.close()


def settled() -> None:
    """Set up: what exists now lives as long as the process, so the collector of reference cycles stops scanning it
    (``gc.freeze``): its collections look only at what came later, which keeps them short beside a frame set's
    time."""
    gc.freeze()


def set_up(link: Link, setup: type[M], make: Callable[[M], T]) -> T | None:
    """In a worker: receive the message it sets up from (a ``setup``), ``make`` what it serves with from it, then
    tell the parent it is ready (:func:`started`). When the message is not a ``setup`` (or not one of the link's
    protocol: another version, say) or ``make`` fails, tell the parent why instead (:class:`~.link.Refused`) and
    return None (the worker then ends); None too when the link closes first."""
    try:
        message = link.recv()
        if not isinstance(message, setup):
            name = link.protocol.name
            raise LinkError(f"{name}: a worker sets up from a {setup.__name__}, not a {type(message).__name__}")
        made = make(message)
    except (EOFError, OSError):
        return None
    except MocapError as e:  # the parent raises it again
        _refuse(link, f"{type(e).__name__}: {e}", e)
        return None
    except Exception as e:  # the parent raises WorkerLost with this text
        _refuse(link, f"{type(e).__name__}: {e}", None)
        return None
    settled()
    link.send(Ready())
    return made


def _refuse(link: Link, reason: str, error: MocapError | None) -> None:
    try:
        link.send(Refused(reason, error))
    except OSError:
        pass
    except Exception:  # the error does not pickle: its text
        link.send(Refused(reason))


def parent_link(protocol: Protocol) -> Link:
    """In a worker's ``__main__``: its end of the link, of ``protocol``, from its command line. The worker ignores
    SIGINT and SIGTERM from here on: Ctrl-C at a terminal and systemd's stop reach every process of the daemon, and
    the daemon stops its workers itself, once its threads are done with them (a worker that died first would look
    like a failure). A daemon that is killed closes the link, which stops the worker."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    return Link(Connection(int(sys.argv[1])), protocol)
