"""Systematic calibration (sysid.model.strapdown, sysid.estimators.systematic): the model's
Jacobians against central differences, recovery of known truth on simulated rotation
sequences (with and without the accelerometer extras), Monte Carlo consistency per method,
batch = EKF = graph = iSAM2, refusal of what a sequence cannot see, and the CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from sysid.estimators import SYSTEMATIC_METHODS, make_estimator
from sysid.estimators.runner import run_estimator
from sysid.io.calibration import Calibration
from sysid.io.session import write_session
from sysid.model.errors import CalibrationError, ConfigError
from sysid.model.frames import exp_so3
from sysid.model.plans import Plan, load_plan
from sysid.model.strapdown import (
    Layout,
    Raw,
    compensate,
    integrate,
    motion_residual,
    prefix_products,
    rate_derivative,
    rest_residual,
)
from sysid.stream.simulate import (
    paper2018_simulator,
    psins19_config,
    psins19_extras,
    psins19_simulator,
    psins19_truth,
)

ALL_EXTRAS = ("quadratic", "lever_arms", "time_offset")
#: a shorter 19-position sequence (10 s rests): 360 s, fast enough to run many times
SHORT = load_plan("psins19").scaled(dwell_s=10.0)
SENSOR = [f"{s}.{k}" for s in ("accel", "gyro")
          for k in ("dKx", "dKy", "dKz", "yx", "zx", "zy", "bx", "by", "bz")] + [
    f"body.{k}" for k in ("m12", "m13", "m21", "m23", "m31", "m32")]


def _run(method: str, sim, **options) -> Calibration:
    est = make_estimator(method, sim.meta, **options)
    return run_estimator(est, sim.chunks()).calibration


def _z(cal: Calibration, truth: Calibration) -> np.ndarray:
    v, s, t = cal.values(), cal.sigmas(), truth.values()
    return np.array([(v[n] - t[n]) / s[n] for n in SENSOR])


def _truth(sim) -> Calibration:
    return Calibration.from_truth(sim.truth, sim.meta.gravity_mps2)


# -- the model ----------------------------------------------------------------------------

def _motion(rng: np.random.Generator, n: int = 300):
    """A smooth turn about a tilted axis from a tilted attitude, with noisy outputs."""
    dt = np.full(n, 0.01)
    t = np.arange(n) * 0.01
    rate = 0.15 * np.sin(np.pi * t / t[-1])[:, None] * np.array([0.3, 0.9, 0.2])
    dth = rate * dt[:, None]
    C0 = exp_so3(np.array([0.3, -1.2, 0.5]))
    A = prefix_products(exp_so3(dth))
    A_mid = np.concatenate([np.eye(3)[None], A[:-1]]) @ exp_so3(0.5 * dth)
    f_b = np.einsum("nji,j->ni", C0 @ A_mid, np.array([0.0, 0.0, 9.8]))
    raw = Raw(dth + rng.normal(0, 1e-6, (n, 3)), f_b * dt[:, None] + rng.normal(0, 1e-4, (n, 3)),
              dt, rate_derivative(dth / dt[:, None], np.cumsum(dt)))
    return raw, C0


@pytest.mark.parametrize("extras", [(), ALL_EXTRAS])
def test_residual_jacobians_match_central_differences(extras):
    rng = np.random.default_rng(1)
    layout = Layout(extras)
    raw, C0 = _motion(rng)
    p = rng.normal(0, 1e-3, layout.size)
    if "lever_arms" in extras:
        p[layout.slice("lever_arms")] = rng.normal(0, 0.05, 6)
        p[layout.slice("time_offset")] = 0.005
    C1 = exp_so3(np.array([0.31, -1.21, 0.52]))
    gn, wie = np.array([0.0, 0.0, -9.8]), np.array([0.0, 5e-5, 5e-5])
    arw, vrw = np.full(3, 3e-7), np.full(3, 1e-4)

    def motion(p, Ca=C0, Cb=C1):
        it = integrate(compensate(p, raw, layout), Ca, wie, raw.dt_s, arw, vrw)
        return motion_residual(it, Ca, Cb, gn)

    def rest(p, C=C0):
        return rest_residual(compensate(p, raw, layout, at_rest=True), raw.dt_s, C, gn, wie,
                             arw, vrw)

    for fn in (motion, rest):
        res = fn(p)
        J = np.zeros_like(res.J_p)
        for k in range(layout.size):
            h = max(abs(p[k]) * 1e-4, 1e-7)
            e = np.zeros(layout.size)
            e[k] = h
            J[:, k] = (fn(p + e).r - fn(p - e).r) / (2 * h)
        rel = np.abs(J - res.J_p).max(axis=0) / (np.abs(J).max(axis=0) + 1e-12)
        assert rel.max() < 1e-5, (fn.__name__, layout.names()[int(np.argmax(rel))], rel.max())
    res = motion(p)
    for which in (0, 1):
        J = np.zeros((6, 3))
        for k in range(3):
            e = np.zeros(3)
            e[k] = 1e-6
            args = [(exp_so3(s * e) @ C0, C1) if which == 0 else (C0, exp_so3(s * e) @ C1)
                    for s in (1, -1)]
            J[:, k] = (motion(p, *args[0]).r - motion(p, *args[1]).r) / 2e-6
        assert np.abs(J - res.J_att[which]).max() < 1e-8 * np.abs(J).max()


def test_intervals_chain():
    """Integrating a motion in two pieces gives the whole's solution, error model and noise."""
    raw, C0 = _motion(np.random.default_rng(2))
    layout, wie = Layout(ALL_EXTRAS), np.array([0.0, 5e-5, 5e-5])
    arw, vrw = np.full(3, 3e-7), np.full(3, 1e-4)
    p = np.zeros(layout.size)
    whole = integrate(compensate(p, raw, layout), C0, wie, raw.dt_s, arw, vrw)
    h = len(raw) // 3
    a = integrate(compensate(p, raw[:h], layout), C0, wie, raw[:h].dt_s, arw, vrw)
    C1 = a.E_end @ C0 @ a.A_end
    b = integrate(compensate(p, raw[h:], layout), C1, wie, raw[h:].dt_s, arw, vrw)
    assert np.allclose(b.E_end @ C1 @ b.A_end, whole.E_end @ C0 @ whole.A_end, atol=1e-14)
    assert np.allclose(a.dV + b.dV, whole.dV, atol=1e-12)
    assert np.allclose(b.A_end.T @ a.eps_p + b.eps_p, whole.eps_p, atol=1e-12)
    assert np.allclose(a.dV_p + b.dV_psi @ C1 @ a.eps_p + b.dV_p, whole.dV_p, atol=1e-10)
    # the covariance of (psi, dV) in n: the first piece's carried through the second
    T = np.eye(6)
    T[:3, :3] = C1
    F = np.eye(6)
    F[:3, :3], F[3:, :3] = b.E_end, b.dV_psi
    Tb, Tw = np.eye(6), np.eye(6)
    Tb[:3, :3] = Tw[:3, :3] = whole.E_end @ C0 @ whole.A_end
    chained = F @ T @ a.cov @ T.T @ F.T + Tb @ b.cov @ Tb.T
    assert np.allclose(chained, Tw @ whole.cov @ Tw.T, rtol=1e-9, atol=1e-22)


