import numpy as np
import pytest
from conftest import ideal_simulator

from sysid.estimators.norm.batch import BatchEstimator, calibrate_segments
from sysid.estimators.norm.triad import fit_norm_exact
from sysid.io.calibration import PARAMETER_NAMES, PARAMETERS, SENSOR_PARAMETERS, Calibration
from sysid.model.chunk import STATIC
from sysid.model.errors import CalibrationError
from sysid.model.plans import Plan, load_plan
from sysid.model.sensors import ImuModel
from sysid.stream.segments import segment_stats
from sysid.stream.simulate import NoiseSpec, paper2018_simulator

TINY = NoiseSpec(1e-13, 1e-16)  # "noise-free" but a finite noise model for the weights


def _truth(sim):
    e = sim.turntable.errors
    return Calibration.from_truth(sim.truth, sim.meta.gravity_mps2, (e.tilt_x0, e.tilt_y0))


def test_noise_free_session_is_recovered_to_machine_precision():
    sim = ideal_simulator(noise=TINY)
    segs = segment_stats(sim.chunks(), 100.0)
    cal = calibrate_segments(segs, sim.meta, "norm-exact")
    assert cal.diagnostics["unification"]["variant"] == "angle-free"
    want = _truth(sim).values()
    # machine precision: 1e-11 of dimensionless / rad values; gyro biases in deg/h are
    # read against a 36000 deg/h input, so 1e-9 deg/h is 3e-14 of it
    tol = {n: 1e-9 if u == "deg/h" else 1e-11 for n, u in PARAMETERS}
    for variant in ("auto", "table2-exact"):
        got = calibrate_segments(segs, sim.meta, "norm-exact", unification=variant).values()
        for n in PARAMETER_NAMES:
            assert abs(got[n] - want[n]) < tol[n], (variant, n, got[n] - want[n])


def test_norm_linear_bias_is_the_dropped_second_order_terms():
    """On noise-free data the paper's recovery leaves dK about -6e-6 (accelerometer, where
    (1+dK)^-2 is expanded to first order), far above the noise-free exact solution."""
    sim = ideal_simulator(noise=TINY)
    segs = segment_stats(sim.chunks(), 100.0)
    err = {n: calibrate_segments(segs, sim.meta, "norm-linear").values()[n]
           - _truth(sim).values()[n] for n in SENSOR_PARAMETERS}
    for a in "xyz":
        assert err[f"accel.dK{a}"] == pytest.approx(-5.9e-6, abs=0.15e-6)
        assert abs(err[f"gyro.dK{a}"]) < 1e-6


def test_traditional_is_exact_when_the_fixture_is_the_body_frame():
    base = ideal_simulator(noise=TINY)
    truth = ImuModel(base.truth.accel, base.truth.gyro)  # theta4 = lambda4 = 0
    sim = ideal_simulator(noise=TINY)
    sim.truth = truth
    cal = calibrate_segments(segment_stats(sim.chunks(), 100.0), sim.meta, "traditional")
    np.testing.assert_allclose(cal.accel.to_vector(), truth.accel.to_vector(), atol=1e-11)
    np.testing.assert_allclose(cal.gyro_matrix, truth.gyro_matrix, atol=1e-11)


def test_noisy_session_within_4_sigma(paper_session):
    sim, segs = paper_session
    cal = calibrate_segments(segs, sim.meta, "norm-exact")
    v, s, t = cal.values(), cal.sigmas(), _truth(sim).values()
    names = list(SENSOR_PARAMETERS) + [f"body.m{k}" for k in ("12", "13", "21", "23", "31", "32")]
    for n in names:
        assert abs(v[n] - t[n]) < 4 * s[n], (n, (v[n] - t[n]) / s[n])
    assert cal.diagnostics["accel_fit"].consistent and cal.diagnostics["gyro_fit"].consistent


