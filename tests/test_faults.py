"""Faults injected into a simulated paper2018 stream: each is detected and reported (count and
where), and the estimate stays within 3 sigma of the clean run's, or the segment or the run is
refused with the reason. Degenerate plans and data are refused with the parameters concerned.
"""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest

from sysid.analysis.detectors import NOISE_MODELS, clean_rates, detection_rates
from sysid.estimators import make_estimator
from sysid.estimators.runner import calibrate_stream, run_estimator
from sysid.estimators.shared.plausibility import check_calibration, check_segments, enforce
from sysid.io.calibration import PARAMETER_NAMES, Calibration
from sysid.model.chunk import MOVE, Chunk, concat_chunks, rechunk
from sysid.model.errors import CalibrationError, SessionError
from sysid.model.plans import Plan, Step, load_plan
from sysid.model.sensors import PulseScale
from sysid.stream.faults import (
    ACCEL_RANGE_KEY,
    COUNTER_BITS_KEY,
    CounterDecoder,
    FaultReport,
    counters_to_increments,
)
from sysid.stream.guard import (
    GAP_FACTOR,
    SETTLE_SIGMA,
    SETTLE_SIGMA_RATE,
    SPIKE_SIGMA,
    StreamGuard,
)
from sysid.stream.segments import segment_stats
from sysid.stream.simulate import paper2018_simulator

SEED = 3
CHUNK = 4096
METHODS = ("norm-exact", "ekf", "graph", "graph-incremental")


@pytest.fixture(scope="module")
def clean():
    """(meta, whole stream as one Chunk, {method: clean RunResult})."""
    sim = paper2018_simulator(np.random.default_rng(SEED))
    whole = sim.run()
    runs = {m: calibrate_stream(m, sim.meta, rechunk([whole], CHUNK)) for m in METHODS}
    return sim.meta, whole, runs


def _rows(c: Chunk, segment: int) -> np.ndarray:
    return np.flatnonzero((c.segment == segment) & (c.mode != MOVE))


def _copy(c: Chunk) -> Chunk:
    return Chunk(**{k: np.array(v, copy=True) for k, v in vars(c).items()})


def _run(meta, stream: Chunk | list[Chunk], method: str = "norm-exact", **kw):
    chunks = rechunk([stream], CHUNK) if isinstance(stream, Chunk) else stream
    return run_estimator(make_estimator(method, meta), chunks, **kw)


def _z(result, clean_result) -> dict[str, float]:
    """(estimate - clean estimate) / clean sigma, for every parameter with a sigma."""
    v, v0, s0 = (result.calibration.values(), clean_result.calibration.values(),
                 clean_result.calibration.sigmas())
    return {n: (v[n] - v0[n]) / s0[n] for n in PARAMETER_NAMES
            if math.isfinite(s0[n]) and s0[n] > 0}


def assert_within_3_sigma(result, clean_result) -> None:
    z = _z(result, clean_result)
    worst = max(z, key=lambda n: abs(z[n]))
    assert abs(z[worst]) < 3.0, (worst, z[worst])


def assert_off(meta, stream, clean_result) -> None:
    """Without the guard the same fault moves the estimate by more than 3 sigma (so the test
    above it shows the guard at work), or the solver gives up."""
    try:
        res = _run(meta, stream, guard=False, final=False)
    except CalibrationError:
        return
    z = _z(res, clean_result)
    assert max(abs(x) for x in z.values()) > 3.0


