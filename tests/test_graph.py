"""The GTSAM factor graph: agreement with norm-exact, incremental = batch, analytic Jacobians,
NEES over a seeded Monte Carlo, the robust loss against a contaminated dwell, checkpoints, and
what is unobservable."""

from __future__ import annotations

import json
from dataclasses import replace

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

from sysid.estimators import make_estimator, restore_estimator
from sysid.estimators.norm import graph as G  # noqa: N812
from sysid.estimators.norm.batch import calibrate_segments
from sysid.estimators.norm.graph import unification
from sysid.estimators.norm.triad import MIN_POSITIONS
from sysid.estimators.runner import run_estimator
from sysid.estimators.shared import graphs
from sysid.estimators.shared.lsq import numeric_jacobian
from sysid.estimators.shared.noise import noise_for
from sysid.io.calibration import PARAMETER_NAMES, SENSOR_PARAMETERS
from sysid.model.chunk import RATE, STATIC, Chunk, concat_chunks
from sysid.model.errors import CalibrationError, ConfigError
from sysid.model.frames import exp_so3
from sysid.model.plans import load_plan
from sysid.stream.segments import SegmentArrays, segment_stats
from sysid.stream.simulate import paper2018_simulator

BODY = [n for n in PARAMETER_NAMES if n.startswith("body.")]


@pytest.fixture(scope="module")
def session():
    """(meta, chunks, segment statistics) of a paper2018 session, seed 3."""
    sim = paper2018_simulator(np.random.default_rng(3))
    chunks = list(sim.chunks(5000))
    return sim.meta, chunks, segment_stats(chunks, sim.meta.sample_rate_hz)


@pytest.fixture(scope="module")
def batch(session):
    meta, _, segs = session
    return G.calibrate_graph(segs, meta)


def stream(est, chunks: list[Chunk]):
    for c in chunks:
        est.update(c)
    est.finish()
    return est


def z_diff(a, b, names) -> dict[str, float]:
    """(a - b) / sigma_b per name."""
    va, vb, sb = a.values(), b.values(), b.sigmas()
    return {n: (va[n] - vb[n]) / sb[n] for n in names}


def sigma_ratio(a, b, names) -> dict[str, float]:
    sa, sb = a.sigmas(), b.sigmas()
    return {n: sa[n] / sb[n] for n in names}


# -- agreement ------------------------------------------------------------------------------

def test_batch_graph_reproduces_norm_exact(session, batch):
    meta, _, segs = session
    ne = calibrate_segments(segs, meta, "norm-exact")
    dz = z_diff(batch, ne, SENSOR_PARAMETERS)
    assert max(abs(v) for v in dz.values()) < 0.01, dz
    ratio = sigma_ratio(batch, ne, SENSOR_PARAMETERS)
    assert all(abs(r - 1) < 0.05 for r in ratio.values()), ratio
    # the two-stage unification: same residuals, full (not diagonal) noise weighting
    # and the same turntable error model (unify.turntable_covariance), but the graph weights
    # the four Table 2 dwells by that full covariance where norm-exact weights them by the
    # noise and carries the turntable in a sandwich covariance: the per-gimbal angle errors
    # leave the direction of tilt_y0 out, so its GLS sigma is 0.126x norm-exact's (measured)
    dz = z_diff(batch, ne, BODY)
    assert max(abs(v) for v in dz.values()) < 0.2, dz
    ratio = sigma_ratio(batch, ne, [n for n in BODY if n != "body.tilt_y0"])
    assert all(abs(r - 1) < 0.05 for r in ratio.values()), ratio
    assert 0.04 < sigma_ratio(batch, ne, ["body.tilt_y0"])["body.tilt_y0"] < 0.4
    assert batch.diagnostics["unification"]["formulation"] == "two-stage"
    assert batch.diagnostics["unification"]["turntable"] == ne.diagnostics["unification"][
        "turntable"]
    assert "unobservable" not in batch.diagnostics and batch.unobservable == []
    assert batch.diagnostics["accel_fit"].dof == 16 - 9


