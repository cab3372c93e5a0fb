"""Session files, the exchange format between a rig (or the simulator) and the estimators.

A session ``NAME`` is ``NAME.csv`` (one row per IMU sample, columns ``stream.COLUMNS``), the
sidecar ``NAME.json`` (``SessionMeta``, format ``sysid-session/1``) and, for simulated runs,
``NAME.truth.json``. Reading streams the CSV through ``pyarrow.csv`` in blocks, so memory is
bounded by the chunk size; writing is vectorised and atomic (see ``sysid.atomic``).

Every defect of the input raises ``SessionError`` with a one-line message that names the file
and the line (1-based, the header is line 1) or the key, and what is wrong.
"""

from __future__ import annotations

import csv
import gzip
import json
import math
import os
import sys
import zlib
from collections.abc import Callable, Iterable, Iterator
from contextlib import AbstractContextManager
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv

from sysid.io.atomic import atomic_open, atomic_write_text
from sysid.model.chunk import (
    ACCEL_NOISE_KEY,
    COLUMNS,
    GYRO_NOISE_KEY,
    MODE_CODES,
    MODE_NAMES,
    SESSION_FORMAT,
    TURNTABLE_ANGLE_SIGMA_KEY,
    Chunk,
    SessionMeta,
    concat_chunks,
)
from sysid.model.errors import ConfigError, SessionError
from sysid.model.frames import Array
from sysid.model.sensors import PulseScale

PathLike = str | os.PathLike[str]

#: Columns holding floats (all but ``segment`` and ``mode``).
_FLOAT_COLUMNS = tuple(c for c in COLUMNS if c not in ("segment", "mode"))
# segment is parsed as float64 and checked to be integral, so that "3.0" from a tool that
# writes every number as a float is accepted and "3.5" is reported by name and line.
_COLUMN_TYPES = {c: pa.string() if c == "mode" else pa.float64() for c in COLUMNS}


# pyarrow imports pandas, when it is installed (about 0.5 s), on the first pa.array, pa.scalar
# or Array.to_numpy: the reading path builds its arrays from buffers instead.
def _string_array(values: tuple[str, ...]) -> pa.Array:
    """A pyarrow string array of ``values``."""
    offsets = np.cumsum([0, *(len(v.encode()) for v in values)], dtype=np.int32)
    return pa.Array.from_buffers(pa.string(), len(values), [None, pa.py_buffer(offsets),
                                                            pa.py_buffer("".join(values).encode())])


def _to_numpy(col: pa.Array, null: float) -> np.ndarray:
    """A writable numpy copy of a fixed-width numeric pyarrow array, ``null`` where it is null."""
    dtype = np.dtype(col.type.to_pandas_dtype())
    out = np.frombuffer(col.buffers()[1], dtype=dtype, count=len(col) + col.offset)[col.offset:]
    out = out.astype(np.float64 if np.isnan(null) else dtype, copy=True)
    if col.null_count:
        valid = np.unpackbits(np.frombuffer(col.buffers()[0], np.uint8), bitorder="little")
        out[valid[col.offset:col.offset + len(col)] == 0] = null
    return out


_MODE_VALUE_SET = _string_array(MODE_NAMES)
_MAX_EXACT_INT = 2.0**53
_HEADER = (",".join(COLUMNS) + "\n").encode()
# Mode names need no quoting; the header is written by hand because Arrow always quotes it.
_WRITE_OPTIONS = pacsv.WriteOptions(include_header=False, quoting_style="none")
_SCHEMA = pa.schema([(c, _COLUMN_TYPES[c]) for c in COLUMNS]).set(
    COLUMNS.index("segment"), pa.field("segment", pa.int64()))

# The reader parses the file in blocks of whole lines of about this many bytes (1 MiB: ~10k
# rows, large enough that Arrow's per-call cost is negligible). Only one block is in memory at
# a time: Arrow's own streaming reader reads up to 32 blocks ahead.
_BLOCK_BYTES = 1 << 20
_MAX_LINE_BYTES = 1 << 20
# Blank lines are errors, not skipped: then data row k is exactly file line k + 2, which turns
# an array index into the line number of a message.
_PARSE_OPTIONS = pacsv.ParseOptions(ignore_empty_lines=False)
# mode is read dictionary-encoded: its few names map to codes in numpy, without
# pyarrow.compute (45 ms to import)
_CONVERT_OPTIONS = pacsv.ConvertOptions(
    column_types={**_COLUMN_TYPES, "mode": pa.dictionary(pa.int32(), pa.string())},
    include_columns=list(COLUMNS), null_values=[],
    strings_can_be_null=False, quoted_strings_can_be_null=False)