def test_unknown_extra_is_refused():
    with pytest.raises(ConfigError, match=r"unknown systematic extra\(s\) 'ka3'; choose from "
                                          r"quadratic, lever_arms, time_offset"):
        Layout(("ka3",))


# -- recovery of known truth --------------------------------------------------------------

@pytest.fixture(scope="module")
def short_session():
    return psins19_simulator(np.random.default_rng(11), plan=SHORT)


@pytest.fixture(scope="module")
def runs(short_session):
    return {m: _run(m, short_session) for m in SYSTEMATIC_METHODS}


def test_every_method_recovers_the_truth_within_sigma(short_session, runs):
    truth = _truth(short_session)
    for method, cal in runs.items():
        z = _z(cal, truth)
        assert np.abs(z).max() < 3.5, (method, z)
        assert 0.5 < np.sqrt(np.mean(z**2)) < 1.6, (method, z)
        assert cal.diagnostics["fit"].consistent, (method, cal.diagnostics["fit"])


def test_batch_ekf_graph_and_isam2_agree(runs):
    ref = runs["systematic-batch"]
    v0, s0 = ref.values(), ref.sigmas()
    for method, cal in runs.items():
        v, s = cal.values(), cal.sigmas()
        diff = max(abs(v[n] - v0[n]) / s0[n] for n in SENSOR)
        ratio = [s[n] / s0[n] for n in SENSOR]
        assert diff < 0.05, (method, diff)
        assert 0.99 < min(ratio) and max(ratio) < 1.01, (method, ratio)