@pytest.mark.parametrize("options", [{}, {"window": 4}, {"tol": 1e-6, "max_steps": 1}])
def test_incremental_after_last_segment_matches_batch(session, batch, options):
    meta, chunks, _ = session
    est = stream(G.IncrementalGraphEstimator(meta, **options), chunks)
    cal = est.estimate()
    dz = z_diff(cal, batch, PARAMETER_NAMES)
    assert max(abs(v) for v in dz.values()) < 0.1, dz
    ratio = sigma_ratio(cal, batch, PARAMETER_NAMES)
    assert all(abs(r - 1) < 0.01 for r in ratio.values()), ratio
    live = cal.diagnostics["graph"]["live_factors"]
    assert max(live.values()) <= max(options.get("window", 1), 1)
    assert cal.diagnostics["accel_fit"].chi2 == pytest.approx(
        batch.diagnostics["accel_fit"].chi2, rel=0.02)


def test_incremental_graph_stays_bounded_on_a_long_stream():
    sim = paper2018_simulator(np.random.default_rng(5), plan=load_plan("icosahedron12").repeated(3))
    chunks = list(sim.chunks(3000))
    est = G.IncrementalGraphEstimator(sim.meta)
    sizes = []
    for c in chunks:
        if est.update(c):
            sizes.append(est._isam.getFactorsUnsafe().nrFactors())
    est.finish()
    # a summary prior and one live factor per triad, whatever the length of the stream
    assert max(sizes[24:]) == 4
    segs = segment_stats(chunks, sim.meta.sample_rate_hz)
    dz = z_diff(est.estimate(body=False), G.calibrate_graph(segs, sim.meta, body=False),
                SENSOR_PARAMETERS)
    assert max(abs(v) for v in dz.values()) < 0.1, dz


def test_incremental_summary_is_gtsams_linear_container(session):
    meta, chunks, _ = session
    est = stream(G.IncrementalGraphEstimator(meta), chunks[:8])
    graph = est._isam.getFactorsUnsafe()
    for s in G.SENSORS:
        tr = est._tracks[s]
        if tr.prior_index is not None:
            assert isinstance(graph.at(tr.prior_index), gtsam.LinearContainerFactor)
    assert any(est._tracks[s].prior_index is not None for s in G.SENSORS)


@pytest.mark.parametrize("method", ["graph", "graph-incremental"])
def test_with_noise_from_the_data_the_final_graph_estimate_is_norm_exacts(unstated, method):
    """Issue 13 item 5: no densities in the sidecar, random truth; the final estimate uses the
    final noise (graph-incremental re-weights its factors at finish()). Measured over the
    three sessions: sensors 0.003 sigma and 1.2e-6 on sigma; body 0.026 sigma and 1.7%
    (the graph's own two-stage unification)."""
    meta, chunks, ref = unstated
    cal = run_estimator(make_estimator(method, meta), chunks, guard=False).calibration
    dz = z_diff(cal, ref, SENSOR_PARAMETERS)
    assert max(abs(v) for v in dz.values()) < 0.01, dz
    ratio = sigma_ratio(cal, ref, SENSOR_PARAMETERS)
    assert all(abs(r - 1) < 1e-5 for r in ratio.values()), ratio
    # dodecahedron20 has no Table 2 dwells: its body values are M_g only
    body = [n for n in BODY if "tilt" not in n and np.isfinite(ref.sigmas()[n])]
    assert len(body) >= 6
    dz = z_diff(cal, ref, body)
    assert max(abs(v) for v in dz.values()) < 0.08, dz
    ratio = sigma_ratio(cal, ref, body)
    assert all(abs(r - 1) < 0.05 for r in ratio.values()), ratio
    assert cal.diagnostics["noise"]["source"] == "data"
    assert cal.diagnostics["noise"]["weights"].startswith("final")
    assert all(c.converged for c in cal.diagnostics["convergence"])


