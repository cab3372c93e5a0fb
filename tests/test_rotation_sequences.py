"""Rotation sequences in the simulator: turn steps (IMU axes and gimbals), the accelerometer
extras (quadratic scale factor, lever arms, time offset), PSINS's 19-position preset, and the
replay of ``Simulator.chunks()``."""

import json

import numpy as np
import pytest
from scipy.integrate import quad

from sysid.io.calibration import Calibration
from sysid.model.chunk import MOVE, concat_chunks
from sysid.model.plans import Plan, load_plan
from sysid.model.sensors import AccelExtras, ImuModel
from sysid.model.turntable import Turntable, TurntableErrors
from sysid.model.units import DEG
from sysid.stream.simulate import (
    PSINS_KA,
    PSINS_KG,
    SimConfig,
    Simulator,
    paper2018_simulator,
    paper2018_truth,
    psins19_extras,
    psins19_simulator,
    psins19_truth,
)

#: a short sequence: rest, a turn about each kind of axis, rests between
SHORT = {"steps": [
    {"mode": "static", "alpha_deg": 1.0, "beta_deg": -91.0, "gamma_deg": -91.0, "dwell_s": 2.0},
    {"mode": "turn", "axis": "y", "angle_deg": 90.0, "rate_dps": 10.0, "dwell_s": 2.0},
    {"mode": "turn", "axis": "-x", "angle_deg": -90.0, "rate_dps": 10.0, "dwell_s": 2.0},
    {"mode": "turn", "axis": "z", "angle_deg": 90.0, "rate_dps": 10.0, "dwell_s": 2.0},
    {"mode": "turn", "axis": "inner", "angle_deg": 45.0, "rate_dps": 10.0, "dwell_s": 2.0},
    {"mode": "turn", "axis": "middle", "angle_deg": -30.0, "rate_dps": 10.0, "dwell_s": 2.0},
    {"mode": "turn", "axis": "outer", "angle_deg": 120.0, "rate_dps": 10.0, "dwell_s": 2.0}],
    "starts_at_rest": True}


def _quiet(plan: Plan, truth: ImuModel, **config) -> Simulator:
    """Noise-free, unquantised, on an ideal table at latitude 34 N."""
    cfg = SimConfig(latitude_deg=34.0, quantise=False, **config)
    return Simulator(plan, truth, Turntable(), cfg, np.random.default_rng(0))


def _si(sim: Simulator, ch):
    """Sample means of the outputs: accelerometer m/s^2, gyro rad/s, shape (n, 3)."""
    s = sim.config.scale
    return (ch.acc / (s.accel_pulses_per_mps2_s(sim.g) * sim.dt),
            ch.gyro / (s.gyro_pulses_per_rad() * sim.dt))


def _moves(ch) -> list[np.ndarray]:
    idx = np.flatnonzero(ch.mode == MOVE)
    return np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1) if len(idx) else []


def test_turn_gyro_increments_integrate_to_the_commanded_angle():
    """Ideal sensor, no noise: along the turn's axis the gyro increments sum to the angle
    turned plus the (constant) Earth-rate component along it, to 1e-12 rad."""
    plan = Plan.from_dict(SHORT)
    sim = _quiet(plan, ImuModel())
    ch = sim.run()
    _, w = _si(sim, ch)
    turns = _moves(ch)
    assert len(turns) == 6 and ch.segment[0] == 0  # starts at rest: no move before step 1
    for rows, step, prev in zip(turns, plan.steps[1:], plan.steps[:-1], strict=True):
        C0 = prev.C_n_k
        if step.axis in ("x", "y", "z", "-x", "-y", "-z"):
            u = step.turn_axis_k
        else:  # the gimbal's axis in k on an ideal table
            below_middle = Turntable().C_n_k(0.0, 0.0, prev.beta_deg * DEG)  # Ry(beta)
            u = {"outer": C0.T[:, 2], "middle": below_middle.T[:, 0],
                 "inner": np.array([0.0, 1.0, 0.0])}[step.axis]
        earth_along_u = u @ C0.T @ sim.w_ie_n * len(rows) * sim.dt
        turned = u @ w[rows].sum(axis=0) * sim.dt - earth_along_u
        assert abs(turned - step.angle_deg * DEG) < 1e-12
        # and the whole turn: 90 deg at 10 deg/s plus the ramps, in whole samples
        assert len(rows) == int(np.ceil((abs(step.angle_deg) / 10.0 + 10.0 / 30.0) / sim.dt))


