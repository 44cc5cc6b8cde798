"""Trial files: marker trajectories from TRC and C3D files, and back.

A :class:`Trial` holds what the model needs: marker labels, positions ``(F, M, 3)`` in mm with NaN for gaps, the
frame rate and the file's first frame number: a TRC's first Frame#, a C3D's header first frame (1-based, as Mokka
and Nexus number the frames; ezc3d gives it 0-based). C3D goes through ezc3d, in mm where POINT:UNITS is missing or
empty. Only position points are read from a C3D; the points that its ``POINT:ANGLES``, ``FORCES``, ``MOMENTS``,
``POWERS``, ``REACTIONS`` and ``SCALARS`` parameters list (model outputs in degrees, N, N·mm, W) are left out.
A file cut short is an error naming what is missing, for TRC (rows, or header lines) as for C3D (fewer bytes than
its header's frames need, which ezc3d would read as fewer frames).

Trial files come in their lab's axes. :func:`~mocapd.daemon.stages.model.markerset.axis_map` turns a spec such as
``("-Z", "X", "Y")`` ("GCS X is the file's −Z, GCS Y is its X, GCS Z is its Y") into the matrix that takes them to the
seed's GCS (Z up, Y anterior, X right); :meth:`Trial.to_gcs` applies it.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import struct
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from mocapd.daemon.core.errors import TrialError

log = logging.getLogger(__name__)

_UNIT_SCALE_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
_NON_POSITION_GROUPS = ("ANGLES", "FORCES", "MOMENTS", "POWERS", "REACTIONS", "SCALARS")


@dataclasses.dataclass(frozen=True, eq=False)
class Trial:
    """Marker trajectories of one trial.

    ``markers`` is ``(F, M, 3)`` float64 in mm, NaN where a marker is not seen; ``labels`` has M names in file
    order; ``first_frame`` is the number the file gives its first frame (1-based in TRC and C3D files).
    """

    labels: tuple[str, ...]
    markers: np.ndarray
    rate_hz: float
    first_frame: int = 1
    source: str = ""

    def __post_init__(self) -> None:
        if self.markers.ndim != 3 or self.markers.shape[1:] != (len(self.labels), 3):
            raise ValueError(f"markers must be (F, {len(self.labels)}, 3), got {self.markers.shape}")
        if len(set(self.labels)) != len(self.labels):
            dup = sorted({n for n in self.labels if self.labels.count(n) > 1})
            raise ValueError(f"duplicate marker labels: {', '.join(dup)}")
        if not (self.rate_hz > 0 and math.isfinite(self.rate_hz)):
            raise ValueError(f"rate must be positive, got {self.rate_hz}")

    @property
    def n_frames(self) -> int:
        return self.markers.shape[0]

    @property
    def frame_numbers(self) -> np.ndarray:
        """``(F,)`` the file's frame numbers."""
        return self.first_frame + np.arange(self.n_frames)

    @property
    def times_s(self) -> np.ndarray:
        """``(F,)`` seconds since the first frame."""
        return np.arange(self.n_frames) / self.rate_hz

    def marker(self, label: str) -> np.ndarray:
        """``(F, 3)`` mm, the trajectory of one marker."""
        try:
            return self.markers[:, self.labels.index(label)]
        except ValueError:
            raise KeyError(f"{self.source or 'trial'} has no marker {label!r}") from None

    def frames(self, first: int, last: int) -> Trial:
        """The frames numbered ``first`` to ``last`` inclusive (file frame numbers)."""
        lo, hi = first - self.first_frame, last - self.first_frame + 1
        if not (0 <= lo < hi <= self.n_frames):
            raise TrialError(
                f"{self.source or 'trial'}: frames {first}-{last} are outside the trial's "
                f"{self.first_frame}-{self.first_frame + self.n_frames - 1}"
            )
        return dataclasses.replace(self, markers=self.markers[lo:hi], first_frame=first)

    def to_gcs(self, axes: np.ndarray) -> Trial:
        """The trial in the GCS, given the ``(3, 3)`` matrix of
        :func:`~mocapd.daemon.stages.model.markerset.axis_map`: ``p_gcs = axes @ p_file``."""
        return dataclasses.replace(self, markers=self.markers @ np.asarray(axes, dtype=float).T)


