"""Typed TOML files: frozen dataclasses filled from TOML, with every key checked.

Every file mocapd reads that a person writes by hand (the daemon config, marker sets, subject files) goes through
:func:`from_dict`. An unknown key, a missing required key, a wrong type or a value out of range raises
:class:`ConfigError` naming the file, the key path and what was expected, for example::

    mocapd.toml: model.min_tracking_markers: expected an integer >= 3, got 2

A file other tools write too (the calibration) may be read with ``ignored``, a list: an unknown key is then left out
and its key path appended to the list, unless it is a near miss of a known key. A near miss is an error in every
file, and its message names the known key: ``camera[0].dsit: unknown key (did you mean 'dist'?)``.

A dataclass field may carry limits in its metadata with :func:`setting`. Supported field types: ``bool``, ``int``,
``float`` (an integer is accepted), ``str``, ``Literal[...]``, ``tuple[T, ...]``, fixed ``tuple[T1, T2]``,
``dict[str, T]`` / ``Mapping[str, T]`` (read-only), ``T | None`` and nested dataclasses (TOML tables; arrays of tables
for ``tuple[D, ...]``).
"""

from __future__ import annotations

import collections.abc
import copyreg
import dataclasses
import difflib
import ipaddress
import math
import re
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar
from urllib.parse import urlsplit

from .errors import ConfigError

NEAR_MISS = 0.75
"""An unknown key is a near miss of the known key it matches at this ratio or better (:mod:`difflib`, both keys
compared in lower case). One swap in a four-letter key (``dsit``) scores 0.75 and a letter off in a longer one
(``resolutoin``) 0.9; words of other tools' calibrations (``rotation``, ``translation``, ``rms``, ``k1``) at most
0.67, so they are not near misses. A one-letter key is a near miss only of the same letter in the other case
(``T`` of ``t``, ``k`` of ``K``). A swap in a three-letter key (``dtl``, 0.67) is not caught."""


def _read_only(table: dict) -> types.MappingProxyType:
    return types.MappingProxyType(table)


# The tables of a loaded file are read-only mapping proxies; they pickle as their contents, so that whatever holds
# them (a calibration, a marker set) can go to a worker process (.worker).
copyreg.pickle(types.MappingProxyType, lambda proxy: (_read_only, (dict(proxy),)))

T = TypeVar("T")


def setting(
    default: Any = dataclasses.MISSING, *, ge: float | None = None, le: float | None = None, gt: float | None = None
) -> Any:
    """A dataclass field with a default and optional numeric limits (``ge`` ≤ value ≤ ``le``, value > ``gt``)."""
    limits = {k: v for k, v in (("ge", ge), ("le", le), ("gt", gt)) if v is not None}
    if isinstance(default, (list, dict)):
        raise TypeError("mutable defaults are not allowed: use a tuple")
    return dataclasses.field(default=default, metadata={"limits": limits})


def load(cls: type[T], path: str | Path, *, ignored: list[str] | None = None) -> T:
    """Read the TOML file at ``path`` into the frozen dataclass ``cls`` (``ignored``: as in :func:`from_dict`)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e.strerror}") from e
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from e
    return loads(cls, text, source=str(path), ignored=ignored)


def loads(cls: type[T], text: str, *, source: str, ignored: list[str] | None = None) -> T:
    """Parse TOML ``text`` into ``cls``; ``source`` names the text in error messages (``ignored``: as in
    :func:`from_dict`)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML: {e}") from e
    return from_dict(cls, data, source=source, ignored=ignored)


def from_dict(cls: type[T], data: Any, *, source: str, path: str = "", ignored: list[str] | None = None) -> T:
    """Build the dataclass ``cls`` from the parsed TOML ``data``; errors name ``source`` and the key path.

    With ``ignored`` None an unknown key is an error; with a list, the key paths of the unknown keys that are not
    near misses (:data:`NEAR_MISS`) are appended to it, in the file's order, and those keys are left out."""
    return _convert(cls, data, source, path, ignored)