def test_turn_samples_match_a_direct_quadrature():
    """Every sample of an IMU-axis turn against 40-point Gauss-Legendre on its pieces between
    the ramp's corners (the trapezoid written out here), of the angular rate theta'(t) u +
    R_u(theta)^T C_k_n(0) w_ie (measured 5e-16 rad) and of the specific force R_u(theta)^T
    C_k_n(0) (0, 0, g) (measured 3e-13 m/s in the ramps, Simpson's fourth-order term)."""
    plan = Plan.from_dict(SHORT)
    sim = _quiet(plan, ImuModel())
    ch = sim.run()
    f, w = _si(sim, ch)
    rows = _moves(ch)[0]
    u, C0 = np.array([0.0, 1.0, 0.0]), plan.steps[0].C_n_k
    a, v = 30.0 * DEG, 10.0 * DEG
    ta, T = v / a, np.pi / 2 / v + v / a
    x, weights = np.polynomial.legendre.leggauss(40)
    for k in range(len(rows)):
        t0, t1 = k * sim.dt, (k + 1) * sim.dt
        edges = sorted({t0, t1} | {p for p in (ta, T - ta, T) if t0 < p < t1})
        ref_w, ref_f = np.zeros(3), np.zeros(3)
        for p0, p1 in zip(edges[:-1], edges[1:], strict=True):
            t = np.clip(0.5 * (p1 - p0) * x + 0.5 * (p1 + p0), 0.0, T)
            theta = np.where(t < ta, 0.5 * a * t**2, np.where(
                t > T - ta, np.pi / 2 - 0.5 * a * (T - t) ** 2, 0.5 * a * ta**2 + v * (t - ta)))
            rate = np.where(t < ta, a * t, np.where(t > T - ta, a * (T - t), v))
            C_k_n = np.swapaxes(C0 @ Turntable().C_n_k(0.0 * t, 0.0 * t, theta), 1, 2)  # R_y
            half = 0.5 * (p1 - p0) * weights[:, None]
            ref_w += (half * (rate[:, None] * u + C_k_n @ sim.w_ie_n)).sum(axis=0)
            ref_f += (half * sim.g * C_k_n[:, :, 2]).sum(axis=0)
        np.testing.assert_allclose(w[rows[k]] * sim.dt, ref_w, rtol=0, atol=2e-15)
        np.testing.assert_allclose(f[rows[k]] * sim.dt, ref_f, rtol=0, atol=1e-12)


@pytest.mark.parametrize("truth", [paper2018_truth(), psins19_truth(9.8)], ids=["paper", "psins"])
def test_every_psins19_rest_reads_the_model_of_its_attitude(truth):
    """Noise-free, unquantised: each rest's accelerometer mean is T_a C_b_k C_k_n g + b_a and
    its gyro mean M_g C_k_n w_ie + b_g in the body frame, to 1e-9 (m/s^2, rad/s relative)."""
    plan = load_plan("psins19")
    sim = _quiet(plan, truth)
    ch = sim.run()
    f, w = _si(sim, ch)
    assert sorted(set(ch.segment)) == list(range(-1, 19))
    for k, step in enumerate(plan.steps):
        m = ch.segment == k
        assert m.sum() == round(step.dwell_s / sim.dt)
        C_k_n = step.C_n_k.T
        f_model = truth.accel.apply(truth.C_b_k @ C_k_n @ [0.0, 0.0, sim.g])
        w_model = truth.gyro_matrix @ truth.C_b_k @ C_k_n @ sim.w_ie_n + truth.gyro.bias
        np.testing.assert_allclose(f[m].mean(axis=0), f_model, rtol=0, atol=1e-9)
        np.testing.assert_allclose(w[m].mean(axis=0), w_model, rtol=0, atol=1e-9 * 7.3e-5)
        np.testing.assert_array_equal(ch.middle_deg[m], step.alpha_deg)


