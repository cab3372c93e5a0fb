import numpy as np
import pytest
from scipy.linalg import expm

from sysid.model.frames import (
    exp_so3,
    flip_lower_cholesky,
    log_so3,
    lower_times_rotation,
    skew,
    wahba,
)
from sysid.model.sensors import ImuModel, TriadModel, TriadPrior, k_vector_rows, mounting_dcm
from sysid.stream.simulate import paper2018_truth

PAPER_ACCEL = TriadModel([0.002, 0.008, 0.006], [1e-4, 1e-4, 1e-4], [0.0008, -0.001, -0.0032])


def random_triads(n, seed=3):
    rng = np.random.default_rng(seed)
    return [TriadModel(rng.normal(0, 1e-2, 3), rng.normal(0, 1e-2, 3), rng.normal(0, 1e-2, 3))
            for _ in range(n)]


@pytest.mark.parametrize("tri", random_triads(20))
def test_k_vector_round_trip_is_exact(tri):
    for r0 in (1.0, 0.17):
        scaled = TriadModel(tri.scale_factor_error, tri.misalignment, tri.bias * r0)
        back = TriadModel.from_k_vector(scaled.to_k_vector(r0), r0)
        np.testing.assert_allclose(back.to_vector(), scaled.to_vector(), rtol=0, atol=1e-14)


def test_k_vector_satisfies_the_ellipsoid_rows():
    tri = PAPER_ACCEL
    rng = np.random.default_rng(0)
    f = rng.normal(size=(50, 3))
    f /= np.linalg.norm(f, axis=1)[:, None]
    x = tri.apply(f)  # |T^-1 (x - b)| = 1
    np.testing.assert_allclose(k_vector_rows(x) @ tri.to_k_vector(1.0), 1.0, atol=1e-14)


def test_paper_recovery_is_biased_by_dropped_second_order_terms():
    """docs/method.md: the paper's recovery formulas leave about -6e-6 in the accelerometer dK."""
    err = TriadModel.from_k_vector_paper(PAPER_ACCEL.to_k_vector(1.0), 1.0).to_vector() \
        - PAPER_ACCEL.to_vector()
    np.testing.assert_allclose(err[:3], -5.9e-6, atol=0.1e-6)
    assert np.all(np.abs(err[3:6]) < 2e-8)


def test_apply_and_compensate_are_inverse():
    tri = random_triads(1)[0]
    u = np.random.default_rng(1).normal(size=(10, 3))
    np.testing.assert_allclose(tri.compensate(tri.apply(u)), u, atol=1e-14)


def test_triad_validation_messages():
    with pytest.raises(ValueError, match="scale_factor_error must have 3 elements"):
        TriadModel([0, 0], [0, 0, 0], [0, 0, 0])
    with pytest.raises(ValueError, match="bias must be finite"):
        TriadModel([0, 0, 0], [0, 0, 0], [0, np.nan, 0])
    with pytest.raises(ValueError, match="9 elements"):
        TriadModel.from_vector(np.zeros(8))
    with pytest.raises(ValueError, match="lower-triangular"):
        TriadModel.from_T(np.ones((3, 3)), np.zeros(3))


def test_factorisations():
    rng = np.random.default_rng(2)
    M = np.eye(3) + rng.normal(0, 1e-2, (3, 3))
    T, C = lower_times_rotation(M)
    np.testing.assert_allclose(T @ C, M, atol=1e-15)
    np.testing.assert_allclose(np.triu(T, 1), 0, atol=1e-15)
    np.testing.assert_allclose(C @ C.T, np.eye(3), atol=1e-15)
    A = M.T @ M
    L = flip_lower_cholesky(A)
    np.testing.assert_allclose(L.T @ L, A, atol=1e-14)
    np.testing.assert_allclose(np.triu(L, 1), 0, atol=0)


def test_mounting_dcm_is_the_exact_form_of_eq13():
    th = np.array([12, 2, -5]) / 60 * np.pi / 180
    np.testing.assert_allclose(mounting_dcm(th), expm(-skew(th)), atol=1e-15)
    # eq 13 to first order: element (1,3) is -dtheta_y4 (docs/method.md)
    np.testing.assert_allclose(mounting_dcm(th)[0, 2], -th[1], atol=1e-5)


