"""Hostile input, fuzzed at a fixed seed: session files, sidecars and streams.

Every case ends in the documented one-line error (``SessionError`` from the reader, a
``CalibrationError`` when the data cannot be calibrated; exit 2 and no traceback from the CLI),
or in data that an independent reference parser agrees with, value for value. Never another
exception, a hang (each example has a deadline), or a silently wrong value.
"""

from __future__ import annotations

import csv
import json
import math
import re
import subprocess
import sys
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, event, given, settings
from hypothesis import strategies as st

from sysid.cli import main
from sysid.estimators import make_estimator
from sysid.estimators.runner import run_estimator
from sysid.io.calibration import SENSOR_PARAMETERS, Calibration
from sysid.io.session import read_meta, read_session, sidecar_path, write_session
from sysid.model.chunk import COLUMNS, MODE_NAMES, Chunk
from sysid.model.errors import CalibrationError, SessionError
from sysid.model.plans import Plan, Step, load_plan
from sysid.stream.guard import StreamGuard
from sysid.stream.simulate import paper2018_simulator

FUZZ = settings(derandomize=True, deadline=timedelta(seconds=5), database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow, HealthCheck.data_too_large])
ONE_LINE = r"[^\n]+$"
_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")


class Base(tuple):
    """A fixture's tuple, short in hypothesis' reports."""

    def __repr__(self) -> str:
        return f"<fixture {type(self[0]).__name__}>"


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Base:
    """A small good session (rows spread over a whole simulated run: moves, dwells, rate
    runs). Each example overwrites its two files."""
    sim = paper2018_simulator(np.random.default_rng(0))
    whole = sim.run()
    path = tmp_path_factory.mktemp("fuzz") / "s.csv"
    write_session(path, sim.meta, [whole[::1500]])
    return Base((path, path.read_bytes(), sidecar_path(path).read_bytes()))


def reference_read(data: bytes) -> list[list[float | str]] | None:
    """An independent reading of a session CSV: the rows (COLUMNS order; numbers as floats,
    mode as text), or None where the format says the file is bad. Numbers are plain decimals
    (spaces and tabs around them ignored, as Arrow does), so that "reader accepts, reference
    refuses" flags anything the reader lets through that a person would not call a number."""
    if not data.endswith((b"\n", b"\r")):
        return None  # empty, or the last line cut short
    lines = re.split(rb"\r\n|\n|\r", data.removesuffix(b"\n").removesuffix(b"\r"))
    try:
        text = [line.decode("utf-8") for line in lines]
    except UnicodeDecodeError:
        return None
    text[0] = text[0].removeprefix("\ufeff")
    try:
        rows = [next(csv.reader([line]), []) for line in text]
    except csv.Error:
        return None
    if not text[0].strip():
        return None
    names = [n.strip() for n in rows[0]]
    if any(names.count(c) != 1 for c in COLUMNS):
        return None
    out, prev_t = [], -math.inf
    for row in rows[1:]:
        if len(row) != len(names):
            return None
        values: list[float | str] = []
        for c in COLUMNS:
            s = row[names.index(c)]
            if c == "mode":
                if s not in MODE_NAMES:
                    return None
                values.append(s)
                continue
            s = s.strip(" \t")  # as Arrow does around numbers
            if not _NUMBER.fullmatch(s) or not math.isfinite(x := float(s)):
                return None
            if c == "segment" and (x != int(x) or abs(x) > 2.0**53):
                return None
            values.append(x)
        if not values[0] > prev_t:
            return None
        prev_t = values[0]
        out.append(values)
    return out


def _rows_of(chunk: Chunk) -> list[list[float | str]]:
    cols = chunk.to_columns()
    return [[MODE_NAMES[int(cols[c][i])] if c == "mode" else float(cols[c][i]) for c in COLUMNS]
            for i in range(len(chunk))]


def _assert_session_error(exc: SessionError, path: Path) -> None:
    msg = str(exc)
    assert re.match(re.escape(str(path)) + r"(:\d+)?: " + ONE_LINE, msg), msg


# ---------------------------------------------------------------------------------- CSV edits

BAD_VALUES = ["nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e309", "-1e309", "9" * 400,
              "1e308", "-1.7976931348623157e308", "5e-324", "", " ", "abc", "0x10", "1_000",
              "1,5", '"1"', " 1", "1 ", "+1", "1e", "--1", ".", "1.2.3", "١", "½", "\x00"]


def _lines(data: bytes) -> list[bytes]:
    return data.split(b"\n")