def test_the_gimbal_turns_and_a_repeat_reach_their_rests():
    """Gimbal turns through the chain, and a repeated plan (its first turn moved to its start
    first): every rest reads its commanded attitude."""
    plan = Plan.from_dict(SHORT).repeated(2)
    truth = paper2018_truth()
    sim = _quiet(plan, truth)
    ch = sim.run()
    f, _ = _si(sim, ch)
    for k, step in enumerate(plan.steps):
        m = ch.segment == k
        f_model = truth.accel.apply(truth.C_b_k @ step.C_n_k.T @ [0.0, 0.0, sim.g])
        np.testing.assert_allclose(f[m].mean(axis=0), f_model, rtol=0, atol=1e-9)
    # the repeat starts with a move back to the first rest (6 turns + 1 move + 6 turns)
    assert len(_moves(ch)) == 13


def test_turns_on_a_table_with_errors_reach_the_attitude_they_turn_to():
    """With turntable errors, an IMU-axis turn rotates the true attitude about the fixture's
    own axis: the rest after it reads C_k_n(true start) R_y(90)^T, not the chain."""
    plan = Plan.from_dict(SHORT)
    truth = ImuModel()
    tt = Turntable(TurntableErrors.paper2018(60.0 * 4.8e-6))
    cfg = SimConfig(latitude_deg=34.0, quantise=False)
    sim = Simulator(plan, truth, tt, cfg, np.random.default_rng(2))
    f, _ = _si(sim, ch := sim.run())
    first = f[ch.segment == 0].mean(axis=0) / sim.g  # up in k at the first rest
    after = f[ch.segment == 1].mean(axis=0) / sim.g
    R_y = Turntable().C_n_k(0.0, 0.0, np.pi / 2)
    np.testing.assert_allclose(after, R_y.T @ first, rtol=0, atol=1e-12)
    ideal = plan.steps[1].C_n_k.T[:, 2]
    assert 1e-5 < np.linalg.norm(after - ideal) < 1e-3  # the table's errors are in it