def test_paper_truth_has_table3_gyro_matrix():
    M = paper2018_truth().gyro_matrix
    expected = np.array([[1.002, 1e-4, 1e-4], [2e-4, 0.9985, 1e-4], [-6e-4, 5e-4, 0.9985]])
    np.testing.assert_allclose(M, expected, atol=1e-15)


def test_exp_and_log_match_the_matrix_exponential_from_tiny_angles_to_pi():
    """numpy's Rodrigues exp and atan2 log, one vector and many, from 1e-12 rad (the series
    branch) to 3.14 rad (the log's scipy branch above 3 rad), against scipy's expm."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    axes = rng.normal(size=(40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    phi = axes * np.concatenate([np.geomspace(1e-12, 2.9, 36), [3.0, 3.05, 3.1, 3.14]])[:, None]
    C = exp_so3(phi)
    for p, c in zip(phi, C, strict=True):
        np.testing.assert_allclose(c, expm(skew(p)), rtol=0, atol=4e-15)
        np.testing.assert_allclose(exp_so3(p), c, rtol=0, atol=1e-15)  # one vs many: rounding
    np.testing.assert_allclose(log_so3(C), phi, rtol=1e-9, atol=1e-20)
    np.testing.assert_allclose(log_so3(C[-1]), phi[-1], rtol=1e-9)
    np.testing.assert_allclose(log_so3(C), Rotation.from_matrix(C).as_rotvec(), rtol=1e-9,
                               atol=1e-20)


def test_wahba_recovers_rotation():
    rng = np.random.default_rng(4)
    C = mounting_dcm(rng.normal(0, 0.1, 3))
    v = rng.normal(size=(5, 3))
    np.testing.assert_allclose(wahba(v @ C.T, v), C, atol=1e-14)


def test_prior_draw_uses_the_generator():
    p = TriadPrior(sigma_scale_factor=1e-3)
    a, b = p.draw(np.random.default_rng(9)), p.draw(np.random.default_rng(9))
    np.testing.assert_array_equal(a.to_vector(), b.to_vector())
    assert ImuModel().gyro_matrix.shape == (3, 3)


def test_unknown_triad_is_explicit_and_still_validated():
    from sysid.model.sensors import UnknownTriad

    p = np.arange(9, dtype=float) * 1e-3
    p[[1, 7]] = np.nan
    tri = TriadModel.unknown(p)
    assert isinstance(tri, UnknownTriad) and isinstance(tri, TriadModel)
    np.testing.assert_array_equal(np.isnan(tri.to_vector()), np.isnan(p))
    assert np.all(np.isnan(TriadModel.unknown().to_vector()))
    assert type(TriadModel.unknown(np.zeros(9))) is TriadModel  # finite: the plain model
    with pytest.raises(ValueError, match="bias must be finite"):
        TriadModel.unknown([0, 0, 0, 0, 0, 0, 0, np.inf, 0])
    with pytest.raises(ValueError, match="9 elements"):
        TriadModel.unknown(np.zeros(8))


def test_prior_serialiser_round_trip():
    import json

    from sysid.model.sensors import ImuPrior

    prior = ImuPrior(TriadPrior(PAPER_ACCEL, 2e-3, 3e-3, 4e-2), TriadPrior(sigma_bias=1e-5))
    back = ImuPrior.from_dict(json.loads(json.dumps(prior.to_dict())))
    np.testing.assert_array_equal(back.accel.mean.to_vector(), PAPER_ACCEL.to_vector())
    assert (back.accel.sigma_scale_factor, back.accel.sigma_misalignment_rad,
            back.accel.sigma_bias, back.gyro.sigma_bias) == (2e-3, 3e-3, 4e-2, 1e-5)


def test_a_partial_calibration_document_loads_back(tmp_path):
    from sysid.io.calibration import Calibration

    p = PAPER_ACCEL.to_vector()
    p[3] = np.nan
    cal = Calibration("ekf", TriadModel.unknown(p), TriadModel.unknown(), gravity_mps2=9.8)
    cal.save(tmp_path / "c.json")
    back = Calibration.load(tmp_path / "c.json")
    np.testing.assert_array_equal(back.accel.to_vector(), p)
    assert np.all(np.isnan(back.gyro.to_vector()))
