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