def test_chunks_replay_the_same_session():
    """Issue 22 item 8: two methods opened on one simulator see the same session; the first
    pass still advances the caller's generator past it (as a caller drawing on expects)."""
    rng = np.random.default_rng(5)
    sim = paper2018_simulator(rng, plan="table2")
    a = sim.run()
    after_first = rng.uniform()
    b = concat_chunks(sim.chunks(777))
    for name in ("t_s", "acc", "gyro", "outer_deg"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    one, two = sim.chunks(500), sim.chunks(500)  # two passes open at once
    np.testing.assert_array_equal(next(one).acc, next(two).acc)
    np.testing.assert_array_equal(next(two).gyro, next(one).gyro)
    assert after_first != np.random.default_rng(5).uniform()  # advanced past the session
    assert not np.array_equal(paper2018_simulator(np.random.default_rng(6),
                                                  plan="table2").run().acc, a.acc)


# -- the accelerometer extras ----------------------------------------------------------------

def _pair(extras: AccelExtras, plan: Plan | None = None, **config):
    """(sim without, sim with) the extras: psins19's truth, noise-free and unquantised."""
    plan = plan or Plan.from_dict(SHORT)
    base = psins19_truth(9.8)
    return (_quiet(plan, base, **config), _quiet(plan, base.replace(accel_extras=extras),
                                                  **config))


def test_zero_extras_change_nothing():
    a, b = _pair(AccelExtras(np.zeros(3), np.zeros((3, 3)), 0.0))
    ca, cb = a.run(), b.run()
    np.testing.assert_array_equal(ca.acc, cb.acc)
    np.testing.assert_array_equal(ca.gyro, cb.gyro)
    noisy = paper2018_simulator(np.random.default_rng(1), plan="table2")
    zero = paper2018_simulator(np.random.default_rng(1), plan="table2",
                               truth=paper2018_truth().replace(accel_extras=AccelExtras()))
    np.testing.assert_array_equal(noisy.run().acc, zero.run().acc)


def test_quadratic_scale_factor_adds_ka2_u_squared():
    ka2 = np.array([1e-6, 2e-6, 3e-6])  # 1/(m/s^2)
    a, b = _pair(AccelExtras(quadratic_per_mps2=ka2))
    fa, _ = _si(a, ca := a.run())
    fb, _ = _si(b, b.run())
    u = fa - a.truth.accel.bias  # u = T_a f, every sample
    np.testing.assert_allclose(fb - fa, ka2 * u**2, rtol=1e-9, atol=1e-15)
    # at the first rest, against T_a C_k_n g directly
    T_a, m = a.truth.accel.T, ca.segment == 0
    u0 = T_a @ a.plan.steps[0].C_n_k.T @ [0.0, 0.0, a.g]
    np.testing.assert_allclose((fb - fa)[m].mean(axis=0), ka2 * u0**2, rtol=1e-9)


def test_lever_arms_add_the_tangential_and_centripetal_terms():
    """A turn about z from rest (accelerating at 20 deg/s^2 for exactly 50 samples): over the
    ramp, accelerometer i adds T_a[i] . (integral of dw/dt x r_i + w x (w x r_i)), here by
    quadrature of the inertial rate (turn and Earth); then at cruise the constant centripetal
    term. Rows are the x, y, z accelerometers' positions in b (= k), m."""
    r = np.array([[0.01, 0.02, 0.03], [0.04, 0.05, 0.06], [0.0, 0.0, 0.0]])
    plan = Plan.from_dict({"steps": [
        {"mode": "static", "alpha_deg": 0.0, "beta_deg": 0.0, "dwell_s": 1.0},
        {"mode": "turn", "axis": "z", "angle_deg": 90.0, "rate_dps": 10.0}],
        "starts_at_rest": True})
    a, b = _pair(AccelExtras(lever_arms_b_m=r), plan, slew_accel_dps2=20.0)
    fa, _ = _si(a, ca := a.run())
    fb, _ = _si(b, b.run())
    d = (fb - fa) * a.dt  # the lever arms' part of each sample's integral of u
    rows = _moves(ca)[0]
    acc, v = 20.0 * DEG, 10.0 * DEG
    ta = v / acc  # 0.5 s: 50 samples
    u = np.array([0.0, 0.0, 1.0])
    T_a = a.truth.accel.T

    def w_k(t):  # inertial rate in k: the turn and the Earth rate seen from the turning fixture
        th = 0.5 * acc * t * t
        return acc * t * u + Turntable().C_n_k(th, 0.0, 0.0).T @ a.w_ie_n

    def centripetal(t, i, j):
        w = w_k(t)
        return np.cross(w, np.cross(w, r[i]))[j]

    for i in range(3):
        tangential = np.cross(w_k(ta) - w_k(0.0), r[i])
        cen = [quad(centripetal, 0.0, ta, args=(i, j), epsabs=1e-15)[0] for j in range(3)]
        expect = T_a[i] @ (tangential + cen)
        assert d[rows[:50], i].sum() == pytest.approx(expect, rel=1e-9, abs=1e-15)
    cruise = rows[200]
    w = v * u
    for i in range(3):
        expect = T_a[i] @ np.cross(w, np.cross(w, r[i])) * a.dt
        assert d[cruise, i] == pytest.approx(expect, rel=2e-3)  # the Earth rate's share 1e-3
    assert np.all(d[ca.segment >= 0] == 0.0)  # at rest (fixed on the Earth) nothing


def test_time_offset_lags_the_accelerometer_samples():
    """tau = one sample interval: at cruise each accelerometer sample of a turn reads the
    previous one of the unshifted stream but for the second-order term tau^2/2 f'' (1e-3 of
    the change; 1.5e-2 in the ramps, where f'' holds g theta''); exactly, the first-order
    model adds -tau T_a (f(t) - f(t - dt)), f = C_k_n g at the sample boundaries."""
    dt = 0.01
    a, b = _pair(AccelExtras(time_offset_s=dt))
    fa, _ = _si(a, ca := a.run())
    fb, _ = _si(b, b.run())
    rows = _moves(ca)[0]  # the turn about y
    inner = rows[40:-40]  # the cruise (the ramps take 33.3 samples)
    change = np.abs(fa[inner] - fa[inner - 1]).max()
    assert change > 1e-2
    np.testing.assert_allclose(fb[inner], fa[inner - 1], rtol=0, atol=2e-3 * change)
    # exactly the first-order term: f at sample ends from the commanded attitude (ideal table)
    C = Turntable().C_n_k(ca.outer_deg * DEG, ca.middle_deg * DEG, ca.inner_deg * DEG)
    f_end = C[:, 2, :] * a.g  # C_k_n (0, 0, g) at each sample's end
    T_a = a.truth.accel.T
    expect = -dt * (f_end[rows] - f_end[rows - 1]) @ T_a.T / a.dt
    np.testing.assert_allclose(fb[rows] - fa[rows], expect, rtol=0, atol=1e-12)
    assert np.all(fb[ca.segment >= 0] == fa[ca.segment >= 0])


# -- the psins19 preset and the document ---------------------------------------------------

def test_psins19_truth_is_the_inverse_of_psins_compensation():
    g = 9.7965
    t = psins19_truth(g, psins19_extras(g))
    np.testing.assert_allclose(t.gyro_matrix, np.linalg.inv(PSINS_KG), rtol=0, atol=1e-15)
    np.testing.assert_allclose(t.accel.T, np.linalg.inv(PSINS_KA), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(t.theta4, 0.0)
    # PSINS compensates w = Kg N - eb, f = Ka N - db: zero input gives N = Kg^-1 eb, Ka^-1 db
    np.testing.assert_allclose(PSINS_KG @ t.gyro.bias / (DEG / 3600), [0.1, 0.2, 0.3], rtol=1e-12)
    np.testing.assert_allclose(PSINS_KA @ t.accel.bias / (1e-6 * g), [100, 200, 300], rtol=1e-12)
    ex = t.accel_extras
    np.testing.assert_allclose(ex.quadratic_per_mps2 * g * 1e6, [10, 20, 30], rtol=1e-12)
    assert ex.time_offset_s == 0.005 and np.all(ex.lever_arms_b_m[2] == 0.0)


def test_calibration_document_states_the_extras(tmp_path):
    g = 9.7965
    truth = psins19_truth(g, psins19_extras(g))
    cal = Calibration.from_truth(truth, g)
    cal.save(tmp_path / "t.json")
    doc = json.loads((tmp_path / "t.json").read_text())
    assert doc["accel_extras"]["quadratic_ug_per_g2"] == pytest.approx([10.0, 20.0, 30.0])
    assert doc["accel_extras"]["lever_arms_m"][1] == pytest.approx([0.04, 0.05, 0.06])
    assert doc["accel_extras"]["time_offset_s"] == 0.005
    back = Calibration.load(tmp_path / "t.json").accel_extras
    np.testing.assert_allclose(back.quadratic_per_mps2, truth.accel_extras.quadratic_per_mps2,
                               rtol=1e-15)
    assert "accel_extras" not in Calibration.from_truth(psins19_truth(g), g).to_document()


def test_simulate_cli_psins19_preset_with_extras(tmp_path, capsys):
    from sysid.cli.app import main
    from sysid.io.session import read_meta
    from sysid.model.units import HOUR

    plan = tmp_path / "short.toml"
    plan.write_text('starts_at_rest = true\nsteps = [ { mode = "static", alpha_deg = 1.0, '
                    'beta_deg = -91.0, gamma_deg = -91.0, dwell_s = 1.0 }, { mode = "turn", '
                    'axis = "y", angle_deg = 90.0, rate_dps = 10.0, dwell_s = 1.0 } ]\n')
    out = tmp_path / "p.csv"
    assert main(["simulate", "--preset", "psins19", "--plan", str(plan), "--out", str(out),
                 "--accel-quadratic-ug-per-g2", "10,20,30", "--accel-lever-arms-cm",
                 "1,2,3,4,5,6", "--accel-time-offset-ms", "5"]) == 0
    meta = read_meta(out)
    g = meta.gravity_mps2
    assert meta.latitude_deg == 34.0 and meta.sample_rate_hz == 100.0
    acc_density, gyro_density = meta.stated_noise
    assert acc_density == pytest.approx(10e-6 * g)  # 10 ug/sqrt(Hz)
    assert gyro_density == pytest.approx(0.001 * DEG / np.sqrt(HOUR))  # 0.001 deg/sqrt(h)
    doc = json.loads((tmp_path / "p.truth.json").read_text())
    np.testing.assert_allclose(doc["accel_extras"]["lever_arms_m"],
                               [[0.01, 0.02, 0.03], [0.04, 0.05, 0.06], [0.0, 0.0, 0.0]])
    assert doc["accel_extras"]["time_offset_s"] == pytest.approx(0.005)
    with pytest.raises(SystemExit):
        main(["simulate", "--accel-lever-arms-cm", "1,2,3", "--out", str(out)])
    assert "expected 6 comma-separated numbers, got 3" in capsys.readouterr().err


def test_psins19_simulator_streams_the_sequence():
    sim = psins19_simulator(np.random.default_rng(0))
    ch = sim.run()
    assert ch.segment[0] == 0 and len(_moves(ch)) == 18
    # PSINS's 982 s, each turn longer by its ramps (10 / 30 s) rounded up to whole samples
    assert ch.t_s[-1] == pytest.approx(982.0 + 18 * 0.34)


def test_turns_take_every_noise_model_and_stream_independently_of_the_chunk_size():
    from sysid.stream.noise import NoiseSpec

    every = NoiseSpec(accel_density=2e-4, gyro_density=3e-7, accel_bias_instability_mps2=2e-5,
                      gyro_bias_instability_radps=5e-8, accel_bias_rw_mps2_per_sqrt_s=1e-6,
                      gyro_bias_rw_radps_per_sqrt_s=1e-9, temperature_rate_K_per_h=5.0,
                      accel_temp_coeff_mps2_per_K=1e-5, sample_jitter_s=1e-4, student_t_dof=5.0)
    sim = psins19_simulator(np.random.default_rng(4), plan=Plan.from_dict(SHORT), noise=every,
                            truth=psins19_truth(9.8, psins19_extras(9.8)))
    whole = sim.run()
    parts = concat_chunks(sim.chunks(333))
    for name in ("t_s", "acc", "gyro", "inner_deg"):
        np.testing.assert_array_equal(getattr(parts, name), getattr(whole, name))
    assert len(_moves(whole)) == 6


def test_psins19_rest_means_scatter_by_the_stated_noise():
    """PSINS's VRW 10 ug/sqrt(Hz): each rest's accelerometer mean is off the model by
    N / sqrt(dwell) (chi-square over 19 rests x 3 axes)."""
    sim = psins19_simulator(np.random.default_rng(7))
    ch = sim.run()
    f, _ = _si(sim, ch)
    t = sim.truth
    z = []
    for k, step in enumerate(sim.plan.steps):
        m = ch.segment == k
        model = t.accel.apply(step.C_n_k.T @ [0.0, 0.0, sim.g])
        z.append((f[m].mean(axis=0) - model) / (sim.config.noise.accel_density
                                                 / np.sqrt(step.dwell_s)))
    z = np.concatenate(z)
    assert 0.55 < np.mean(z**2) < 1.6 and np.max(np.abs(z)) < 4.0


def test_the_live_progress_takes_no_norm_bound_on_a_rotation_sequence():
    """``sysid calibrate`` on a terminal asks for the plan's norm-observation bound: a
    sequence without rate runs has none (it was a LinAlgError)."""
    from sysid.viz.live import plan_bounds

    assert plan_bounds(psins19_simulator(np.random.default_rng(0)).meta) is None
    assert plan_bounds(paper2018_simulator(np.random.default_rng(0)).meta)
