"""The control commands' table: every command of the protocol, its arguments and their limits, and whether it acts
on the daemon (docs/protocol.md, "Commands"). The daemon's control server (``daemon/service/control.py``) checks
requests against it; a client (``mocapd.daemon.client``, ``mocapctl``) builds its requests and its command line
from it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from mocapd.daemon.wire.messages import RequestError

_JSON_TYPES = {str: "a string", int: "an integer", float: "a number", bool: "true or false"}
MAX_PATH_CHARS = 4096
"""A path argument is at most this long (Linux's PATH_MAX)."""


@dataclasses.dataclass(frozen=True)
class Arg:
    """A command's argument: the Python type of its JSON value (``str``, ``int``, ``float`` (an integer is
    accepted) or ``bool``) and its limits, checked before any handler runs: a number from ``low`` (excluded when
    ``low_open``) to ``high``; a string of ``low`` to ``high`` characters."""

    type: type
    low: float | None = None
    high: float | None = None
    low_open: bool = False

    def describe(self) -> str:
        """What the argument must be, as the error replies and docs/protocol.md say it."""
        what = _JSON_TYPES[self.type]
        if self.type is str:
            return f"{what} of {self.low:g} to {self.high:g} characters"
        if self.low is None:
            return what
        low = f"more than {self.low:g}" if self.low_open else f"from {self.low:g}"
        return f"{what} {low} {'and at most' if self.low_open else 'to'} {self.high:g}"

    def of_type(self, value: Any) -> bool:
        if self.type is bool:
            return isinstance(value, bool)
        return isinstance(value, (int, float) if self.type is float else self.type) and not isinstance(value, bool)

    def within(self, value: Any) -> bool:
        """Whether ``value`` (of the type) is within the limits; NaN never is."""
        if self.low is None:
            return True
        size = len(value) if self.type is str else value
        return (size > self.low if self.low_open else size >= self.low) and size <= self.high


PATH = Arg(str, 1, MAX_PATH_CHARS)
"""A path argument."""
JOB_TIMEOUT = Arg(float, 0, 3600, low_open=True)
"""A job's ``job_timeout_s``: it fails with ``timeout`` when it is not over this long after it started."""
JOB_ID = Arg(int, 1, 10**15)
"""A job's ``id``."""


@dataclasses.dataclass(frozen=True)
class Command:
    """A control command: its arguments (name → :class:`Arg`), which of them are required, a line of help, and
    whether it acts on the daemon (``act``: it needs the token; a command that only reports, ``act=False``, needs
    none)."""

    name: str
    help: str
    args: Mapping[str, Arg] = dataclasses.field(default_factory=dict)
    required: tuple[str, ...] = ()
    act: bool = True

    def check(self, args: dict[str, Any]) -> dict[str, Any]:
        """``args`` if they fit the spec; RequestError ``bad-args`` naming the first that does not, and its
        limits."""
        for name in sorted(set(args) - set(self.args)):
            known = ", ".join(self.args) or "none"
            raise RequestError("bad-args", f"{self.name}: unknown argument {name[:40]!r} (arguments: {known})")
        for name in self.required:
            if name not in args:
                raise RequestError("bad-args", f"{self.name}: argument {name!r} is required")
        for name, value in args.items():
            arg = self.args[name]
            if not (arg.of_type(value) and arg.within(value)):
                got = _shown(value) if arg.of_type(value) else type(value).__name__
                raise RequestError("bad-args", f"{self.name}: {name}: expected {arg.describe()}, got {got}")
        return args


def _shown(value: int | float | str) -> str:
    """A number or string of a request in an error reply: no longer than 40 characters."""
    text = f"a string of {len(value)} characters" if isinstance(value, str) else repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


COMMANDS = {
    c.name: c
    for c in (
        Command("status", "the daemon's status (rates, drops, latency, cameras)", act=False),
        Command("description", "segment, joint, marker and camera names", act=False),
        Command(
            "calibrate-subject",
            "capture static frames, auto-label them and store the subject (a job)",
            {"frames": Arg(int, 1, 2000), "path": PATH, "overwrite": Arg(bool), "job_timeout_s": JOB_TIMEOUT},
            act=True,
        ),
        Command(
            "load-subject",
            "load a subject file (a job)",
            {"path": PATH, "job_timeout_s": JOB_TIMEOUT},
            ("path",),
            act=True,
        ),
        Command(
            "load-calibration",
            "load a camera calibration file (a job)",
            {"path": PATH, "job_timeout_s": JOB_TIMEOUT},
            ("path",),
            act=True,
        ),
        Command(
            "calibrate-wand",
            "capture the wand (and the L-frame) for some seconds, solve the rig's calibration and "
            "load it (a job; progress on the calibration topic)",
            {
                "seconds": Arg(float, 0, 600, low_open=True),
                "output": PATH,
                "report": PATH,
                "wand_mm": Arg(str, 1, 1000),
                "lframe_mm": Arg(str, 1, 1000),
                "refine": Arg(bool),
                "warn_px": Arg(float, 0, 1000, low_open=True),
                "overwrite": Arg(bool),
                "job_timeout_s": JOB_TIMEOUT,
            },
            ("seconds",),
            act=True,
        ),
        Command("job", "a job: its state, and once it is over its result or error", {"id": JOB_ID}, ("id",), act=False),
        Command("cancel", "cancel a running job, releasing what it holds", {"id": JOB_ID}, ("id",), act=True),
        Command(
            "record-start",
            "start recording a session (named by the date and time unless given a name)",
            {"name": Arg(str, 1, 255)},
            act=True,
        ),
        Command("record-stop", "stop recording", act=True),
        Command(
            "event",
            "mark an event (a label, at t_ns on the daemon's clock, default now): published on the event topic, and "
            "kept with the session being recorded",
            {"label": Arg(str, 1, 255), "t_ns": Arg(int, 0, 2**63 - 1), "source": Arg(str, 1, 255)},
            ("label",),
            act=True,
        ),
        Command("shutdown", "stop the daemon", act=True),
    )
}
"""Every command of the protocol, by name (docs/protocol.md, "Commands")."""
JOB_COMMANDS = ("calibrate-subject", "calibrate-wand", "load-subject", "load-calibration")
"""The commands that start a job and answer with it at once (``{"job": ...}``; docs/protocol.md, "Jobs")."""