_REQUIRED_KEYS = ("latitude_deg", "gravity_mps2", "sample_rate_hz", "accel_scale_pps_per_g",
                  "gyro_scale_pulses_per_arcsec")
_KNOWN_KEYS = ("format", *_REQUIRED_KEYS, "plan", "description")
# Optional keys the estimators read as finite numbers >= 0 (they stay in ``extra``).
_OPTIONAL_NUMBERS = (ACCEL_NOISE_KEY, GYRO_NOISE_KEY, TURNTABLE_ANGLE_SIGMA_KEY)


# ---------------------------------------------------------------------------------- paths


def session_base(csv_path: PathLike) -> Path:
    """``NAME.csv`` or ``NAME.csv.gz`` -> ``NAME``, the stem its companion files share."""
    p = Path(csv_path)
    name = p.name.removesuffix(".gz")
    return p.with_name(name.removesuffix(".csv") if name.endswith(".csv") else Path(name).stem)


def sidecar_path(csv_path: PathLike) -> Path:
    """``NAME.csv`` (or ``NAME.csv.gz``) -> ``NAME.json``, the session's metadata."""
    return _companion(csv_path, ".json")


def truth_path(csv_path: PathLike) -> Path:
    """``NAME.csv`` (or ``NAME.csv.gz``) -> ``NAME.truth.json``, the simulator's truth."""
    return _companion(csv_path, ".truth.json")


def _companion(csv_path: PathLike, suffix: str) -> Path:
    base = session_base(csv_path)
    return base.with_name(base.name + suffix)


def check_session_path(csv_path: PathLike) -> Path:
    """The session file ``csv_path``, or ``SessionError`` when it is missing or a folder."""
    p = Path(csv_path)
    if p.is_dir():
        raise SessionError(f"{p}: is a folder, not a session file (give NAME.csv, with "
                           "NAME.json beside it)")
    if not p.exists():
        raise SessionError(f"{p}: session file not found")
    return p


def _open_data(path: Path) -> IO[bytes]:
    """The session's bytes: gunzipped when the file is gzip (by its magic bytes, whatever
    its name), so ``NAME.csv.gz`` reads directly."""
    f = open(path, "rb")  # noqa: SIM115 (returned to a with-block)
    if f.peek(2)[:2] == b"\x1f\x8b":
        return gzip.GzipFile(fileobj=f, mode="rb")  # type: ignore[return-value]
    return f


# ---------------------------------------------------------------------------------- sidecar


def read_meta(csv_path: PathLike) -> SessionMeta:
    """Read and validate the sidecar of the session ``csv_path`` (``NAME.csv``); the session
    file itself must exist."""
    return read_sidecar(sidecar_path(check_session_path(csv_path)), Path(csv_path).name)


