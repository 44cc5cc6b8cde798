"""Real-time scheduling for the daemon's threads and its processing worker (``pipeline.realtime_priority``).

On a loaded machine the kernel's fair scheduler lets other work run between a frame set's last frame and its pose:
at 200 Hz on this 2-core machine the simulator's rendering of the next pulse, the next frames' detection and the
worker's processing take about 1.5 cores, and the pose's 99th percentile was 7–10 ms against 1.6–2.2 ms for its
median. Under ``SCHED_FIFO`` the daemon's threads and the worker run as soon as they are woken, ahead of every
normal process, until they wait again (``bench/bench_daemon.py --realtime-priority``; docs/daemon.md).

The processing worker runs one priority above the daemon's threads (``PipelineConfig.thread_priority``): a frame
set's last stage goes first, so that its pose, and the worker's libzmq thread that sends it, do not wait behind the
next pulse's detection, which has a whole trigger period for itself. In alternated 20 s runs at 200 and 250 Hz the
99th percentile fell from 4.3–6.2 to 3.4–4.7 ms (three pairs of four), most of it in the pose's hop to the
subscriber (docs/daemon.md).

The policy is set on the calling thread, and threads and processes inherit it from the thread that starts them
(libzmq's I/O threads too, and the pools a worker's native libraries start at import), so :func:`use` comes first,
before the runtime starts any; the pools the daemon's libraries started at import stay normal, and idle: the frame
path does not use them. What does long work off the frame path goes back with :func:`normal`: a wand calibration's
solving thread and the recorder's writing thread (encoding, fsync). The simulator's render workers, which stand in
for the cameras' own electronics and so should take from the host only what nothing else wants, go to
``SCHED_IDLE`` with :func:`idle` beside a real-time frame path (:func:`permitted`), and back to normal otherwise.
The processing worker calls :func:`use` itself. A replay runs at the priority of its own ``--config`` (none by
default), not of the session's.

Setting it needs ``CAP_SYS_NICE`` or an ``RLIMIT_RTPRIO`` of at least the priority (systemd: ``LimitRTPRIO=``;
``systemd/mocapd.service``). Without either the daemon says so and runs at normal priority. The kernel keeps 5 % of
each second for normal processes whatever real-time threads do (``kernel.sched_rt_runtime_us``).
"""

from __future__ import annotations

import logging
import os
import threading

log = logging.getLogger(__name__)


def use(priority: int, *, who: str = "the daemon") -> bool:
    """Put the calling thread under ``SCHED_FIFO`` at ``priority`` (1–99; 0: leave it as it is), and with it the
    threads and processes it starts from now on. Whether that took; when it is not permitted, a warning naming what
    would permit it."""
    if priority == 0:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        log.warning("pipeline.realtime_priority = %d: %s may not use real-time scheduling (it needs CAP_SYS_NICE, "
                    "or an RLIMIT_RTPRIO of at least %d: LimitRTPRIO= under systemd); it runs at normal priority",
                    priority, who, priority)
        return False
    log.info("%s runs under SCHED_FIFO at priority %d", who, priority)
    return True


def permitted(priority: int) -> bool:
    """Whether a thread here may go under ``SCHED_FIFO`` at ``priority`` (False for 0), as :func:`use` would:
    tried in a thread of its own, which then ends."""
    if priority == 0:
        return False
    outcome = []

    def attempt() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except PermissionError:
            outcome.append(False)
        else:
            outcome.append(True)

    trial = threading.Thread(target=attempt, name="realtime-permitted")
    trial.start()
    trial.join()
    return outcome[0]


def normal() -> None:
    """Put the calling thread back under the normal scheduler, if it is under SCHED_FIFO (which may always do so)."""
    if os.sched_getscheduler(0) == os.SCHED_FIFO:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def idle() -> None:
    """Put the calling thread under ``SCHED_IDLE``, from any policy (lowering needs no permission): it runs only on a
    core that no other thread wants, a normal process's included, and a thread woken on its core takes the core at
    once. The kernel places a woken thread on such a core as on an idle one."""
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