@st.composite
def csv_edits(draw, good: bytes) -> bytes:
    """One damaged copy of ``good`` (a session CSV)."""
    lines = _lines(good)  # the last element is b"" (the file ends with a line break)
    n = len(lines) - 1
    data_line = st.integers(1, n - 1)
    kind = draw(st.sampled_from(["truncate", "delimiter", "value", "time", "mode", "column",
                                 "bytes", "empty", "blank", "crlf", "random"]))
    if kind == "truncate":
        return good[:draw(st.integers(0, len(good) - 1))]
    if kind == "delimiter":
        sep = draw(st.sampled_from([b";", b"\t", b" ", b"|", b", "]))
        k = draw(st.one_of(st.none(), data_line))
        if k is None:
            return good.replace(b",", sep)
        lines[k] = lines[k].replace(b",", sep)
        return b"\n".join(lines)
    if kind == "value":
        k, col = draw(data_line), draw(st.integers(0, len(COLUMNS) - 1))
        value = draw(st.sampled_from(BAD_VALUES) | st.text(max_size=6))
        fields = lines[k].split(b",")
        fields[col] = value.encode("utf-8", "surrogatepass")
        lines[k] = b",".join(fields)
        return b"\n".join(lines)
    if kind == "time":
        k = draw(st.integers(2, n - 1))
        how = draw(st.sampled_from(["duplicate", "swap", "repeat t", "earlier t", "chunk"]))
        if how == "duplicate":
            lines.insert(k, lines[k])
        elif how == "swap":
            lines[k - 1], lines[k] = lines[k], lines[k - 1]
        elif how == "chunk":  # a block of lines sent twice
            j = draw(st.integers(1, k))
            lines[k:k] = lines[j:k + 1]
        else:
            fields = lines[k].split(b",")
            t_prev = float(lines[k - 1].split(b",")[0])
            t = t_prev if how == "repeat t" else t_prev - draw(st.floats(1e-9, 1e3))
            fields[0] = repr(t).encode()
            lines[k] = b",".join(fields)
        return b"\n".join(lines)
    if kind == "mode":
        k = draw(data_line)
        fields = lines[k].split(b",")
        fields[COLUMNS.index("mode")] = draw(
            st.sampled_from(["Static", "STATIC", "rate ", "spin", "1", "", "mov e"])
            | st.text(min_size=1, max_size=8)).encode("utf-8", "surrogatepass")
        lines[k] = b",".join(fields)
        return b"\n".join(lines)
    if kind == "column":
        how = draw(st.sampled_from(["drop header", "drop everywhere", "rename", "duplicate"]))
        col = draw(st.integers(0, len(COLUMNS) - 1))
        if how == "rename":
            names = lines[0].split(b",")
            names[col] = draw(st.sampled_from([b"t", b"Acc_X", b"gyro-x", b"", b"mode "]))
            lines[0] = b",".join(names)
        elif how == "duplicate":
            lines[0] += b"," + lines[0].split(b",")[col]
        else:
            upto = 1 if how == "drop header" else n
            for i in range(upto):
                fields = lines[i].split(b",")
                del fields[col]
                lines[i] = b",".join(fields)
        return b"\n".join(lines)
    if kind == "bytes":
        junk = draw(st.binary(min_size=1, max_size=4).filter(lambda b: not _utf8(b))
                    | st.sampled_from([b"\xff", b"\xc3", b"\xed\xa0\x80", b"\x00"]))
        pos = draw(st.integers(0, len(good)))
        return good[:pos] + junk + good[pos:]
    if kind == "empty":
        return draw(st.sampled_from([b"", b"\n", b"\r\n", b"\xef\xbb\xbf", b"   \n", b"\n\n"]))
    if kind == "blank":
        lines.insert(draw(st.integers(1, n)), draw(st.sampled_from([b"", b"\r", b" ", b","])))
        return b"\n".join(lines)
    if kind == "crlf":
        k = draw(data_line)
        lines[k] += b"\r"
        return b"\n".join(lines).replace(b"\n", b"\r\n") if draw(st.booleans()) else \
            b"\n".join(lines)
    b = bytearray(good)
    alphabet = b'0123456789.,-+eE\n\r" \xff\x00nanif'
    for _ in range(draw(st.integers(1, 5))):
        pos = draw(st.integers(0, len(b) - 1))
        op = draw(st.integers(0, 2))
        ch = alphabet[draw(st.integers(0, len(alphabet) - 1))]
        if op == 0:
            b[pos] = ch
        elif op == 1:
            b.insert(pos, ch)
        else:
            del b[pos]
    return bytes(b)


