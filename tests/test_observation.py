"""Every analytic Jacobian of the norm observation (``sysid.model.observation``) and of the
body-frame gyro matrix against central differences, over random triads of both sensors."""

import numpy as np
import pytest

from sysid.estimators.shared.lsq import numeric_jacobian
from sysid.model import observation as obs
from sysid.model.earth import rate_norm
from sysid.model.frames import exp_so3
from sysid.model.sensors import ImuPrior, TriadModel, gyro_matrix_jacobians
from sysid.model.units import DEG_PER_H

G = 9.80665
R0_GYRO = float(rate_norm(np.deg2rad(20.0), np.deg2rad(40.0)))
#: relative tolerance of a central-difference check: its truncation and rounding error at the
#: steps below is at most 3.0e-10 of the largest entry over these cases (measured); a wrong
#: entry is off by order 1
RTOL = 1e-9


def _cases():
    """(sensor, triad, outputs x (n, 3) SI, input norm r0): four triads per sensor drawn from
    inflated datasheet priors (so the Jacobians are exercised far from the identity)."""
    prior = ImuPrior()
    out = []
    for sensor, tp, r0 in (("accel", prior.accel, G), ("gyro", prior.gyro, R0_GYRO)):
        for seed in range(4):
            rng = np.random.default_rng(100 + seed)
            p = tp.mean.to_vector() + rng.standard_normal(9) * tp.sigma_vector * 5
            p[6:] = rng.standard_normal(3) * 1e-2 * r0  # bias about 1% of the input norm
            tri = TriadModel.from_vector(p)
            u = rng.standard_normal((6, 3))
            u *= r0 / np.linalg.norm(u, axis=1)[:, None]
            out.append(pytest.param(sensor, tri, tri.apply(u), r0, id=f"{sensor}-{seed}"))
    return out


def _steps(sensor: str, r0: float) -> np.ndarray:
    return np.array([1e-6] * 6 + [1e-6 * r0] * 3)


def _assert_close(analytic, numeric, what):
    scale = np.max(np.abs(numeric))
    assert analytic.shape == numeric.shape, what
    err = np.max(np.abs(analytic - numeric)) / scale
    assert err < RTOL, f"{what}: relative error {err:.2g}"


@pytest.mark.parametrize(("sensor", "tri", "x", "r0"), _cases())
def test_norm_jacobians_match_central_differences(sensor, tri, x, r0):
    p = tri.to_vector()
    h, Jp, Jx = obs.jacobians(p, x)
    np.testing.assert_allclose(h, r0, rtol=1e-12)  # outputs made from inputs of norm r0
    for n in range(len(x)):
        num_p = numeric_jacobian(lambda q, n=n: obs.residual(q, x[n:n + 1], r0), p,
                                 _steps(sensor, r0))
        _assert_close(Jp[n:n + 1], num_p, f"dh/dp row {n}")
        num_x = numeric_jacobian(lambda xx: obs.residual(p, xx[None], r0), x[n], 1e-6 * r0)
        _assert_close(Jx[n:n + 1], num_x, f"dh/dx row {n}")
    e, (J1,) = obs.norm_error(p, x[0], r0)  # the graph factor's form
    assert e.shape == (1,) and J1.shape == (1, 9)
    np.testing.assert_allclose(J1, Jp[:1], rtol=1e-14)


@pytest.mark.parametrize(("sensor", "tri", "x", "r0"), _cases())
def test_compensation_jacobians_match_central_differences(sensor, tri, x, r0):
    p = tri.to_vector()
    y, Dp, Dx = obs.compensation(p, x[0])
    np.testing.assert_allclose(y, tri.compensate(x[0]), rtol=1e-13)
    _assert_close(Dp, numeric_jacobian(lambda q: obs.compensation(q, x[0])[0], p,
                                       _steps(sensor, r0)), "dy/dp")
    _assert_close(Dx, numeric_jacobian(lambda xx: obs.compensation(p, xx)[0], x[0], 1e-6 * r0),
                  "dy/dx")
    Y, DP, _ = obs.compensation(p, x)  # the batched form agrees row by row
    np.testing.assert_allclose(Y[0], y, rtol=1e-15)
    np.testing.assert_allclose(DP[0], Dp, rtol=1e-15)