def read_trial(path: str | Path) -> Trial:
    """Read a ``.trc`` or ``.c3d`` file. Raises :class:`TrialError` naming the file when it cannot be read."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".trc":
        return _read_trc(path)
    if suffix == ".c3d":
        return _read_c3d(path)
    raise TrialError(f"{path}: unknown trial format {suffix!r} (expected .trc or .c3d)")


def write_trial(
    trial: Trial,
    path: str | Path,
    *,
    angles: Mapping[str, np.ndarray] | None = None,
    events: Sequence[tuple[str, float]] = (),
) -> None:
    """Write ``trial`` as TRC or C3D, by the suffix of ``path``. Gaps: ``nan`` in TRC, residual −1 in C3D.
    ``angles`` (C3D only): name → ``(F, 3)`` degrees (NaN for gaps), written after the markers as points that
    ``POINT:ANGLES`` lists, as Plug-in Gait does (and :func:`read_trial` leaves out). ``events`` (C3D only):
    label and time (s; frame n at (n − 1) / rate), as ``EVENT:LABELS`` and ``EVENT:TIMES`` (minutes 0, seconds),
    context ``General``."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".trc":
        if angles or events:
            raise TrialError(f"{path}: a TRC file holds markers only, not angles or events")
        _write_trc(trial, path)
    elif suffix == ".c3d":
        _write_c3d(trial, path, dict(angles or {}), events)
    else:
        raise TrialError(f"{path}: unknown trial format {suffix!r} (expected .trc or .c3d)")


# --- TRC ----------------------------------------------------------------------------------------------------------


def _read_trc(path: Path) -> Trial:
    try:
        lines = path.read_text(encoding="utf-8", errors="strict").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise TrialError(f"{path}: cannot read TRC file: {e}") from e
    if not lines or not lines[0].startswith("PathFileType"):
        raise TrialError(f"{path}: not a TRC file (no PathFileType header)")
    if len(lines) < 5:
        raise TrialError(
            f"{path}: the file is cut after line {len(lines)}: a TRC file has 5 header lines, then "
            "its rows (truncated?)"
        )
    keys, values = lines[1].split("\t"), lines[2].split("\t")
    header = {k.strip(): v.strip() for k, v in zip(keys, values)}
    try:
        rate = float(header["DataRate"])
        n_frames = int(header["NumFrames"])
        n_markers = int(header["NumMarkers"])
        units = header["Units"].lower()
    except (KeyError, ValueError) as e:
        raise TrialError(f"{path}: bad TRC header line 3 ({e})") from e
    if units not in _UNIT_SCALE_TO_MM:
        raise TrialError(f"{path}: unknown TRC units {units!r} (expected mm, cm or m)")
    names = [n.strip() for n in lines[3].split("\t")[2::3]]
    names = [n for n in names if n]
    declared = n_markers
    if len(names) < n_markers:
        raise TrialError(f"{path}: header says {n_markers} markers, line 4 names {len(names)}")
    n_markers = len(names)  # parse every named column; empty extra ones are dropped below
    rows = [(i + 1, ln) for i, ln in enumerate(lines[5:], start=5) if ln.strip()]
    width = 2 + 3 * n_markers
    data = np.full((len(rows), n_markers * 3), np.nan)
    frame_numbers = np.empty(len(rows), dtype=np.int64)
    for r, (line_no, text) in enumerate(rows):
        fields = text.rstrip("\r\n").split("\t")
        if len(fields) < 2 or len(fields) > width + 1:
            raise TrialError(f"{path}: line {line_no} has {len(fields)} fields, expected {width}")
        if len(fields) < width:
            # Trailing empty fields (missing markers at the end of the row) may be dropped by some writers, but a
            # row cut inside a number is a truncated file.
            if r == len(rows) - 1:
                raise TrialError(
                    f"{path}: line {line_no} is cut short ({len(fields)} of {width} fields): the file is truncated"
                )
            fields += [""] * (width - len(fields))
        try:
            frame_numbers[r] = int(float(fields[0]))
            data[r] = [float(f) if f.strip() else np.nan for f in fields[2:width]]
        except ValueError as e:
            raise TrialError(f"{path}: line {line_no}: not a number ({e})") from e
    if len(rows) != n_frames:
        raise TrialError(f"{path}: header says {n_frames} frames, the file holds {len(rows)} (truncated?)")
    if n_frames and np.any(np.diff(frame_numbers) != 1):
        bad = int(np.flatnonzero(np.diff(frame_numbers) != 1)[0]) + 1
        raise TrialError(f"{path}: frame numbers are not consecutive at frame {frame_numbers[bad]}")
    markers = data.reshape(len(rows), n_markers, 3) * _UNIT_SCALE_TO_MM[units]
    if n_markers > declared:
        # Cortex leaves its empty virtual markers out of NumMarkers (BMC walk2.trc: 28 declared, 55 named).
        extra_has_data = not np.isnan(markers[:, declared:]).all()
        log.warning(
            "%s: header says %d markers, line 4 names %d: %s",
            path,
            declared,
            n_markers,
            "reading them all" if extra_has_data else "the extra columns are empty and left out",
        )
        if not extra_has_data:
            names, markers = names[:declared], markers[:, :declared]
    first = int(frame_numbers[0]) if n_frames else 1
    return _trial(names, markers, rate, first, path)