def _utf8(b: bytes) -> bool:
    try:
        b.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return True


def _read_as_the_reference_does(base: Base, bad: bytes) -> SessionError | None:
    """Write ``bad`` as the session and read it: the reader either refuses with a one-line
    ``SessionError`` (returned) or gives exactly the rows of the reference parser."""
    path, _, side = base
    path.write_bytes(bad)
    sidecar_path(path).write_bytes(side)
    expected = reference_read(bad)
    try:
        _, chunk = read_session(path)
    except SessionError as exc:
        _assert_session_error(exc, path)
        return exc
    assert expected is not None, "the reader accepted a file the format refuses"
    assert _rows_of(chunk) == expected
    return None


@settings(FUZZ, max_examples=2000)
@given(data=st.data())
def test_damaged_session_csv_gives_session_error_or_the_right_data(base, data):
    _read_as_the_reference_does(base, data.draw(csv_edits(base[1])))


# Hypothesis mixes constants mined from every loaded non-library module into its draws, so
# which damaged files the test above tries depends on what the suite imported before it (the
# examples, for one). The cases that once slipped through are pinned here for every order.
@pytest.mark.parametrize("cut", ["header, no line break", "header + CR", "header + LF",
                                 "last line cut", "last line without its break"])
def test_edge_truncations_agree_with_the_reference(base, cut):
    good = base[1]
    header = good.split(b"\n")[0]
    bad = {"header, no line break": header, "header + CR": header + b"\r",
           "header + LF": header + b"\n", "last line cut": good[:-7],
           "last line without its break": good[:-1]}[cut]
    refusal = _read_as_the_reference_does(base, bad)
    if reference_read(bad) is None:
        assert refusal is not None and "no line break at the end of the file" in str(refusal)
    else:
        assert refusal is None, f"the reader refused a good file: {refusal}"


# ---------------------------------------------------------------------------------- sidecars

KEYS = ("format", "latitude_deg", "gravity_mps2", "sample_rate_hz", "accel_scale_pps_per_g",
        "gyro_scale_pulses_per_arcsec", "plan", "description",
        "accel_noise_density_mps2_sqrt_s", "gyro_noise_density_radps_sqrt_s",
        "turntable_angle_sigma_rad", "pulse_counter_bits", "accel_range_g", "gyro_range_dps")
JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-10**400, 10**400) | st.text(max_size=8)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.sampled_from([0, -1, 1e-300, 1e300, 9.8, 45.0, 100.0, "sysid-session/1",
                       "sysid-session/2", "imu-log/1", [1.0, 2.0, 3.0], [0, 1, 1], [1, 2]]),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner,
                                                                max_size=3),
    max_leaves=6)


@st.composite
def sidecar_edits(draw, good: bytes) -> bytes:
    doc = json.loads(good)
    kind = draw(st.sampled_from(["set", "drop", "text", "bytes", "truncate"]))
    if kind == "set":
        for _ in range(draw(st.integers(1, 3))):
            doc[draw(st.sampled_from(KEYS))] = draw(JSON_VALUES)
    elif kind == "drop":
        doc.pop(draw(st.sampled_from(KEYS[:6])))
    elif kind == "text":
        return draw(st.sampled_from([b"", b"{}", b"[]", b"null", b"1", b'"sysid-session/1"',
                                     b"{" * 100000, b'{"format": "sysid-session/1",}',
                                     b"\xef\xbb\xbf" + good, b"NaN"]))
    elif kind == "bytes":
        pos = draw(st.integers(0, len(good)))
        return good[:pos] + draw(st.sampled_from([b"\xff", b"\x80\x80", b"\x00"])) + good[pos:]
    else:
        return good[:draw(st.integers(0, len(good) - 1))]
    return json.dumps(doc, allow_nan=True).encode()


@settings(FUZZ, max_examples=800)
@given(data=st.data())
def test_damaged_sidecar_gives_session_error_or_a_valid_meta(base, data):
    path, good, side = base
    path.write_bytes(good)
    sidecar_path(path).write_bytes(data.draw(sidecar_edits(side)))
    try:
        meta = read_meta(path)
    except SessionError as exc:
        _assert_session_error(exc, sidecar_path(path))
        return
    assert -90 <= meta.latitude_deg <= 90 and 9 <= meta.gravity_mps2 <= 10.5
    assert 0 < meta.sample_rate_hz <= 1e5
    assert all(0 < x < math.inf for x in (*meta.scale.accel_pps_per_g,
                                          *meta.scale.gyro_pulses_per_arcsec))
    for key in ("accel_noise_density_mps2_sqrt_s", "gyro_noise_density_radps_sqrt_s",
                "turntable_angle_sigma_rad"):
        assert key not in meta.extra or 0 <= float(meta.extra[key]) < math.inf
    try:  # the guard reads its own keys (counter bits, ranges) from the sidecar
        StreamGuard(meta)
    except SessionError as exc:
        assert re.fullmatch(r"sidecar: key '\w+': must be " + ONE_LINE, str(exc)), str(exc)


