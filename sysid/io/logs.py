"""Unlabelled IMU logs on disk: the text and CSV readers, the sample clock, and the log type
every reader produces (``ImuLog``), which ``sysid.fieldlogs`` calibrates.

The log type
    ``ImuLog``: ``t_s`` (n,) sample times in s on one clock, ``acc`` (n, 3) and ``gyro`` (n, 3)
    (or None) in the units named by ``accel_unit`` (``m/s^2`` or ``counts``) and ``gyro_unit``
    (``rad/s`` or ``counts``): readers convert ``g`` and ``deg/s`` to SI, so only SI or raw
    counts reach the calibration. ``clock`` records what was done to the time stamps
    (``ClockReport``), ``source`` names the files. Another reader (a ROS bag, a vendor format)
    plugs in by returning an ``ImuLog``: build the arrays, convert the units with
    ``to_si_accel`` / ``to_si_gyro``, and pass the raw stamps through ``repair_clock``.

Files
    Plain text or CSV, one sample per line, fields separated by whitespace, commas,
    semicolons or tabs; blank lines and lines starting with ``#`` or ``%`` are skipped; the
    first line may be a header (no numeric field). ``.gz`` files are read directly. Two layouts:
    - two files ``t x y z`` (accelerometer and gyro, the same stamps), ``read_logs``;
    - one file with named columns, ``read_table`` + ``columns_of``: the header's names are
      recognised (``t``/``time``/``timestamp``, ``acc_x``/``ax``/``accel_x``...,
      ``gyr_x``/``gx``/``gyro_x``/``omega_x``..., a sample index ``n_samples``/``index``) or
      given as ``t,ax,ay,az,gx,gy,gz`` (``--columns``; ``t`` may be omitted with a rate).
    As for sessions, a value is the mean over the interval that ends at its time stamp. Every
    defect raises ``SessionError`` with one line ``FILE:LINE: what is wrong``.

Clock (``repair_clock``)
    Stamps printed coarsely on a regular clock (the T265's 0.01 s print of a 200 Hz clock, so
    half the stamps repeat) are rebuilt from the sample index and the fitted rate, when every
    stamp lies within its print resolution of the fitted line. A clock that truly runs
    backwards is an error naming the line; gaps (a step over ``GAP_FACTOR`` nominal
    intervals) are kept and reported, and a motion across a gap is left out of the gyro fit.
    A log with no time column needs the rate (``rate_hz``): t = index / rate.
"""

from __future__ import annotations

import gzip
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from sysid.io.atomic import atomic_open
from sysid.model.chunk import COLUMNS
from sysid.model.errors import SessionError

LOG_COLUMNS = ("t", "x", "y", "z")
ACCEL_UNITS = ("m/s^2", "g", "counts")
GYRO_UNITS = ("rad/s", "deg/s", "counts")
#: A step between stamps over this many nominal sample intervals is a gap.
GAP_FACTOR = 3.0
_SEPARATORS = b",;\t\r\v\f"
_SPACE, _NEWLINE = 32, 10
_MAX_FIELD = 64  # characters; no number is longer
#: Recognised column names (lower case) of one-file logs.
_NAMES = {
    "t": ("t", "time", "time_s", "timestamp", "stamp", "t_s", "sec", "seconds"),
    "index": ("n_samples", "n", "index", "sample", "samples", "idx", "counter"),
    "ax": ("ax", "acc_x", "accel_x", "acc_x_mps2", "accx", "a_x", "accelerometer_x"),
    "ay": ("ay", "acc_y", "accel_y", "acc_y_mps2", "accy", "a_y", "accelerometer_y"),
    "az": ("az", "acc_z", "accel_z", "acc_z_mps2", "accz", "a_z", "accelerometer_z"),
    "gx": ("gx", "gyr_x", "gyro_x", "gyrx", "g_x", "omega_x", "wx", "gyroscope_x"),
    "gy": ("gy", "gyr_y", "gyro_y", "gyry", "g_y", "omega_y", "wy", "gyroscope_y"),
    "gz": ("gz", "gyr_z", "gyro_z", "gyrz", "g_z", "omega_z", "wz", "gyroscope_z"),
}
_ROLES = ("t", "ax", "ay", "az", "gx", "gy", "gz")


# ---------------------------------------------------------------------------------- tables


@dataclass
class Table:
    """The numbers of one text file: ``data`` (n, k), the header's names (or None) and each
    row's 1-based line in the file (for messages)."""

    path: Path
    data: np.ndarray
    names: list[str] | None
    lines: np.ndarray

    def __len__(self) -> int:
        return int(self.data.shape[0])