def _fail(source: str, path: str, expected: str, value: Any) -> typing.NoReturn:
    where = f"{source}: {path}" if path else source
    raise ConfigError(f"{where}: expected {expected}, got {_show(value)}")


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _join(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


def _describe(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if tp is bool:
        return "true or false"
    if tp is int:
        return "an integer"
    if tp is float:
        return "a number"
    if tp is str:
        return "a string"
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"an array of {_plural(args[0])}"
        return f"an array of {len(args)} values"
    if origin in (dict, collections.abc.Mapping):
        return "a table"
    if dataclasses.is_dataclass(tp):
        return "a table"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in typing.get_args(tp) if a is not type(None))
    return str(tp)


def _plural(tp: Any) -> str:
    return {bool: "booleans", int: "integers", float: "numbers", str: "strings"}.get(tp, "tables")


def _convert(tp: Any, value: Any, source: str, path: str, ignored: list[str] | None) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return _dataclass(tp, value, source, path, ignored)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(tp) if a is not type(None)]
        for option in options:
            try:
                return _convert(option, value, source, path, ignored)
            except ConfigError:
                continue
        _fail(source, path, _describe(tp), value)
    if origin is Literal:
        if value in typing.get_args(tp) and type(value) in {type(a) for a in typing.get_args(tp)}:
            return value
        _fail(source, path, _describe(tp), value)
    if origin is tuple:
        if not isinstance(value, list):
            _fail(source, path, _describe(tp), value)
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, source, _join(path, i), ignored) for i, v in enumerate(value))
        if len(value) != len(args):
            _fail(source, path, _describe(tp), value)
        return tuple(_convert(a, v, source, _join(path, i), ignored) for i, (a, v) in enumerate(zip(args, value)))
    if origin in (dict, collections.abc.Mapping):
        if not isinstance(value, dict):
            _fail(source, path, "a table", value)
        key_type, value_type = typing.get_args(tp)
        return _read_only({k: _convert(value_type, v, source, _join(path, k), ignored) for k, v in value.items()})
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            return float(value)
    elif tp is str:
        if isinstance(value, str):
            return value
    else:
        raise TypeError(f"config: unsupported field type {tp!r} at {path}")
    _fail(source, path, _describe(tp), value)


def _dataclass(cls: Any, value: Any, source: str, path: str, ignored: list[str] | None) -> Any:
    if not isinstance(value, dict):
        _fail(source, path, "a table", value)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = [key for key in value if key not in fields]
    for key in unknown:
        near = _near_miss(key, fields)
        if near is not None or ignored is None:
            hint = f"did you mean {near!r}?" if near else f"expected one of: {', '.join(sorted(fields))}"
            raise ConfigError(f"{source}: {_join(path, key)}: unknown key ({hint})")
    if unknown:  # and so ignored is a list
        ignored.extend(_join(path, key) for key in unknown)
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, f in fields.items():
        key_path = _join(path, name)
        if name not in value:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"{source}: {key_path}: required key is missing ({_describe(hints[name])})")
            continue
        converted = _convert(hints[name], value[name], source, key_path, ignored)
        _check_limits(f.metadata.get("limits", {}), converted, source, key_path, hints[name])
        kwargs[name] = converted
    try:
        return cls(**kwargs)
    except ValueError as e:  # a dataclass's own __post_init__ check
        raise ConfigError(f"{source}: {path or 'top level'}: {e}") from e


def _near_miss(key: str, known: collections.abc.Iterable[str]) -> str | None:
    """The known key that ``key`` is a near miss of (:data:`NEAR_MISS`), or None."""
    by_lower = {k.lower(): k for k in known}
    match = difflib.get_close_matches(key.lower(), by_lower, n=1, cutoff=NEAR_MISS)
    return by_lower[match[0]] if match else None


def _check_limits(limits: dict[str, float], value: Any, source: str, path: str, tp: Any) -> None:
    if not limits or value is None:
        return
    numbers = value if isinstance(value, tuple) else (value,)
    for number in numbers:
        ok = (
            number >= limits.get("ge", -math.inf)
            and number <= limits.get("le", math.inf)
            and number > limits.get("gt", -math.inf)
        )
        if not ok:
            bounds = [
                f">= {limits['ge']:g}" if "ge" in limits else "",
                f"> {limits['gt']:g}" if "gt" in limits else "",
                f"<= {limits['le']:g}" if "le" in limits else "",
            ]
            kind = "an integer" if int in (tp, *typing.get_args(tp)) else "a number"
            _fail(source, path, f"{kind} " + " and ".join(b for b in bounds if b), number)