# ---------------------------------------------------------------------------------- the CLI


def _cli(path: Path, capsys) -> tuple[int, str]:
    code = main(["calibrate", str(path), "--out", str(path.with_suffix(".cal.json"))])
    err = capsys.readouterr().err
    return code, err


def _assert_cli_error(code: int, err: str) -> None:
    assert code == 2, err
    assert "Traceback" not in err
    assert re.fullmatch(r"sysid calibrate: error: [^\n]+\n", err), err


@pytest.fixture(scope="module")
def cli_base(tmp_path_factory) -> Base:
    """A whole session that calibrates, small: the paper's plan with 1 s dwells and rate runs
    at 180 deg/s, sampled at 20 Hz (1,924 rows), and its clean calibration."""
    plan = load_plan("paper2018").scaled(dwell_s=1.0)
    plan = Plan("tiny", tuple(Step(**{**vars(s), "rate_dps": 180.0}) if s.mode == "rate"
                              else s for s in plan.steps))
    sim = paper2018_simulator(np.random.default_rng(0), plan=plan, sample_rate_hz=20.0,
                              slew_rate_dps=180.0, slew_accel_dps2=360.0, settle_s=0.1)
    path = tmp_path_factory.mktemp("cli") / "s.csv"
    write_session(path, sim.meta, sim.chunks())
    clean = run_estimator(make_estimator("norm-exact", sim.meta), sim.chunks()).calibration
    return Base((path, path.read_bytes(), sidecar_path(path).read_bytes(), clean))


@settings(FUZZ, max_examples=150)
@given(data=st.data())
def test_cli_on_damaged_files_exits_2_with_one_line_or_calibrates(cli_base, data, capsys):
    """A session that calibrates, damaged (its CSV or its sidecar): exit 2 with one line on
    stderr and no document, or exit 0 (a harmless edit, such as an extra sidecar key) with a
    document whose sensor parameters are within 5 sigma of the undamaged session's."""
    path, good, side, clean = cli_base
    out = path.with_suffix(".cal.json")
    out.unlink(missing_ok=True)
    if data.draw(st.booleans()):
        path.write_bytes(data.draw(csv_edits(good)))
        sidecar_path(path).write_bytes(side)
    else:
        path.write_bytes(good)
        sidecar_path(path).write_bytes(data.draw(sidecar_edits(side)))
    code, err = _cli(path, capsys)
    if code == 0:
        event("calibrated")
        cal = Calibration.load(out)
        v, s, ref = cal.values(), cal.sigmas(), clean.values()
        z = {p: (v[p] - ref[p]) / s[p] for p in SENSOR_PARAMETERS}
        worst = max(z, key=lambda p: abs(z[p]))
        assert abs(z[worst]) < 5.0, (worst, z[worst])
        return
    event("exit 2")
    _assert_cli_error(code, err)
    assert not out.exists()


def test_cli_on_missing_and_odd_paths(tmp_path, capsys):
    for target in (tmp_path / "none.csv", tmp_path):
        _assert_cli_error(*_cli(target, capsys))
    d = tmp_path / "dir.csv"
    d.mkdir()
    _assert_cli_error(*_cli(d, capsys))