@dataclass
class LogFile:
    """One ``t x y z`` file: times t_s (n,), values (n, 3) as read, lines (n,)."""

    path: Path
    t_s: np.ndarray
    values: np.ndarray
    lines: np.ndarray

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


def _read_bytes(p: Path) -> bytes:
    try:
        raw = p.read_bytes()
        if p.suffix == ".gz":
            raw = gzip.decompress(raw)
    except FileNotFoundError:
        raise SessionError(f"{p}: log file not found") from None
    except OSError as e:
        raise SessionError(f"{p}: cannot read: {e.strerror or e}") from None
    except EOFError:
        raise SessionError(f"{p}: cannot read: the gzip stream is cut short") from None
    return raw.removeprefix(b"\xef\xbb\xbf")


def read_table(path: str | Path, names: tuple[str, ...] | None = None) -> Table:
    """Read a numeric text table (delimiters, comments and header as in the module
    docstring), vectorised; ``names``: the expected columns (their count is checked and they
    name the columns in messages), else the header's or the first row's field count."""
    p = Path(path)
    buf = np.frombuffer(_read_bytes(p).translate(
        bytes.maketrans(_SEPARATORS, b" " * len(_SEPARATORS))), np.uint8).copy()
    is_nl = buf == _NEWLINE
    is_sep = is_nl | (buf == _SPACE)
    nl = np.flatnonzero(is_nl)
    n_lines = len(nl) + 1
    starts = np.flatnonzero(~is_sep & np.concatenate(([True], is_sep[:-1])))
    tok_line = np.searchsorted(nl, starts)  # 0-based line of every token
    fields = np.bincount(tok_line, minlength=n_lines)
    is_first = np.diff(tok_line, prepend=-1) != 0  # each line's first field
    data = fields > 0
    first_char = buf[starts[is_first]]
    data[tok_line[is_first][(first_char == ord("#")) | (first_char == ord("%"))]] = False
    data_lines = np.flatnonzero(data)
    header = None
    if len(data_lines):
        text = _line_text(buf, nl, data_lines[0])
        if not any(_parses(s) for s in text.split()):
            header = [s.decode(errors="replace").strip().lower() for s in text.split()]
            if tuple(header) == COLUMNS:
                raise SessionError(f"{p}: a sysid turntable session (header {','.join(COLUMNS[:3])}"
                                   ",...): `sysid calibrate` reads it; this command reads a "
                                   "sensor log (t x y z, or named columns)")
            data[data_lines[0]] = False
            data_lines = data_lines[1:]
    if not len(data_lines):
        raise SessionError(f"{p}: empty log: no samples")
    cols = names or (tuple(header) if header else tuple(f"column {k + 1}" for k in
                                                         range(fields[data_lines[0]])))
    k_cols = len(cols)
    bad = fields[data_lines] != k_cols
    if bad.any():
        k = data_lines[bad.argmax()]
        raise SessionError(f"{p}:{k + 1}: found {fields[k]} fields, expected {k_cols} "
                           f"({' '.join(cols)})")
    if len(starts) > 1 and int(np.max(np.diff(starts))) > _MAX_FIELD:
        sep = np.flatnonzero(is_sep)
        width = np.append(sep, len(buf))[np.searchsorted(sep, starts)] - starts
        long = (width > _MAX_FIELD) & data[tok_line]
        if long.any():  # a corrupt file: keep the token array small
            i = int(long.argmax())
            raise SessionError(f"{p}:{tok_line[i] + 1}: not a number: a field of {width[i]} "
                               "characters")
    bounds = np.concatenate(([0], nl + 1, [len(buf)]))
    for k in np.flatnonzero(~data):  # blank the header and comments: the parse sees data only
        buf[bounds[k]:bounds[k + 1] - (k < len(nl))] = _SPACE
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            values = np.fromstring(buf.tobytes(), dtype=np.float64, sep=" ")
        if values.size != len(data_lines) * k_cols:
            raise ValueError
    except (ValueError, DeprecationWarning):
        tokens = np.array(buf.tobytes().split())
        j = _first_bad_token(tokens)
        raise SessionError(f"{p}:{data_lines[j // k_cols] + 1}: column {cols[j % k_cols]!r}: "
                           f"not a number: {tokens[j].decode(errors='replace')!r}") from None
    values = values.reshape(-1, k_cols)
    lines = data_lines + 1
    finite = np.isfinite(values)
    if not finite.all():
        j = int(np.flatnonzero(~finite.ravel())[0])
        raise SessionError(f"{p}:{lines[j // k_cols]}: column {cols[j % k_cols]!r}: value "
                           f"{float(values.ravel()[j])!r} is not finite")
    return Table(p, values, header, lines)