def test_covariance_is_honest_over_a_seeded_monte_carlo():
    z = []
    for seed in range(40):
        sim = paper2018_simulator(np.random.default_rng(100 + seed), plan="icosahedron12")
        cal = calibrate_segments(segment_stats(sim.chunks(), 100.0), sim.meta, "norm-exact",
                                 body=False)
        v, s, t = cal.values(), cal.sigmas(), _truth(sim).values()
        z.extend((v[n] - t[n]) / s[n] for n in SENSOR_PARAMETERS)
    z = np.array(z)
    assert abs(np.mean(z)) < 0.15
    assert 0.8 < np.mean(z**2) < 1.25


def _plan_subset(n_static: int, n_rate: int, name="icosahedron12") -> Plan:
    p = load_plan(name)
    return Plan("subset", tuple(p.static_steps[:n_static] + p.rate_steps[:n_rate]))


def _segs(plan):
    sim = paper2018_simulator(np.random.default_rng(0), plan=plan)
    return sim.meta, segment_stats(sim.chunks(), 100.0)


def test_refuses_fewer_than_nine_positions():
    meta, segs = _segs(_plan_subset(8, 12))
    with pytest.raises(CalibrationError, match="accelerometer: norm-exact: need at least 9 "
                       "usable positions, got 8"):
        calibrate_segments(segs, meta, "norm-exact")


def test_refuses_a_coplanar_plan():
    meta, segs = _segs(load_plan("coplanar12"))
    with pytest.raises(CalibrationError, match="rank-deficient plan.*one plane"):
        calibrate_segments(segs, meta, "norm-exact")


def test_refuses_without_rate_runs():
    meta, segs = _segs(_plan_subset(12, 0))
    with pytest.raises(CalibrationError, match="gyro: the session has no rate runs"):
        calibrate_segments(segs, meta, "norm-exact")


def test_refuses_missing_unification_data():
    meta, segs = _segs(_plan_subset(12, 12))
    with pytest.raises(CalibrationError, match="lacks the four Table 2 dwells"):
        calibrate_segments(segs, meta, "norm-exact", unification="table2-exact")


def test_refuses_non_convergence(paper_session):
    sim, segs = paper_session
    st = [s for s in segs if s.mode == STATIC]
    x = np.array([s.acc_mean_mps2(sim.meta) for s in st])
    with pytest.raises(CalibrationError, match=r"^norm-exact: Gauss-Newton did not converge in 1 "
                                               r"iterations \(pending step [0-9.e+-]+ sigma, "
                                               r"tolerance 1e-06\)$"):
        fit_norm_exact(x, np.full(len(x), sim.meta.gravity_mps2), np.full_like(x, 1e-10),
                       max_iter=1)
    cal = calibrate_segments(segs, sim.meta)
    conv = cal.diagnostics["convergence"]
    assert [c.solver for c in conv] == ["accelerometer norm-exact: Gauss-Newton",
                                        "gyro norm-exact: Gauss-Newton",
                                        "frame unification: angle-free Gauss-Newton",
                                        "frame unification: Table 2 attitude Gauss-Newton"]
    assert all(c.converged and c.last_step_sigma <= c.tolerance_sigma
               and 1 <= c.iterations <= 5 for c in conv), conv
    assert [c.tolerance_sigma for c in conv] == [1e-6, 1e-6, 1e-3, 1e-3]
    # the records are in the document and read back
    doc = cal.to_document()
    assert [c["solver"] for c in doc["diagnostics"]["convergence"]] == [c.solver for c in conv]
    assert Calibration.from_document(doc).diagnostics["convergence"] == conv


def test_angle_free_unification_that_cannot_converge_in_its_cap_is_refused(paper_session):
    from sysid.estimators.norm.batch import fit_triads
    from sysid.estimators.shared import unify
    from sysid.estimators.shared.convergence import StoppingRule
    from sysid.estimators.shared.noise import noise_for
    from sysid.stream.segments import SegmentArrays

    sim, segs = paper_session
    seg = SegmentArrays.from_stats(segs, sim.meta, noise_for(segs, sim.meta))
    fa, fg = fit_triads(seg, sim.meta, "norm-exact")
    g, lat = sim.meta.gravity_mps2, sim.meta.latitude_rad
    with pytest.raises(CalibrationError, match=r"^frame unification: angle-free Gauss-Newton did "
                                               r"not converge in 1 iterations \(pending step "
                                               r"[0-9.e+-]+ sigma, tolerance 0.001\)$"):
        unify.angle_free(seg, fa, fg, g, lat, rule=StoppingRule(max_iterations=1))
    u = unify.angle_free(seg, fa, fg, g, lat)
    assert u.convergence[0].converged and 2 <= u.convergence[0].iterations <= 5