def _nine_dwell_session(seed: int):
    """paper2018 with only its first 9 dwells (exactly the 9 parameters), random truth."""
    from sysid.model.plans import Plan
    from sysid.model.sensors import ImuModel, ImuPrior

    steps, dwells = [], 0
    for st in load_plan("paper2018").steps:
        dwells += st.mode == "static"
        if st.mode != "static" or dwells <= 9:
            steps.append(st)
    rng = np.random.default_rng(seed)
    prior = ImuPrior()
    truth = ImuModel(prior.accel.draw(rng), prior.gyro.draw(rng), rng.normal(0, 3e-3, 3),
                     rng.normal(0, 3e-3, 3))
    sim = paper2018_simulator(rng, truth=truth, plan=Plan("nine-dwells", tuple(steps)))
    return sim.meta, list(sim.chunks(5000))


def test_nine_dwells_lm_runs_to_convergence_and_incremental_agrees():
    """Issue 13 item 8: at exactly 9 dwells LM needs 52 iterations here (it stopped at a cap of
    50 before, unchecked). Measured: graph-incremental within 0.0057 sigma and 0.71% on sigma
    of the converged batch graph."""
    meta, chunks = _nine_dwell_session(2)
    batch = stream(G.GraphEstimator(meta), chunks).estimate(body=False)
    (conv,) = batch.diagnostics["convergence"]
    assert conv.converged and 50 < conv.iterations < G.LM_MAX_ITERATIONS, conv
    assert conv.last_step_sigma < G.CONVERGED_SIGMA
    inc = stream(G.IncrementalGraphEstimator(meta), chunks).estimate(body=False)
    assert inc.diagnostics["convergence"][0].converged
    dz = z_diff(inc, batch, SENSOR_PARAMETERS)
    assert max(abs(v) for v in dz.values()) < 0.02, dz
    ratio = sigma_ratio(inc, batch, SENSOR_PARAMETERS)
    assert all(abs(r - 1) < 0.021 for r in ratio.values()), ratio


def test_lm_that_does_not_converge_is_refused(monkeypatch):
    meta, chunks = _nine_dwell_session(2)
    segs = segment_stats(chunks, meta.sample_rate_hz)
    monkeypatch.setattr(graphs, "LM_MAX_ITERATIONS", 10)
    cal = G.calibrate_graph(segs, meta, body=False)
    (conv,) = cal.diagnostics["convergence"]
    assert not conv.converged and conv.iterations == 10
    (why,) = [u.reason for u in cal.unobservable if u.what == "convergence"]
    assert "did not converge in 10 iterations" in why
    with pytest.raises(CalibrationError, match=r"graph: Levenberg-Marquardt did not converge "
                                                r"in 10 iterations \(pending step"):
        G.calibrate_graph(segs, meta, body=False, partial=False)
    with pytest.raises(CalibrationError, match="did not converge"):
        run_estimator(G.GraphEstimator(meta), chunks, guard=False)


def test_joint_graph_option(session, batch):
    meta, _, segs = session
    joint = G.calibrate_graph(segs, meta, joint=True)
    assert joint.diagnostics["unification"]["formulation"] == "joint"
    # the rate runs' accelerometer outputs inform the accelerometer triad: smaller sigmas
    ratio = sigma_ratio(joint, batch, SENSOR_PARAMETERS[:9])
    assert all(r < 0.8 for r in ratio.values()), ratio
    assert max(abs(v) for v in z_diff(joint, batch, SENSOR_PARAMETERS[:9]).values()) < 4
    # the gyro triad sees no more data
    assert all(abs(r - 1) < 0.01 for r in sigma_ratio(joint, batch, SENSOR_PARAMETERS[9:]).values())


# -- analytic Jacobians ---------------------------------------------------------------------

def _triads(rng):
    truth = paper2018_simulator(rng).truth
    return truth.accel.to_vector(), truth.gyro.to_vector()


def _check(fn, args, steps, rtol=1e-6):
    """Each analytic Jacobian of fn(*args) against central differences."""
    _, Hs = fn(*args)
    assert len(Hs) == len(steps)
    for i, step in enumerate(steps):
        def f(v, i=i):
            a = list(args)
            a[i] = v
            return fn(*a)[0]

        num = numeric_jacobian(f, args[i], step)
        assert Hs[i].ndim == 2 and Hs[i].shape == num.shape
        scale = np.max(np.abs(num)) + 1e-300
        np.testing.assert_allclose(Hs[i], num, rtol=0, atol=rtol * scale, err_msg=f"block {i}")