def _line_text(buf: np.ndarray, nl: np.ndarray, line: int) -> bytes:
    """The bytes of 0-based line ``line``; nl: the positions of the line breaks."""
    lo = int(nl[line - 1]) + 1 if line > 0 else 0
    hi = int(nl[line]) if line < len(nl) else len(buf)
    return buf[lo:hi].tobytes()


def _parses(s: bytes) -> bool:
    try:
        np.array([s]).astype(np.float64)
    except ValueError:
        return False
    return True


def _first_bad_token(tokens: np.ndarray, block: int = 1024) -> int:
    """Index of the first token that does not read as a number (vectorised per block)."""
    for lo in range(0, len(tokens), block):
        try:
            tokens[lo:lo + block].astype(np.float64)
        except ValueError:
            return lo + next(i for i, s in enumerate(tokens[lo:lo + block]) if not _parses(s))
    raise AssertionError("no bad token")


def read_log(path: str | Path) -> LogFile:
    """Read a ``t x y z`` file; the time must increase (``repair_clock`` judges how)."""
    tab = read_table(path, LOG_COLUMNS)
    t = tab.data[:, 0].copy()
    back = np.flatnonzero(np.diff(t) < 0)
    if len(back):
        i = int(back[0]) + 1
        raise SessionError(f"{tab.path}:{tab.lines[i]}: time runs backwards: {float(t[i])!r} "
                           f"after {float(t[i - 1])!r} on line {tab.lines[i - 1]}")
    return LogFile(tab.path, t, tab.data[:, 1:].copy(), tab.lines)


def read_logs(accel_path: str | Path, gyro_path: str | Path | None = None
              ) -> tuple[LogFile, LogFile | None]:
    """Read an accelerometer file and, optionally, a gyro file with the same time stamps (to
    1 % of the sample interval)."""
    acc = read_log(accel_path)
    if gyro_path is None:
        return acc, None
    gyr = read_log(gyro_path)
    n = min(len(acc), len(gyr))
    tol = 0.01 * float(np.median(np.diff(acc.t_s))) if len(acc) > 1 else 1e-9
    off = np.flatnonzero(np.abs(acc.t_s[:n] - gyr.t_s[:n]) > tol)
    if len(off):
        i = int(off[0])
        raise SessionError(f"{gyr.path}:{gyr.lines[i]}: time {float(gyr.t_s[i])!r} does not "
                           f"match {acc.path}:{acc.lines[i]} ({float(acc.t_s[i])!r}): the accel "
                           "and gyro time stamps must match")
    if len(acc) != len(gyr):
        raise SessionError(f"{gyr.path}: {len(gyr)} samples, {acc.path} has {len(acc)}: the "
                           "accel and gyro time stamps must match")
    return acc, gyr


def write_log(path: str | Path, t_s: ArrayLike, values: ArrayLike, delimiter: str = " ",
              header: str | None = None) -> None:
    """Write a ``t x y z`` log (or any columns: values (n, k)) atomically, 17 significant
    digits, so a read gives back the same numbers."""
    data = np.column_stack([np.asarray(t_s, float), np.asarray(values, float)])
    with atomic_open(path) as f:
        np.savetxt(f, data, fmt="%.17g", delimiter=delimiter, header=header or "", comments="")


def columns_of(table: Table, columns: str | None = None) -> dict[str, int]:
    """Which column holds what (roles ``t``, ``index``, ``ax``..``gz``): from ``columns``
    (comma-separated roles in file order, ``-`` to skip one) or the header's names."""
    if columns is not None:
        roles = [c.strip().lower() for c in columns.split(",")]
        if len(roles) != table.data.shape[1]:
            raise SessionError(f"{table.path}: --columns names {len(roles)} columns, the file "
                               f"has {table.data.shape[1]}")
        unknown = sorted(set(roles) - set(_ROLES) - {"index", "-"})
        if unknown:
            raise SessionError(f"--columns: unknown name(s) {', '.join(unknown)}: use "
                               f"{','.join(_ROLES)}, index or - (skip)")
        out = {r: k for k, r in enumerate(roles) if r != "-"}
    elif table.names is None:
        raise SessionError(f"{table.path}: no header line to name the columns: give "
                           "--columns (for example t,ax,ay,az,gx,gy,gz)")
    else:
        out = {}
        for k, name in enumerate(table.names):
            role = next((r for r, alias in _NAMES.items() if name in alias), None)
            if role is not None and role not in out:
                out[role] = k
    missing = [r for r in ("ax", "ay", "az") if r not in out]
    if missing:
        have = ", ".join(table.names or []) or "no names"
        raise SessionError(f"{table.path}: no accelerometer column(s) {', '.join(missing)} "
                           f"among the header's ({have}): give --columns")
    return out