@pytest.mark.parametrize(("sensor", "tri", "x", "r0"), _cases())
def test_k_form_jacobians_and_variance(sensor, tri, x, r0):
    """The EKF's form: residual 0 on the ellipsoid, H the rows, the x-gradient by differences,
    and the first-order variance against a Monte Carlo of the noise."""
    K = tri.to_k_vector(r0)
    xn = x / r0
    res, H, Gx = obs.k_jacobians(K, xn)
    np.testing.assert_allclose(res, 0.0, atol=1e-12)
    for n in range(len(xn)):
        _assert_close(H[n:n + 1], numeric_jacobian(lambda k, n=n: obs.k_jacobians(
            k, xn[n])[0], K, 1e-6), f"dr/dK row {n}")
        _assert_close(Gx[n:n + 1], numeric_jacobian(lambda xx: obs.k_jacobians(K, xx)[0],
                                                    xn[n], 1e-6), f"dr/dx row {n}")
    rng = np.random.default_rng(7)
    var = np.full((1, 3), 1e-10)
    draws = xn[0] + rng.standard_normal((20000, 3)) * np.sqrt(var)
    mc = np.var(obs.k_jacobians(K, draws)[0])
    assert abs(mc / obs.k_row_variance(K, xn[:1], var)[0] - 1) < 0.05  # 20k draws: 1% sigma


@pytest.mark.parametrize(("sensor", "tri", "x", "r0"), _cases())
def test_residual_variance_matches_monte_carlo(sensor, tri, x, r0):
    p = tri.to_vector()
    rng = np.random.default_rng(8)
    var = (np.array([[1.0, 2.0, 0.5]]) * 1e-5 * r0) ** 2
    draws = x[0] + rng.standard_normal((20000, 3)) * np.sqrt(var)
    mc = np.var(obs.residual(p, draws, r0))
    assert abs(mc / obs.residual_variance(p, x[:1], var)[0] - 1) < 0.05


@pytest.mark.parametrize("seed", range(4))
def test_gyro_matrix_jacobians_match_central_differences(seed):
    rng = np.random.default_rng(seed)
    tp = ImuPrior().gyro
    p = tp.mean.to_vector() + rng.standard_normal(9) * tp.sigma_vector * 5
    p[6:] = rng.standard_normal(3) * 10 * DEG_PER_H
    C = exp_so3(rng.standard_normal(3) * 0.1)
    M, dp, dphi = gyro_matrix_jacobians(TriadModel.from_vector(p), C)
    np.testing.assert_allclose(M, TriadModel.from_vector(p).T @ C, rtol=1e-15)
    num_p = numeric_jacobian(lambda q: (TriadModel.from_vector(q).T @ C).reshape(-1), p, 1e-6)
    _assert_close(dp.reshape(9, 9), num_p, "dM/dp")
    num_phi = numeric_jacobian(lambda f: (TriadModel.from_vector(p).T @ exp_so3(f) @ C)
                               .reshape(-1), np.zeros(3), 1e-6)
    _assert_close(dphi.reshape(9, 3), num_phi, "dM/dphi")


def test_norm_linear_covariance_matches_central_differences():
    """norm-linear's analytic dK/dx (the normal equations of eqs 7/11 differentiated) gives the
    covariance that central differences through the whole fit give."""
    from sysid.estimators.norm.triad import algebraic_k, fit_norm_linear
    from sysid.estimators.shared.lsq import propagate

    rng = np.random.default_rng(11)
    tri = TriadModel(np.array([2e-3, 8e-3, -6e-3]), np.array([1e-4, 2e-4, -1e-4]),
                     np.array([0.01, -0.02, 0.03]))
    u = rng.normal(size=(14, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    r0 = np.full(14, 9.8)
    x = tri.apply(9.8 * u) + rng.normal(size=(14, 3)) * 1e-4
    var = rng.uniform(0.5, 2.0, size=(14, 3)) * 1e-8
    fit = fit_norm_linear(x, r0, var)
    ref = propagate(lambda xx: TriadModel.from_k_vector_paper(algebraic_k(xx, r0), 9.8)
                    .to_vector(), x, var)
    np.testing.assert_allclose(fit.covariance, ref, rtol=1e-6, atol=1e-9 * np.abs(ref).max())
