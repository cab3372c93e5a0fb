import numpy as np
import pytest

from sysid.model.chunk import RATE, STATIC
from sysid.model.earth import normal_gravity_mps2, rate_norm
from sysid.model.errors import PlanError
from sysid.model.observation import predicted_norm
from sysid.model.plans import check_plan, icosahedron_vertices, load_plan
from sysid.model.turntable import Turntable, TurntableErrors
from sysid.model.units import ARCSEC, DEG


def test_table1_positions_land_on_icosahedron_vertices():
    rep = check_plan(load_plan("icosahedron12"))
    assert rep.up_to_vertex_arcsec.max() < 2.0
    assert rep.axis_to_vertex_arcsec.max() < 2.0
    # every vertex is used once
    nearest = np.argmax(rep.up_k @ icosahedron_vertices().T, axis=1)
    assert sorted(nearest) == list(range(12))


def test_information_matrices_rank():
    assert "rank 9/9" in check_plan(load_plan("icosahedron12")).format()
    coplanar = check_plan(load_plan("coplanar12"))
    assert np.linalg.matrix_rank(coplanar.accel_information, tol=1e-9) < 9


def test_chain_is_a_rotation_and_outer_axis_ignores_gamma():
    e = TurntableErrors.paper2018(60 * ARCSEC)
    tt = Turntable(e)
    C = tt.C_n_k(np.linspace(0, 6, 7), 0.3, -1.1, 1e-4, -2e-4)
    np.testing.assert_allclose(C @ np.swapaxes(C, -1, -2), np.broadcast_to(np.eye(3), C.shape),
                               atol=1e-15)
    u = tt.outer_axis_k(0.3, -1.1, 1e-4, -2e-4)
    # the outer axis in n, expressed in k, is the same whatever gamma
    np.testing.assert_allclose(np.einsum("nji,j->ni", C, tt.outer_axis_n), np.tile(u, (7, 1)),
                               atol=1e-15)


def test_ideal_turntable_gives_unit_norm_and_expected_rate(ideal_session):
    sim, segs = ideal_session
    meta = sim.meta
    st = [s for s in segs if s.mode == STATIC]
    rt = [s for s in segs if s.mode == RATE]
    f = np.array([s.acc_mean_mps2(meta) for s in st])
    w = np.array([s.gyro_mean_radps(meta) for s in rt])
    np.testing.assert_allclose(predicted_norm(sim.truth.accel.to_vector(), f) / meta.gravity_mps2,
                               1.0, rtol=0, atol=1e-13)
    r0 = rate_norm(np.array([s.rate_dps for s in rt]) * DEG, meta.latitude_rad)
    np.testing.assert_allclose(predicted_norm(sim.truth.gyro.to_vector(), w), r0, rtol=1e-12)


def test_normal_gravity_values():
    assert normal_gravity_mps2(0.0) == pytest.approx(9.7803253359)
    assert normal_gravity_mps2(np.pi / 2) == pytest.approx(9.8321849379, abs=1e-8)


def test_plan_errors(tmp_path):
    with pytest.raises(PlanError, match="not found"):
        load_plan("no-such-plan")
    bad = tmp_path / "bad.toml"
    bad.write_text('steps = [ { mode = "spin", alpha_deg = 0.0, beta_deg = 0.0 } ]\n')
    with pytest.raises(PlanError, match="step 1: mode must be one of"):
        load_plan(bad)
    bad.write_text('steps = [ { mode = "static", alpha_deg = 0.0 } ]\n')
    with pytest.raises(PlanError, match="step 1: missing beta_deg"):
        load_plan(bad)
    bad.write_text('steps = [ { mode = "rate", alpha_deg = 0.0, beta_deg = 0.0 } ]\n')
    with pytest.raises(PlanError, match="rate_dps != 0"):
        load_plan(bad)
    bad.write_text("steps = [ {")
    with pytest.raises(PlanError, match="not a valid TOML plan"):
        load_plan(bad)


def test_paper_schedule_contents():
    p = load_plan("paper2018")
    assert len(p.static_steps) == 16 and len(p.rate_steps) == 14
    assert {s.role for s in p.steps} == {"norm", "attitude", "unify"}
    assert all(s.duration_s == pytest.approx(36.0) for s in p.rate_steps)


# -- turn steps (rotation sequences) -------------------------------------------------------

def _psins_rests_up_k() -> np.ndarray:
    """'Up' in k at PSINS's 19 rests, by a direct product of axis rotations (scipy): att0 =
    (pitch 1, roll -91, yaw -91) deg as Rz(yaw) Rx(pitch) Ry(roll), then the 18 turns of
    test_system_calibration_19pos.m as Cnb0 * rv2m(U * angle)."""
    from scipy.spatial.transform import Rotation

    C = Rotation.from_euler("ZXY", [-91.0, 1.0, -91.0], degrees=True)  # intrinsic z, x, y
    turns = [((0, 1, 0), 90)] * 3 + [((0, 1, 0), -90)] * 3 + [((0, 0, 1), 90)] \
        + [((1, 0, 0), 90)] * 3 + [((-1, 0, 0), 90)] * 3 + [((0, 0, 1), 90)] * 2 \
        + [((0, 0, -1), 90)] * 3
    ups = [C.inv().apply([0.0, 0.0, 1.0])]
    for u, a in turns:
        C = C * Rotation.from_rotvec(np.deg2rad(a) * np.array(u, float))
        ups.append(C.inv().apply([0.0, 0.0, 1.0]))
    return np.array(ups)