def test_the_noise_from_the_data_is_every_method_s_whole_session_noise(short_session):
    """With the densities taken from the rests' scatter, the filter's later passes and iSAM2's
    estimate use every rest's, as the batch fit does."""
    cals = {m: _run(m, short_session, noise="data")
            for m in ("systematic-batch", "systematic-ekf", "systematic-graph-incremental")}
    v0, s0 = cals["systematic-batch"].values(), cals["systematic-batch"].sigmas()
    for method, cal in cals.items():
        v, s = cal.values(), cal.sigmas()
        assert max(abs(v[n] - v0[n]) / s0[n] for n in SENSOR) < 0.05, method
        assert max(abs(s[n] / s0[n] - 1) for n in SENSOR) < 0.01, method


def test_extras_are_recovered_within_sigma():
    g = psins19_config().gravity
    extras = psins19_extras(g)
    sim = psins19_simulator(np.random.default_rng(5), plan=SHORT,
                            truth=psins19_truth(g, extras))
    cal = _run("systematic-batch", sim, extras=ALL_EXTRAS)
    assert np.abs(_z(cal, _truth(sim))).max() < 3.5
    got = cal.diagnostics["systematic"]["extras"]
    ka2 = np.array(got["quadratic"]["value_ug_per_g2"])
    ka2_sigma = np.array(got["quadratic"]["sigma_ug_per_g2"])
    assert np.all(np.abs(ka2 - [10.0, 20.0, 30.0]) < 3 * ka2_sigma), (ka2, ka2_sigma)
    arms = np.array([got["lever_arms"]["value_m"]["x"], got["lever_arms"]["value_m"]["y"]])
    arms_sigma = np.array([got["lever_arms"]["sigma_m"]["x"], got["lever_arms"]["sigma_m"]["y"]])
    assert np.all(np.abs(arms - extras.lever_arms_b_m[:2]) < 3 * arms_sigma), (arms, arms_sigma)
    tau = got["time_offset"]
    assert abs(tau["value_s"] - 0.005) < 3 * tau["sigma_s"], tau
    # the extras ignored, the quadratic term lands in the biases: the fit check sees it
    plain = _run("systematic-batch", sim)
    assert not plain.diagnostics["fit"].consistent


def test_paper2018_session_within_three_sigma():
    """The paper's session: 16 dwells and the slews between them (the rate runs after the last
    dwell are no motion between rests); whole pulses, the counters' fractions shared by
    neighbouring rests and motions: modelled, the fit check passes without scaling."""
    sim = paper2018_simulator(np.random.default_rng(4))
    cals = {m: _run(m, sim) for m in ("systematic-batch", "systematic-ekf")}
    for method, cal in cals.items():
        assert np.abs(_z(cal, _truth(sim))).max() < 3.0, method
        check = cal.diagnostics["fit"]
        assert check.consistent and check.scale == 1.0, (method, check)
    seq = cals["systematic-batch"].diagnostics["systematic"]["sequence"]
    assert seq["rests"] == 16 and seq["motions"] == 15 and seq["unused_s"] > 500
    v0, s0 = cals["systematic-batch"].values(), cals["systematic-batch"].sigmas()
    v1 = cals["systematic-ekf"].values()
    assert max(abs(v1[n] - v0[n]) / s0[n] for n in SENSOR) < 0.05


@pytest.mark.slow
@pytest.mark.parametrize("method,runs_", [("systematic-batch", 8), ("systematic-ekf", 6),
                                          ("systematic-graph", 3),
                                          ("systematic-graph-incremental", 3)])