def _quantised(extra: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Whole-count increments of a fractional series, the fraction carried (a real counter)."""
    cum = np.floor(rng.uniform(size=extra.shape[1]) + np.cumsum(extra, axis=0))
    return np.diff(cum, axis=0, prepend=np.zeros((1, extra.shape[1])))


# ---------------------------------------------------------------------------------- clean


def test_clean_stream_passes_untouched(clean):
    meta, whole, runs = clean
    guard = StreamGuard(meta)
    out = concat_chunks(list(guard.filter(rechunk([whole], 997))))
    assert not guard.report(), guard.report().format()
    for name in vars(whole):
        np.testing.assert_array_equal(getattr(out, name), getattr(whole, name))
    assert runs["norm-exact"].faults is not None and not runs["norm-exact"].faults
    unguarded = _run(meta, whole, guard=False)
    assert unguarded.calibration.values() == runs["norm-exact"].calibration.values()


@pytest.mark.parametrize("seed", [11, 12])
@pytest.mark.parametrize("config", [{"quantise": False}, {"lever_arm_k_m": (0.1, -0.05, 0.03)},
                                    {"sample_rate_hz": 400.0}])
def test_no_false_alarms_on_other_clean_sessions(seed, config):
    sim = paper2018_simulator(np.random.default_rng(seed), **config)
    guard = StreamGuard(sim.meta)
    for _ in guard.filter(sim.chunks(8192)):
        pass
    assert not guard.report(), guard.report().format()


# ---------------------------------------------------------------------------------- faults


@pytest.mark.parametrize("segment", [2, 20])  # a dwell and a rate run
def test_gap_with_the_increments_carried_is_kept_and_reported(clean, segment):
    meta, whole, runs = clean
    rows = _rows(whole, segment)
    i = rows[len(rows) // 2]
    c = _copy(whole)
    c.acc[i + 3] += c.acc[i:i + 3].sum(axis=0)  # a counter read late: pulses over 4 intervals
    c.gyro[i + 3] += c.gyro[i:i + 3].sum(axis=0)
    keep = np.ones(len(c), bool)
    keep[i:i + 3] = False
    res = _run(meta, c[keep])
    gaps = res.faults.of_kind("gap")
    assert len(gaps) == 1 and not res.faults.refused
    g = gaps[0]
    assert (g.sample, g.t_s, g.segment, g.count) == (i, whole.t_s[i + 3], segment, 3)
    assert res.faults.events["spike"] == 0
    seg = next(s for s in res.segments if s.segment == segment)
    assert seg.n == len(rows) - 3 and seg.duration_s == pytest.approx(len(rows) / 100.0)
    z = _z(res, runs["norm-exact"])
    assert max(abs(x) for x in z.values()) < 0.05  # the same sums over the same time


@pytest.mark.parametrize("where", [400, -1])  # inside the dwell; its last sample (found by
def test_gap_with_the_increments_lost_is_caught_by_the_spike_test(clean, where):  # the fuzz)
    meta, whole, runs = clean
    rows = _rows(whole, 5)
    i = rows[where] - (2 if where == -1 else 0)
    keep = np.ones(len(whole), bool)
    keep[i:i + 2] = False  # rows lost with their pulses: the next one covers 3 intervals
    c = whole[keep]
    res = _run(meta, c)
    assert [(g.sample, g.count) for g in res.faults.of_kind("gap")] == [(i, 2)]
    spikes = res.faults.of_kind("spike")
    assert {f.sample for f in spikes} == {i} and {f.segment for f in spikes} == {5}
    assert res.faults.rejected == {5: 1}
    assert res.segments[5].rejected_samples == 1
    assert_within_3_sigma(res, runs["norm-exact"])
    assert_off(meta, c, runs["norm-exact"])


@pytest.mark.parametrize("method", METHODS)
def test_duplicated_and_decreasing_chunks_are_dropped(clean, method):
    meta, whole, runs = clean
    chunks = list(rechunk([whole], 1000))
    bad = chunks[:6] + [chunks[5]] + chunks[6:12] + [chunks[10][100:150]] + chunks[12:]
    res = _run(meta, bad, method)
    dup = res.faults.of_kind("duplicate")
    assert [(f.sample, f.count) for f in dup] == [(6000, 1000), (13000, 50)]
    assert dup[0].t_s == whole.t_s[5000] and dup[1].t_s == whole.t_s[10100]
    assert res.calibration.values() == runs[method].calibration.values()


def test_counter_wrap_around_is_decoded_exactly(clean):
    meta, whole, runs = clean
    bits = 16
    inc = np.hstack([whole.acc, whole.gyro])
    counts = np.mod(np.cumsum(inc, axis=0), 2**bits)  # unsigned 16-bit counters
    expected = int(np.sum(np.diff(counts, axis=0) != inc[1:]))  # crossings of 0 / 2^16
    assert expected > 500
    c = Chunk(**{**vars(whole), "acc": counts[:, :3], "gyro": counts[:, 3:]})
    cmeta = dataclasses.replace(meta, extra={**meta.extra, COUNTER_BITS_KEY: bits})
    res = _run(cmeta, c)
    assert res.faults.events["counter_wrap"] == expected
    first = res.faults.of_kind("counter_wrap")[0]
    j = ["acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z"].index(first.axis)
    i = first.sample
    assert counts[i, j] - counts[i - 1, j] != inc[i, j]
    assert "reference reading" in res.faults.notes[0]
    assert res.calibration.values() == runs["norm-exact"].calibration.values()


def test_counters_to_increments():
    inc = np.array([[5, -3], [100, 7], [-120, 0], [90, 1]], float)
    signed = np.cumsum(inc, axis=0) + np.array([100, -100])
    wrapped = np.mod(signed + 128, 256) - 128  # 8-bit signed counters
    np.testing.assert_array_equal(wrapped[:, 0], [105, -51, 85, -81])
    got, wraps = counters_to_increments(wrapped, 8, previous=[100, -100])
    np.testing.assert_array_equal(got, inc)
    np.testing.assert_array_equal(wraps, [[False, False], [True, False], [True, False],
                                          [True, False]])
    # an increment of half the range or more cannot be told from one the other way round
    far, _ = counters_to_increments([[0.0], [200.0]], 8)
    assert far[1, 0] == -56
    first, _ = counters_to_increments(wrapped, 8)
    assert np.isnan(first[0]).all()
    dec = CounterDecoder(8, previous=[100, -100])
    parts = [dec.decode(wrapped[:1])[0], dec.decode(wrapped[1:])[0]]
    np.testing.assert_array_equal(np.vstack(parts), got)
    with pytest.raises(SessionError, match=r"reading 1.5 \(row 0, column 0\) is not an integer"):
        counters_to_increments([[1.5, 0.0]], 8)
    with pytest.raises(ValueError, match="counter bits must be an integer in"):
        counters_to_increments([[1.0]], 64)


@pytest.mark.parametrize("stated", [True, False])
def test_saturated_samples_are_dropped(clean, stated):
    meta, whole, runs = clean
    rows = _rows(whole, 5)
    limit = 216.0  # 2 g at 10800 pulses/s/g and 100 Hz
    c = _copy(whole)
    shock = rows[300:330]
    c.acc[shock, 0] = limit  # a shock clipped at the range for 0.3 s
    c.acc[rows[700:703], 0] = -limit
    m = dataclasses.replace(meta, extra={**meta.extra, ACCEL_RANGE_KEY: 2.0}) if stated else meta
    res = _run(m, c)
    sat = res.faults.of_kind("saturated")
    assert [(f.sample, f.count, f.axis, f.segment) for f in sat] == [
        (rows[300], 30, "acc_x", 5), (rows[700], 3, "acc_x", 5)]
    assert ("stated range" if stated else "repeated extreme value") in sat[0].detail
    assert res.faults.events["spike"] == 0 and res.faults.rejected == {5: 33}
    assert_within_3_sigma(res, runs["norm-exact"])
    assert_off(meta, c, runs["norm-exact"])


def test_a_dwell_saturated_throughout_is_refused(clean):
    meta, whole, runs = clean
    rows = _rows(whole, 7)
    c = _copy(whole)
    limit = 150.0
    c.acc[rows, 1] = np.minimum(c.acc[rows, 1], limit)
    c.acc[rows, 1] = limit
    m = dataclasses.replace(meta, extra={**meta.extra,
                                         ACCEL_RANGE_KEY: limit / (10400.0 * 0.01)})
    res = _run(m, c)
    assert list(res.faults.refused) == [7]
    assert res.faults.refused[7].startswith(f"{len(rows)} of {len(rows)} samples rejected "
                                            "(saturated")
    assert all(s.segment != 7 for s in res.segments)
    assert_within_3_sigma(res, runs["norm-exact"])


@pytest.mark.parametrize("method", METHODS)
def test_spikes_are_dropped(clean, method):
    meta, whole, runs = clean
    rng = np.random.default_rng(7)
    c = _copy(whole)
    pulses = np.hstack([c.acc, c.gyro])
    where = []
    for seg in (1, 4, 9, 13, 17, 22, 26, 29):
        rows = _rows(whole, seg)
        for i in rng.choice(rows[20:-20], 2, replace=False):
            j = int(rng.integers(6))
            pulses[i, j] += rng.choice([-1, 1]) * rng.uniform(50, 3000)
            where.append((int(i), j))
    c = Chunk(**{**vars(c), "acc": pulses[:, :3], "gyro": pulses[:, 3:]})
    res = _run(meta, c, method)
    axes = ["acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z"]
    found = sorted((f.sample, f.axis) for f in res.faults.of_kind("spike"))
    assert found == sorted((i, axes[j]) for i, j in where)
    assert res.faults.events["spike"] == 16 and not res.faults.refused
    assert_within_3_sigma(res, runs[method])
    if method == "norm-exact":
        assert_off(meta, c, runs[method])


def test_non_finite_pulses_are_rejected(clean):
    meta, whole, runs = clean
    rows = _rows(whole, 3)
    c = _copy(whole)
    c.acc[rows[10], 2] = np.nan
    c.gyro[rows[20], 0] = np.inf
    res = _run(meta, c)
    bad = res.faults.of_kind("nonfinite")
    assert [(f.sample, f.axis) for f in bad] == [(rows[10], "acc_z"), (rows[20], "gyro_x")]
    assert res.faults.rejected == {3: 2}
    assert_within_3_sigma(res, runs["norm-exact"])


def test_non_finite_times_are_dropped(clean):
    meta, whole, runs = clean
    c = _copy(whole)
    c.t_s[100] = np.nan  # in the first move
    res = _run(meta, c)
    # the row is dropped: a gap of one sample before the next
    assert [(f.kind, f.sample, f.segment) for f in res.faults.faults] == [
        ("nonfinite", 100, -1), ("gap", 101, -1)]
    assert_within_3_sigma(res, runs["norm-exact"])


def test_rate_run_cut_short_is_refused(clean):
    meta, whole, runs = clean
    rows = _rows(whole, 20)
    keep = np.ones(len(whole), bool)
    keep[rows[int(0.7 * len(rows)):]] = False  # the rig stopped after 0.7 revolutions
    c = whole[keep]
    res = _run(meta, c)
    assert list(res.faults.refused) == [20]
    assert res.faults.refused[20] == ("rate run cut short: its commanded outer angle covers "
                                      "0.7 revolutions, not a whole number")
    refusal = res.faults.of_kind("refused")[0]
    assert (refusal.sample, refusal.segment, refusal.count) == (rows[0], 20, int(0.7 * len(rows)))
    assert all(s.segment != 20 for s in res.segments)
    # the norm hardly feels the missing 0.3 revolution (the horizontal Earth rate left in
    # the mean is perpendicular to the axis), the rate-run directions do: refused anyway
    assert_within_3_sigma(res, runs["norm-exact"])


def test_dwell_cut_short_is_refused_when_the_plan_is_known(clean):
    meta, whole, runs = clean
    rows = _rows(whole, 3)
    keep = np.ones(len(whole), bool)
    keep[rows[300:]] = False
    c = whole[keep]
    res = _run(meta, c)
    assert res.faults.refused == {3: "dwell cut short: 3 s of the plan's 10 s"}
    assert_within_3_sigma(res, runs["norm-exact"])
    # without the plan a short dwell is just a short dwell: kept
    res = _run(dataclasses.replace(meta, plan=None), c)
    assert not res.faults.refused and res.segments[3].n == 300
    assert_within_3_sigma(res, runs["norm-exact"])


def test_segment_seen_twice_and_mode_against_the_plan_are_refused(clean):
    meta, whole, runs = clean
    c = _copy(whole)
    c.segment[_rows(whole, 9)] = 2  # a second "segment 2", after segments 3..8
    rows = _rows(whole, 4)
    c.mode[rows] = 1  # a dwell labelled as a rate run
    res = _run(meta, c, final=False)
    assert res.faults.refused[2] == "segment id 2 seen again after other samples"
    assert res.faults.refused[4] == "labelled rate, but step 4 of the plan is static"


def _settling(n: int, amplitude, tau_s: float, rng) -> np.ndarray:
    t = (np.arange(n) + 0.5) / 100.0
    return _quantised(np.outer(np.exp(-t / tau_s), amplitude), rng)


@pytest.mark.parametrize("method", METHODS)
def test_unsettled_dwell_head_is_trimmed(clean, method):
    meta, whole, runs = clean
    rows = _rows(whole, 4)
    c = _copy(whole)
    c.acc[rows] += _settling(len(rows), [1.0, -0.6, 0.3], 0.4, np.random.default_rng(1))
    res = _run(meta, c, method)
    (f,) = res.faults.of_kind("unsettled")
    assert (f.sample, f.segment) == (rows[0], 4) and not res.faults.refused
    assert 100 <= res.faults.trimmed[4] <= 500  # the transient: 4 tau = 1.6 s
    seg = next(s for s in res.segments if s.segment == 4)
    assert seg.n == len(rows) - res.faults.trimmed[4]
    assert_within_3_sigma(res, runs[method])
    if method == "norm-exact":
        assert_off(meta, c, runs[method])


def test_dwell_never_settled_and_unsettled_rate_run_are_refused(clean):
    meta, whole, runs = clean
    rng = np.random.default_rng(2)
    c = _copy(whole)
    rows = _rows(whole, 6)
    c.acc[rows] += _settling(len(rows), [0.5, 0.5, 0.5], 8.0, rng)
    rows = _rows(whole, 21)
    c.gyro[rows] += _settling(len(rows), [0.0, 3.0, 0.0], 1.0, rng)
    res = _run(meta, c)
    assert re.fullmatch(r"dwell not settled: settle_z [\d.]+ > threshold 6\.5, transient over "
                        "more than half of it", res.faults.refused[6])
    assert re.fullmatch(r"rate run not settled: settle_z [\d.]+ > threshold 8, transient over "
                        r"its first [\d.]+ s \(the head cannot be trimmed without breaking "
                        r"whole revolutions\)", res.faults.refused[21])
    assert sorted(res.faults.refused) == [6, 21]
    assert_within_3_sigma(res, runs["norm-exact"])


def test_report_formats_and_round_trips(clean):
    meta, whole, _ = clean
    c = _copy(whole)
    c.acc[_rows(whole, 1)[50], 0] += 1000
    guard = StreamGuard(meta, max_records=1)
    for _ in guard.filter(rechunk([c], CHUNK)):
        pass
    rep = guard.report()
    text = rep.format()
    assert text.splitlines()[0] == "stream guard: 1 spike"
    assert "spike: sample" in text and ("segment 1, acc_x): spike_z 1e+03 > threshold 8 (+1000 "
                                        "counts from the running median, robust sigma 1)") in text
    back = FaultReport.from_dict(rep.to_dict())
    assert back == rep


def test_guard_checkpoint_mid_segment_resumes_identically(clean):
    import json

    meta, whole, _ = clean
    c = _copy(whole)
    c.acc[_rows(whole, 2)[30], 1] -= 500
    chunks = list(rechunk([c], 1500))
    a = StreamGuard(meta)
    full = [x for ch in chunks for x in a.push(ch)] + a.close()
    b = StreamGuard(meta)
    first = [x for ch in chunks[:3] for x in b.push(ch)]  # sample 4500: inside segment 2
    assert b.get_state()["buffer_id"] == 2
    b = StreamGuard.from_state(meta, json.loads(json.dumps(b.get_state())))
    rest = [x for ch in chunks[3:] for x in b.push(ch)] + b.close()
    x, y = concat_chunks(full), concat_chunks(first + rest)
    for name in vars(x):
        np.testing.assert_array_equal(getattr(x, name), getattr(y, name))
    assert b.report() == a.report()


# ---------------------------------------------------------------------------------- degenerate


def _plan(statics: list[Step], rates: list[Step], name: str) -> Plan:
    return Plan(name, tuple(statics + rates))


def _simulate(plan: Plan, seed: int = 5, **config):
    sim = paper2018_simulator(np.random.default_rng(seed), plan=plan, **config)
    return sim.meta, list(sim.chunks(CHUNK))


PAPER = load_plan("paper2018")


def test_too_few_positions_is_refused():
    meta, chunks = _simulate(_plan(PAPER.static_steps[:8], PAPER.rate_steps, "eight"))
    with pytest.raises(CalibrationError, match="accelerometer: norm-exact: need at least 9 "
                                               "usable positions, got 8"):
        calibrate_stream("norm-exact", meta, chunks)


def test_coplanar_positions_are_refused_with_the_parameters():
    ring = [Step("static", alpha_deg=a, beta_deg=0.0) for a in range(0, 360, 30)]
    meta, chunks = _simulate(_plan(ring, PAPER.rate_steps, "ring"))
    with pytest.raises(CalibrationError, match=r"accelerometer: norm-exact: rank-deficient "
                                               r"plan .*not observable: .*dKx") as e:
        calibrate_stream("norm-exact", meta, chunks)
    assert "one plane" in str(e.value)


def test_no_rate_runs_is_refused():
    meta, chunks = _simulate(_plan(PAPER.static_steps, [], "static-only"))
    with pytest.raises(CalibrationError, match="gyro: the session has no rate runs"):
        calibrate_stream("norm-exact", meta, chunks)


@pytest.mark.parametrize("method", ["norm-exact", "ekf"])
def test_gyro_that_reads_zero_is_refused(clean, method):
    meta, whole, _ = clean
    c = _copy(whole)
    c.gyro[:, 1] = 0.0
    with pytest.raises(CalibrationError, match=r"implausible: gyro.dKy, gyro.yx, gyro.by: "
                                               r"gyro y reads zero over the \d+ rate runs, which "
                                               r"turn it through [\d.]+ deg/s: a dead or stuck"):
        _run(meta, c, method)


def _scaled(meta, sensor: str, factor: float):
    s = meta.scale
    scale = (PulseScale(np.asarray(s.accel_pps_per_g) * factor, s.gyro_pulses_per_arcsec)
             if sensor == "accel" else
             PulseScale(s.accel_pps_per_g, np.asarray(s.gyro_pulses_per_arcsec) * factor))
    return dataclasses.replace(meta, scale=scale)


@pytest.mark.parametrize("sensor", ["accel", "gyro"])
def test_scale_factor_off_by_10x_in_the_sidecar_is_refused(clean, sensor):
    """Every dwell (rate run) then reads a tenth of the input's norm: the guard refuses each
    segment, naming the sidecar key, and too few are left."""
    meta, whole, _ = clean
    if sensor == "accel":
        want = (r"accelerometer: norm-exact: need at least 9 usable positions, got 0; body: "
                r"needs both triads \(stream guard: 16 refused .*; refused segment\(s\) 0: "
                r"accelerometer reads a mean norm of 0.1\d* g, expected 1 g: a dead triad, or a "
                r"wrong accel_scale_pps_per_g")
    else:
        want = (r"gyro: the session has no rate runs .* \(stream guard: 14 refused .*; refused "
                r"segment\(s\) 16: gyro reads a mean norm of 0.99\d* deg/s, expected 10 deg/s: "
                r"a dead triad, or a wrong gyro_scale_pulses_per_arcsec")
    with pytest.raises(CalibrationError, match=want):
        _run(_scaled(meta, sensor, 10.0), whole)


@pytest.mark.parametrize("sensor", ["accel", "gyro"])
def test_scale_factor_off_by_30_percent_is_implausible(clean, sensor):
    """Within the guard's factor of two, the fit runs and the plausibility check refuses it."""
    meta, whole, _ = clean
    key = "accel_scale_pps_per_g" if sensor == "accel" else "gyro_scale_pulses_per_arcsec"
    with pytest.raises(CalibrationError, match=rf"implausible: {sensor}.dKx, {sensor}.dKy, "
                                               rf"{sensor}.dKz: scale-factor error "
                                               rf"(-0.2[23]\d*(, )?){{3}} beyond \+-0.2: "
                                               rf"is the sidecar's {key} right\?$"):
        _run(_scaled(meta, sensor, 1.3), whole)


def test_check_calibration_limits(clean):
    meta, _, runs = clean
    cal = runs["norm-exact"].calibration
    assert check_calibration(cal, meta, max_rate_dps=10.0) == []
    doc = cal.to_document()
    doc["accel"]["bias_g"][1] = 1.5
    doc["gyro"]["bias_deg_per_h"][2] = -40000.0  # -11 deg/s
    doc["gyro"]["misalignment_rad"]["zx"] = 0.3
    bad = Calibration.from_document(doc)
    object.__setattr__(bad.accel, "scale_factor_error", np.array([np.nan, 0.008, 0.006]))
    problems = check_calibration(bad, meta, max_rate_dps=10.0)
    text = [str(p) for p in problems]
    assert text == ["accel.dKx: not finite",
                    "gyro.zx: misalignment +0.3 rad beyond +-0.1 rad",
                    "accel.by: bias +1.5 g beyond the sensor's range 1 g",
                    "gyro.bz: bias -11.1 deg/s beyond the sensor's range 10 deg/s"]
    with pytest.raises(CalibrationError, match="implausible: accel.dKx: not finite; gyro.zx"):
        enforce(problems)
    # a stated range replaces the defaults
    wide = dataclasses.replace(meta, extra={**meta.extra, ACCEL_RANGE_KEY: 2.0,
                                            "gyro_range_dps": 400.0})
    assert [p.parameters for p in check_calibration(bad, wide)] == [("accel.dKx",),
                                                                     ("gyro.zx",)]


def test_stuck_accelerometer_axis_is_refused(clean):
    meta, whole, _ = clean
    segs = segment_stats(rechunk([whole], CHUNK), meta.sample_rate_hz)
    for s in segs:
        s.acc_sum = s.acc_sum.copy()
        s.acc_sum[2] = 1234.0 * s.n / 1000  # constant output
    (p,) = check_segments(segs, meta)
    assert p.parameters == ("accel.dKz", "accel.zx", "accel.zy", "accel.bz")
    assert p.reason.startswith("accel z hardly changes (spread")
    assert p.reason.endswith("over the 16 static dwells, which turn it through 1.85 g: a dead "
                             "or stuck channel")


def test_refusal_message_names_the_refused_segments(clean):
    meta, whole, _ = clean
    keep = np.ones(len(whole), bool)
    for seg in range(16, 22):  # six rate runs cut short: 8 remain, too few for the gyro
        rows = _rows(whole, seg)
        keep[rows[len(rows) // 2:]] = False
    with pytest.raises(CalibrationError, match=r"gyro: norm-exact: need at least 9 usable "
                                               r"positions, got 8; body: needs both triads "
                                               r"\(stream guard: 6 gap "
                                               r"\(\d+ samples\), 6 refused \(\d+ samples\); "
                                               r"refused segment\(s\) 16: rate run cut short: "
                                               r".*; and 3 more\)$"):
        _run(meta, whole[keep])


# ---------------------------------------------------------------------------------- atomic writes


class _DiskFull:
    """A file object that takes ``budget`` bytes (or characters), writes part of the next
    write and then fails as a full disk does (or raises ``error``)."""

    def __init__(self, f, budget: int, error: BaseException) -> None:
        self._f, self._left, self._error = f, budget, error

    def write(self, data):
        if len(data) > self._left:
            self._f.write(data[:self._left])
            self._left = 0
            raise self._error
        self._left -= len(data)
        return self._f.write(data)

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return self._f.__exit__(*exc)


@pytest.fixture
def disk_full(monkeypatch):
    """Every file opened by ``sysid.io.atomic`` fails after ``budget`` bytes."""
    import errno
    import os

    import sysid.io.atomic

    def arm(budget: int = 64, error: BaseException | None = None) -> None:
        real = os.fdopen
        err = error or OSError(errno.ENOSPC, "No space left on device")
        monkeypatch.setattr(sysid.io.atomic.os, "fdopen",
                            lambda fd, *a, **k: _DiskFull(real(fd, *a, **k), budget, err))

    return arm


def _writers(clean, tmp_path):
    """(name, target files, write()) for every writer of the package."""
    from sysid.analysis.compare import CompareResult, MethodRun
    from sysid.analysis.montecarlo import MonteCarloResult
    from sysid.io.logs import write_log
    from sysid.io.session import write_session
    from sysid.viz.logger import RunLogger

    meta, whole, runs = clean
    cal = runs["norm-exact"].calibration
    session = tmp_path / "s.csv"
    cmp = CompareResult(session, 840.0, None, [MethodRun("norm-exact", cal, 1.0, 0.1, 100)])
    table = {"method": np.array(["norm-exact"], object), "value": np.array([1.0])}
    mc = MonteCarloResult(table, [], [], ["norm-exact"], 1, 0)
    return [
        ("calibration", [tmp_path / "c.json"], lambda: cal.save(tmp_path / "c.json")),
        ("session", [session, session.with_suffix(".json")],
         lambda: write_session(session, meta, rechunk([whole[:5000]], 1000))),
        ("compare csv", [tmp_path / "c.csv"], lambda: cmp.write_csv(tmp_path / "c.csv")),
        ("compare figure", [tmp_path / "c.png"], lambda: cmp.plot(tmp_path / "c.png")),
        ("monte carlo table", [tmp_path / "m.parquet"], lambda: mc.write(tmp_path / "m.parquet")),
        ("rerun log", [tmp_path / "r.rrd"], lambda: RunLogger(tmp_path / "r.rrd", meta).close()),
        ("imu log", [tmp_path / "a.txt"],
         lambda: write_log(tmp_path / "a.txt", whole.t_s[:500], whole.acc[:500])),
    ]


def test_every_writer_is_atomic(clean, tmp_path, disk_full):
    """A write that fails half way (a full disk) leaves no file and no temporary; one that
    replaces a file leaves the old one whole."""
    import os

    writers = _writers(clean, tmp_path)
    for _, _, write in writers:
        write()  # a good first version
    good = {p: p.read_bytes() for _, targets, _ in writers for p in targets if p.exists()}
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    disk_full(budget=64)
    for name, targets, write in writers + _writers(clean, fresh):
        with pytest.raises(OSError):  # pyarrow and matplotlib pass the OSError on
            write()
        for p in targets:
            assert (p.read_bytes() == good[p]) if p in good else not p.exists(), (name, p)
    assert sorted(os.listdir(fresh)) == []
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]


def test_an_interrupted_save_leaves_nothing(clean, tmp_path, disk_full):
    cal = clean[2]["norm-exact"].calibration
    disk_full(budget=1000, error=KeyboardInterrupt())
    with pytest.raises(KeyboardInterrupt):
        cal.save(tmp_path / "c.json")
    assert list(tmp_path.iterdir()) == []


def test_cli_calibrate_prints_the_fault_report(clean, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the document lands in the working folder
    from sysid.cli import main
    from sysid.io.session import write_session

    meta, whole, runs = clean
    c = _copy(whole)
    i = _rows(whole, 3)[123]
    c.gyro[i, 2] += 800
    path = tmp_path / "s.csv"
    write_session(path, meta, rechunk([c], 65536))
    assert main(["calibrate", str(path)]) == 0
    out = capsys.readouterr().out
    assert "stream guard: 1 spike\n" in out
    assert re.search(rf"\n  spike: sample {i} \(t {whole.t_s[i]:.6g} s, segment 3, gyro_z\): "
                     r"spike_z 80\d > threshold 8 \(\+80\d counts from the running median", out)
    doc = Calibration.load(path.with_suffix(".norm-exact.json")).diagnostics["faults"]
    assert doc["events"]["spike"] == 1 and doc["rejected"] == {"3": 1}


# ---------------------------------------------------------------------------------- calibrated


def _clean_segments(rng, count: int, n: int, sigma: float, rate: bool = False,
                    rrw: float = 0.0, jitter: float = 0.0):
    """``count`` clean segments of ``n`` samples at 100 Hz as (X, w, pulses (count, n, 6)):
    a dwell's constant rate or a rate run's three revolutions of rotating gravity (108.37 and
    40 + 25 counts per sample), white noise of ``sigma`` counts per sample, a rate random walk
    of ``rrw`` sigma over the segment, a sample-time jitter of ``jitter`` intervals (one per
    sample, all axes); counts quantised with the fraction carried."""
    phi = 6 * np.pi * np.arange(n) / n if rate else np.zeros(n)
    level = 108.37 + (40.0 * np.cos(phi) + 25.0 * np.sin(phi) if rate else 0.0 * phi)
    x = level[:, None] + sigma * rng.standard_normal((count, n, 6))
    if rrw:
        x += np.cumsum(rrw * sigma / n * rng.standard_normal((count, n, 6)), axis=1)
    c = np.cumsum(x, axis=1) + jitter * 108.37 * rng.standard_normal((count, n, 1))
    c = np.floor(c + rng.uniform(size=(count, 1, 6)))
    pulses = np.diff(c, axis=1, prepend=0.0 * c[:, :1])
    pulses[:, 0] = np.round(x[:, 0])
    w = np.ones(n)
    X = np.column_stack([w, np.cos(phi), np.sin(phi)]) if rate else w[:, None]
    return X, w, pulses


#: The settling test on clean segments other than the thresholds were fitted on (those: the
#: paper's sensors, noise stated): noise taken from the data, 5 s to 36 s, white noise from
#: 0.05 to 3 counts per sample, drift, jitter. Before the dof-corrected statistic, without a
#: stated noise: 1.6e-2 alarms per 5 s dwell, 1.5e-3 per 10 s (24% at 2.4 s, which is now
#: not tested), and 48% at 0.1 count (the carried fraction's lag-one covariance overstated
#: the quantisation and took the white noise to 0).
SETTLE_CASES = [  # (mode, samples, sigma counts, stated, drift/jitter)
    ("dwell", 500, 0.3, False, {}), ("dwell", 1000, 0.1, False, {}),
    ("dwell", 1000, 3.0, False, {}), ("dwell", 1000, 0.3, False, {"rrw": 1.0}),
    ("dwell", 1000, 0.3, False, {"jitter": 0.01}), ("dwell", 500, 1.0, True, {}),
    ("rate", 1000, 0.3, False, {}), ("rate", 3600, 3.0, False, {"rrw": 1.0}),
    ("rate", 1000, 0.05, True, {"jitter": 0.01})]


@pytest.mark.parametrize(("mode", "n", "sigma", "stated", "extra"), SETTLE_CASES)
def test_settle_false_alarm_rate_holds_off_the_tuning_set(mode, n, sigma, stated, extra):
    """The settling statistic alone (vectorised over segments) on 1,000 clean segments per
    case: at most 4 alarms. Power of the test: at the stated rate (1e-3 a segment; Poisson
    mean 1) it passes with probability 0.996; at 1e-2 (mean 10) with 0.029."""
    from sysid.stream.guard import settle_z

    rng = np.random.default_rng([17, n, int(100 * sigma), len(extra)])
    thr = SETTLE_SIGMA_RATE if mode == "rate" else SETTLE_SIGMA
    floor = np.full(6, sigma**2 if stated else 0.0)
    alarms = 0
    for _ in range(4):
        X, w, p = _clean_segments(rng, 250, n, sigma, rate=mode == "rate", **extra)
        alarms += int(np.sum(settle_z(X, p, w, floor).max(axis=-1) > thr))
    assert alarms <= 4, alarms


@pytest.mark.parametrize("sigma", [0.05, 0.3, 3.0])
def test_spike_false_alarm_rate_holds_on_clean_segments(sigma):
    """The spike statistic alone (its floor threshold, the running median exact) on 1,000
    clean 10 s dwells of six axes: at most 4 alarms (power as above)."""
    from sysid.stream.guard import spike_z

    rng = np.random.default_rng([18, int(100 * sigma)])
    alarms = 0
    for _ in range(4):
        _, _, p = _clean_segments(rng, 250, 1000, sigma)
        z, _, _ = spike_z(p, 21)
        alarms += int(np.sum(z.max(axis=(-2, -1)) > SPIKE_SIGMA))
    assert alarms <= 4, alarms


@pytest.mark.parametrize("model", list(NOISE_MODELS))
def test_no_false_alarm_on_clean_sessions_of_every_noise_model(model):
    """Two clean paper2018 sessions (32 dwells, 28 rate runs) per noise model: no detector
    alarms, and every statistic stays below its threshold (examples/guard_rates.py measures
    3,000 segments per model). The spike threshold follows the measured tail: SPIKE_SIGMA for
    every model but heavy tails well above the quantisation (noisy-student-t3), where the
    tail fit raises it to hundreds of robust sigmas (medians measured here: 166 over the
    dwells, 352 over the rate runs; it alarmed on 68% of the dwells at 8)."""
    r = clean_rates(model, 2, seed=SEED)
    assert r.segments == {"static": 32, "rate": 28}
    measured = {"static": 166.0, "rate": 352.0}
    for mode in ("static", "rate"):
        assert not any(r.alarms[mode].values()), (mode, r.alarms[mode])
        v = r.values[mode]
        settle = SETTLE_SIGMA_RATE if mode == "rate" else SETTLE_SIGMA
        assert np.nanmax(v["settle_z"]) < settle and np.nanmax(v["gap_steps"]) < GAP_FACTOR
        assert np.nanmax(v["range_fraction"]) < 1.0
        thr = np.array(v["spike_threshold"])
        assert np.max(np.array(v["spike_z"]) / thr) < 1.0
        if model == "noisy-student-t3":
            assert measured[mode] / 3 <= np.median(thr) <= 3 * measured[mode]
        else:
            assert np.all(thr == SPIKE_SIGMA)


def test_the_spike_threshold_follows_the_tail():
    """spike_threshold on exceedance counts: a normal tail and a plateau of spikes keep the
    floor; a Student-t-like tail (counts falling 8-10x per octave) gives the power-law
    extrapolation from its top octave to half the 1e-3 budget per triad."""
    from sysid.stream.guard import spike_threshold

    seen, n = 200_000, 3000
    normal = seen * np.array([math.erfc(x / math.sqrt(2)) for x in 2.0 ** np.arange(11)])
    assert spike_threshold(seen, np.round(normal), normal, n, 8.0) == 8.0
    spikes = np.array([20, 20, 20, 20, 20, 20, 20, 19, 15, 8, 2], float)  # 20, up to 2000
    assert spike_threshold(seen, np.round(normal) + spikes, normal, n, 8.0) == 8.0
    quantised = np.array([3000, 20, 20, 20, 20, 20, 20, 19, 15, 8, 2], float)  # sigma 0
    assert spike_threshold(seen, quantised, np.zeros(11), n, 8.0) == 8.0
    tail = np.array([30000, 8000, 1000, 110, 12, 1, 0, 0, 0, 0, 0], float)
    upper = 11 + 2 * math.sqrt(11)  # in (16, 32]; alpha from 98 in (8, 16] and 11, both moved
    alpha = math.log2((98 - 2 * math.sqrt(98)) / upper)
    want = 16 * (upper / (1 - 2**-alpha) / seen / (1e-3 / (2 * n))) ** (1 / alpha)
    assert spike_threshold(seen, tail, np.zeros(11), n, 8.0) == pytest.approx(want)
    assert 2.1 < alpha < 2.3 and 200 < want < 400


@pytest.mark.parametrize("model", ["white", "noisy"])
def test_each_injected_fault_kind_is_detected(model):
    """A 30-count spike, five lost rows, 20 samples at the range, a settling transient of
    tau 0.5 s: each detected in dwells and rate runs. Not asserted: the transient in a rate
    run of the noisy sensor (2 counts per sample on a 1-count noise: below the rate-run
    threshold, which is set high because a rate run cannot be trimmed; guard_rates.py
    measures its detection rate)."""
    d = detection_rates(model, 3, seed=SEED)
    for fault, modes in d.items():
        for mode, (hit, n) in modes.items():
            assert n == 3
            if (model, fault, mode) != ("noisy", "transient", "rate"):
                assert hit == 3, (fault, mode, hit)


def test_the_local_median_is_the_running_median_where_it_matters():
    """The guard's local level: on a smooth signal (a rate run's rotating gravity, 1-count
    noise) as close to the signal as scipy's running median (RMS 0.26 against 0.30 counts,
    measured); across a step and a clipped shock it is the running median exactly (the bends
    go to the rank filter); a spike does not move it."""
    from scipy.ndimage import median_filter

    from sysid.stream.guard import _running_median

    rng = np.random.default_rng(4)
    t = np.arange(3600) / 100.0
    signal = 108.0 * np.cos(np.deg2rad(10.0) * t)[:, None] * np.ones((1, 2))
    smooth = signal + rng.normal(size=(3600, 2))
    exact = median_filter(smooth, size=(21, 1), mode="mirror")
    rms_new, rms_exact = (np.sqrt(np.mean((x - signal) ** 2))
                          for x in (_running_median(smooth, 21), exact))
    assert 0.6 * rms_exact < rms_new < 1.05 * rms_exact
    assert np.max(np.abs(_running_median(smooth, 21) - signal)) < 1.6
    edgy = np.round(smooth)
    edgy[1000:, 0] += 50.0  # a step
    edgy[2000:2030, 1] = 150.0  # a clipped shock
    level = _running_median(edgy, 21)
    exact = median_filter(edgy, size=(21, 1), mode="mirror")
    for col, rows in ((0, slice(980, 1020)), (1, slice(1980, 2050))):
        np.testing.assert_array_equal(level[rows, col], exact[rows, col])
    spiked = edgy.copy()
    spiked[500, 0] += 1000.0
    assert np.max(np.abs(_running_median(spiked, 21)[490:511, 0] - level[490:511, 0])) <= 1.0