def dumps(obj: Any) -> str:
    """Write a config dataclass back as TOML (tables for nested dataclasses); the inverse of :func:`loads`."""
    lines: list[str] = []
    _dump_table(obj, "", lines)
    return "\n".join(lines).strip() + "\n"


def _dump_table(obj: Any, prefix: str, lines: list[str]) -> None:
    nested = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            nested.append((f.name, value))
        elif value is not None:
            lines.append(f"{f.name} = {toml_value(value)}")
    for name, value in nested:
        lines.append(f"\n[{prefix}{name}]")
        _dump_table(value, f"{prefix}{name}.", lines)


def toml_value(value: Any) -> str:
    """One TOML value: booleans, numbers (floats written exactly), strings, (nested) arrays, tables and
    dataclasses (inline tables)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if hasattr(value, "tolist"):
        return toml_value(value.tolist())
    if isinstance(value, (dict, types.MappingProxyType)):
        return "{ " + ", ".join(f"{_key(k)} = {toml_value(v)}" for k, v in value.items()) + " }"
    if dataclasses.is_dataclass(value):  # an element of an array of tables, written inline
        return toml_value(
            {f.name: getattr(value, f.name) for f in dataclasses.fields(value) if getattr(value, f.name) is not None}
        )
    raise TypeError(f"cannot write {type(value).__name__} as TOML")


_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def toml_key(key: str) -> str:
    """One TOML key: bare when TOML allows it (ASCII letters, digits, ``_`` and ``-``), else quoted, so that any
    name (``R.ASIS``, ``V Sacral``, ``Ünterschenkel``) is one key and never a dotted path."""
    return key if _BARE_KEY.fullmatch(key) else toml_value(key)


_key = toml_key


# --- the daemon's own configuration -------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LogConfig:
    """``[log]``: the level of the entry point's log handler."""

    level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """``[model]``: the marker set, the subject file and how strict the pose fit is."""

    markerset: str = "lower-extremity"
    """A bundled marker set name or a path to a marker set TOML file."""
    subject: str | None = None
    """Path of the subject file written by the static calibration; None until the subject is calibrated."""
    subjects: str | None = None
    """The folder the control socket may write subject files in (``calibrate-subject path``); None: the folder of
    ``subject``, or the daemon's working directory without one."""
    min_tracking_markers: int = setting(3, ge=3)
    """A segment is tracked in a frame only with at least this many of its tracking markers visible."""
    template: bool = False
    """Without a subject (no ``subject`` file, no ``pipeline.calibrate_subject``): identify the subject from the
    marker set's template in any posture, then calibrate it from its own walking (docs/reconstruction.md, "Without
    a subject file: the template"). Until it is calibrated, its identifications run in the processing stage."""


@dataclasses.dataclass(frozen=True)
class SyncConfig:
    """``[sync]``: how the frame-set assembler (``daemon/stages/assemble.py``) groups the cameras' frames."""

    mode: Literal["hardware", "software", "index"] = "hardware"
    """``hardware``: by trigger pulse; ``software``: by timestamp (cameras without a trigger input); ``index``: by
    the frames' index in their recordings (``file://`` cameras; a rig of recordings always runs so)."""
    deadline_ms: float = setting(20.0, gt=0, le=1000)
    """A frame set goes out at the latest this long after its trigger (host time), with the cameras that made it."""
    tolerance_us: float = setting(500.0, gt=0, le=100_000)
    """Hardware sync: a frame whose device time is further than this from every pulse is out of sync."""
    latency_ms: float = setting(2.0, ge=-100, le=1000)
    """Hardware sync: the shortest delay from a pulse's host time to its frame's arrival, used to anchor a camera
    until a camera's own delay is measured; it must be right to within half a trigger period."""
    software_tolerance_ms: float = setting(4.0, gt=0, le=1000)
    """Software sync: frames of one set lie within this of its first frame."""
    max_pending: int = setting(256, ge=1, le=100_000)
    """Frames of one camera waiting for their pulse; beyond this the oldest is dropped and counted."""