def test_partial_estimate_says_what_is_unobservable():
    meta, segs = _segs(_plan_subset(12, 0))
    est = BatchEstimator(meta)
    est._segments = segs
    cal = est.estimate()
    why = {u.what: u.reason for u in cal.unobservable}
    assert "no rate runs" in why["gyro"] and set(why) == {"gyro", "body"}
    assert np.isnan(cal.values()["gyro.dKx"])
    # the accelerometer as soon as its 12 dwells determine it, with its sigmas
    assert np.isfinite(cal.values()["accel.dKx"]) and cal.sigmas()["accel.dKx"] > 0
    est._segments = segs[:8]  # 8 dwells cannot give 9 parameters
    assert set(u.what for u in est.estimate().unobservable) == {"accel", "gyro"}


def test_document_round_trip_and_apply(paper_session, tmp_path):
    sim, segs = paper_session
    cal = calibrate_segments(segs, sim.meta, "norm-exact")
    path = tmp_path / "cal.json"
    cal.save(path)
    back = Calibration.load(path)
    for n, d in back.diff(cal).items():
        assert d["difference"] == 0.0 or (np.isnan(d["value"]) and np.isnan(d["other"])), n
    assert back.sigmas() == pytest.approx(cal.sigmas())
    # compensated static pulses have |f_b| = g
    ch = paper2018_simulator(np.random.default_rng(0), plan="table2").run()
    m = ch.segment == 0
    f_b, w_b = cal.apply(ch.acc[m], ch.gyro[m], 0.01, sim.meta.scale)
    assert np.linalg.norm(f_b.mean(axis=0)) == pytest.approx(sim.meta.gravity_mps2, rel=3e-5)


def test_batch_options_are_typed_validated_and_old_checkpoints_load():
    import json

    from sysid.estimators import restore_estimator
    from sysid.estimators.norm.batch import BatchOptions

    with pytest.raises(ValueError, match="method must be one of .* got 'norm'"):
        BatchEstimator(ideal_simulator(noise=TINY).meta, method="norm")
    with pytest.raises(ValueError, match="unification must be one of .* got 'none'"):
        BatchOptions(unification="none")
    with pytest.raises(ValueError, match="noise source must be one of .* got 'loud'"):
        BatchOptions(noise="loud")
    sim = ideal_simulator(noise=TINY)
    est = BatchEstimator(sim.meta, "norm-linear", "table2-exact", "stated", block_samples=50)
    for chunk in sim.chunks():
        est.update(chunk)
    state = json.loads(json.dumps(est.get_state()))
    assert state["options"] == {"method": "norm-linear", "unification": "table2-exact",
                                "noise": "stated", "block_samples": 50}
    back = restore_estimator(state)
    assert back.options == est.options and back.name == "norm-linear"
    # a checkpoint written before the options were typed: flat keys
    old = {k: v for k, v in state.items() if k != "options"}
    old.update(method="norm-linear", unification="table2-exact", noise="stated")
    assert restore_estimator(old).options == est.options
    a, b = est.estimate().values(), restore_estimator(old).estimate().values()
    assert a == b


def test_projected_chi2_equals_the_dense_pseudo_inverse():
    """The angle-free fit's O(n) chi-square (Woodbury) against r^T (R V R)^+ r built densely."""
    from scipy.linalg import block_diag

    from sysid.estimators.shared.unify import projected_chi2

    rng = np.random.default_rng(8)
    n, k = 15, 6
    J = rng.normal(size=(3 * n, k))
    blocks = np.array([(lambda A: A @ A.T + 0.1 * np.eye(3))(rng.normal(size=(3, 3)))
                       for _ in range(n)])
    S = rng.normal(size=(3 * n, 18))
    L = rng.normal(size=(18, 18))
    cov_s = 0.01 * L @ L.T
    V = block_diag(*blocks) + S @ cov_s @ S.T
    R = np.eye(3 * n) - J @ np.linalg.solve(J.T @ J, J.T)
    r = R @ rng.normal(size=3 * n)
    dense = r @ np.linalg.pinv(R @ V @ R.T, hermitian=True) @ r
    assert projected_chi2(r, J, blocks, S, cov_s) == pytest.approx(dense, rel=1e-10)