def test_angle_free_factor_jacobian_matches_central_differences():
    pa, pg = _triads(np.random.default_rng(0))
    C0 = exp_so3([0.01, -0.02, 0.005])
    q = np.array([2e-3, -1e-3, 3e-3, 0.02, -0.01, 0.03])  # phi far from 0: exercises J_r
    acc, gyro = np.array([1.0, -6.5, 7.2]), np.array([0.09, 0.11, -0.07])
    _check(lambda a, b, qq: G.angle_free_error(a, b, qq, acc, gyro, 0.17, C0, 9.8),
           [pa, pg, q], [G.UNITS["accel"], G.UNITS["gyro"], G.UNIFY_UNIT])


def test_attitude_factor_jacobian_matches_central_differences():
    pa, _ = _triads(np.random.default_rng(0))
    v = np.array([3e-3, 5e-4, -1.5e-3, 2e-4, -3e-4])
    acc = np.array([0.05, -0.3, 9.7])
    for alpha, gamma in [(0.0, 0.0), (np.pi / 2, 0.0), (0.0, np.pi), (np.pi / 2, np.pi)]:
        _check(lambda a, vv, al=alpha, ga=gamma: G.attitude_error(a, vv, acc, al, ga, 9.8),
               [pa, v], [G.UNITS["accel"], G.ATTITUDE_UNIT])


def _whitened_check(factor, values, keys_units):
    """The gtsam-linearised (whitened, key-unit) Jacobian of a factor against central
    differences of its whitened error."""
    A, _ = factor.linearize(values).jacobian()
    cols = []
    for key, _ in keys_units:
        z0 = values.atVector(key)

        def f(z, key=key):
            v = gtsam.Values(values)
            v.update(key, z)
            return factor.whitenedError(v)

        cols.append(numeric_jacobian(f, z0, np.maximum(np.abs(z0) * 1e-6, 1e-3)))
    num = np.hstack(cols)
    assert A.shape == num.shape
    np.testing.assert_allclose(A, num, rtol=0, atol=1e-6 * np.max(np.abs(num)))


def test_every_graph_factor_linearises_to_its_analytic_jacobian(session):
    meta, _, segs = session
    pa, pg = _triads(np.random.default_rng(0))
    seg = SegmentArrays.from_stats(segs, meta, noise_for(segs, meta))
    un = unification.Unifier(seg, meta, pa, pg)
    values = gtsam.Values()
    values.insert(G.KEYS["accel"], pa / G.UNITS["accel"])
    values.insert(G.KEYS["gyro"], pg / G.UNITS["gyro"])
    values.insert(G.UNIFY_KEY, np.array([100.0, -50.0, 30.0, 5.0, -3.0, 8.0]))
    values.insert(G.ATTITUDE_KEY, np.array([3000.0, 500.0, -1500.0, 60.0, -30.0]))
    ka, kg = (G.KEYS["accel"], G.UNITS["accel"]), (G.KEYS["gyro"], G.UNITS["gyro"])
    ku, kt = (G.UNIFY_KEY, G.UNIFY_UNIT), (G.ATTITUDE_KEY, G.ATTITUDE_UNIT)
    _whitened_check(G.norm_factor("accel", np.array([3.1, -5.2, 7.9]), 9.8, 1e-4), values, [ka])
    # robust: inside the Huber threshold (IRLS linearises with the weight held fixed)
    _whitened_check(G.norm_factor("gyro", np.array([0.1, -0.12, 0.08]), 0.17, 1e-2, 1.345),
                    values, [kg])
    _whitened_check(unification.observation_factor(un.runs[0], None), values, [ka, kg, ku])
    _whitened_check(unification.observation_factor(un.runs[0], (pa, pg)), values, [ku])
    _whitened_check(unification.observation_factor(un.dwells[0], None), values, [ka, kg, kt])
    _whitened_check(unification.observation_factor(un.dwells[0], (pa, pg)), values, [kt])