def test_psins19_is_the_19_position_sequence():
    p = load_plan("psins19")
    assert len(p.steps) == 19 and p.starts_at_rest
    assert [s.mode for s in p.steps] == ["static"] + ["turn"] * 18
    assert len(p.static_steps) == 19 and len(p.turn_steps) == 18 and not p.rate_steps
    assert [s.dwell_s for s in p.steps] == [70.0, 90.0] + [40.0] * 16 + [20.0]
    assert [s.axis for s in p.turn_steps] == ["y"] * 6 + ["z"] + ["x"] * 3 + ["-x"] * 3 \
        + ["z"] * 2 + ["-z"] * 3
    assert [s.angle_deg for s in p.turn_steps] == [90.0] * 3 + [-90.0] * 3 + [90.0] * 12
    assert all(s.rate_dps == 10.0 for s in p.turn_steps)
    assert sum(s.duration_s for s in p.steps) == pytest.approx(982.0)  # PSINS's 98,200 samples
    up_direct = _psins_rests_up_k()
    up_steps = np.array([s.C_n_k.T[:, 2] for s in p.steps])
    np.testing.assert_allclose(up_steps, up_direct, rtol=0, atol=1e-13)
    np.testing.assert_allclose(check_plan(p).up_k, up_direct, rtol=0, atol=1e-13)
    # the first rest: x_k up but for the 1 deg of pitch and of roll beyond -90
    assert np.cos(np.deg2rad(1.5)) < up_direct[0][0] < np.cos(np.deg2rad(1.0))


def test_plan_show_lists_the_turns():
    text = check_plan(load_plan("psins19")).format()
    assert "19 steps (1 static, 0 rate, 18 turns)" in text
    assert "turn -x +90 deg at 10 deg/s, rest 40 s" in text
    assert "turn y +90 deg at 10 deg/s, rest 90 s" in text
    assert "accelerometer norm-observation information (9 parameters, unit noise): rank 9/9" \
        in text


def test_gimbal_angles_rebuild_the_attitude_even_at_gimbal_lock():
    from sysid.model.turntable import ideal_gimbal_angles

    rng = np.random.default_rng(3)
    ang = rng.uniform(-np.pi, np.pi, (200, 3))
    ang[:50, 1] = np.pi / 2  # locked: only gamma + beta matters
    ang[50:100, 1] = -np.pi / 2
    C = Turntable().C_n_k(ang[:, 0], ang[:, 1], ang[:, 2])
    rebuilt = Turntable().C_n_k(*ideal_gimbal_angles(C))
    np.testing.assert_allclose(rebuilt, C, rtol=0, atol=1e-14)


def test_turn_steps_round_trip_and_gimbal_turns_add_their_angle():
    from sysid.model.plans import Plan

    p = Plan.from_dict({"steps": [
        {"mode": "static", "alpha_deg": 10.0, "beta_deg": 20.0, "gamma_deg": 30.0},
        {"mode": "turn", "axis": "middle", "angle_deg": -45.0, "rate_dps": 5.0},
        {"mode": "turn", "axis": "outer", "angle_deg": 400.0, "rate_dps": 20.0, "dwell_s": 3.0},
        {"mode": "turn", "axis": "-y", "angle_deg": 30.0, "rate_dps": 5.0}]})
    assert [(s.gamma_deg, s.alpha_deg, s.beta_deg) for s in p.steps[1:3]] == \
        [(30.0, -35.0, 20.0), (430.0, -35.0, 20.0)]
    expect = p.steps[2].C_n_k @ Turntable().C_n_k(0.0, 0.0, np.deg2rad(-30.0))
    np.testing.assert_allclose(p.steps[3].C_n_k, expect, rtol=0, atol=1e-14)
    again = Plan.from_dict(p.to_dict())
    assert again.steps == p.steps
    assert p.steps[1].duration_s == pytest.approx(9.0 + 10.0)
    np.testing.assert_allclose(p.steps[3].turn_start_deg(), (430.0 - 360.0, -35.0, 20.0),
                               atol=1e-12)
    assert p.steps[2].turn_start_deg() == (30.0, -35.0, 20.0)


@pytest.mark.parametrize(("step", "message"), [
    ({"axis": "w", "angle_deg": 90.0, "rate_dps": 9.0},
     "step 2: a turn's axis must be one of ('x', 'y', 'z', '-x', '-y', '-z', 'outer', 'middle', "
     "'inner'), got 'w'"),
    ({"axis": "x", "rate_dps": 9.0}, "step 2: missing angle_deg"),
    ({"angle_deg": 90.0, "rate_dps": 9.0}, "step 2: missing axis"),
    ({"axis": "x", "angle_deg": 0.0, "rate_dps": 9.0},
     "step 2: a turn needs a finite angle_deg != 0, got 0"),
    ({"axis": "x", "angle_deg": 90.0, "rate_dps": -9.0},
     "step 2: a turn needs rate_dps > 0 (the sign of angle_deg turns it the other way), got -9"),
    ({"axis": "x", "angle_deg": 90.0, "rate_dps": 9.0, "dwell_s": 0.0},
     "step 2: dwell_s must be > 0"),
    ({"axis": "inner", "angle_deg": 90.0, "rate_dps": 9.0, "beta_deg": 80.0},
     "step 2: the turn ends at alpha 0.000000, beta 90.000000, gamma 0.000000 deg, 10 deg from "
     "the angles stated"),
])
def test_bad_turn_steps_are_refused(step, message):
    from sysid.model.plans import Plan

    steps = [{"mode": "static", "alpha_deg": 0.0, "beta_deg": 0.0}, {"mode": "turn", **step}]
    with pytest.raises(PlanError) as err:
        Plan.from_dict({"steps": steps}, "t.toml")
    assert str(err.value) == f"t.toml: {message}"
