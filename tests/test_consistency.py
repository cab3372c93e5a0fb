"""Monte Carlo consistency of every reported number: for all 32 parameters of the document
(``PARAMETERS``: both triads, body m_ij, theta4, lambda4, the tilt) the RMS of error / sigma
over 200 seeded sessions (100 for the slow noise models) lies in [0.8, 1.25], per noise model;
and a bias that drifts through the session is flagged and scaled, not silently trusted.

Each session draws its own truth (around the paper's), its turntable's zero, perpendicularity
and tilt errors (normal, 5 arcsec: the uncertainty the unification carries by default) and its
1' angular-position errors. 20 Hz sampling with the paper's densities: the segment means'
statistics of 100 Hz at a fifth of the simulation cost, but not the noise estimate's (a block of
100 samples holds 5x the white noise beside the same quantisation), so the noise taken from
the data is also tested at 100 Hz. Noise models (``noise_model``, the simulator's
``NoiseSpec``): white, white without stated densities or angular scatter, and marked slow,
Student-t, flicker, sample-time jitter (2 and 100 us) and a bias random walk (mild and ten
times that).
The fastest path: segment statistics straight into
``calibrate_segments`` (norm-exact, angle-free unification).
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from sysid.estimators.norm.batch import calibrate_segments
from sysid.io.calibration import PARAMETER_NAMES, Calibration
from sysid.model.chunk import ACCEL_NOISE_KEY, GYRO_NOISE_KEY, TURNTABLE_ANGLE_SIGMA_KEY
from sysid.model.earth import normal_gravity_mps2
from sysid.model.plans import load_plan
from sysid.model.sensors import ImuModel, TriadModel
from sysid.model.turntable import Turntable, TurntableErrors
from sysid.model.units import ARCMIN, ARCSEC, DEG, DEG_PER_H
from sysid.stream.noise import NoiseSpec
from sysid.stream.segments import segment_stats
from sysid.stream.simulate import Simulator, paper2018_config, paper2018_truth

RUNS = 200
#: sessions per model where the white-noise model is not the point: one parameter's RMS of
#: err/sigma then has a standard error of about 0.07, so [0.8, 1.25] is -2.9 to +3.6 of them
#: (Student-t's heavy tails keep RUNS: at 100 its extremes read 0.826 and 1.202)
HEAVY_RUNS = 100
RATE_HZ = 20.0
#: the mild bias random walk of issue 13 (gyro rad/s/sqrt(s), accelerometer in g/sqrt(s))
MILD_GYRO_RW, MILD_ACCEL_RW_G = 1.6e-4 * DEG_PER_H, 1.6e-7
GROUPS = {"accel": slice(0, 9), "gyro": slice(9, 18), "theta4": slice(18, 21),
          "lambda4": slice(21, 24), "tilt": slice(24, 26), "body m_ij": slice(26, 32)}


def _truth(rng: np.random.Generator) -> ImuModel:
    base = paper2018_truth()

    def near(t: TriadModel, bias_sigma: float) -> TriadModel:
        return TriadModel(t.scale_factor_error + rng.normal(0, 1e-3, 3),
                          t.misalignment + rng.normal(0, 1e-3, 3),
                          t.bias + rng.normal(0, bias_sigma, 3))

    return ImuModel(near(base.accel, 0.01), near(base.gyro, 0.5 * DEG_PER_H),
                    rng.normal(0, 10 * ARCMIN, 3), rng.normal(0, 10 * ARCMIN, 3))


def noise_model(model: str) -> NoiseSpec:
    """The paper's white noise (1e-5 g, 0.01 deg/h per position) plus the model's extra."""
    g = normal_gravity_mps2(45 * DEG)
    k = {"drift": 1.0, "drift-10x": 10.0}.get(model, 0.0)
    extra = {"student-t": {"student_t_dof": 4.0},
             "jitter": {"sample_jitter_s": 2e-6},
             "jitter-1e-4": {"sample_jitter_s": 1e-4},
             "flicker": {"gyro_bias_instability_radps": 1e-3 * DEG_PER_H,
                         "accel_bias_instability_mps2": 1e-6 * g}}.get(model, {})
    if k:
        extra = {"gyro_bias_rw_radps_per_sqrt_s": k * MILD_GYRO_RW,
                 "accel_bias_rw_mps2_per_sqrt_s": k * MILD_ACCEL_RW_G * g}
    return NoiseSpec.position_sigma(1e-5, 10.0, 0.01, 36.0, g, **extra)


def trial(i: int, model: str, seed: int = 2026,
          rate_hz: float = RATE_HZ) -> tuple[np.ndarray, np.ndarray, dict]:
    """(error, sigma) of the 32 parameters in document units and the diagnostics, session i."""
    rng = np.random.default_rng([seed, i])
    geometry = rng.normal(0.0, 5 * ARCSEC, 6)  # tilt_x0, tilt_y0, perp_mo, perp_mi, zeros
    sim = Simulator(load_plan("paper2018"), _truth(rng),
                    Turntable(TurntableErrors(*geometry, angle_error_rad=ARCMIN)),
                    paper2018_config(sample_rate_hz=rate_hz, noise=noise_model(model)), rng)
    meta = sim.meta
    if model == "white-unstated":  # noise and angular scatter estimated from the data
        for key in (ACCEL_NOISE_KEY, GYRO_NOISE_KEY, TURNTABLE_ANGLE_SIGMA_KEY):
            del meta.extra[key]
    cal = calibrate_segments(segment_stats(sim.chunks(), rate_hz), meta)
    e = sim.turntable.errors
    truth = Calibration.from_truth(sim.truth, meta.gravity_mps2, (e.tilt_x0, e.tilt_y0)).values()
    v, s = cal.values(), cal.sigmas()
    err = np.array([v[p] - truth[p] for p in PARAMETER_NAMES])
    return err, np.array([s[p] for p in PARAMETER_NAMES]), cal.diagnostics


@cache
def normalised(model: str, runs: int = RUNS) -> np.ndarray:
    """error / sigma, shape (runs, 32); a trial that raises fails the test (no silent drop)."""
    return np.array([(lambda e, s, _: e / s)(*trial(i, model)) for i in range(runs)])


def _out_of_band(z: np.ndarray) -> dict[str, float]:
    rms = np.sqrt(np.mean(z**2, axis=0))
    return {p: round(float(r), 3) for p, r in zip(PARAMETER_NAMES, rms, strict=True)
            if not 0.8 <= r <= 1.25}


@pytest.mark.parametrize("model", ["white", "white-unstated"])
def test_every_reported_sigma_is_right_under_white_noise(model):
    z = normalised(model)
    assert np.all(np.isfinite(z))
    assert _out_of_band(z) == {}
    for name, sl in GROUPS.items():  # each group as a whole, tighter
        assert 0.88 <= np.sqrt(np.mean(z[:, sl] ** 2)) <= 1.12, name


@pytest.mark.slow
@pytest.mark.parametrize("model", ["student-t", "flicker", "jitter", "jitter-1e-4"])
def test_every_reported_sigma_is_right_under_heavier_noise(model):
    """Student-t white noise (4 dof, same RMS); gyro bias instability 1e-3 deg/h and
    accelerometer 1e-6 g (flicker over 1-1000 s); 2 us and 100 us RMS sample-time jitter
    (estimated from the pulses, ``estimate_jitter``: without it the gyro's RMS error/sigma
    at 100 us was 1.50, up to 2.12 for one parameter, and 1.35 already at 10 us). 100
    sessions each but Student-t's, 200 (measured extremes 0.876-1.130 over the 32
    parameters at 100)."""
    z = normalised(model, RUNS if model == "student-t" else HEAVY_RUNS)
    assert np.all(np.isfinite(z))
    assert _out_of_band(z) == {}


@pytest.mark.slow
def test_every_reported_sigma_is_right_under_a_mild_drifting_bias():
    """A bias random walk of 1.6e-4 deg/h/sqrt(s) and 1.6e-7 g/sqrt(s): below what the noise
    model tests can see, and harmless to the sigmas (100 sessions; extremes 0.916-1.168)."""
    z = normalised("drift", HEAVY_RUNS)
    assert np.all(np.isfinite(z))
    assert _out_of_band(z) == {}


def test_at_100_hz_the_noise_from_the_data_says_how_little_it_knows():
    """At 100 Hz, the default rate (the tests above run at 20 Hz, where a 100-sample block
    holds 5x the white noise), a block of the paper's gyro in a rate run holds 3% white noise
    beside the counter's end fractions: the data determine the gyro noise on a few degrees of
    freedom, and its estimate spreads over 0-3x the truth. With the blocks' count for its
    dof (462; the accelerometer's 144), the fit checks scaled 8 of 120 sessions and the dof
    claimed a spread of 7% (12%) where it is 105-120% (22-24%). Now the dof are the
    estimate's own: over 60 sessions the spread of a segment sum's variance ``n s^2 + 1/6``
    is sqrt(2 / dof) to within 2x (measured 0.70x gyro, 0.78x accelerometer), at most 2
    sessions are scaled (measured 0), every sigma is finite and every group's RMS
    error/sigma is in [0.8, 1.25] (measured 0.92-1.13)."""
    from sysid.stream.segments import QUANT_VAR, NoiseEstimate

    runs = [trial(i, "white-unstated", seed=5, rate_hz=100.0) for i in range(60)]
    z = np.array([e / s for e, s, _ in runs])
    assert np.all(np.isfinite(z))
    for name, sl in GROUPS.items():
        assert 0.8 <= np.sqrt(np.mean(z[:, sl] ** 2)) <= 1.25, name
    checks = [[d["accel_fit"], d["gyro_fit"], d["unification"]["fit"]] for _, _, d in runs]
    assert sum(any(c.scale > 1.0 for c in cs) for cs in checks) <= 2
    meta = Simulator(load_plan("paper2018"), paper2018_truth(), Turntable(TurntableErrors()),
                     paper2018_config(sample_rate_hz=100.0), np.random.default_rng(0)).meta
    for sensor, n, fit in (("accel", 1000, 0), ("gyro", 3600, 1)):
        key = f"{sensor}_density_{'mps2' if sensor == 'accel' else 'radps'}_sqrt_s"
        var = np.array([getattr(NoiseEstimate.from_densities(*([d] * 2), meta),
                                "acc_var" if sensor == "accel" else "gyro_var")
                        for d in (np.array(r[2]["noise"][key]) for r in runs)])
        V = n * var + QUANT_VAR  # counts^2 of a dwell's (1000) or a rate run's (3600) sum
        dof = np.median([cs[fit].noise_dof for cs in checks])
        spread = np.std(V, axis=0) / np.mean(V, axis=0)
        assert np.all((0.5 < spread / np.sqrt(2 / dof)) & (spread / np.sqrt(2 / dof) < 2.0)), \
            (sensor, dof, spread)


def test_theta4_unbiased_when_the_turntable_geometry_is_drawn():
    """The zero and perpendicularity errors are carried in the sigma, not absorbed as a bias:
    with them drawn per session, theta4_y and lambda4_y have no mean error (|t| < 3.5)."""
    z = normalised("white")
    for p in ("body.theta4_y", "body.lambda4_y"):
        k = PARAMETER_NAMES.index(p)
        t = z[:, k].mean() / (z[:, k].std(ddof=1) / np.sqrt(len(z)))
        assert abs(t) < 3.5, (p, t)


def test_white_noise_rarely_triggers_the_noise_model_test():
    scaled = [trial(i, "white")[2]["unification"]["fit"].scale > 1.0 for i in range(40)]
    assert sum(scaled) <= 3  # 1% per session expected


@pytest.mark.slow
def test_a_strongly_drifting_bias_is_flagged_and_scaled():
    """At ten times the mild drift the gyro's errors reach 11 sigma unscaled; the angle-free
    fit's chi2 (36 dof) flags every session and its Birge ratio scales both triads."""
    runs = [trial(i, "drift-10x") for i in range(30)]
    for _, _, d in runs:
        assert d["unification"]["fit"].scale > 1.5
        assert d["gyro_fit"].warning and d["accel_fit"].warning
    z = np.array([e / s for e, s, _ in runs])
    gyro = np.sqrt(np.mean(z[:, GROUPS["gyro"]] ** 2))
    assert 0.6 <= gyro <= 1.6  # 2.8 without the scaling


def test_the_document_says_what_theta4_is_and_which_turntable_sigmas_it_carries():
    _, _, stated = trial(0, "white")
    _, _, silent = trial(0, "white-unstated")
    for d in (stated, silent):
        u = d["unification"]
        assert "true zero" in u["definition"] and "C_b_k = expm(-[theta4 x])" in u["definition"]
        assert u["turntable"]["zero_sigma_rad"] == pytest.approx(5 * ARCSEC)
        assert u["turntable"]["source"]["zero"].startswith("default: 5 arcsec")
    assert stated["unification"]["turntable"]["source"]["angle"] == "stated"
    est = silent["unification"]["turntable"]
    assert est["source"]["angle"].startswith("estimated from the static dwells")
    # the simulator's 1' uniform errors: sigma 1'/sqrt(3) = 1.68e-4 rad, 27 dof (+-14%)
    assert est["angle_sigma_rad"] == pytest.approx(ARCMIN / np.sqrt(3), rel=0.45)


def test_angle_errors_act_about_the_middle_and_inner_axes_only():
    """At the Table 2 dwells 'up' lies along z_k or y_k (the inner axis): an error about the
    middle (x_k) and inner axes cannot turn it about z_k, so theta4_z owes nothing to them."""
    from sysid.estimators.norm.batch import fit_triads
    from sysid.estimators.shared import unify
    from sysid.estimators.shared.noise import noise_for
    from sysid.stream.segments import SegmentArrays

    rng = np.random.default_rng(1)
    sim = Simulator(load_plan("paper2018"), paper2018_truth(),
                    Turntable(TurntableErrors(angle_error_rad=ARCMIN)),
                    paper2018_config(sample_rate_hz=RATE_HZ), rng)
    segs = segment_stats(sim.chunks(), RATE_HZ)
    seg = SegmentArrays.from_stats(segs, sim.meta, noise_for(segs, sim.meta))
    fa, _ = fit_triads(seg, sim.meta, "norm-exact")
    g = sim.meta.gravity_mps2
    none = unify.TurntableSigma(0.0, 0.0, 0.0)
    angle = unify.TurntableSigma(1e-4, 0.0, 0.0)
    s0 = np.sqrt(np.diag(unify.solve_attitude(seg, fa, g, none)[2]))
    s1 = np.sqrt(np.diag(unify.solve_attitude(seg, fa, g, angle)[2]))
    assert s1[2] == pytest.approx(s0[2], rel=0.01)  # theta4_z: noise only (+0.14%)
    assert np.all(s1[[0, 1, 3, 4]] > 4 * s0[[0, 1, 3, 4]])  # theta4_x, _y, tilt: 5.8-9.4x