def is_local(endpoint: str) -> bool:
    """Whether ``endpoint`` can only be reached from this host: ipc://, inproc://, or tcp:// on a loopback
    address (127.0.0.0/8, ::1, localhost)."""
    scheme = endpoint.split("://", 1)[0]
    if scheme in ("ipc", "inproc"):
        return True
    host = urlsplit(endpoint.replace(":*", ":0")).hostname or ""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a wildcard, an interface name or another host


@dataclasses.dataclass(frozen=True)
class SocketConfig:
    """What a ZeroMQ socket of the daemon binds to, and how it is secured (``docs/configuration.md``)."""

    endpoint: str
    allow_remote: bool = False
    """An endpoint that is not loopback (nor ipc:// or inproc://) is refused unless this is true."""
    curve_secret_key: str | None = None
    """Path of the server's CURVE key file (``zmq.auth.create_certificates``): clients must know its public key,
    and traffic is encrypted."""
    curve_clients: str | None = None
    """Directory of the public key files of the clients allowed in (needs ``curve_secret_key``); without it, any
    client that knows the server key may connect."""
    insecure_remote: bool = False
    """A non-loopback endpoint without ``curve_secret_key`` is refused unless this is true: the socket is then open,
    unencrypted, to anyone who can reach it."""

    def __post_init__(self) -> None:
        if (
            self.allow_remote
            and not is_local(self.endpoint)
            and self.curve_secret_key is None
            and not self.insecure_remote
        ):
            raise ValueError(
                f"endpoint {self.endpoint} is not loopback and has no CURVE key: set curve_secret_key "
                "(docs/configuration.md), or insecure_remote = true to serve it unencrypted to anyone "
                "who can reach it"
            )


@dataclasses.dataclass(frozen=True)
class PublishConfig(SocketConfig):
    """``[publish]``: the ZeroMQ PUB socket (topics ``pose``, ``markers``, ``status``, ``description``)."""

    endpoint: str = "tcp://127.0.0.1:5570"
    send_hwm: int = setting(256, ge=1, le=1_000_000)
    """Messages queued per subscriber; beyond this, messages to a slow subscriber are dropped and counted."""
    description_interval_s: float = setting(1.0, gt=0, le=3600)
    """The ``description`` message is re-sent this often (and at once when it changes)."""


@dataclasses.dataclass(frozen=True)
class ControlConfig(SocketConfig):
    """``[control]``: the ZeroMQ control socket (JSON requests and replies)."""

    endpoint: str = "tcp://127.0.0.1:5571"
    max_request_bytes: int = setting(65536, ge=256, le=16 * 1024 * 1024)
    """Longer requests are answered with an error, unread."""
    token_file: str | None = None
    """The file the daemon writes its control token into at start (mode 0640) and removes at stop: the commands
    that act on the daemon need it (docs/protocol.md). None: ``/run/mocapd/control.token`` under systemd
    (``$RUNTIME_DIRECTORY``), else ``$XDG_RUNTIME_DIR/mocapd-control.token``, else
    ``/tmp/mocapd-control-<uid>.token`` (:mod:`.token_file`)."""


def is_loopback_host(host: str) -> bool:
    """Whether ``host`` (an address to bind to) is loopback: 127.0.0.0/8, ``::1`` or ``localhost``."""
    try:
        return host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a wildcard, a name or another host's address


@dataclasses.dataclass(frozen=True)
class QtmRtConfig:
    """``[qtm_rt]``: the QTM real-time protocol server (``mocapd qtm-rt``, docs/qtm-rt.md)."""

    enabled: bool = False
    """``mocapd run`` starts the server beside the daemon (as ``mocapd qtm-rt``), and stops it with it."""
    address: str = "127.0.0.1"
    port: int = setting(22223, ge=0, le=65535)
    """QTM's little-endian port by default; 0: one the system chooses (logged)."""
    allow_remote: bool = False
    """An ``address`` that is not loopback is refused unless this is true."""
    max_clients: int = setting(32, ge=1, le=1024)
    send_buffer_kib: int = setting(1024, ge=4, le=65536)
    """A client that leaves more than this unread is dropped (the others are not held back)."""

    def __post_init__(self) -> None:
        if not self.allow_remote and not is_loopback_host(self.address):
            raise ValueError(f"address {self.address} is not loopback; set allow_remote = true to serve it")