def _write_trc(trial: Trial, path: Path) -> None:
    m = len(trial.labels)
    head = [
        f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"{trial.rate_hz:.6g}\t{trial.rate_hz:.6g}\t{trial.n_frames}\t{m}\tmm\t{trial.rate_hz:.6g}\t"
        f"{trial.first_frame}\t{trial.n_frames}",
        "Frame#\tTime\t" + "\t".join(f"{n}\t\t" for n in trial.labels),
        "\t\t" + "\t".join(f"X{i}\tY{i}\tZ{i}" for i in range(1, m + 1)),
        "",
    ]
    flat = trial.markers.reshape(trial.n_frames, 3 * m)
    body = []
    for frame, t, row in zip(trial.frame_numbers, trial.times_s, flat):
        values = "\t".join(f"{v:.5f}" for v in row)  # a gap is "nan", as OpenSim writes it
        body.append(f"{frame}\t{t:.6f}\t{values}")
    try:
        path.write_text("\n".join(head + body) + "\n", encoding="utf-8")
    except OSError as e:
        raise TrialError(f"{path}: cannot write TRC file: {e.strerror}") from e


# --- C3D ----------------------------------------------------------------------------------------------------------


def _read_c3d(path: Path) -> Trial:
    import ezc3d

    if not path.is_file():
        raise TrialError(f"{path}: no such file")
    cut = _c3d_cut(path)
    if cut:
        raise TrialError(f"{path}: the file is cut: {cut} (truncated?)")
    try:
        c3d = ezc3d.c3d(str(path))
        point = c3d["parameters"]["POINT"]
        labels = list(point["LABELS"]["value"])
        for extra in ("LABELS2", "LABELS3", "LABELS4"):
            labels += list(point[extra]["value"]) if extra in point else []
        rate = float(np.asarray(point["RATE"]["value"]).ravel()[0])
        units = str(point["UNITS"]["value"][0]).strip().lower() if point.get("UNITS", {}).get("value") else "mm"
        points = np.asarray(c3d["data"]["points"], dtype=float)
        residuals = np.asarray(c3d["data"]["meta_points"]["residuals"], dtype=float)
        first = int(c3d["header"]["points"]["first_frame"]) + 1
        skip = {str(n).strip() for g in _NON_POSITION_GROUPS if g in point for n in point[g]["value"]}
    except (OSError, RuntimeError, KeyError, IndexError, ValueError) as e:
        raise TrialError(f"{path}: cannot read C3D file: {e}") from e
    if units not in _UNIT_SCALE_TO_MM:
        raise TrialError(f"{path}: unknown POINT:UNITS {units!r} (expected mm, cm or m)")
    labels = [str(n).strip() for n in labels][: points.shape[1]]
    if len(labels) != points.shape[1]:
        raise TrialError(f"{path}: {points.shape[1]} points but {len(labels)} labels")
    keep = [i for i, n in enumerate(labels) if n not in skip and n]
    xyz = points[:3, keep, :].transpose(2, 1, 0) * _UNIT_SCALE_TO_MM[units]
    xyz[residuals[0, keep, :].T < 0] = np.nan
    return _trial([labels[i] for i in keep], xyz, rate, first, path)


