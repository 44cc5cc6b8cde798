"""The real trigger firmware, built with avr-gcc and run in simavr: for the conformance tests, and for anyone who
wants the board without the board.

:func:`build` runs the firmware's Makefile (``firmware/``) into a directory of your choice; :class:`SimulatedBoard`
starts the harness (``firmware/harness/simtrigger.c``), which loads the ELF into simavr's ATmega328P at 16 MHz,
paces the simulation to the wall clock and bridges the UART to a pseudo-terminal: :attr:`SimulatedBoard.url` is a
``serial://`` URL for :class:`~mocapd.drivers.trigger.board.TriggerBoard`. The harness can log the trigger pins
cycle by cycle (:meth:`SimulatedBoard.edges`) and emulate cameras on the exposure inputs (:class:`Camera`).
"""

from __future__ import annotations

import os
import select
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from mocapd.daemon.core.errors import DeviceError, DeviceTimeout

FIRMWARE_DIR = Path(__file__).with_name("firmware")
CPU_HZ = 16_000_000
"""Cycles per second of the simulated ATmega328P (16 cycles per microsecond)."""


def missing_tools() -> list[str]:
    """What is missing to build and run the firmware in simavr (Debian: gcc-avr avr-libc libsimavr-dev
    libelf-dev pkg-config make gcc); empty when nothing is."""
    missing = [tool for tool in ("make", "avr-gcc", "cc", "pkg-config") if shutil.which(tool) is None]
    if "pkg-config" not in missing:
        probe = subprocess.run(["pkg-config", "--exists", "simavr"], capture_output=True, check=False)
        if probe.returncode != 0:
            missing.append("simavr (pkg-config)")
    if not Path("/usr/lib/avr/include/avr/io.h").exists() and "avr-gcc" not in missing:
        missing.append("avr-libc")
    return missing


@dataclass(frozen=True)
class FirmwareBuild:
    elf: Path
    hex: Path
    harness: Path


def build(build_dir: Path, *, timeout_s: float = 120.0) -> FirmwareBuild:
    """Build the firmware and the harness into ``build_dir``. Raises :class:`DeviceError` with the compiler's
    output when the build fails."""
    build_dir.mkdir(parents=True, exist_ok=True)
    result = subprocess.run(
        ["make", "-C", str(FIRMWARE_DIR), f"BUILD={build_dir}", "all", "harness"],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )
    if result.returncode != 0:
        raise DeviceError(f"building the trigger firmware failed:\n{result.stdout}{result.stderr}")
    return FirmwareBuild(build_dir / "trigger.elf", build_dir / "trigger.hex", build_dir / "simtrigger")


@dataclass(frozen=True)
class Camera:
    """A camera on the next exposure input (A0, A1, ...): ``delay_us`` after each rising edge of D9 its
    exposure-active output is on for ``exposure_us``; ``active_low`` when that output pulls low."""

    delay_us: int
    exposure_us: int
    active_low: bool = False

    def argument(self) -> str:
        return f"{self.delay_us}:{self.exposure_us}" + (":low" if self.active_low else "")


@dataclass(frozen=True)
class Edge:
    """A level change of a trigger output, at a simulator cycle (``pin`` 1 is D9/PB1, 2 is D10/PB2)."""

    cycle: int
    pin: int
    level: int


class SimulatedBoard:
    """The firmware running in simavr, its UART on a pseudo-terminal. ``misses`` are (camera, pulse) pairs: that
    camera does not expose on that rising edge of D9 (counted from 0 at power-on)."""

    def __init__(
        self,
        firmware: FirmwareBuild,
        *,
        cameras: Sequence[Camera] = (),
        misses: Iterable[tuple[int, int]] = (),
        log_edges: bool = False,
    ) -> None:
        self._firmware = firmware
        self._cameras = tuple(cameras)
        self._misses = tuple(misses)
        self._dir = Path(tempfile.mkdtemp(prefix="mocapd-simavr-"))
        self._edges_path = self._dir / "edges.txt" if log_edges else None
        self._process: subprocess.Popen[bytes] | None = None
        self._stderr = None
        self.port_path = ""

    @property
    def url(self) -> str:
        return f"serial://{self.port_path}"

    def start(self, *, timeout_s: float = 10.0) -> SimulatedBoard:
        command = [str(self._firmware.harness)]
        if self._edges_path is not None:
            command += ["--edges", str(self._edges_path)]
        for camera in self._cameras:
            command += ["--camera", camera.argument()]
        for camera_index, pulse in self._misses:
            command += ["--miss", f"{camera_index}:{pulse}"]
        command.append(str(self._firmware.elf))
        self._stderr = open(self._dir / "stderr.txt", "wb")  # kept open while the process runs
        self._process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=self._stderr)
        assert self._process.stdout is not None
        line = self._read_line(self._process.stdout.fileno(), timeout_s=timeout_s)
        if not line.startswith("PTY "):
            self.close(timeout_s=timeout_s)
            raise DeviceError(f"simavr harness did not start: {line!r}; {self.stderr()}")
        self.port_path = line.split(" ", 1)[1]
        return self

    def _read_line(self, fd: int, *, timeout_s: float) -> str:
        data = b""
        deadline = time.monotonic() + timeout_s
        while not data.endswith(b"\n"):
            remaining = deadline - time.monotonic()
            ready, _, _ = select.select([fd], [], [], max(0.0, remaining))
            if not ready:
                raise DeviceTimeout(f"simavr harness printed no terminal within {timeout_s} s")
            chunk = os.read(fd, 256)
            if not chunk:
                break
            data += chunk
        return data.decode(errors="replace").strip()

    def stderr(self) -> str:
        path = self._dir / "stderr.txt"
        return path.read_text(errors="replace") if path.exists() else ""

    def close(self, *, timeout_s: float = 5.0) -> None:
        """Stop the simulation (the edge log is complete afterwards). Raises :class:`DeviceError` when the
        harness failed (the firmware crashed, for one)."""
        process, self._process = self._process, None
        if process is None:
            return
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
        try:
            returncode = process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
            raise DeviceError(f"simavr harness did not stop within {timeout_s} s") from None
        finally:
            if process.stdout is not None:
                process.stdout.close()
            if self._stderr is not None:
                self._stderr.close()
        if returncode != 0:
            raise DeviceError(f"simavr harness exited with {returncode}: {self.stderr()}")

    def edges(self) -> list[Edge]:
        """The logged level changes of the trigger outputs, in order (complete once :meth:`close` returned)."""
        if self._edges_path is None:
            raise DeviceError("this simulated board was started without log_edges=True")
        edges = []
        for line in self._edges_path.read_text().splitlines():
            cycle, pin, level = line.split()
            edges.append(Edge(int(cycle), int(pin), int(level)))
        return edges

    def cleanup(self) -> None:
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> SimulatedBoard:
        return self.start() if self._process is None else self

    def __exit__(self, *exc: object) -> None:
        try:
            self.close()
        finally:
            self.cleanup()
