"""Worker processes: a module of mocapd run as ``python -m MODULE FD`` in a process of its own, linked to its parent
by a socket pair (a :class:`multiprocessing.connection.Connection`: pickled messages both ways).

The daemon's threads share one interpreter lock. Work that is mostly Python and numpy, and that need not share the
daemon's objects, runs faster in a process of its own, with its own lock: the processing stage
(:mod:`.process_worker`) and the simulator's rendering (:mod:`mocapd.sim.render_workers`). A worker is started with
a fresh interpreter (not forked from the daemon's threads), answers ``"ready"`` once it is set up (or what stopped
it: one of mocapd's errors, or the text of another), and stops when it is sent None or its link closes.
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

log = logging.getLogger(__name__)

T = TypeVar("T")

START_TIMEOUT_S = 60.0
"""A worker starts a fresh interpreter and imports numpy, OpenCV and SciPy: on a busy 2-core machine, seconds."""
STOP_TIMEOUT_S = 2.0


class WorkerLost(MocapError):
    """A worker process has gone (it exited, was killed, or its link broke)."""


def spawn(module: str, *, inherit: Sequence[int] = ()) -> tuple[subprocess.Popen, Connection]:
    """Start ``python -m module FD``, FD being its end of a new link, with the file descriptors ``inherit`` too
    (under the same numbers); the process and the parent's end of the link."""
    mine, theirs = socket.socketpair()
    try:
        process = subprocess.Popen(
            [sys.executable, "-m", module, str(theirs.fileno())], pass_fds=[theirs.fileno(), *inherit]
        )
    finally:
        theirs.close()
    return process, Connection(mine.detach())


def started(link: Connection, name: str, *, timeout_s: float = START_TIMEOUT_S) -> None:
    """Wait for the worker ``name`` on ``link`` to say it is ready. What stopped it: one of mocapd's errors as
    raised there (a ConfigError, say), or WorkerLost naming the worker and saying why."""
    try:
        if not link.poll(timeout_s):
            raise WorkerLost(f"{name} did not start within {timeout_s:.0f} s")
        reply = link.recv()
    except (EOFError, OSError) as e:
        raise WorkerLost(f"{name} exited while starting") from e
    if isinstance(reply, MocapError):
        raise reply
    if reply != "ready":
        raise WorkerLost(f"{name} failed to start: {reply}")


def stop(process: subprocess.Popen, link: Connection, *, reader: threading.Thread | None = None) -> None:
    """Tell the worker to stop and wait for it (killing it after :data:`STOP_TIMEOUT_S`); then for ``reader``, a
    thread of the parent's reading the link, which the worker's end closing has ended; then close the link."""
    try:
        link.send(None)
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
    (``gc.freeze``). A full collection of everything a daemon holds takes tens of milliseconds, a frame set's time
    many times over; after this one it only looks at what came later."""
    gc.freeze()


def set_up(link: Connection, make: Callable[[], T]) -> T | None:
    """In a worker: ``make()`` what it serves with, then tell the parent it is ready (:func:`started`); when that
    fails, tell the parent why instead and return None (the worker then ends)."""
    try:
        made = make()
    except MocapError as e:  # the parent raises it again
        link.send(e)
        return None
    except Exception as e:  # the parent raises WorkerLost with this text
        link.send(f"{type(e).__name__}: {e}")
        return None
    settled()
    link.send("ready")
    return made


def parent_link() -> Connection:
    """In a worker's ``__main__``: its end of the link, from its command line. The worker ignores SIGINT and
    SIGTERM from here on: Ctrl-C at a terminal and systemd's stop reach every process of the daemon, and the daemon
    stops its workers itself, once its threads are done with them (a worker that died first would look like a
    failure). A daemon that is killed closes the link, which stops the worker."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    return Connection(int(sys.argv[1]))