def _c3d_cut(path: Path) -> str:
    """What the C3D file at ``path`` lacks of what its own header promises, or ``""``. ezc3d reads a file cut
    inside its data as fewer frames, and rewrites its header to match; this reads the header itself: the
    parameter block (word 1), points (2) and analog samples (3) per frame, first and last frame (4, 5), the scale
    factor (words 7-8; negative: 4-byte floats, else 2-byte integers) and the data block (9), in the byte order of
    the processor named in the parameter section (84 Intel, 85 DEC: little endian; 86 MIPS: big endian). A header
    that is not a C3D one is left to ezc3d to refuse. The frame count of the header is a 16-bit word, so a file
    of more frames is checked for the first 65535 of them only."""
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            head = f.read(512)
            if len(head) < 20 or head[1] != 0x50 or head[0] < 2:
                return "" if len(head) >= 20 else f"it is {size} bytes, less than its 512-byte header"
            parameters = head[0] - 1
            f.seek(512 * parameters)
            start = f.read(4)
    except OSError as e:
        raise TrialError(f"{path}: cannot read C3D file: {e.strerror}") from e
    if len(start) < 4:
        return f"it is {size} bytes and ends before its parameter section (at byte {512 * parameters})"
    processor = start[3] - 83
    order, sign_byte = {1: ("<", 15), 2: ("<", 13), 3: (">", 12)}.get(processor, ("<", 15))
    n_points, analog, first, last = struct.unpack_from(order + "4H", head, 2)
    (data_block,) = struct.unpack_from(order + "H", head, 16)
    value_bytes = 4 if head[sign_byte] & 0x80 else 2
    frames = max(0, last - first + 1)
    frame_bytes = (4 * n_points + analog) * value_bytes
    data_start = 512 * max(data_block - 1, 0)
    need = data_start + frames * frame_bytes
    if size >= need or not frame_bytes:
        return ""
    if size <= data_start:
        return (
            f"it is {size} bytes and ends before its frame data (at byte {data_start}): none of the "
            f"{frames} frames of its header is there"
        )
    whole = (size - data_start) // frame_bytes
    return (
        f"it is {size} bytes, its header's {frames} frames ({first}-{last}) of {n_points} points and {analog} "
        f"analog samples need {need}: only {whole} whole frames are there"
    )


def _write_c3d(trial: Trial, path: Path, angles: dict[str, np.ndarray], events: Sequence[tuple[str, float]]) -> None:
    import ezc3d

    c3d = ezc3d.c3d()
    labels = list(trial.labels) + list(angles)
    xyz = np.concatenate(
        [trial.markers, *(np.asarray(a, float).reshape(trial.n_frames, 1, 3) for a in angles.values())], axis=1
    )
    c3d["parameters"]["POINT"]["RATE"]["value"] = [trial.rate_hz]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = labels
    c3d.add_parameter("POINT", "UNITS", ["mm"])
    if angles:
        c3d.add_parameter("POINT", "ANGLES", list(angles))
        c3d.add_parameter("POINT", "ANGLE_UNITS", ["deg"])
    gaps = np.isnan(xyz).any(axis=2).T  # (M, F)
    points = np.ones((4, len(labels), trial.n_frames))
    points[:3] = np.nan_to_num(xyz.transpose(2, 1, 0))
    points[:3, gaps] = 0.0
    c3d["data"]["points"] = points
    residuals = np.zeros((1, len(labels), trial.n_frames))
    residuals[0, gaps] = -1.0
    c3d["data"]["meta_points"]["residuals"] = residuals
    c3d["header"]["points"]["first_frame"] = trial.first_frame - 1
    if events:
        c3d.add_parameter("EVENT", "USED", [len(events)])
        c3d.add_parameter("EVENT", "LABELS", [label for label, _ in events])
        c3d.add_parameter("EVENT", "CONTEXTS", ["General"] * len(events))
        c3d.add_parameter("EVENT", "TIMES", np.array([[0.0] * len(events), [t for _, t in events]]))
    try:
        c3d.write(str(path))
    except (RuntimeError, TypeError, ValueError) as e:
        raise TrialError(f"{path}: cannot write C3D file: {e}") from e


def _trial(labels: list[str], markers: np.ndarray, rate: float, first: int, path: Path) -> Trial:
    try:
        return Trial(tuple(labels), markers, rate, first, str(path))
    except ValueError as e:
        raise TrialError(f"{path}: {e}") from e