# ---------------------------------------------------------------------------------- clock


@dataclass
class ClockReport:
    """What ``repair_clock`` did: ``action`` (``as recorded``, ``rebuilt`` or ``from rate``),
    the rate (Hz), the print resolution seen (s), repeated stamps, gaps (their start times,
    s, and lengths, s) and a sentence for the document."""

    action: str
    rate_hz: float
    resolution_s: float | None = None
    repeated: int = 0
    gaps: list[tuple[float, float]] = field(default_factory=list)
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"action": self.action, "rate_hz": self.rate_hz,
                "resolution_s": self.resolution_s, "repeated_stamps": self.repeated,
                "gaps": [list(g) for g in self.gaps], "note": self.note}


def repair_clock(t_s: ArrayLike | None, n: int, rate_hz: float | None = None,
                 where: str = "log", lines: np.ndarray | None = None
                 ) -> tuple[np.ndarray, ClockReport]:
    """Sample times (n,) s and what was done (module docstring). ``t_s`` the stamps as read
    (non-decreasing) or None (then ``rate_hz`` is needed); ``rate_hz`` given with stamps
    overrides the fitted rate."""
    k = np.arange(n, dtype=float)
    if t_s is None:
        if rate_hz is None:
            raise SessionError(f"{where}: no time column: give the sample rate (--rate-hz)")
        if not rate_hz > 0:
            raise SessionError(f"--rate-hz {rate_hz!r}: must be positive")
        return k / rate_hz, ClockReport("from rate", float(rate_hz),
                                        note=f"no time column: t = index / {rate_hz:g} Hz")
    t = np.asarray(t_s, float)
    dt = np.diff(t)
    back = np.flatnonzero(dt < 0)
    if len(back):
        i = int(back[0]) + 1
        line = f":{lines[i]}" if lines is not None else f" sample {i}"
        raise SessionError(f"{where}{line}: time runs backwards ({float(t[i])!r} after "
                           f"{float(t[i - 1])!r}): not a clock that can be repaired")
    step = float(np.median(dt[dt > 0])) if np.any(dt > 0) else 0.0
    if step <= 0:
        raise SessionError(f"{where}: every time stamp is the same: give --rate-hz")
    repeated = int(np.sum(dt == 0))
    if repeated == 0:
        gaps = np.flatnonzero(dt > GAP_FACTOR * step)
        rate = 1.0 / step if rate_hz is None else float(rate_hz)
        rep = ClockReport("as recorded", rate, gaps=[(float(t[i]), float(dt[i])) for i in gaps])
        if len(gaps):
            rep.note = (f"{len(gaps)} gap(s) over {GAP_FACTOR:g} sample intervals; motions "
                        "across them are left out of the gyro fit")
        return t, rep
    # Repeats: a regular clock printed coarsely? Fit t = t0 + k / rate and check that every
    # stamp is within the print resolution (the smallest step between distinct stamps).
    res = float(np.min(dt[dt > 0]))
    A = np.column_stack([np.ones(n), k])
    (t0, per), *_ = np.linalg.lstsq(A, t - t[0], rcond=None)
    miss = np.abs(t - t[0] - t0 - per * k)
    if per <= 0 or float(np.max(miss)) > res + 0.5 * per:
        i = int(np.argmax(miss))
        line = f":{lines[i]}" if lines is not None else f" sample {i}"
        raise SessionError(f"{where}{line}: {repeated} repeated time stamps and the stamps "
                           f"stray {float(np.max(miss)):.3g} s from a regular clock (more than "
                           f"the {res:.3g} s print resolution): gaps or an irregular clock "
                           "cannot be rebuilt; give --rate-hz if the clock is regular")
    rate = 1.0 / per if rate_hz is None else float(rate_hz)
    out = t[0] + t0 + k / rate
    return out, ClockReport(
        "rebuilt", rate, res, repeated,
        note=f"{repeated} repeated stamps (printed to {res:.3g} s): times rebuilt from the "
             f"sample index at the fitted {rate:.6g} Hz (largest stamp offset "
             f"{float(np.max(miss)):.3g} s)")