def test_a_jacobian_of_the_wrong_shape_is_refused_not_accepted():
    key = G.KEYS["accel"]
    f = G.custom_factor(gtsam.noiseModel.Isotropic.Sigma(1, 1.0), [key], [G.UNITS["accel"]],
                        lambda p: (np.zeros(1), [np.zeros((1, 8))]))
    values = gtsam.Values()
    values.insert(key, np.zeros(9))
    with pytest.raises(ValueError,
                       match=r"factor Jacobian 0 has shape \(1, 8\), expected \(1, 9\)"):
        f.linearize(values)


# -- statistics ------------------------------------------------------------------------------

def test_nees_of_the_sensor_parameters_is_inside_the_95_percent_bounds():
    runs, nees = 50, []
    for seed in range(runs):
        sim = paper2018_simulator(np.random.default_rng(1000 + seed), plan="icosahedron12")
        cal = G.calibrate_graph(segment_stats(sim.chunks(), sim.meta.sample_rate_hz), sim.meta,
                                body=False)
        for sensor in ("accel", "gyro"):
            e = getattr(cal, sensor).to_vector() - getattr(sim.truth, sensor).to_vector()
            nees.append(e @ np.linalg.solve(cal.covariance[sensor], e))
    mean = np.sum(nees) / runs  # 18 degrees of freedom per run
    lo, hi = chi2.ppf([0.025, 0.975], 18 * runs) / runs
    assert lo < mean < hi, (lo, mean, hi)