def test_bad_options_and_an_unusable_calibration_are_config_errors():
    from sysid.estimators import make_estimator
    from sysid.estimators.shared.partial import nan_calibration
    from sysid.model.errors import ConfigError

    meta, segs = _segs(_plan_subset(12, 12))
    with pytest.raises(ConfigError, match=r"^method 'norm-exact' takes no option 'robust'; its "
                                          r"options: unification, noise, block_samples$"):
        make_estimator("norm-exact", meta, robust=True)
    with pytest.raises(ConfigError, match="unification must be one of"):
        make_estimator("norm-exact", meta, unification="none")
    cal = nan_calibration("norm-exact", meta, {}, {"body": "why"})
    with pytest.raises(ConfigError, match=r"^calibration 'norm-exact' has no body-frame gyro "
                                          r"matrix: it cannot compensate the gyro$"):
        cal.apply(np.ones((2, 3)), np.ones((2, 3)), 0.01, meta.scale)


def test_pooled_noise_dof_is_the_dof_of_the_mixed_variance():
    from sysid.estimators.shared.fitcheck import pooled_noise_dof

    rng = np.random.default_rng(3)
    w, d = np.array([0.7, 0.3]), np.array([20, 400])
    mix = w @ (rng.chisquare(d[:, None], (2, 200_000)) / d[:, None])  # mean 1
    dof = pooled_noise_dof(w, d)
    assert dof == 40  # (sum w)^2 / sum(w^2 / d) = 40.4
    assert 2.0 / np.var(mix) == pytest.approx(dof, rel=0.03)  # var of chi2(n)/n is 2/n
    assert pooled_noise_dof([1.0, 0.0], [144, 462]) == 144
    assert pooled_noise_dof([0.5, 0.5], [0, 0]) == 0  # stated noise: chi-square
    assert pooled_noise_dof([0.5, 0.5], [0, 100]) == 400  # stated share: no estimation error


def test_the_chi_square_tail_is_scipys():
    from scipy import special

    from sysid.estimators.shared.fitcheck import chi2_sf

    for dof in (1, 2, 5, 18, 182, 10_000):
        x = dof * np.array([1e-3, 0.2, 0.9, 1.0, 1.1, 2.0, 5.0])
        got = [chi2_sf(float(v), dof) for v in x]
        assert got == pytest.approx(special.chdtrc(dof, x), rel=1e-10, abs=1e-300), dof
    assert chi2_sf(0.0, 3) == 1.0


def test_the_joint_angle_free_f_test_takes_both_triads_noise_dof(paper_session):
    from sysid.estimators.shared.fitcheck import pooled_noise_dof
    from sysid.estimators.shared.noise import noise_for

    sim, segs = paper_session
    nm = noise_for(segs, sim.meta, "data")
    u = calibrate_segments(segs, sim.meta, noise="data").diagnostics["unification"]
    shares = u["noise_shares"]
    assert shares["accel"] + shares["gyro"] == pytest.approx(1.0)
    # the rate runs' specific force carries most of the residuals' noise, so the dof of its
    # estimate (from the dwells) rule the test, not the gyro's few (at 100 Hz its white
    # noise is a few percent of the quantisation's scatter)
    assert 0.9 < shares["accel"] < 1.0 and nm.gyro_dof < 10 < nm.acc_dof
    expected = pooled_noise_dof([shares["accel"], shares["gyro"]], [nm.acc_dof, nm.gyro_dof])
    assert u["fit"].noise_dof == expected
    assert 0.9 * nm.acc_dof < expected < 1.1 * nm.acc_dof


