"""Real-time scheduling for the daemon's threads and its processing worker (``pipeline.realtime_priority``), and a
bound on the processors' wake-up from idle (``pipeline.cpu_latency_us``). Why, and what each does to the latency:
docs/daemon.md, "Real-time scheduling", with the figures of ``bench/bench_daemon.py``.

Under the kernel's fair scheduler, on a loaded machine, other work runs between a frame set's last frame and its
pose. Under ``SCHED_FIFO`` (:func:`use`) the daemon's threads and the worker run as soon as they are woken, ahead of
every normal process, until they wait again. The processing worker runs one priority above the daemon's threads
(``PipelineConfig.thread_priority``): a frame set's last stage goes first, so that its pose, and the worker's libzmq
thread that sends it, do not wait behind the next pulse's detection, which has a whole trigger period for itself.

The policy is set on the calling thread, and threads and processes inherit it from the thread that starts them
(libzmq's I/O threads too, and the pools a worker's native libraries start at import), so :func:`use` comes first,
before the runtime starts any; the pools the daemon's libraries started at import stay normal, and idle: the frame
path does not use them. What does long work off the frame path goes back with :func:`normal`: a wand calibration's
solving thread and the recorder's writing thread (encoding, fsync). The simulator's render workers, which stand in
for the cameras' own electronics and so should take from the host only what nothing else wants, go to
``SCHED_IDLE`` with :func:`idle` beside a real-time frame path (:func:`permitted`), and to :func:`background`
(nice 10) beside a frame path at normal priority, whose threads would starve them under ``SCHED_IDLE``.
The processing worker calls :func:`use` itself. A replay runs at the priority of its own ``--config`` (none by
default), not of the session's.

Setting it needs ``CAP_SYS_NICE`` or an ``RLIMIT_RTPRIO`` of at least the priority (systemd: ``LimitRTPRIO=``;
``systemd/mocapd.service``). Without either the daemon says so and runs at normal priority. The kernel keeps 5 % of
each second for normal processes whatever real-time threads do (``kernel.sched_rt_runtime_us``).

A processor with nothing to run sleeps, and the deeper it sleeps the longer it takes to wake, and the colder its
caches are then (a lab PC's deepest C-states take 100 µs and more to leave; a virtual machine's processor may be
handed to another guest meanwhile); the frame path sleeps and wakes several times per frame set.
:func:`hold_cpu_latency` asks the kernel's CPU latency QoS (``/dev/cpu_dma_latency``, as ``cyclictest`` and tuned's
latency-performance profile do) to keep every processor's wake-up within a bound while the daemon runs; 0 keeps
them polling when idle, at the cost of their power (``pipeline.cpu_latency_us``). The device is root's alone unless
a udev rule gives it to the daemon's group (``systemd/99-mocapd.rules``); without it the daemon says so and runs
on.
"""

from __future__ import annotations

import logging
import os
import struct
import threading

log = logging.getLogger(__name__)

CPU_LATENCY = "/dev/cpu_dma_latency"
"""The kernel's CPU latency QoS: a request holds while its file is open (Documentation/power/pm_qos_interface.rst)."""
NO_CPU_LATENCY_BOUND_US = 2_000_000_000
"""What :func:`cpu_latency_bound_us` reads while no request is held (the kernel's default, 2000 s)."""


def use(priority: int, *, who: str = "the daemon") -> bool:
    """Put the calling thread under ``SCHED_FIFO`` at ``priority`` (1–99; 0: leave it as it is), and with it the
    threads and processes it starts from now on. Whether that took; when it is not permitted, a warning naming what
    would permit it."""
    if priority == 0:
        return False
    if not _fifo(priority):
        log.warning(
            "pipeline.realtime_priority = %d: %s may not use real-time scheduling (it needs CAP_SYS_NICE, "
            "or an RLIMIT_RTPRIO of at least %d: LimitRTPRIO= under systemd); it runs at normal priority",
            priority,
            who,
            priority,
        )
        return False
    log.info("%s runs under SCHED_FIFO at priority %d", who, priority)
    return True


def _fifo(priority: int) -> bool:
    """Put the calling thread under ``SCHED_FIFO`` at ``priority`` (1–99); whether it was permitted."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        return False
    return True


def hold_cpu_latency(us: int, *, device: str = CPU_LATENCY) -> int | None:
    """Ask that no processor take more than ``us`` µs (≥ 0) to wake from idle, for as long as the file descriptor
    returned is open (close it to let go; the kernel lets go when the process ends). None, with a warning naming
    what would permit it, when ``device`` may not be opened or written."""
    try:
        fd = os.open(device, os.O_WRONLY | os.O_CLOEXEC)
    except OSError as e:
        log.warning(
            "pipeline.cpu_latency_us = %d: cannot open %s (%s; a udev rule gives it to the daemon's group: "
            "systemd/99-mocapd.rules); the processors sleep as deep as they like",
            us,
            device,
            e.strerror,
        )
        return None
    try:
        os.write(fd, struct.pack("=i", us))
    except OSError as e:
        os.close(fd)
        log.warning("pipeline.cpu_latency_us = %d: %s refused it (%s)", us, device, e.strerror)
        return None
    log.info("the processors wake from idle within %d µs while the daemon runs (%s)", us, device)
    return fd


def cpu_latency_bound_us(*, device: str = CPU_LATENCY) -> int:
    """The bound the kernel holds the processors' wake-up to now, µs: the tightest request held, by any process
    (:data:`NO_CPU_LATENCY_BOUND_US` when none is). OSError when ``device`` may not be read (root's alone, unless
    a udev rule says otherwise)."""
    with open(device, "rb") as f:
        (us,) = struct.unpack("=i", f.read(4))
    return us


def permitted(priority: int) -> bool:
    """Whether a thread here may go under ``SCHED_FIFO`` at ``priority`` (False for 0), as :func:`use` would:
    tried in a thread of its own, which then ends."""
    if priority == 0:
        return False
    outcome = []
    trial = threading.Thread(target=lambda: outcome.append(_fifo(priority)), name="realtime-permitted")
    trial.start()
    trial.join()
    return outcome[0]


def normal(pid: int = 0) -> None:
    """Put the calling thread (or the process ``pid``'s main thread) back under the normal scheduler, if it is under
    SCHED_FIFO (which may always be done)."""
    if os.sched_getscheduler(pid) == os.SCHED_FIFO:
        os.sched_setscheduler(pid, os.SCHED_OTHER, os.sched_param(0))


BACKGROUND_NICE = 10
"""The nice value of :func:`background` work: beside threads at 0 it gets about a tenth of their share of a core
they keep busy (the kernel's weights, 110 against 1024)."""


def background() -> None:
    """Put the calling thread under the normal scheduler at nice :data:`BACKGROUND_NICE` (raising it needs no
    permission): it gives way to the normal threads woken beside it, but, unlike under ``SCHED_IDLE``, is not
    starved while they keep the cores busy."""
    normal()
    os.setpriority(os.PRIO_PROCESS, 0, max(os.getpriority(os.PRIO_PROCESS, 0), BACKGROUND_NICE))


def idle() -> None:
    """Put the calling thread under ``SCHED_IDLE``, from any policy (lowering needs no permission): it runs only on a
    core that no other thread wants, a normal process's included, and a thread woken on its core takes the core at
    once. The kernel places a woken thread on such a core as on an idle one."""
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