def _contaminate(chunks: list[Chunk], segment: int, axis: int, step_g: float,
                 meta) -> list[Chunk]:
    """A step of step_g on one accelerometer axis over the first third of a dwell (pulses)."""
    whole = concat_chunks(chunks)
    idx = np.flatnonzero((whole.segment == segment) & (whole.mode == STATIC))
    hit = idx[: len(idx) // 3]
    acc = whole.acc.copy()
    acc[hit, axis] += step_g * meta.scale.accel_pps_per_g[axis] / meta.sample_rate_hz
    bad = replace(whole, acc=acc)
    return [bad[i:i + 5000] for i in range(0, len(bad), 5000)]


def test_robust_graph_resists_a_contaminated_dwell_and_reports_it(session, batch):
    meta, chunks, segs = session
    target = 4
    axis = int(np.argmax(np.abs(segs[target].acc_sum)))  # the axis nearest the vertical
    dirty = _contaminate(chunks, target, axis, 1e-3, meta)
    dirty_segs = segment_stats(dirty, meta.sample_rate_hz)
    plain = G.calibrate_graph(dirty_segs, meta, body=False)
    robust = G.calibrate_graph(dirty_segs, meta, huber_k=1.345, body=False)
    accel = SENSOR_PARAMETERS[:9]
    assert max(abs(v) for v in z_diff(plain, batch, accel).values()) > 3
    assert max(abs(v) for v in z_diff(robust, batch, SENSOR_PARAMETERS).values()) < 3
    worst = robust.diagnostics["rejections"][0]
    assert (worst.segment, worst.sensor, worst.status) == (target, "accel", "downweighted")
    assert worst.weight < 0.1 and abs(worst.value) > 10 and worst.gate == 1.345
    assert worst.quantity == "residual_sigma"
    assert "rejections" not in plain.diagnostics
    # the streaming robust graph flags the same segment
    inc = stream(G.IncrementalGraphEstimator(meta, robust=True), dirty).estimate(body=False)
    assert inc.diagnostics["rejections"][0].segment == target
    assert max(abs(v) for v in z_diff(inc, batch, SENSOR_PARAMETERS).values()) < 3


# -- streaming protocol ------------------------------------------------------------------------

@pytest.mark.parametrize("method", ["graph", "graph-incremental"])
def test_checkpoint_and_resume_mid_stream_gives_the_same_result(session, method):
    meta, chunks, _ = session
    whole = make_estimator(method, meta, noise="auto")
    half = len(chunks) // 2
    first = make_estimator(method, meta, noise="auto")
    for c in chunks[:half]:
        first.update(c)
    state = json.loads(json.dumps(first.get_state()))
    assert state["method"] == method
    resumed = stream(restore_estimator(state), chunks[half:])
    a, b = stream(whole, chunks).estimate(), resumed.estimate()
    dz = z_diff(b, a, PARAMETER_NAMES)
    assert max(abs(v) for v in dz.values()) < 1e-6, dz
    assert sigma_ratio(b, a, PARAMETER_NAMES) == pytest.approx(
        {n: 1.0 for n in PARAMETER_NAMES}, rel=1e-6)


@pytest.mark.parametrize("noise", ["stated", "data"])
def test_checkpoints_and_observers_do_not_change_the_incremental_run(session, noise):
    """get_state() and estimate() after every segment leave the iSAM2 as it was: the run
    ends bit for bit where an unobserved run ends."""
    meta, chunks, segs = session
    plain = make_estimator("graph-incremental", meta, noise=noise)
    watched = make_estimator("graph-incremental", meta, noise=noise)
    for est in (plain, watched):
        for seg in segs:
            est.update_segment(seg)
            if est is watched:
                est.get_state()
                est.estimate(body=seg.segment % 10 == 0)
        est.finish()
    a, b = plain.estimate(), watched.estimate()
    np.testing.assert_array_equal(list(b.values().values()), list(a.values().values()))
    np.testing.assert_array_equal(list(b.sigmas().values()), list(a.sigmas().values()))


@pytest.mark.parametrize("method", ["graph", "graph-incremental"])
def test_registry_and_pipeline_run_the_graph(session, method):
    meta, chunks, _ = session
    result = run_estimator(make_estimator(method, meta, noise="stated"), chunks)
    assert result.calibration.method == method
    assert np.all(np.isfinite(list(result.calibration.values().values())))


@pytest.mark.parametrize("cls", [G.GraphEstimator, G.IncrementalGraphEstimator])
def test_unobservable_parts_are_nan_with_the_reason(session, cls):
    meta, chunks, segs = session
    whole = concat_chunks(chunks)
    # the first five dwells only
    cut = int(np.flatnonzero(whole.segment == 5)[0])
    cal = stream(cls(meta), [whole[:cut]]).estimate()
    why = {u.what: u.reason for u in cal.unobservable}
    assert why["accel"] == "accelerometer: need at least 9 static segments, got 5"
    assert why["gyro"].startswith("gyro: ")
    assert why["body"] == "frame unification: needs both triads"
    assert all(np.isnan(v) for v in cal.values().values())
    # every dwell, no rate run: the accelerometers are observable, the gyros are not
    cut = int(np.flatnonzero(whole.mode == RATE)[0])
    cal = stream(cls(meta), [whole[:cut]]).estimate()
    why = {u.what: u.reason for u in cal.unobservable}
    assert set(why) == {"gyro", "body"}
    assert np.all(np.isfinite(cal.accel.to_vector()))
    assert np.all(np.isnan(cal.gyro.to_vector()))
    with pytest.raises(CalibrationError, match="gyro"):
        cal = stream(cls(meta), [whole[:cut]]).estimate(partial=False)


def test_options_are_typed_validated_and_old_checkpoints_load(session):
    meta, chunks, _ = session
    with pytest.raises(ValueError, match="window must be >= 1, got 0"):
        G.IncrementalGraphEstimator(meta, window=0)
    with pytest.raises(ValueError, match="huber_k must be positive, got -1"):
        G.GraphEstimator(meta, huber_k=-1.0)
    with pytest.raises(ConfigError, match="tol must be finite and > 0, got 0"):
        G.IncrementalGraphEstimator(meta, tol=0.0)
    with pytest.raises(ConfigError, match="noise source must be one of .* got 'loud'"):
        G.GraphEstimator(meta, noise="loud")
    est = G.IncrementalGraphEstimator(meta, robust=True, tol=1e-5)
    assert (est.options.window, est.options.huber_k) == (2 * MIN_POSITIONS, G.HUBER_K)
    cal = stream(est, chunks[:6]).estimate(body=False)
    doc = json.loads(json.dumps(cal.to_document()))
    assert doc["diagnostics"]["graph"]["options"]["tol"] == 1e-5
    state = json.loads(json.dumps(est.get_state()))
    opts = state.pop("options")  # the flat layout checkpoints had before typed options
    state.update({k: opts[k] for k in ("noise", "huber_k", "window", "tol", "max_steps")},
                 prior=opts["prior"])
    back = restore_estimator(state)
    assert back.options.to_dict() == est.options.to_dict()