@dataclasses.dataclass(frozen=True)
class LslConfig:
    """``[lsl]``: the Lab Streaming Layer outlets (``mocapd lsl``, docs/lsl.md)."""

    enabled: bool = False
    """``mocapd run`` starts the outlets beside the daemon (as ``mocapd lsl``), and stops them with it."""
    name: str = "mocapd"
    """The streams are ``NAME-markers`` and ``NAME-segments``."""
    source_id: str = "mocapd"
    """The streams' source ids are ``SOURCE_ID-markers`` and ``SOURCE_ID-segments`` (a recorder that lost them
    finds them again by it)."""
    allow_remote: bool = False
    """False: liblsl answers discovery on this host only (its ``ResolveScope = machine``); true: on the network."""
    events: bool = True
    """Read other programs' LSL ``Markers`` streams and send each marker to the daemon as an event (published on
    its ``event`` topic and kept with the session being recorded); it needs the control token."""


@dataclasses.dataclass(frozen=True)
class NodesConfig(SocketConfig):
    """``[nodes]``: the ZeroMQ ROUTER socket the camera nodes (``mocapd node``) connect to, bound only when a camera
    is a node's (``url = "node://NODE/CAMID"``); off loopback it needs CURVE: ``curve_secret_key`` and
    ``curve_clients``, the allow-list of the nodes' public keys (docs/nodes.md)."""

    endpoint: str = "tcp://127.0.0.1:5572"


@dataclasses.dataclass(frozen=True)
class WebConfig:
    """``[web]``: the browser display (``mocapd web``, docs/web.md), a process beside the daemon that reads the
    daemon's ``publish`` and ``control`` endpoints."""

    bind: str = "127.0.0.1"
    """The address the HTTP server listens on; one that is not loopback is refused unless ``allow_remote``."""
    port: int = setting(8080, ge=0, le=65535)
    """The HTTP port (0: one the system chooses, written in the log)."""
    rate_hz: float = setting(60.0, gt=0, le=1000)
    """The display's rate: each browser is sent the latest pose and markers at most this often."""
    allow_remote: bool = False
    """A ``bind`` address that is not loopback is refused unless this is true."""
    token_file: str | None = None
    """The file holding the operator token the display's controls need (its first line); None: a fresh token,
    printed at start."""
    calibration: str | None = None
    """The calibration file whose cameras the 3-D view shows; None: ``capture.calibration``."""

    def __post_init__(self) -> None:
        host = f"[{self.bind}]" if ":" in self.bind else self.bind
        if not self.allow_remote and not is_local(f"tcp://{host}:0"):
            raise ValueError(
                f"bind: {self.bind} is not loopback; set allow_remote = true to serve the display to others"
            )


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """``[[capture.cameras]]``: one camera, by its id in the calibration file and the URL of its device."""

    id: str
    url: str