# ---------------------------------------------------------------------------------- the log


@dataclass
class ImuLog:
    """An IMU log ready to calibrate (module docstring): t_s (n,) s; acc (n, 3) in
    ``accel_unit`` (m/s^2 or counts); gyro (n, 3) in ``gyro_unit`` (rad/s or counts) or None;
    the clock report; the source files; the units as read (before conversion to SI)."""

    t_s: np.ndarray
    acc: np.ndarray
    gyro: np.ndarray | None
    accel_unit: str = "m/s^2"
    gyro_unit: str = "rad/s"
    clock: ClockReport | None = None
    source: list[str] = field(default_factory=list)
    units_read: tuple[str, str] = ("m/s^2", "rad/s")

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def counts(self) -> bool:
        return self.accel_unit == "counts"


def to_si_accel(x: np.ndarray, unit: str, g_mps2: float) -> tuple[np.ndarray, str]:
    """Accelerometer values in m/s^2 (``g`` multiplied by the local gravity g_mps2), or
    counts left as they are; returns the values and the unit they are now in."""
    if unit not in ACCEL_UNITS:
        raise SessionError(f"--accel-unit {unit!r}: use one of {', '.join(ACCEL_UNITS)}")
    return (x * g_mps2, "m/s^2") if unit == "g" else (x, unit)


def to_si_gyro(x: np.ndarray, unit: str) -> tuple[np.ndarray, str]:
    """Gyro values in rad/s (``deg/s`` converted), or counts left as they are."""
    if unit not in GYRO_UNITS:
        raise SessionError(f"--gyro-unit {unit!r}: use one of {', '.join(GYRO_UNITS)}")
    return (x * (math.pi / 180.0), "rad/s") if unit == "deg/s" else (x, unit)


def load_log(accel: str | Path, gyro: str | Path | None = None, *, columns: str | None = None,
             rate_hz: float | None = None, accel_unit: str = "m/s^2",
             gyro_unit: str = "rad/s", g_mps2: float = 9.80665) -> ImuLog:
    """Read an IMU log: two ``t x y z`` files (``accel``, ``gyro``), or one file with named
    columns (``accel`` alone, when it has more than four columns or ``columns`` is given).
    Units as stated (``g`` uses ``g_mps2``); the clock through ``repair_clock``."""
    if gyro is None and (columns is not None or _width(accel) > 4):
        tab = read_table(accel)
        roles = columns_of(tab, columns)
        d = tab.data
        acc = d[:, [roles["ax"], roles["ay"], roles["az"]]]
        gyr = d[:, [roles[r] for r in ("gx", "gy", "gz")]] if all(
            r in roles for r in ("gx", "gy", "gz")) else None
        stamps = d[:, roles["t"]] if "t" in roles else None
        lines, where, source = tab.lines, str(tab.path), [str(tab.path)]
    else:
        a, g = read_logs(accel, gyro)
        acc, gyr = a.values, None if g is None else g.values
        stamps, lines, where = a.t_s, a.lines, str(a.path)
        source = [str(a.path)] + ([] if g is None else [str(g.path)])
    t, clock = repair_clock(stamps, len(acc), rate_hz, where, lines)
    if gyr is not None and (accel_unit == "counts") != (gyro_unit == "counts"):
        raise SessionError("--accel-unit and --gyro-unit: both raw counts or neither "
                           f"(got {accel_unit} and {gyro_unit})")
    acc, au = to_si_accel(acc, accel_unit, g_mps2)
    gu = gyro_unit
    if gyr is not None:
        gyr, gu = to_si_gyro(gyr, gyro_unit)
    return ImuLog(t, np.ascontiguousarray(acc), None if gyr is None else
                  np.ascontiguousarray(gyr), au, gu, clock, source, (accel_unit, gyro_unit))


def _width(path: str | Path) -> int:
    """Fields on the first data line of a file (to tell one-file from t x y z logs)."""
    text = _read_bytes(Path(path))[:4096].translate(
        bytes.maketrans(_SEPARATORS, b" " * len(_SEPARATORS)))
    for line in text.split(b"\n"):
        if line.strip() and line.lstrip()[:1] not in (b"#", b"%"):
            return len(line.split())
    return 0


__all__ = ["ACCEL_UNITS", "GAP_FACTOR", "GYRO_UNITS", "LOG_COLUMNS", "ClockReport", "ImuLog",
           "LogFile", "Table", "columns_of", "load_log", "read_log", "read_logs", "read_table",
           "repair_clock", "to_si_accel", "to_si_gyro", "write_log"]
