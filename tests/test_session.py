"""Session files: round trip, streaming, every bad-input message, atomicity, bounded memory."""

from __future__ import annotations

import json
import os
import re
import tracemalloc
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from sysid.io.atomic import atomic_open, atomic_write_text
from sysid.io.session import (
    SessionWriter,
    iter_session,
    meta_from_dict,
    meta_to_dict,
    read_meta,
    read_session,
    sidecar_path,
    truth_path,
    write_session,
)
from sysid.model.chunk import COLUMNS, Chunk, SessionMeta, concat_chunks
from sysid.model.errors import SessionError
from sysid.model.sensors import PulseScale

FIELDS = tuple(Chunk.__dataclass_fields__)
RATE_HZ = 100.0


def make_chunk(n: int, seed: int = 0, t0: float = 0.0) -> Chunk:
    """n samples at 100 Hz after t0 s: random angles and rates (full-precision floats) and
    integer-valued pulse counts, as a rig produces."""
    rng = np.random.default_rng(seed)
    segment = np.repeat(np.arange(n // 20 + 1), 20)[:n].astype(np.int64)
    mode = rng.integers(0, 3, n).astype(np.int8)
    segment[mode == 2] = -1
    return Chunk(
        t_s=t0 + np.arange(1, n + 1) / RATE_HZ,
        segment=segment,
        mode=mode,
        outer_deg=rng.uniform(-180.0, 180.0, n),
        middle_deg=np.round(rng.uniform(-180.0, 180.0, n)),
        inner_deg=rng.standard_normal(n) * 10.0 ** rng.integers(-300, 300, n),
        outer_rate_dps=rng.standard_normal(n),
        acc=np.round(rng.normal(0.0, 1e4, (n, 3))),
        gyro=np.round(rng.normal(0.0, 1e3, (n, 3))),
    )


def make_meta() -> SessionMeta:
    return SessionMeta(
        latitude_deg=39.9042, gravity_mps2=9.80147, sample_rate_hz=RATE_HZ,
        scale=PulseScale([10800.5, 10400.0, 10600.25], [1.1866, 1.1867, 1.1865]),
        plan={"name": "dong18", "steps": [[0, 90, 0], [90, 0, 180]]},
        description="unit-test session",
        extra={"rig": "T3-01", "temperature_c": 24.5, "notes": [1, None, "x"]},
    )


def assert_chunks_identical(a: Chunk, b: Chunk) -> None:
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        # Bit-exact comparison: distinguishes -0.0 from 0.0 and compares NaN payloads.
        assert x.tobytes() == y.tobytes(), name


def assert_meta_identical(a: SessionMeta, b: SessionMeta) -> None:
    assert meta_to_dict(a) == meta_to_dict(b)
    assert (a.plan, a.description, a.extra) == (b.plan, b.description, b.extra)


@pytest.fixture
def session(tmp_path: Path) -> Path:
    """A good 60-sample session at tmp_path/s.csv."""
    path = tmp_path / "s.csv"
    write_session(path, make_meta(), [make_chunk(60)])
    return path


def rewrite_line(path: Path, line_no: int, edit) -> None:
    """Replace file line ``line_no`` (1-based, bytes without the newline) by ``edit(line)``."""
    lines = path.read_bytes().split(b"\n")
    lines[line_no - 1] = edit(lines[line_no - 1])
    path.write_bytes(b"\n".join(lines))


def set_field(column: str, value: bytes):
    i = COLUMNS.index(column)

    def edit(line: bytes) -> bytes:
        fields = line.split(b",")
        fields[i] = value
        return b",".join(fields)

    return edit


def edit_sidecar(path: Path, **changes) -> None:
    side = sidecar_path(path)
    d = json.loads(side.read_text())
    for k, v in changes.items():
        if v is None:
            del d[k]
        else:
            d[k] = v
    side.write_text(json.dumps(d))


# ---------------------------------------------------------------------------------- round trip


def test_paths() -> None:
    assert sidecar_path("d/run1.csv") == Path("d/run1.json")
    assert truth_path("d/run1.csv") == Path("d/run1.truth.json")


def test_round_trip_is_bit_exact(tmp_path: Path) -> None:
    whole = make_chunk(5000, seed=1)
    # Values whose shortest representation is tricky: signed zero, subnormals, extremes.
    edge = [0.0, -0.0, 5e-324, -2.2250738585072014e-308, 1.7976931348623157e308, 0.1,
            1 / 3, 2.0**53 + 2, 123456789.12345679, 1e-7, -1e22]
    whole.outer_deg[:len(edge)] = edge
    path = tmp_path / "r.csv"
    cuts = [0, 1, 2, 999, 1000, 3333, 5000]
    write_session(path, make_meta(), (whole[a:b] for a, b in zip(cuts, cuts[1:], strict=False)))
    meta, back = read_session(path)
    assert_chunks_identical(back, whole)
    assert_meta_identical(meta, make_meta())
    assert read_meta(path).extra == make_meta().extra
    assert path.read_text().splitlines()[0] == ",".join(COLUMNS)


@pytest.mark.parametrize("chunk_rows", [1, 7, 1000])
def test_streaming_equals_whole_read(tmp_path: Path, chunk_rows: int) -> None:
    # ~2.6 MB: spans several parse blocks, so block seams and chunk seams both occur.
    path = tmp_path / "big.csv"
    write_session(path, make_meta(), [make_chunk(12_000, seed=2)])
    _, whole = read_session(path)
    chunks = list(iter_session(path, chunk_rows=chunk_rows))
    assert all(len(c) == chunk_rows for c in chunks[:-1])
    assert 1 <= len(chunks[-1]) <= chunk_rows
    assert_chunks_identical(concat_chunks(chunks), whole)


def test_reader_accepts_any_column_order_and_extra_columns(session: Path) -> None:
    _, expected = read_session(session)
    rows = [line.split(",") for line in session.read_text().splitlines()]
    order = list(reversed(range(len(COLUMNS))))
    text = "\n".join(",".join([r[i] for i in order] + ["note" if k == 0 else f"n{k}"])
                     for k, r in enumerate(rows)) + "\n"
    session.write_text(text)
    assert_chunks_identical(read_session(session)[1], expected)


def test_reader_accepts_integral_float_segments_and_crlf(session: Path) -> None:
    _, expected = read_session(session)
    rewrite_line(session, 2, set_field("segment", f"{expected.segment[0]}.0".encode()))
    session.write_bytes(session.read_bytes().replace(b"\n", b"\r\n"))
    assert_chunks_identical(read_session(session)[1], expected)


def test_header_only_session_has_no_samples(tmp_path: Path) -> None:
    path = tmp_path / "e.csv"
    write_session(path, make_meta(), [])
    _, whole = read_session(path)
    assert len(whole) == 0 and whole.acc.shape == (0, 3)
    assert list(iter_session(path)) == []


def test_truth_is_written_and_a_stale_one_removed(tmp_path: Path) -> None:
    path = tmp_path / "t.csv"
    truth = {"accel": {"bias": [0.01, -0.02, 0.003]}, "seed": 7}
    write_session(path, make_meta(), [make_chunk(10)], truth=truth)
    assert json.loads(truth_path(path).read_text()) == truth
    write_session(path, make_meta(), [make_chunk(10)])
    assert not truth_path(path).exists()


def test_meta_dict_round_trip_keeps_extra_keys() -> None:
    d = meta_to_dict(make_meta())
    assert d["format"] == "sysid-session/1" and d["rig"] == "T3-01"
    assert_meta_identical(meta_from_dict(d), make_meta())


# ---------------------------------------------------------------------------------- bad input


def raises(match: str):
    """pytest.raises for a SessionError whose one-line message matches ``match``."""
    return pytest.raises(SessionError, match=match)


def check_one_line(excinfo) -> None:
    assert "\n" not in str(excinfo.value)


CSV_CASES = {
    # name: (edit of the good file's text lines, expected message after "s.csv")
    "non-numeric": (lambda p: rewrite_line(p, 5, set_field("acc_y", b"abc")),
                    r"s\.csv:5: column 'acc_y': not a number: 'abc'$"),
    "empty field": (lambda p: rewrite_line(p, 6, set_field("gyro_z", b"")),
                    r"s\.csv:6: column 'gyro_z': not a number: ''$"),
    "nan": (lambda p: rewrite_line(p, 7, set_field("outer_deg", b"nan")),
            r"s\.csv:7: column 'outer_deg': value nan is not finite$"),
    "inf": (lambda p: rewrite_line(p, 9, set_field("acc_z", b"-inf")),
            r"s\.csv:9: column 'acc_z': value -inf is not finite$"),
    "time repeated": (lambda p: rewrite_line(p, 10, set_field("t_s", b"0.08")),
                      r"s\.csv:10: t_s not strictly increasing: 0\.08 after 0\.08 on the line "
                      r"before$"),
    "time backwards": (lambda p: rewrite_line(p, 3, set_field("t_s", b"0.005")),
                       r"s\.csv:3: t_s not strictly increasing: 0\.005 after 0\.01 "),
    "unknown mode": (lambda p: rewrite_line(p, 6, set_field("mode", b"spin")),
                     r"s\.csv:6: unknown mode 'spin' \(expected static, rate, move\)$"),
    "truncated line": (lambda p: rewrite_line(p, 8, lambda line: line[: len(line) // 2]),
                       r"s\.csv:8: found \d+ fields, expected 13 \(truncated line\?\)$"),
    "extra field": (lambda p: rewrite_line(p, 4, lambda line: line + b",1"),
                    r"s\.csv:4: found 14 fields, expected 13$"),
    "blank line": (lambda p: rewrite_line(p, 11, lambda line: b""),
                   r"s\.csv:11: blank line \(expected 13 fields\)$"),
    "non-utf8 mode": (lambda p: rewrite_line(p, 4, set_field("mode", b"st\xffatic")),
                      r"s\.csv:4: not valid UTF-8 \(byte 0xff at column \d+\)$"),
    "non-utf8 number": (lambda p: rewrite_line(p, 12, set_field("acc_x", b"12\xe934")),
                        r"s\.csv:12: not valid UTF-8 \(byte 0xe9 at column \d+\)$"),
    "segment fraction": (lambda p: rewrite_line(p, 5, set_field("segment", b"1.5")),
                         r"s\.csv:5: column 'segment': not an integer: 1\.5$"),
    "segment text": (lambda p: rewrite_line(p, 5, set_field("segment", b"one")),
                     r"s\.csv:5: column 'segment': not an integer: 'one'$"),
    "empty file": (lambda p: p.write_bytes(b""), r"s\.csv: empty file: no header line$"),
    "no header": (lambda p: p.write_bytes(b"\n"), r"s\.csv: empty file: no header line$"),
    "non-utf8 header": (lambda p: rewrite_line(p, 1, lambda line: b"\xfe" + line),
                        r"s\.csv:1: not valid UTF-8 \(byte 0xfe at column 1\)$"),
    "missing columns": (
        lambda p: p.write_text("\n".join(
            ",".join(f for i, f in enumerate(line.split(","))
                     if COLUMNS[i] not in ("acc_z", "gyro_x"))
            for line in p.read_text().splitlines())),
        r"s\.csv:1: missing column\(s\) acc_z, gyro_x$"),
    "duplicate column": (lambda p: rewrite_line(p, 1, lambda line: line + b",acc_x"),
                         r"s\.csv:1: duplicate column\(s\) acc_x$"),
}


@pytest.mark.parametrize("case", CSV_CASES)
def test_bad_csv(session: Path, case: str) -> None:
    corrupt, pattern = CSV_CASES[case]
    corrupt(session)
    with raises(pattern) as excinfo:
        read_session(session)
    check_one_line(excinfo)
    # The streaming reader reports the same defect.
    with raises(pattern):
        for _ in iter_session(session, chunk_rows=7):
            pass


def test_missing_csv(tmp_path: Path) -> None:
    with raises(r"nope\.csv: session file not found$"):
        read_session(tmp_path / "nope.csv")
    with raises(r"nope\.csv: session file not found$"):
        iter_session(tmp_path / "nope.csv")


def test_missing_sidecar(session: Path) -> None:
    sidecar_path(session).unlink()
    with raises(r"s\.json: sidecar not found \(needed beside s\.csv\)$"):
        read_session(session)


def test_errors_deep_in_a_large_file_name_the_exact_line(tmp_path: Path) -> None:
    # 30k lines span many parse blocks: line numbers must count across all of them.
    path = tmp_path / "s.csv"
    write_session(path, make_meta(), [make_chunk(30_000, seed=3)])
    good = path.read_bytes()
    rewrite_line(path, 25_001, set_field("gyro_x", b"1e"))
    with raises(r"s\.csv:25001: column 'gyro_x': not a number: '1e'$"):
        read_session(path)
    path.write_bytes(good)
    rewrite_line(path, 27_345, set_field("t_s", b"1"))
    with raises(r"s\.csv:27345: t_s not strictly increasing: 1\.0 after 273\.43 "):
        read_session(path)
    # Streaming hands out the good chunks before the defect, then raises.
    path.write_bytes(good)
    rewrite_line(path, 20_002, set_field("mode", b"Static"))
    seen = 0
    with raises(r"s\.csv:20002: unknown mode 'Static'"):
        for c in iter_session(path, chunk_rows=1000):
            seen += len(c)
    assert 0 < seen <= 20_000


def test_line_longer_than_a_block(session: Path) -> None:
    rewrite_line(session, 4, lambda line: line + b"0" * (2 << 20))
    with raises(r"s\.csv:4: line longer than 1048576 bytes$"):
        read_session(session)


def test_random_corruption_gives_session_error_or_data(session: Path) -> None:
    """Whatever the damage, the reader returns data or a one-line SessionError naming the
    file and a line; no other exception escapes."""
    good = session.read_bytes()
    rng = np.random.default_rng(5)
    alphabet = b'0123456789.,-+eE\n\r" \xff\x00nanif'
    for _ in range(300):
        b = bytearray(good)
        for _ in range(rng.integers(1, 4)):
            pos, op = int(rng.integers(0, len(b))), rng.integers(0, 3)
            ch = alphabet[rng.integers(0, len(alphabet))]
            if op == 0:
                b[pos] = ch
            elif op == 1:
                b.insert(pos, ch)
            else:
                del b[pos]
        session.write_bytes(bytes(b))
        try:
            read_session(session)
        except SessionError as e:
            assert re.match(re.escape(str(session)) + r"(:\d+)?: [^\n]+$", str(e)), str(e)


def test_chunk_rows_must_be_positive(session: Path) -> None:
    with pytest.raises(ValueError, match="chunk_rows must be >= 1, got 0"):
        iter_session(session, chunk_rows=0)


SIDECAR_CASES = {
    "wrong format": ({"format": "imu-log/1"},
                     r"s\.json: unsupported format string \"imu-log/1\", "
                     r"expected string \"sysid-session/1\"$"),
    "wrong version": ({"format": "sysid-session/2"},
                      r"s\.json: unsupported format string \"sysid-session/2\", "
                      r"expected string \"sysid-session/1\"$"),
    "missing format": ({"format": None}, r"s\.json: missing key 'format'"),
    "missing key": ({"gravity_mps2": None}, r"s\.json: missing key\(s\) 'gravity_mps2'$"),
    "two numbers": ({"accel_scale_pps_per_g": [1.0, 2.0]},
                    r"s\.json: malformed key 'accel_scale_pps_per_g': must be an array of 3 "
                    r"numbers, found array \[1\.0, 2\.0\]$"),
    "string number": ({"latitude_deg": "39.9"},
                      r"s\.json: malformed key 'latitude_deg': must be a number, found "
                      r"string \"39\.9\"$"),
    "string in vector": ({"gyro_scale_pulses_per_arcsec": [1.0, "1", 1.0]},
                         r"s\.json: malformed key 'gyro_scale_pulses_per_arcsec'"),
    "boolean": ({"sample_rate_hz": True}, r"s\.json: malformed key 'sample_rate_hz'"),
    "description": ({"description": 3}, r"s\.json: malformed key 'description'"),
    "gravity in cm/s^2": ({"gravity_mps2": 980.147},
                          r"s\.json: key 'gravity_mps2': unit out of range: 980\.147 not in "
                          r"\[9, 10\.5\] m/s\^2$"),
    "latitude": ({"latitude_deg": 120.0},
                 r"s\.json: key 'latitude_deg': unit out of range: 120\.0 not in \[-90, 90\]"),
    "rate zero": ({"sample_rate_hz": 0},
                  r"s\.json: key 'sample_rate_hz': unit out of range: 0\.0 not in \(0, 100000\]"),
    "negative scale": ({"accel_scale_pps_per_g": [1.0, -1.0, 1.0]},
                       r"s\.json: key 'accel_scale_pps_per_g': unit out of range: "
                       r"\[1\.0, -1\.0, 1\.0\] not in \(0, inf\)"),
}


@pytest.mark.parametrize("case", SIDECAR_CASES)
def test_bad_sidecar(session: Path, case: str) -> None:
    changes, pattern = SIDECAR_CASES[case]
    edit_sidecar(session, **changes)
    with raises(pattern) as excinfo:
        read_session(session)
    check_one_line(excinfo)


@pytest.mark.parametrize(("text", "pattern"), [
    (b'{"format": "sysid-session/1",\n "latitude_deg": 1,,}',
     r"s\.json: not valid JSON: Expecting property name enclosed in double quotes at line 2 "
     r"column 20$"),
    (b"", r"s\.json: not valid JSON: Expecting value at line 1 column 1$"),
    (b"[1, 2]", r"s\.json: the sidecar must be a JSON object, found array \[1, 2\]$"),
    (b'{"a": "\xff"}', r"s\.json: not valid UTF-8 \(byte 0xff at offset 7\)$"),
])
def test_sidecar_not_json(session: Path, text: bytes, pattern: str) -> None:
    sidecar_path(session).write_bytes(text)
    with raises(pattern):
        read_meta(session)


# ---------------------------------------------------------------------------------- writing


def test_writer_rejects_what_the_reader_would(tmp_path: Path) -> None:
    path = tmp_path / "w.csv"
    c = make_chunk(50)
    with raises(r"w\.csv: cannot write sample 50 \(line 52\): t_s not strictly increasing: "
                r"0\.01 after 0\.5 "), SessionWriter(path, make_meta()) as w:
        w.write(c)
        w.write(c)  # the same times again: not after the first chunk
    bad = make_chunk(50)
    bad.acc[3, 1] = np.nan
    with raises(r"cannot write sample 3 \(line 5\): column 'acc_y': value nan is not finite"):
        write_session(path, make_meta(), [bad])
    bad = make_chunk(50)
    bad.mode[4] = 7
    with raises(r"cannot write sample 4 \(line 6\): unknown mode 7"):
        write_session(path, make_meta(), [bad])
    bad = make_chunk(50)
    bad.gyro = bad.gyro[:, :2]
    with raises(r"gyro has shape \(50, 2\), expected \(50, 3\)"):
        write_session(path, make_meta(), [bad])
    meta = make_meta()
    meta.gravity_mps2 = 980.0
    with raises(r"w\.json: key 'gravity_mps2': unit out of range"):
        write_session(path, meta, [c])
    assert os.listdir(tmp_path) == []


def test_interrupted_write_leaves_no_partial_file(tmp_path: Path) -> None:
    path = tmp_path / "a.csv"

    def chunks_then_failure(n_good: int):
        for k in range(n_good):
            yield make_chunk(100, seed=k, t0=k)
        raise RuntimeError("rig disconnected")

    with pytest.raises(RuntimeError, match="rig disconnected"):
        write_session(path, make_meta(), chunks_then_failure(5), truth={"x": 1})
    assert os.listdir(tmp_path) == []
    # Over an existing session, the old files stay whole and untouched.
    write_session(path, make_meta(), [make_chunk(30)], truth={"x": 1})
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    with pytest.raises(RuntimeError):
        write_session(path, make_meta(), chunks_then_failure(3))
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_atomic_helpers(tmp_path: Path) -> None:
    target = tmp_path / "doc.txt"
    atomic_write_text(target, "v1\n")
    with pytest.raises(KeyError), atomic_open(target) as f:
        f.write("half of v2")
        raise KeyError("boom")
    assert target.read_text() == "v1\n" and os.listdir(tmp_path) == ["doc.txt"]
    with atomic_open(target, "wb") as f:
        f.write(b"v3")
    assert target.read_bytes() == b"v3"
    with pytest.raises(ValueError, match="mode"), atomic_open(target, "a"):
        pass


# ---------------------------------------------------------------------------------- memory


@pytest.fixture(scope="module")
def million_rows(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("big") / "m.csv"
    n = 1_000_000
    # Short integer-valued fields keep the file (about 45 MB) and the test fast.
    rng = np.random.default_rng(4)
    small = Chunk(
        t_s=np.arange(1, n + 1, dtype=float), segment=np.zeros(n, np.int64),
        mode=np.zeros(n, np.int8), outer_deg=np.zeros(n), middle_deg=np.zeros(n),
        inner_deg=np.zeros(n), outer_rate_dps=np.zeros(n),
        acc=rng.integers(0, 10, (n, 3)).astype(float),
        gyro=rng.integers(0, 10, (n, 3)).astype(float))
    write_session(path, make_meta(), (small[k:k + 250_000] for k in range(0, n, 250_000)))
    return path


def test_streaming_memory_is_bounded_by_the_chunk(million_rows: Path) -> None:
    tracemalloc.start()
    try:
        _, whole = read_session(million_rows)
        n_whole = len(whole)
        whole_bytes = sum(getattr(whole, name).nbytes for name in FIELDS)
        del whole
        whole_peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.reset_peak()
        n_stream = 0
        arrow_peak = 0
        for c in iter_session(million_rows, chunk_rows=10_000):
            n_stream += len(c)
            arrow_peak = max(arrow_peak, pa.total_allocated_bytes())
        stream_peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert n_stream == n_whole == 1_000_000
    assert stream_peak < 0.3 * whole_peak, (stream_peak, whole_peak)
    # Arrow's own buffers (not seen by tracemalloc) stay at a few parse blocks.
    assert arrow_peak < 0.3 * whole_bytes, (arrow_peak, whole_bytes)


def test_error_messages_name_file_first(session: Path) -> None:
    rewrite_line(session, 5, set_field("acc_y", b"abc"))
    with pytest.raises(SessionError) as excinfo:
        read_session(session)
    assert re.match(re.escape(str(session)) + r":5: ", str(excinfo.value))


# -- what a new user meets (issue 13 item 7) -----------------------------------------------


def test_gzipped_session_reads_directly(session: Path) -> None:
    import gzip

    gz = session.with_name("z.csv.gz")
    gz.write_bytes(gzip.compress(session.read_bytes()))
    session.with_name("z.json").write_bytes(session.with_suffix(".json").read_bytes())
    meta, chunk = read_session(gz)
    assert_chunks_identical(chunk, read_session(session)[1])
    assert_chunks_identical(concat_chunks(iter_session(gz, 7)), chunk)
    assert sidecar_path(gz) == session.with_name("z.json")
    damaged = session.with_name("d.csv.gz")
    damaged.write_bytes(gzip.compress(session.read_bytes())[:-30])
    session.with_name("d.json").write_bytes(session.with_suffix(".json").read_bytes())
    with pytest.raises(SessionError, match=r"d\.csv\.gz: damaged gzip file: Compressed file "):
        read_session(damaged)


@pytest.mark.parametrize("args, message", [
    (["nosuch.csv"], "nosuch.csv: session file not found"),
    (["."], r".: is a folder, not a session file \(give NAME.csv, with NAME.json beside it\)"),
    (["SESSION", "--out", "nodir/x.json"], "nodir/x.json: folder nodir does not exist"),
    (["SESSION", "--rrd", "nodir/x.rrd"], "nodir/x.rrd: folder nodir does not exist"),
    (["SESSION", "--out", "."], r".: is a folder; give a file name"),
])
def test_calibrate_messages_name_the_problem(session: Path, args, message, monkeypatch,
                                             capsys) -> None:
    """Each is checked before the work starts (a missing output folder is not found after the
    whole run, and not named by its temporary file)."""
    from sysid.cli.app import main

    monkeypatch.chdir(session.parent)
    args = [str(session) if a == "SESSION" else a for a in args]
    assert main(["calibrate", *args]) == 2
    err = capsys.readouterr().err
    assert re.fullmatch(f"sysid calibrate: error: {message}.*\n", err), err
    assert ".tmp" not in err and not list(session.parent.glob("*.json"))[1:]