@dataclasses.dataclass(frozen=True)
class CaptureConfig:
    """``[capture]``: the calibration, the cameras and the trigger board, and how the cameras expose."""

    calibration: str | None = None
    """Path of the calibration file (``docs/calibration.md``); its camera ids name the cameras below."""
    calibrations: str | None = None
    """The folder the control socket may write calibrations and their reports in (``calibrate-wand``); None: the
    folder of ``calibration``, or the daemon's working directory without one."""
    cameras: tuple[CameraConfig, ...] = ()
    trigger: str | None = None
    """URL of the trigger board (``serial:///dev/mocapd-trigger``, ``sim-trigger://``); needed by hardware sync."""
    rate_hz: float = setting(200.0, gt=0, le=2000)
    """Trigger rate (hardware sync), or the cameras' own frame rate (software sync)."""
    exposure_us: float = setting(500.0, gt=0, le=100_000)
    gain_db: float = setting(0.0, ge=0, le=48)
    frame_timeout_s: float = setting(1.0, gt=0, le=60)
    """A camera that delivers no frame for this long is reported as stalled (it is not closed)."""
    reopen_interval_s: float = setting(0.5, gt=0, le=60)
    """A camera that vanished is tried again this often."""
    sim: str | None = None
    """A simulator scenario file (``docs/simulator.md``) that ``sim://`` cameras and ``sim-trigger://`` live in."""
    sim_cable: str | None = None
    """The simulated trigger cable's ZeroMQ endpoint (docs/nodes.md): ``mocapd run --sim`` binds it and publishes
    its board's pulses on it, a node serving ``sim://`` cameras connects to it and fires them on its world's
    trigger line. For tests on one host only."""


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """``[pipeline]``: the bounded queues between the threads, and the static subject calibration."""

    inbox: int = setting(1024, ge=16, le=1_000_000)
    """Centroid sets and pulses waiting for the assembler; beyond this, new ones are dropped and counted."""
    frame_sets: int = setting(64, ge=1, le=100_000)
    """Frame sets waiting for processing; beyond this, new ones are dropped and counted."""
    static_frames: int = setting(100, ge=10, le=100_000)
    """Frame sets a static subject calibration captures, unless the request says otherwise."""
    calibrate_subject: bool = False
    """Calibrate the subject from the first ``static_frames`` frame sets at start (the subject stands still)."""
    realtime_priority: int = setting(0, ge=0, le=99)
    """Run the processing worker under SCHED_FIFO at this priority, 2–99, and the daemon's threads one below
    (:attr:`thread_priority`); 0: the normal scheduler. It needs CAP_SYS_NICE or LimitRTPRIO= (docs/daemon.md)."""
    cpu_latency_us: int | None = setting(None, ge=0, le=100_000)
    """While the daemon runs, no processor takes longer than this to wake from idle, µs (the kernel's CPU latency
    QoS, ``/dev/cpu_dma_latency``); 0: they poll instead of sleeping, at the cost of their power. Absent: the
    processors sleep as deep as their idle governor likes. It needs write access to the device (docs/daemon.md)."""

    def __post_init__(self) -> None:
        if self.realtime_priority == 1:
            raise ValueError(
                "realtime_priority = 1: expected 0 (the normal scheduler) or 2–99 (the processing "
                "worker's priority; the daemon's threads run one below it, and SCHED_FIFO starts at 1)"
            )

    @property
    def thread_priority(self) -> int:
        """The daemon's threads' SCHED_FIFO priority: one below the processing worker's, so that a frame set's
        pose goes out before the next frames' detection takes the core; 0 (the normal scheduler) with it."""
        return self.realtime_priority - 1 if self.realtime_priority else 0


@dataclasses.dataclass(frozen=True)
class RecordConfig:
    """``[record]``: where sessions are recorded and what they hold besides the centroids (``docs/recording.md``)."""

    directory: str = "sessions"
    """Sessions are directories in here (relative to the daemon's working directory unless absolute); the control
    socket's ``record-start`` writes nowhere else."""
    fsync_interval_ms: float = setting(500.0, gt=0, le=1000)
    """Recorded data is flushed to the disk this often: a power cut loses at most about this much."""
    raw_cameras: tuple[str, ...] = ()
    """Cameras whose raw frames are recorded too (losslessly, as PNG)."""
    raw_every: int = setting(10, ge=1)
    """... every this many frames."""


@dataclasses.dataclass(frozen=True)
class DetectorConfig:
    """How the detector (:mod:`.detect`) reduces a camera's frames to marker centroids."""

    threshold_dn: int = setting(40, ge=1, le=254)
    """Pixels brighter than this belong to a marker; they weigh their brightness above it."""
    min_diameter_px: float = setting(2.0, gt=0)
    """Blobs smaller than this (the diameter of a disk of their area) are dropped ..."""
    max_diameter_px: float = setting(40.0, gt=0)
    """... and so are blobs bigger than this."""
    min_roundness: float = setting(0.7, ge=0, le=1)
    """A blob rounder than this (√(λ₂/λ₁)) is one marker; below it, one of two merged markers is assumed."""
    min_split_roundness: float = setting(0.3, ge=0, le=1)
    """A blob less round than this is neither one marker nor two: it is dropped (a streak, a cable)."""


def _overrides(cls: type) -> type:
    """A frozen dataclass of the fields of the dataclass ``cls``, each of them optional (None: as ``cls`` has it),
    within the same limits."""
    hints = typing.get_type_hints(cls)
    return dataclasses.make_dataclass(
        f"{cls.__name__}Overrides",
        [(f.name, hints[f.name] | None, setting(None, **f.metadata["limits"])) for f in dataclasses.fields(cls)],
        frozen=True,
    )