@pytest.mark.parametrize("method", ["norm-exact", "graph"])
def test_estimate_solves_once_per_completed_segment_not_per_call(method, monkeypatch):
    """A per-chunk estimate loop solves once per completed segment (linear in the chunks);
    every call still gets its own calibration, equal to a fresh solve."""
    from sysid.estimators import make_estimator
    from sysid.estimators.norm import batch
    from sysid.estimators.norm.graph import batch as graph_batch

    module, name = (batch, "calibrate_segments") if method == "norm-exact" else \
        (graph_batch, "calibrate_graph")
    solve, calls = getattr(module, name), []
    monkeypatch.setattr(module, name, lambda *a, **k: calls.append(len(a[0])) or solve(*a, **k))
    sim = paper2018_simulator(np.random.default_rng(0))
    est = make_estimator(method, sim.meta)
    chunks = 0
    for chunk in sim.chunks(500):
        est.update(chunk)
        cal = est.estimate(body=False)
        chunks += 1
    assert chunks > 5 * len(est.segments)  # many chunks per segment
    assert calls == sorted(set(calls)) and len(calls) <= len(est.segments) + 1
    again = est.estimate(body=False)
    fresh = solve(est.segments, sim.meta, *(("norm-exact",) if method == "norm-exact" else ()),
                  partial=True, body=False)
    assert again is not cal and np.isfinite(cal.values()["gyro.bz"])
    for other in (again, fresh):
        np.testing.assert_array_equal(list(other.values().values()), list(cal.values().values()))
    cal.diagnostics["mutated"] = True
    assert "mutated" not in est.estimate(body=False).diagnostics


def test_the_noise_from_the_data_says_when_the_data_hardly_determine_it(paper_session):
    """At 100 Hz the paper's gyro noise is a few percent of a rate run's within-block scatter
    (the rest is the counter's quantisation): the document gives its few dof and a warning
    that says what to do; with the noise stated there is none."""
    from sysid.estimators.shared.noise import FEW_NOISE_DOF

    sim, segs = paper_session
    noise = calibrate_segments(segs, sim.meta, noise="data").diagnostics["noise"]
    assert noise["dof"]["gyro"] < FEW_NOISE_DOF < noise["dof"]["accel"]
    (warning,) = noise["warnings"]
    assert warning.startswith(f"gyro white noise: the data determine it on {noise['dof']['gyro']}"
                              " degree")
    assert "state gyro_noise_density_radps_sqrt_s in the sidecar" in warning
    stated = calibrate_segments(segs, sim.meta, noise="stated").diagnostics["noise"]
    assert stated["dof"] == {"accel": 0, "gyro": 0} and stated["warnings"] == []


def test_an_attitude_scatter_no_table_could_have_is_refused_not_estimated(paper_session):
    """Dwell residuals that no angular scatter explains (here: a noise claimed 100x too small,
    so the radial residuals stay) end the search at 5.7 deg with the reason, instead of a
    scatter of tens of degrees (seen: 17 deg, and a theta4 sigma of 8.5 deg, on a 20 Hz
    session whose accelerometer noise from the data came out at 0.4x)."""
    from sysid.estimators.norm.batch import fit_triads
    from sysid.estimators.shared.noise import noise_for
    from sysid.estimators.shared.unify import estimate_angle_sigma
    from sysid.stream.segments import SegmentArrays

    sim, segs = paper_session
    seg = SegmentArrays.from_stats(segs, sim.meta, noise_for(segs, sim.meta, "stated"))
    fa, _ = fit_triads(seg, sim.meta, "norm-exact")
    seg.acc_var = seg.acc_var * 1e-4
    with pytest.raises(CalibrationError, match=r"^frame unification: the dwells scatter about "
                       r"their attitudes more than the accelerometer noise and a turntable "
                       r"angular scatter up to 5\.7 deg explain \(chi2 .* for 34 dof\); state "
                       r"turntable_angle_sigma_rad or the accelerometer noise$"):
        estimate_angle_sigma(seg, fa, sim.meta.gravity_mps2)