def read_sidecar(side: PathLike, beside: str | None = None) -> SessionMeta:
    """Read and validate the sidecar file ``side`` itself (a live session's, which has no file
    beside it; ``beside`` names the session file for the message when it is missing)."""
    side = Path(side)
    try:
        raw = side.read_bytes()
    except FileNotFoundError:
        raise SessionError(f"{side}: sidecar not found"
                           + (f" (needed beside {beside})" if beside else "")) from None
    except OSError as e:
        raise SessionError(f"{side}: cannot read the sidecar: {e.strerror}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise SessionError(f"{side}: not valid UTF-8 (byte 0x{raw[e.start]:02x} at offset "
                           f"{e.start})") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise SessionError(f"{side}: not valid JSON: {e.msg} at line {e.lineno} column "
                           f"{e.colno}") from None
    except RecursionError:
        raise SessionError(f"{side}: not valid JSON: nested too deeply") from None
    return meta_from_dict(d, source=str(side))


def meta_from_dict(d: Any, source: str = "<dict>") -> SessionMeta:
    """Validate a parsed sidecar document and build the ``SessionMeta``.

    ``source`` names the document in error messages. Keys other than the known ones go to
    ``SessionMeta.extra`` unchanged. Ranges: latitude [-90, 90] deg, gravity [9, 10.5] m/s^2
    (a value in other units fails), sample rate (0, 1e5] Hz, pulse scales > 0.
    """
    if not isinstance(d, dict):
        raise SessionError(f"{source}: the sidecar must be a JSON object, found {_describe(d)}")
    if "format" not in d:
        raise SessionError(f"{source}: missing key 'format' (expected \"{SESSION_FORMAT}\")")
    if d["format"] != SESSION_FORMAT:
        raise SessionError(f"{source}: unsupported format {_describe(d['format'])}, expected "
                           f"string \"{SESSION_FORMAT}\"")
    missing = [k for k in _REQUIRED_KEYS if k not in d]
    if missing:
        raise SessionError(f"{source}: missing key(s) {', '.join(map(repr, missing))}")
    latitude = _number(d, "latitude_deg", source, -90.0, 90.0, "[-90, 90] deg")
    gravity = _number(d, "gravity_mps2", source, 9.0, 10.5, "[9, 10.5] m/s^2")
    rate = _number(d, "sample_rate_hz", source, 0.0, 1e5, "(0, 100000] Hz", low_open=True)
    accel = _positive_vec3(d, "accel_scale_pps_per_g", source, "pulses/s per g")
    gyro = _positive_vec3(d, "gyro_scale_pulses_per_arcsec", source, "pulses per arcsec")
    for key in _OPTIONAL_NUMBERS:
        if key in d:
            _number(d, key, source, 0.0, sys.float_info.max, "[0, inf)")
    description = d.get("description", "")
    if not isinstance(description, str):
        raise SessionError(f"{source}: malformed key 'description': must be a string, found "
                           f"{_describe(description)}")
    return SessionMeta(
        latitude_deg=latitude, gravity_mps2=gravity, sample_rate_hz=rate,
        scale=PulseScale(accel, gyro), plan=d.get("plan"), description=description,
        extra={k: v for k, v in d.items() if k not in _KNOWN_KEYS},
    )


def meta_to_dict(meta: SessionMeta) -> dict[str, Any]:
    """The sidecar document of ``meta`` (JSON-ready; extra keys follow the known ones)."""
    clash = [k for k in meta.extra if k in _KNOWN_KEYS]
    if clash:
        raise SessionError(f"SessionMeta.extra: key(s) {', '.join(map(repr, clash))} clash "
                           "with sidecar fields")
    d: dict[str, Any] = {
        "format": SESSION_FORMAT,
        "latitude_deg": float(meta.latitude_deg),
        "gravity_mps2": float(meta.gravity_mps2),
        "sample_rate_hz": float(meta.sample_rate_hz),
        "accel_scale_pps_per_g": [float(v) for v in meta.scale.accel_pps_per_g],
        "gyro_scale_pulses_per_arcsec": [float(v) for v in meta.scale.gyro_pulses_per_arcsec],
    }
    if meta.plan is not None:
        d["plan"] = meta.plan
    if meta.description:
        d["description"] = meta.description
    d.update(meta.extra)
    return d


def _describe(v: Any) -> str:
    """A short one-line rendering of a JSON value with its JSON type, for messages."""
    kind = {bool: "boolean", int: "number", float: "number", str: "string", list: "array",
            dict: "object", type(None): "null"}.get(type(v), type(v).__name__)
    text = json.dumps(v, default=repr)
    return f"{kind} {text if len(text) <= 60 else text[:57] + '...'}"


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _to_float(v: int | float) -> float:
    try:
        return float(v)
    except OverflowError:  # a JSON integer beyond float range: out of every range
        return math.inf if v > 0 else -math.inf  # copysign would convert v too


def _number(d: dict[str, Any], key: str, source: str, low: float, high: float,
            allowed: str, low_open: bool = False) -> float:
    v = d[key]
    if not _is_number(v):
        raise SessionError(f"{source}: malformed key {key!r}: must be a number, found "
                           f"{_describe(v)}")
    x = _to_float(v)
    if not (low < x <= high if low_open else low <= x <= high):  # also rejects NaN
        raise SessionError(f"{source}: key {key!r}: unit out of range: {x!r} not in {allowed}")
    return x


def _positive_vec3(d: dict[str, Any], key: str, source: str, unit: str) -> Array:
    """The 3 positive numbers of ``d[key]``, shape (3,)."""
    v = d[key]
    if not (isinstance(v, list) and len(v) == 3 and all(map(_is_number, v))):
        raise SessionError(f"{source}: malformed key {key!r}: must be an array of 3 numbers, "
                           f"found {_describe(v)}")
    x = [_to_float(e) for e in v]
    if not all(0.0 < e < math.inf for e in x):
        raise SessionError(f"{source}: key {key!r}: unit out of range: {x!r} not in "
                           f"(0, inf) {unit}")
    return np.array(x)


# ---------------------------------------------------------------------------------- reading


def iter_session(csv_path: PathLike, chunk_rows: int = 65536) -> Iterator[Chunk]:
    """Stream the samples of ``csv_path`` as ``Chunk``s of ``chunk_rows`` rows (the last may be
    shorter); memory stays proportional to ``chunk_rows`` (or to a 1 MiB parse block, whichever
    is larger), not to the file.

    The header is checked at once (missing file, columns); a defect further on raises
    ``SessionError`` when the stream reaches it, after the good chunks before it.
    """
    if chunk_rows < 1:
        raise ConfigError(f"chunk_rows must be >= 1, got {chunk_rows}")
    path = Path(csv_path)
    names = _read_header(path)
    return _recut(_read_blocks(path, names), chunk_rows)


def read_session(csv_path: PathLike) -> tuple[SessionMeta, Chunk]:
    """The sidecar and all samples of the session ``csv_path``, as one ``Chunk`` (units and
    shapes in ``stream.Chunk``; zero samples for a header-only file that ends its line)."""
    path = Path(csv_path)
    names = _read_header(path)
    meta = read_meta(path)
    chunks = list(_read_blocks(path, names))
    return meta, _concat(chunks)


def _concat(chunks: list[Chunk]) -> Chunk:
    if not chunks:  # a header-only session is valid: zero samples
        f = np.empty(0)
        return Chunk(t_s=f, segment=np.empty(0, np.int64), mode=np.empty(0, np.int8),
                     outer_deg=f, middle_deg=f, inner_deg=f, outer_rate_dps=f,
                     acc=np.empty((0, 3)), gyro=np.empty((0, 3)))
    return chunks[0] if len(chunks) == 1 else concat_chunks(chunks)


def _read_header(path: Path) -> list[str]:
    """Column names of line 1, validated: every column of COLUMNS present, none twice."""
    check_session_path(path)
    try:
        with _open_data(path) as f:
            line = f.readline(_MAX_LINE_BYTES + 1)
    except (OSError, EOFError, zlib.error) as e:
        raise _read_error(path, e) from None
    return header_names(path, line)


def header_names(path: PathLike, line: bytes) -> list[str]:
    """Column names of the header ``line`` (raw bytes with its line break) of the session
    ``path`` (a file name, or a label such as ``<stdin>`` for messages), validated: every
    column of COLUMNS present, none twice."""
    path = Path(path)
    if len(line) > _MAX_LINE_BYTES:
        raise SessionError(f"{path}:1: line longer than {_MAX_LINE_BYTES} bytes")
    text = _decode(path, 1, line.rstrip(b"\r\n")).removeprefix("\ufeff")
    if not text.strip():
        raise SessionError(f"{path}: empty file: no header line")
    try:
        names = [n.strip() for n in next(csv.reader([text]))]
    except csv.Error as e:
        raise SessionError(f"{path}:1: malformed header: {e}") from None
    if not line.endswith((b"\n", b"\r")):  # the writer ends every line, the header too
        raise SessionError(f"{path}:1: no line break at the end of the file (truncated?)")
    missing = [c for c in COLUMNS if c not in names]
    if missing:
        raise SessionError(f"{path}:1: missing column(s) {', '.join(missing)}")
    twice = sorted({c for c in COLUMNS if names.count(c) > 1})
    if twice:
        raise SessionError(f"{path}:1: duplicate column(s) {', '.join(twice)}")
    return names


def _decode(path: Path, line: int, raw: bytes) -> str:
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise SessionError(f"{path}:{line}: not valid UTF-8 (byte 0x{raw[e.start]:02x} at "
                           f"column {e.start + 1})") from None


def _read_blocks(path: Path, names: list[str]) -> Iterator[Chunk]:
    """Parse the data lines block by block into validated Chunks (one per Arrow batch)."""
    rows = 0
    prev_t = -math.inf
    try:
        with _open_data(path) as f:
            f.readline()  # the header, checked by _read_header
            tail = b""
            while True:
                data = f.read(_BLOCK_BYTES)
                buf = tail + data
                if not data and buf:  # the writer ends every line: a cut-short file
                    raise SessionError(f"{path}:{rows + 2}: no line break at the end of the "
                                       "file (truncated?)")
                cut = buf.rfind(b"\n") + 1 if data else len(buf)
                block, tail = buf[:cut], buf[cut:]
                if not block:  # end of file, or no line break yet: read on, within limits
                    if not data:
                        return
                    if len(tail) > _MAX_LINE_BYTES:
                        raise SessionError(f"{path}:{rows + 2}: line longer than "
                                           f"{_MAX_LINE_BYTES} bytes")
                    continue
                for chunk in parse_lines(path, block, names, rows + 2, prev_t):
                    rows += len(chunk)
                    prev_t = float(chunk.t_s[-1])
                    yield chunk
    except (OSError, EOFError, zlib.error) as e:
        raise _read_error(path, e) from None


def _read_error(path: Path, e: OSError | EOFError | zlib.error) -> SessionError:
    """A read failure as a one-line ``SessionError`` (a damaged gzip file says so)."""
    if isinstance(e, gzip.BadGzipFile | EOFError | zlib.error):
        return SessionError(f"{path}: damaged gzip file: {e}")
    return SessionError(f"{path}: cannot read: {getattr(e, 'strerror', None) or e}")


def parse_lines(path: PathLike, block: bytes, names: list[str], first_line: int,
                prev_t: float) -> Iterator[Chunk]:
    """Validated Chunks of ``block``, whole data lines (each ending in a line break) of the
    session ``path`` whose header held ``names``; the first line of the block is file line
    ``first_line`` and its time must follow ``prev_t``. Raises ``SessionError`` naming the
    first bad line. Live sources (``stream.source``) parse what arrives with it."""
    path = Path(path)
    # Unknown columns get unique placeholder names, so that duplicates among them are harmless.
    arrow_names = [n if n in COLUMNS else f"\0extra{i}" for i, n in enumerate(names)]
    table = _parse_block(path, block, arrow_names, names, first_line, prev_t)
    for batch in table.to_batches():
        if batch.num_rows:
            chunk = _batch_to_chunk(path, batch, first_line, prev_t)
            first_line += len(chunk)
            prev_t = float(chunk.t_s[-1])
            yield chunk


def _parse_block(path: Path, block: bytes, arrow_names: list[str], names: list[str],
                 first_line: int, prev_t: float) -> pa.Table:
    """Arrow's parse of whole lines ``block``, the first of which is file line ``first_line``."""
    read_options = pacsv.ReadOptions(column_names=arrow_names, block_size=len(block) + 1,
                                     use_threads=False)
    try:
        return pacsv.read_csv(pa.py_buffer(block), read_options=read_options,
                              parse_options=_PARSE_OPTIONS, convert_options=_CONVERT_OPTIONS)
    except pa.ArrowException as e:
        # Arrow's message names the column but not the line: check the block's lines in Python
        # to find and describe the first bad one.
        index = {c: names.index(c) for c in COLUMNS}
        for k, raw in enumerate(block.splitlines()):
            prev_t = _check_line(path, first_line + k, raw, len(names), index, prev_t)
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise SessionError(f"{path}:{first_line}: cannot parse the block starting at this "
                           f"line: {first}") from None


def _batch_to_chunk(path: Path, batch: pa.RecordBatch, first_line: int,
                    prev_t: float) -> Chunk:
    """Validate one parsed block (columns in COLUMNS order) and convert it to a Chunk."""
    cols = {name: batch.column(i) for i, name in enumerate(COLUMNS)}
    mode = cols["mode"]  # a DictionaryArray: indices into the block's distinct names
    known = np.array([MODE_NAMES.index(m) if m in MODE_NAMES else -1
                      for m in mode.dictionary.to_pylist()], np.int64)
    codes = known[_to_numpy(mode.indices, -1)]
    arrays = {c: _to_numpy(cols[c], math.nan) for c in (*_FLOAT_COLUMNS, "segment")}
    arrays["mode"] = codes
    problem = _first_problem(arrays, prev_t, lambda i: repr(cols["mode"][i].as_py()))
    if problem is not None:
        row, msg = problem
        raise SessionError(f"{path}:{first_line + row}: {msg}")
    return Chunk(
        t_s=arrays["t_s"], segment=arrays["segment"].astype(np.int64),
        mode=codes.astype(np.int8), outer_deg=arrays["outer_deg"],
        middle_deg=arrays["middle_deg"], inner_deg=arrays["inner_deg"],
        outer_rate_dps=arrays["outer_rate_dps"],
        acc=np.column_stack([arrays[f"acc_{a}"] for a in "xyz"]),
        gyro=np.column_stack([arrays[f"gyro_{a}"] for a in "xyz"]),
    )


def _first_problem(arrays: dict[str, np.ndarray], prev_t: float,
                   mode_text: Callable[[int], str]) -> tuple[int, str] | None:
    """The first bad row of a block and what is wrong with it, or None.

    arrays: 1-D arrays keyed by column name; ``mode`` holds codes, -1 for an unknown name.
    Checks run in column order and the time check last, as ``_check_line`` does, so both paths
    report the same defect for the same line.
    """
    problems: list[tuple[int, str]] = []

    def flag(bad: np.ndarray, message: Callable[[int], str]) -> None:
        if bad.any():
            i = int(bad.argmax())
            problems.append((i, message(i)))

    for name in COLUMNS:
        a = arrays[name]
        if name == "mode":
            flag((a < 0) | (a >= len(MODE_NAMES)),
                 lambda i: f"unknown mode {mode_text(i)} (expected {', '.join(MODE_NAMES)})")
            continue

        def not_finite(i: int, a: np.ndarray = a, n: str = name) -> str:
            return f"column {n!r}: value {a[i].item()!r} is not finite"

        def not_integer(i: int, a: np.ndarray = a) -> str:
            return f"column 'segment': not an integer: {a[i].item()!r}"

        flag(~np.isfinite(a), not_finite)
        if name == "segment" and a.dtype.kind == "f":
            flag(np.isfinite(a) & ((a != np.trunc(a)) | (np.abs(a) > _MAX_EXACT_INT)),
                 not_integer)
    t = arrays["t_s"]
    if len(t):
        before = np.concatenate(([prev_t], t[:-1]))
        flag(~(t > before) & np.isfinite(t) & np.isfinite(before),
             lambda i: f"t_s not strictly increasing: {t[i].item()!r} after {before[i].item()!r} "
                       "on the line before")
    return min(problems, key=lambda p: p[0]) if problems else None


def _check_line(path: Path, line_no: int, raw: bytes, n_fields: int, index: dict[str, int],
                prev_t: float) -> float:
    """Validate one data line (without its line break) as Arrow would parse it; returns its
    time."""
    where = f"{path}:{line_no}"
    text = _decode(path, line_no, raw)
    try:
        fields = next(csv.reader([text])) if text else []
    except csv.Error as e:
        raise SessionError(f"{where}: malformed CSV: {e}") from None
    if not fields:
        raise SessionError(f"{where}: blank line (expected {n_fields} fields)")
    if len(fields) != n_fields:
        hint = " (truncated line?)" if len(fields) < n_fields else ""
        raise SessionError(f"{where}: found {len(fields)} fields, expected {n_fields}{hint}")
    values: dict[str, float] = {}
    for name in COLUMNS:
        s = fields[index[name]]
        if name == "mode":
            if s not in MODE_CODES:
                raise SessionError(f"{where}: unknown mode {s!r} "
                                   f"(expected {', '.join(MODE_NAMES)})")
            continue
        x = _parse_number(s)
        if x is None:
            kind = "an integer" if name == "segment" else "a number"
            raise SessionError(f"{where}: column {name!r}: not {kind}: {s!r}")
        if not math.isfinite(x):
            raise SessionError(f"{where}: column {name!r}: value {x!r} is not finite")
        if name == "segment" and (not x.is_integer() or abs(x) > _MAX_EXACT_INT):
            raise SessionError(f"{where}: column 'segment': not an integer: {x!r}")
        values[name] = x
    t = values["t_s"]
    if not t > prev_t:
        raise SessionError(f"{where}: t_s not strictly increasing: {t!r} after {prev_t!r} "
                           "on the line before")
    return t


def _parse_number(s: str) -> float | None:
    """Parse a float with Arrow's grammar: Python's less the digit separators and non-ASCII
    digits that Python accepts and Arrow does not."""
    if not s.isascii() or "_" in s:
        return None
    try:
        return float(s)
    except ValueError:
        return None


def _recut(chunks: Iterable[Chunk], size: int) -> Iterator[Chunk]:
    """Re-cut a stream into chunks of ``size`` rows; unlike ``stream.rechunk`` this slices each
    block once (views), so small sizes cost O(n), not O(n * block)."""
    buf: list[Chunk] = []
    n = 0
    for c in chunks:
        start = 0
        if buf:
            need = size - n
            if len(c) < need:
                buf.append(c)
                n += len(c)
                continue
            yield concat_chunks([*buf, c[:need]])
            buf, n, start = [], 0, need
        while len(c) - start >= size:
            yield c[start:start + size]
            start += size
        if start < len(c):
            buf, n = [c[start:]], len(c) - start
    if buf:
        yield concat_chunks(buf)


# ---------------------------------------------------------------------------------- writing


class SessionWriter:
    """Write a session incrementally: ``NAME.csv``, ``NAME.json`` and, given ``truth``,
    ``NAME.truth.json``.

    Use as a context manager and ``write`` chunks in time order. Nothing appears on disk until
    the block exits cleanly; then the truth and the sidecar are written and the CSV, assembled
    in a temporary file, is renamed into place last, so a session CSV is only ever seen
    complete and with its sidecar. On an exception every temporary file is removed and any
    previous session at the path is left as it was. Without ``truth``, a stale
    ``NAME.truth.json`` of a previous session at the same path is removed, since it would not
    describe the new data.
    """

    def __init__(self, csv_path: PathLike, meta: SessionMeta,
                 truth: dict[str, Any] | None = None) -> None:
        self.path = Path(csv_path)
        side = sidecar_path(self.path)
        # Validate and serialise before any data is written: a bad meta fails at once.
        doc = meta_to_dict(meta)
        meta_from_dict(doc, source=str(side))
        self._sidecar_text = _to_json(doc, side)
        self._truth_text = None if truth is None else _to_json(truth, truth_path(self.path))
        self._rows = 0
        self._prev_t = -math.inf
        self._file_cm: AbstractContextManager[IO[bytes]] | None = None
        self._writer: pacsv.CSVWriter | None = None

    def __enter__(self) -> SessionWriter:
        file_cm = atomic_open(self.path, "wb")
        f = file_cm.__enter__()
        try:
            f.write(_HEADER)
            self._writer = pacsv.CSVWriter(f, _SCHEMA, write_options=_WRITE_OPTIONS)
        except BaseException as e:
            file_cm.__exit__(type(e), e, e.__traceback__)
            raise
        self._file_cm = file_cm
        return self

    def write(self, chunk: Chunk) -> None:
        """Append ``chunk``; its times must continue strictly after the previous chunk's.

        Raises ``SessionError`` (naming the sample and the line it would occupy) for values the
        reader would reject: non-finite, unknown mode code, non-integer segment, time not
        strictly increasing, or arrays of inconsistent shapes.
        """
        if self._writer is None:
            raise RuntimeError("SessionWriter.write outside its 'with' block")
        columns = _chunk_columns(self.path, chunk, self._rows)
        problem = _first_problem(columns, self._prev_t, lambda i: repr(int(columns["mode"][i])))
        if problem is not None:
            row, msg = problem
            k = self._rows + row
            raise SessionError(f"{self.path}: cannot write sample {k} (line {k + 2}): {msg}")
        if not len(chunk):
            return
        self._writer.write_batch(_record_batch(columns))
        self._rows += len(chunk)
        self._prev_t = float(chunk.t_s[-1])

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        file_cm, self._file_cm = self._file_cm, None
        writer, self._writer = self._writer, None
        if file_cm is None or writer is None:
            raise RuntimeError("SessionWriter.__exit__ without __enter__")
        try:
            writer.close()  # flushes the CSV's buffered tail into the temporary file
            if exc_type is None:
                tp = truth_path(self.path)
                if self._truth_text is not None:
                    atomic_write_text(tp, self._truth_text)
                else:
                    tp.unlink(missing_ok=True)
                atomic_write_text(sidecar_path(self.path), self._sidecar_text)
        except BaseException as e:
            file_cm.__exit__(type(e), e, e.__traceback__)
            raise
        file_cm.__exit__(exc_type, exc, tb)


def write_session(csv_path: PathLike, meta: SessionMeta, chunks: Iterable[Chunk],
                  truth: dict[str, Any] | None = None) -> None:
    """Write a whole session atomically from a stream of chunks (see ``SessionWriter``)."""
    with SessionWriter(csv_path, meta, truth) as writer:
        for chunk in chunks:
            writer.write(chunk)


def csv_lines(chunk: Chunk, header: bool = False) -> bytes:
    """The session CSV lines of ``chunk`` exactly as ``SessionWriter`` writes them (with the
    header line first when ``header``), for live writers (``sysid simulate --realtime``)."""
    sink = pa.BufferOutputStream()
    if len(chunk):
        columns = _chunk_columns(Path("<chunk>"), chunk, 0)
        pacsv.write_csv(_record_batch(columns), sink, write_options=_WRITE_OPTIONS)
    return (_HEADER if header else b"") + sink.getvalue().to_pybytes()


def _record_batch(columns: dict[str, np.ndarray]) -> pa.RecordBatch:
    """The Arrow batch of checked columns, in file order with mode names."""
    import pyarrow.compute as pc  # the writing path only

    columns = {**columns, "segment": columns["segment"].astype(np.int64),
               "mode": pc.take(_MODE_VALUE_SET, pa.array(columns["mode"]))}
    return pa.record_batch([columns[c] for c in COLUMNS], schema=_SCHEMA)


def _chunk_columns(path: Path, chunk: Chunk, first: int) -> dict[str, np.ndarray]:
    """The chunk's arrays by CSV column, checked for shape and kind."""
    n = len(chunk)
    where = f"{path}: cannot write the chunk at sample {first}"
    for name in Chunk.__dataclass_fields__:
        a = np.asarray(getattr(chunk, name))
        shape = (n, 3) if name in ("acc", "gyro") else (n,)
        if a.shape != shape:
            raise SessionError(f"{where}: {name} has shape {a.shape}, expected {shape}")
        kinds = "iu" if name == "mode" else "iuf"  # segment may be integral floats
        if a.dtype.kind not in kinds:
            expected = "integer codes" if name == "mode" else "numbers"
            raise SessionError(f"{where}: {name} has dtype {a.dtype}, expected {expected}")
    columns = {k: np.asarray(v) for k, v in chunk.to_columns().items()}
    for c in _FLOAT_COLUMNS:
        columns[c] = columns[c].astype(np.float64, copy=False)
    return columns


def _to_json(doc: Any, path: Path) -> str:
    """JSON text of ``doc``; numpy arrays and scalars become lists and numbers."""
    def default(o: Any) -> Any:
        if isinstance(o, np.ndarray | np.generic):
            return o.tolist()
        raise TypeError(f"{type(o).__name__} is not JSON-serialisable")

    try:
        return json.dumps(doc, indent=2, ensure_ascii=False, default=default) + "\n"
    except (TypeError, ValueError) as e:
        raise SessionError(f"{path}: cannot write as JSON: {e}") from None