@dataclasses.dataclass(frozen=True)
class CameraDetectConfig(_overrides(DetectorConfig)):
    """``[detect.cameras.<id>]``: what differs for one camera, by its id in ``capture.cameras``: any key of
    ``[detect]`` (absent: as there), and its mask."""

    mask: str | None = None
    """Path of an image of the camera's resolution (PNG, 8-bit grey), white (≥ 128) where reflections that do not
    move are to be ignored: the camera finds no marker there."""


@dataclasses.dataclass(frozen=True)
class DetectConfig(DetectorConfig):
    """``[detect]``: the detection settings of every camera, and per camera what differs."""

    cameras: collections.abc.Mapping[str, CameraDetectConfig] = dataclasses.field(
        default_factory=lambda: _read_only({})
    )


@dataclasses.dataclass(frozen=True)
class CorrespondConfig:
    """``[correspond]``: how the cameras' centroids are matched into 3-D points (:mod:`.reconstruct.correspond`)."""

    epipolar_px: float = setting(2.0, gt=0)
    """Two centroids of two cameras may be one marker when each lies within this of the other's epipolar line."""
    reprojection_px: float = setting(2.0, gt=0)
    """A ray belongs to a point when the point projects within this of the ray's centroid."""
    prediction_px: float = setting(10.0, gt=0)
    """A prediction without a gate of its own claims the nearest centroid within this."""
    separation_mm: float = setting(10.0, gt=0)
    """Two points closer than this are one marker (markers are bigger than this)."""
    outlier_factor: float = setting(10.0, gt=0)
    """A ray whose reprojection error exceeds this many times the median RMS residual of the frame's points is
    dropped (a ray of another marker, or of two merged ones, that passed within ``reprojection_px``)."""
    border_px: float = setting(4.0, ge=0)
    """A camera should see a point that projects this far inside its image, or further."""
    refine_steps: int = setting(1, ge=0)
    """Gauss–Newton steps of the maximum-likelihood refinement of the points (:mod:`.reconstruct.triangulate`), from
    the linear solution: with sub-pixel noise one step lands within 1e-6 mm of where more would. 0: the linear DLT,
    cheaper, which weighs each camera by the point's depth (docs/reconstruction.md compares them)."""


@dataclasses.dataclass(frozen=True)
class LabellingConfig:
    """``[labelling]``: how the static pose is labelled without help (:mod:`.identify.labelling`)."""

    gate_mm: float = setting(150.0, gt=0)
    """In the whole-body stage, a template marker matches points within this (of the reference subject's size)."""
    gate_sigmas: float = setting(3.0, gt=0)
    """After the segments are fitted, a marker matches a point within this many σ of its place."""
    cluster_mm: float = setting(8.0, gt=0)
    """A rigid cluster's inter-marker distances must agree within this."""
    doubt_sigmas: float = setting(1.5, gt=0)
    """A labelling that another one beats by less than this (in σ, as a root sum of squares) is in doubt."""


@dataclasses.dataclass(frozen=True)
class TrackingConfig:
    """``[tracking]``: how labelled markers are followed from frame to frame (:mod:`.identify.tracking`)."""

    gate_mm: float = setting(25.0, gt=0)
    """A marker predicted by its segment takes a point within this of the prediction (plus twice the spread of its
    deviation from the segment's rigid geometry)."""
    coast_gate_mm: float = setting(40.0, gt=0)
    """A marker predicted from its own motion takes a point within this (plus ``coast_growth_mm`` per frame
    unseen)."""
    coast_growth_mm: float = setting(5.0, ge=0)
    coast_frames: int = setting(10, ge=0)
    """A marker unseen for longer than this, and not on a tracked segment, is no longer predicted."""
    rigid_mm: float = setting(10.0, gt=0)
    """A marker must lie within this of its segment's rigid fit; a re-identified one within this of its place."""
    reacquire_mm: float = setting(400.0, gt=0)
    """A lost segment is searched for among the points within this of its last position."""
    track_frames: int = setting(10, ge=0)
    """An unlabelled trajectory is kept (and predicted) for this many frames unseen."""