@pytest.mark.parametrize("case", ["nan in the csv", "10x scale in the sidecar"])
def test_cli_through_a_subprocess(tmp_path, case):
    """Two cases end to end through the installed entry point: the exit status, one line on
    stderr, no traceback. The second is a whole good session whose sidecar overstates the
    accelerometer pulse scale tenfold: it reads, and the guard refuses every dwell."""
    sim = paper2018_simulator(np.random.default_rng(1))
    path = tmp_path / "run.csv"
    write_session(path, sim.meta, sim.chunks())
    if case == "nan in the csv":
        lines = path.read_bytes().split(b"\n")
        fields = lines[5000].split(b",")
        fields[COLUMNS.index("gyro_y")] = b"nan"
        lines[5000] = b",".join(fields)
        path.write_bytes(b"\n".join(lines))
        want = rf"sysid calibrate: error: {re.escape(str(path))}:5001: column 'gyro_y': value nan"
    else:
        doc = json.loads(sidecar_path(path).read_text())
        doc["accel_scale_pps_per_g"] = [10 * x for x in doc["accel_scale_pps_per_g"]]
        sidecar_path(path).write_text(json.dumps(doc))
        want = (r"sysid calibrate: error: accel: accelerometer: norm-exact: need at least 9 "
                r"usable positions, got 0; body: needs both triads \(stream guard: 16 "
                r"refused .*accel_scale_pps_per_g")
    run = subprocess.run([sys.executable, "-m", "sysid.cli", "calibrate", str(path)],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert run.returncode == 2, run.stderr
    assert "Traceback" not in run.stderr and run.stderr.count("\n") == 1, run.stderr
    assert re.match(want, run.stderr), run.stderr
    assert not path.with_suffix(".norm-exact.json").exists()


# ---------------------------------------------------------------------------------- streams


def _calibrate_short(meta, chunks):
    # the cheap unification: the stream is on trial here, not the solver
    return run_estimator(make_estimator("norm-exact", meta, unification="table2-linear"),
                         chunks)


@pytest.fixture(scope="module")
def stream() -> Base:
    """(meta, whole stream, its clean calibration) of a short session at 50 Hz."""
    sim = paper2018_simulator(np.random.default_rng(2), plan=_short_plan(), sample_rate_hz=50.0)
    whole = sim.run()
    return Base((sim.meta, whole, _calibrate_short(sim.meta, [whole]).calibration))


def _short_plan() -> Plan:
    """paper2018 with 2 s dwells and rate runs at 90 deg/s (one revolution in 4 s)."""
    plan = load_plan("paper2018").scaled(dwell_s=2.0)
    return Plan("short", tuple(Step(**{**vars(s), "rate_dps": 90.0}) if s.mode == "rate"
                               else s for s in plan.steps))


# no shrinking: an example costs a calibration, and the draws print whole anyway
@settings(FUZZ, max_examples=300, phases=(Phase.explicit, Phase.generate))
@given(data=st.data())
def test_hostile_streams_end_in_a_result_or_a_reason(stream, data):
    """Chunks from an API source (no file validation in between): NaN and inf, huge values,
    times repeated or going back, unknown mode codes, odd segment ids. The run ends in a
    SessionError / CalibrationError saying why, or in a calibration whose every sensor
    parameter is within 5 of its sigmas of the clean stream's (the guard drops or refuses what
    it cannot use, so the rest is a subset of the clean data: the difference has a variance
    of at most the result's); nothing else escapes."""
    meta, whole, clean = stream
    c = Chunk(**{k: np.array(v, copy=True) for k, v in vars(whole).items()})
    n = len(c)
    for _ in range(data.draw(st.integers(1, 6))):
        i = data.draw(st.integers(0, n - 1))
        m = data.draw(st.integers(1, 200))
        field = data.draw(st.sampled_from(["t_s", "acc", "gyro", "mode", "segment",
                                           "outer_deg", "outer_rate_dps"]))
        value = data.draw(st.sampled_from([np.nan, np.inf, -np.inf, 1e300, -1e300, 0.0, 1e6,
                                           -1.0, 3.0, 7.0, 2.0**60]))
        arr = getattr(c, field)
        if field == "mode":
            arr[i:i + m] = np.int8(int(value)) if math.isfinite(value) and abs(value) < 100 \
                else 5
        elif field == "segment":
            arr[i:i + m] = int(value) if math.isfinite(value) and abs(value) < 2**62 else -7
        else:
            arr[i:i + m] = value
    size = data.draw(st.sampled_from([31, 97, 4096, n]))
    chunks = [c[a:a + size] for a in range(0, n, size)]
    if data.draw(st.booleans()):
        k = data.draw(st.integers(0, len(chunks) - 1))
        chunks.insert(k, chunks[max(k - 1, 0)])
    try:
        res = _calibrate_short(meta, chunks)
    except (SessionError, CalibrationError) as exc:
        assert re.fullmatch(ONE_LINE, str(exc)) and str(exc), str(exc)
        event(f"refused: {type(exc).__name__}")
        return
    event("calibrated")
    values, sigmas = res.calibration.values(), res.calibration.sigmas()
    ref = clean.values()
    assert all(math.isfinite(v) for v in values.values())
    z = {p: (values[p] - ref[p]) / sigmas[p] for p in SENSOR_PARAMETERS}
    worst = max(z, key=lambda p: abs(z[p]))
    assert abs(z[worst]) < 5.0, (worst, z[worst], res.faults.summary())