def test_monte_carlo_consistency(method, runs_):
    """RMS error / sigma over seeded sessions (24 parameters each) near 1."""
    z = []
    for k in range(runs_):
        sim = psins19_simulator(np.random.default_rng(100 + k), plan=SHORT)
        z.append(_z(_run(method, sim), _truth(sim)))
    z = np.concatenate(z)
    rms = float(np.sqrt(np.mean(z**2)))
    assert 0.8 < rms < 1.25, (method, rms)


# -- what a sequence cannot see ------------------------------------------------------------

def test_what_a_sequence_cannot_see_is_refused_by_name():
    """Turns about y only (PSINS's first six): the y accelerometer stays horizontal at every
    rest after the first, so its scale and the z bias trade with each other."""
    plan = Plan("y-turns", load_plan("psins19").steps[:7], starts_at_rest=True)
    sim = psins19_simulator(np.random.default_rng(3), plan=plan.scaled(dwell_s=10.0))
    for extras in ((), ("lever_arms",)):
        est = make_estimator("systematic-batch", sim.meta, extras=extras)
        with pytest.raises(CalibrationError, match=r"systematic-batch: the sequence does not "
                                                   r"determine accel\.dKy, accel\.zy, "
                                                   r"accel\.by, accel\.bz \(normal matrix "
                                                   r"condition .*\): leave out the extras it "
                                                   r"cannot see, or use a sequence that turns "
                                                   r"about more axes"):
            run_estimator(est, sim.chunks())


def test_a_parameter_at_the_size_of_its_prior_is_unseen_by_name(short_session):
    """The filter after the first rest: the gyro matrix has seen no turn."""
    est = make_estimator("systematic-ekf", short_session.meta)
    names: list[str] = []

    def first(e, seg):
        if not names:
            names.extend(u.what for u in e.estimate().unobservable)

    with pytest.raises(CalibrationError):
        run_estimator(est, (c for c in short_session.chunks(chunk_size=1000)
                            if c.t_s[0] < 75.0), on_segment=first)
    assert {"gyro.M11", "gyro.M22", "gyro.M33"} <= set(names), names
    assert "accel.bz" not in names  # a rest sees the vertical accelerometer


def test_provisional_estimates_say_what_is_not_yet_determined(short_session):
    est = make_estimator("systematic-ekf", short_session.meta)
    seen = []
    run_estimator(est, short_session.chunks(),
                  on_segment=lambda e, seg: seen.append(e.estimate().unobservable))
    assert len(seen) == 19
    assert seen[0] and not seen[-1]  # the first rest determines nothing of the gyro


def test_checkpoint_and_restore_give_the_same_estimate(short_session):
    chunks = list(short_session.chunks(chunk_size=5000))
    half = len(chunks) // 2
    a = make_estimator("systematic-ekf", short_session.meta)
    for c in chunks[:half]:
        a.update(c)
    state = json.loads(json.dumps(a.get_state()))
    b = type(a).from_state(state)
    for est in (a, b):
        for c in chunks[half:]:
            est.update(c)
        est.finish()
    np.testing.assert_equal(a.estimate().values(), b.estimate().values())  # NaN == NaN


# -- the command line ----------------------------------------------------------------------

def test_cli_calibrates_a_rotation_sequence_with_extras(tmp_path):
    sim = psins19_simulator(np.random.default_rng(8), plan=SHORT)
    write_session(tmp_path / "s.csv", sim.meta, sim.chunks(), truth=_truth(sim).to_document())
    r = subprocess.run([sys.executable, "-m", "sysid.cli", "calibrate", "s.csv", "--method",
                        "systematic-ekf", "--extras", "time_offset", "--no-progress"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "s.systematic-ekf.json").read_text())
    assert doc["method"] == "systematic-ekf"
    assert set(doc["diagnostics"]["systematic"]["extras"]) == {"time_offset"}
    r = subprocess.run([sys.executable, "-m", "sysid.cli", "calibrate", "s.csv", "--method",
                        "norm-exact", "--extras", "time_offset"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2
    assert "--extras is for the systematic methods, not norm-exact" in r.stderr