@dataclasses.dataclass(frozen=True)
class CentralConfig:
    """``[central]`` of a node's TOML file: where the central daemon's ``[nodes]`` socket is, and the CURVE keys
    to reach it (needed off loopback: ``curve_server_key``, the central daemon's public key file, and
    ``curve_secret_key``, the node's own key file, whose public key is in the central daemon's ``curve_clients``)."""

    endpoint: str = "tcp://127.0.0.1:5572"
    curve_server_key: str | None = None
    curve_secret_key: str | None = None
    insecure_remote: bool = False
    """A non-loopback endpoint without CURVE keys is refused unless this is true (the centroids then cross the
    network unencrypted, and anyone may pose as the node)."""
    queue: int = setting(64, ge=1, le=100_000)
    """Centroid frames waiting for the link; beyond this, new ones are dropped and counted."""

    def __post_init__(self) -> None:
        keys = (self.curve_server_key is None, self.curve_secret_key is None)
        if keys[0] != keys[1]:
            raise ValueError("curve_server_key and curve_secret_key go together (docs/nodes.md)")
        if not is_local(self.endpoint) and keys[0] and not self.insecure_remote:
            raise ValueError(
                f"endpoint {self.endpoint} is not loopback and has no CURVE keys: set curve_server_key and "
                "curve_secret_key (docs/nodes.md), or insecure_remote = true to send unencrypted"
            )


@dataclasses.dataclass(frozen=True)
class NodeConfig:
    """A camera node's TOML file (``mocapd node --config NODE.toml``, docs/nodes.md): its name (the NODE of its
    cameras' ``node://NODE/CAMID`` URLs in the central daemon's config), its cameras and how they expose
    (``[capture]``: ``cameras``, ``rate_hz``, ``exposure_us``, ``gain_db``, the timeouts, ``sim``), their detection
    (``[detect]``, masks included) and where the central daemon is (``[central]``)."""

    name: str
    sync: Literal["hardware", "software"] = "hardware"
    """``hardware``: the cameras expose on the trigger board's pulses (wired to them); ``software``: they run free
    at ``capture.rate_hz``. As the central daemon's ``sync.mode``."""
    log: LogConfig = LogConfig()
    central: CentralConfig = CentralConfig()
    capture: CaptureConfig = CaptureConfig()
    detect: DetectConfig = DetectConfig()

    def __post_init__(self) -> None:
        if not self.name or "/" in self.name:
            raise ValueError(f"name: {self.name!r} is not a node's name (no '/', not empty)")
        configured = [c.id for c in self.capture.cameras]
        if not configured:
            raise ValueError("capture.cameras: a node needs cameras ([[capture.cameras]] with id and url)")
        unknown = [cid for cid in self.detect.cameras if cid not in configured]
        if unknown:
            raise ValueError(f"detect.cameras.{unknown[0]}: no camera {unknown[0]!r} in capture.cameras")


@dataclasses.dataclass(frozen=True)
class DaemonConfig:
    """The daemon's TOML file (``/etc/mocapd/mocapd.toml``). Sections are documented in ``docs/configuration.md``."""

    log: LogConfig = LogConfig()
    model: ModelConfig = ModelConfig()
    sync: SyncConfig = SyncConfig()
    publish: PublishConfig = PublishConfig()
    control: ControlConfig = ControlConfig()
    capture: CaptureConfig = CaptureConfig()
    pipeline: PipelineConfig = PipelineConfig()
    record: RecordConfig = RecordConfig()
    detect: DetectConfig = DetectConfig()
    nodes: NodesConfig = NodesConfig()
    correspond: CorrespondConfig = CorrespondConfig()
    labelling: LabellingConfig = LabellingConfig()
    tracking: TrackingConfig = TrackingConfig()
    qtm_rt: QtmRtConfig = QtmRtConfig()
    lsl: LslConfig = LslConfig()
    web: WebConfig = WebConfig()

    def __post_init__(self) -> None:
        configured = [c.id for c in self.capture.cameras]
        unknown = [cid for cid in self.detect.cameras if cid not in configured]
        if configured and unknown:  # none configured: the simulator's (mocapd run --sim) are checked there
            raise ValueError(
                f"detect.cameras.{unknown[0]}: no camera {unknown[0]!r} in capture.cameras "
                f"(configured: {', '.join(configured) or 'none'})"
            )
