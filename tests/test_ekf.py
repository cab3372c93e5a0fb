"""The EKF on the streaming API: agreement with norm-exact, NEES consistency over a seeded Monte
Carlo, checkpoint/resume, chunk-size independence, gating, filterpy reference vs fast path."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scipy.stats import chi2

from sysid.estimators import make_estimator, restore_estimator
from sysid.estimators.norm.batch import calibrate_segments
from sysid.estimators.norm.ekf import BLOCKS, EkfEstimator
from sysid.io.calibration import PARAMETER_NAMES, SENSOR_PARAMETERS, Calibration
from sysid.model.chunk import STATIC, Chunk, SessionMeta, rechunk
from sysid.model.errors import CalibrationError
from sysid.model.plans import Plan, load_plan
from sysid.stream.segments import segment_stats
from sysid.stream.simulate import paper2018_simulator


def values(cal: Calibration, names=PARAMETER_NAMES) -> np.ndarray:
    v = cal.values()
    return np.array([v[n] for n in names])


def sigmas(cal: Calibration, names=PARAMETER_NAMES) -> np.ndarray:
    s = cal.sigmas()
    return np.array([s[n] for n in names])


def run(est: EkfEstimator, whole: Chunk, size: int = 1000, finish: bool = True) -> EkfEstimator:
    for c in rechunk([whole], size):
        est.update(c)
    if finish:
        est.finish()
    return est


def short_plan(**rate) -> Plan:
    """icosahedron12 with 1 s dwells and 90 deg/s rate runs (4 s per revolution)."""
    base = load_plan("icosahedron12")
    steps = tuple(dataclasses.replace(s, dwell_s=1.0) if s.mode == "static"
                  else dataclasses.replace(s, rate_dps=rate.get("rate_dps", 90.0))
                  for s in base.steps)
    return Plan("short", steps)


def simulate_short(seed: int, plan: Plan | None = None):
    sim = paper2018_simulator(np.random.default_rng(seed), plan=plan or short_plan(),
                              slew_rate_dps=360.0, slew_accel_dps2=720.0, settle_s=0.1)
    return sim.meta, sim.run()


@pytest.fixture(scope="module")
def paper() -> tuple[SessionMeta, Chunk, list]:
    sim = paper2018_simulator(np.random.default_rng(11))
    whole = sim.run()
    return sim.meta, whole, segment_stats(rechunk([whole], 10_000), sim.meta.sample_rate_hz)


@pytest.fixture(scope="module")
def paper_ekf(paper) -> EkfEstimator:
    meta, whole, _ = paper
    return run(EkfEstimator(meta), whole)


@pytest.fixture(scope="module")
def short() -> tuple[SessionMeta, Chunk]:
    return simulate_short(5)


def test_end_of_paper_session_agrees_with_norm_exact(paper, paper_ekf):
    meta, _, segs = paper
    ref = calibrate_segments(segs, meta, "norm-exact")
    cal = paper_ekf.estimate()
    z = (values(cal, SENSOR_PARAMETERS) - values(ref, SENSOR_PARAMETERS)) / sigmas(
        ref, SENSOR_PARAMETERS)
    # measured: 0.0066 sigma and 0.70% on sigma (stated densities); about 3x that
    assert np.all(np.abs(z) < 0.02), dict(zip(SENSOR_PARAMETERS, z.round(4), strict=True))
    ratio = sigmas(cal, SENSOR_PARAMETERS) / sigmas(ref, SENSOR_PARAMETERS)
    assert np.all(np.abs(ratio - 1) < 0.021), dict(zip(SENSOR_PARAMETERS, ratio, strict=True))
    assert cal.method == "ekf" and "unobservable" not in cal.diagnostics
    assert np.all(np.isfinite(values(cal)))  # body frame filled by the batch unification
    assert cal.diagnostics["unification"]["source"] == "batch unification on the EKF triads"
    assert cal.diagnostics["unification"]["variant"] == ref.diagnostics["unification"]["variant"]
    assert cal.diagnostics["gated"]["count"] == 0
    assert cal.diagnostics["filter"]["updates"] == {"accel": 16, "gyro": 14}
    # the fit statistic at the filter's K is batch's (algebraic and orthogonal residuals agree
    # to first order)
    for sensor in ("accel", "gyro"):
        fit, ref_fit = cal.fit_check(sensor), ref.fit_check(sensor)
        assert fit is not None and ref_fit is not None and fit.dof == ref_fit.dof
        assert fit.chi2 == pytest.approx(ref_fit.chi2, rel=0.01)


def test_with_noise_from_the_data_the_final_estimate_is_norm_exacts(unstated):
    """Issue 13 item 5: no densities in the sidecar (noise from the data), random truth. The
    provisional weights differ (up to 1 sigma before); finish() re-weights every update with
    the final noise. Measured over the three sessions: 0.028 sigma and 0.8% on sigma."""
    meta, chunks, ref = unstated
    est = EkfEstimator(meta)
    for c in chunks:
        est.update(c)
    assert est.estimate(body=False).diagnostics["noise"]["weights"].startswith("provisional")
    est.finish()
    cal = est.estimate()
    names = [n for n in PARAMETER_NAMES if "tilt" not in n and np.isfinite(ref.sigmas()[n])]
    z = (values(cal, names) - values(ref, names)) / sigmas(ref, names)
    assert np.all(np.abs(z) < 0.08), dict(zip(names, z.round(3), strict=True))
    ratio = sigmas(cal, names) / sigmas(ref, names)
    assert np.all(np.abs(ratio - 1) < 0.025), dict(zip(names, ratio.round(4), strict=True))
    assert cal.diagnostics["noise"]["source"] == "data"
    assert cal.diagnostics["noise"]["weights"].startswith("final")
    back = restore_estimator(json.loads(json.dumps(est.get_state())))
    np.testing.assert_array_equal(values(back.estimate()), values(cal))


def test_filterpy_reference_path_is_identical_to_the_fast_path(short):
    # ``fast`` selects how the per-sample preview of ``trace=True`` is computed, so both run
    # traced over a whole session: every sample's provisional state, static and rate runs
    meta, whole = short
    ests = {"fast": EkfEstimator(meta, trace=True), "ref": EkfEstimator(meta, fast=False,
                                                                        trace=True)}
    traces: dict[str, list[np.ndarray]] = {k: [] for k in ests}
    for c in rechunk([whole], 700):
        for k, est in ests.items():
            est.update(c)
            traces[k].append(est.last_trace)
    a, b = (np.vstack(traces[k]) for k in ("fast", "ref"))
    assert a.shape == (len(whole), 18)
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    # the preview moves sample by sample (in both blocks), so the comparison has content
    moved = np.any(np.nan_to_num(np.diff(b, axis=0)) != 0, axis=1)
    assert moved.mean() > 0.5, moved.mean()
    assert np.isfinite(b[-1]).all()
    diff = np.linalg.norm(np.nan_to_num(a - b), axis=1) / np.linalg.norm(np.nan_to_num(b), axis=1)
    assert diff.max() < 1e-12, diff.max()
    for est in ests.values():
        est.finish()
    np.testing.assert_allclose(values(ests["fast"].estimate()), values(ests["ref"].estimate()),
                               rtol=1e-12)
    path = ests["ref"].estimate(body=False).diagnostics["filter"]["path"]
    assert path.startswith("filterpy ExtendedKalmanFilter (committed") and "one update per" in path
    assert "numpy, vectorised" in ests["fast"].estimate(body=False).diagnostics["filter"]["path"]


def test_monte_carlo_nees_inside_the_chi2_bounds():
    runs, nees = 50, []
    for seed in range(runs):
        sim = paper2018_simulator(np.random.default_rng(seed))
        truth = np.concatenate([sim.truth.accel.to_vector(), sim.truth.gyro.to_vector()])
        est = EkfEstimator(sim.meta)
        row = []
        for seg in segment_stats(sim.chunks(), sim.meta.sample_rate_hz):
            est.update_segment(seg)
            p, cov = est.parameters()
            e = p - truth
            row.append(e @ np.linalg.solve(cov, e))
        nees.append(row)
    mean = np.mean(nees, axis=0)
    lo, hi = chi2.ppf([0.025, 0.975], 18 * runs) / runs
    assert lo < mean[-1] < hi, (lo, mean[-1], hi)
    assert np.all(mean < hi), mean.round(2)


def test_update_segment_equals_feeding_the_samples(paper, paper_ekf):
    meta, _, segs = paper
    est = EkfEstimator(meta)
    for seg in segs:
        est.update_segment(seg)
    np.testing.assert_allclose(est.state_vector()[0], paper_ekf.state_vector()[0], rtol=1e-12)
    with pytest.raises(ValueError, match="a segment of the sample stream is open"):
        e2 = EkfEstimator(meta)
        e2.update(paper[1][:500])
        e2.update_segment(segs[0])


def test_checkpoint_mid_segment_resumes_to_the_identical_result(paper, paper_ekf):
    meta, whole, _ = paper
    dwell10 = np.flatnonzero((whole.segment == 9) & (whole.mode == STATIC))
    cut = int(dwell10[len(dwell10) // 2])  # half-way through the 10th dwell
    est = EkfEstimator(meta)
    run(est, whole[:cut], size=997, finish=False)
    state = json.loads(json.dumps(est.get_state()))
    assert state["method"] == "ekf" and state["meta"]["latitude_deg"] == meta.latitude_deg
    resumed = restore_estimator(state)
    assert isinstance(resumed, EkfEstimator)
    np.testing.assert_array_equal(values(resumed.estimate(body=False)),
                                  values(est.estimate(body=False)))
    for e in (est, resumed):
        run(e, whole[cut:], size=997)
    a, b = est.estimate(), resumed.estimate()
    np.testing.assert_array_equal(values(a), values(b))
    np.testing.assert_array_equal(sigmas(a), sigmas(b))
    np.testing.assert_allclose(values(a, SENSOR_PARAMETERS),  # other chunking, same result
                               values(paper_ekf.estimate(), SENSOR_PARAMETERS), rtol=1e-12)


def test_chunk_sizes_1_7_and_1000_give_the_same_result(short):
    meta, whole = short
    cals = {n: run(EkfEstimator(meta), whole, size=n).estimate() for n in (1, 7, 1000)}
    assert "unobservable" not in cals[1000].diagnostics
    for n in (1, 7):
        np.testing.assert_allclose(values(cals[n]), values(cals[1000]), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(sigmas(cals[n]), sigmas(cals[1000]), rtol=1e-9)


def _with_outlier(whole: Chunk, meta: SessionMeta, segment: int, bias_g: float) -> Chunk:
    """A copy of the stream with a bias step of bias_g on the x accelerometer over the whole
    dwell ``segment`` (integer pulses, fraction carried)."""
    out = Chunk(**{f: np.array(getattr(whole, f)) for f in Chunk.__dataclass_fields__})
    idx = np.flatnonzero((whole.segment == segment) & (whole.mode == STATIC))
    per_sample = bias_g * meta.scale.accel_pps_per_g[0] / meta.sample_rate_hz
    out.acc[idx, 0] += np.diff(np.floor(np.arange(len(idx) + 1) * per_sample))
    return out


def test_outlier_dwell_is_gated_and_both_paths_agree(paper):
    meta, whole, segs = paper
    bad = _with_outlier(whole, meta, segment=10, bias_g=1e-3)
    fast, ref = EkfEstimator(meta), EkfEstimator(meta, fast=False)
    # stream to shortly before the outlier, then record the per-sample provisional states
    start = int(np.flatnonzero(whole.segment == 10)[0]) - 300
    stop = int(np.flatnonzero(whole.segment == 11)[0]) + 200
    traces = []
    for est in (fast, ref):
        run(est, bad[:start], finish=False)
        est.trace = True
        rows = []
        for c in rechunk([bad[start:stop]], 250):
            est.update(c)
            rows.append(est.last_trace)
        traces.append(np.vstack(rows))
        np.testing.assert_array_equal(est.last_trace[-1], est.state_vector()[0])
        est.trace = False
        run(est, bad[stop:])
    a, b = traces
    assert a.shape == (stop - start, 18)
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    diff = np.linalg.norm(np.nan_to_num(a - b), axis=1) / np.linalg.norm(np.nan_to_num(b), axis=1)
    assert diff.max() < 1e-12
    cal, cal_ref = fast.estimate(), ref.estimate()
    gated = cal.diagnostics["gated"]
    n10 = next(s.n for s in segs if s.segment == 10)
    assert gated["count"] == 1 and gated["samples"] == n10
    (g,) = cal.diagnostics["rejections"]
    assert (g.segment, g.sensor, g.status, g.quantity) == (10, "accel", "gated", "nis")
    assert g.value > g.gate == gated["threshold_nis"] and g.samples == n10
    assert gated["threshold_nis"] == pytest.approx(chi2.ppf(0.9999, 1))
    assert cal_ref.diagnostics["gated"] == gated
    assert cal_ref.diagnostics["rejections"] == cal.diagnostics["rejections"]
    np.testing.assert_allclose(values(cal), values(cal_ref), rtol=1e-12)
    # what is left agrees with norm-exact on the clean segments without the outlier
    clean = calibrate_segments([s for s in segs if s.segment != 10], meta)
    z = (values(cal, SENSOR_PARAMETERS) - values(clean, SENSOR_PARAMETERS)) / sigmas(
        clean, SENSOR_PARAMETERS)
    assert np.all(np.abs(z) < 0.5)


def test_partial_and_provisional_estimates(paper):
    meta, whole, segs = paper
    after5 = int(np.flatnonzero(whole.segment == 5)[0])
    est = run(EkfEstimator(meta), whole[:after5], finish=False)
    cal = est.estimate()
    why = {u.what: u.reason for u in cal.unobservable}
    assert why["accel"] == "5 dwells applied so far; the norm observation needs at least 9"
    assert why["gyro"].startswith("no rate run yet")
    assert "body" in why and np.all(np.isnan(values(cal)))
    assert np.all(np.isnan(est.state_vector()[0][BLOCKS["gyro"]]))
    # mid-dwell 10: the open segment is applied provisionally, never committed
    mid = int(np.flatnonzero(whole.segment == 9)[500])
    run(est, whole[after5:mid], finish=False)
    committed = EkfEstimator(meta)
    for seg in segs[:9]:
        committed.update_segment(seg)
    cal = est.estimate(body=False)
    assert cal.diagnostics["provisional"]["applied"] and \
        cal.diagnostics["provisional"]["segment"] == 9
    assert cal.diagnostics["filter"]["updates"]["accel"] == 10
    assert np.all(np.isfinite(values(cal, SENSOR_PARAMETERS[:9])))
    x_prov, x_comm = est.state_vector()[0], committed.state_vector()[0]
    assert not np.allclose(x_prov[:9], x_comm[:9], rtol=1e-12, atol=0)
    # never committed: once dwell 10 completes, the state is that of the ten segments
    run(est, whole[mid:int(np.flatnonzero(whole.segment == 10)[0])], finish=False)
    committed.update_segment(segs[9])
    np.testing.assert_allclose(est.state_vector()[0], committed.state_vector()[0], rtol=1e-12)


def test_refuses_rate_runs_at_different_rates():
    plan = short_plan()
    steps = list(plan.steps)
    k = next(i for i, s in enumerate(steps) if s.mode == "rate")
    steps[k + 1] = dataclasses.replace(steps[k + 1], rate_dps=45.0)
    meta, whole = simulate_short(1, Plan("mixed", tuple(steps)))
    with pytest.raises(CalibrationError, match="every gyro norm run must turn at the same rate"):
        run(EkfEstimator(meta), whole)


def test_data_noise_waits_for_an_estimate(short):
    meta, whole = short
    # 1 s dwells are single 100-sample blocks: the dwells give no noise estimate at all
    est = run(EkfEstimator(meta, noise="data"), whole)
    cal = est.estimate()
    assert {u.what: u.reason for u in cal.unobservable}["noise"].startswith("segments too short")
    assert cal.diagnostics["filter"]["pending_segments"] == len(est.segments)
    # 20-sample blocks: from the first dwell on
    est = run(EkfEstimator(meta, noise="data", block_samples=20), whole)
    cal = est.estimate()
    assert cal.diagnostics["noise"]["source"] == "data"
    assert "unobservable" not in cal.diagnostics
    assert cal.diagnostics["filter"]["pending_segments"] == 0


def test_process_noise_same_in_both_paths_and_inflates_sigma(short):
    meta, whole = short
    a = run(EkfEstimator(meta, process_noise=1e-14), whole)
    b = run(EkfEstimator(meta, process_noise=1e-14, fast=False), whole)
    for u, v in zip(a.state_vector(), b.state_vector(), strict=True):
        np.testing.assert_allclose(u, v, rtol=1e-12, atol=0)
    plain = run(EkfEstimator(meta), whole)
    assert np.all(np.diag(a.state_vector()[1]) > np.diag(plain.state_vector()[1]))


def test_constructor_checks(short):
    meta, _ = short
    with pytest.raises(ValueError, match="noise source must be one of"):
        EkfEstimator(meta, noise="loud")
    with pytest.raises(ValueError, match="gate_probability must be in"):
        EkfEstimator(meta, gate_probability=0.0)
    with pytest.raises(ValueError, match="process_noise must be finite and >= 0"):
        EkfEstimator(meta, process_noise=-1.0)
    opts = EkfEstimator(meta, process_noise=1e-14).estimate(body=False).diagnostics["options"]
    assert opts["process_noise"] == [1e-14] * 18 and opts["fast"] is True
    quiet = dataclasses.replace(meta, extra={})
    with pytest.raises(CalibrationError, match="states no noise densities"):
        EkfEstimator(quiet, noise="stated")
    est = make_estimator("ekf", meta, noise="stated")
    assert isinstance(est, EkfEstimator) and est.noise == "stated"


def test_cli_calibrate_with_the_ekf(short, tmp_path, capsys, monkeypatch):
    from sysid.cli import main

    monkeypatch.chdir(tmp_path)  # the document lands in the working folder
    from sysid.io.session import write_session

    meta, whole = short
    path = tmp_path / "s.csv"
    write_session(path, meta, rechunk([whole], 4096))
    assert main(["calibrate", str(path), "--method", "ekf"]) == 0
    doc = Calibration.load(tmp_path / "s.ekf.json")
    assert doc.method == "ekf"
    assert "accel.dKx" in capsys.readouterr().out
