"""The norm observation (eqs 3, 4): residual, Jacobians and covariance, written once and used by
every estimator (batch least squares, the EKF, the factor graph) and by the Cramer-Rao bound.

For one triad with parameter vector p = [dK(3), misalignment(3), bias(3)] (models.TRIAD_PARAMS)
and a mean output x (SI) whose true input has norm r0:

    y = T^-1 (x - b),  h(p; x) = |y|,  residual = h - r0.

With u = y / |y| and w = T^-T u:  dh/db = -w,  dh/dT_ij = -w_i y_j,  dh/dx = w.
To first order in the noise the residual's variance is ``w^T Sigma_x w``, and
``(h - r0) / |w|`` is the orthogonal distance to the ellipsoid (the ML residual, docs/method.md).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from sysid.model.frames import Array
from sysid.model.sensors import MISALIGNMENT_INDEX, TriadModel, k_vector_to_ellipsoid


def _solve_T(p: Array, x: Array) -> tuple[Array, Array, Array]:
    model = TriadModel.from_vector(p)
    y = model.compensate(x)
    h = np.linalg.norm(y, axis=1)
    u = y / h[:, None]
    w = np.linalg.solve(model.T.T, u.T).T
    return y, h, w


def predicted_norm(p: ArrayLike, x: ArrayLike) -> Array:
    """h = |T^-1 (x - b)| for mean outputs x, shape (n, 3) -> (n,)."""
    return _solve_T(np.asarray(p, float), np.atleast_2d(np.asarray(x, float)))[1]


def residual(p: ArrayLike, x: ArrayLike, r0: ArrayLike) -> Array:
    """Norm residual ``h - r0``, shape (n,); r0 scalar or shape (n,), same unit as x."""
    return predicted_norm(p, x) - np.asarray(r0, float)


def jacobians(p: ArrayLike, x: ArrayLike) -> tuple[Array, Array, Array]:
    """h, dh/dp and dh/dx: shapes (n,), (n, 9) and (n, 3)."""
    x = np.atleast_2d(np.asarray(x, float))
    y, h, w = _solve_T(np.asarray(p, float), x)
    J = np.empty((x.shape[0], 9))
    J[:, 0:3] = -w * y
    for k, (i, j) in enumerate(MISALIGNMENT_INDEX):
        J[:, 3 + k] = -w[:, i] * y[:, j]
    J[:, 6:9] = -w
    return h, J, w


def residual_variance(p: ArrayLike, x: ArrayLike, sigma2_x: ArrayLike) -> Array:
    """First-order variance of the residual from the output noise, shape (n,).

    sigma2_x: per-axis variances of x, shape (n, 3), or full covariances, shape (n, 3, 3).
    """
    _, _, w = jacobians(p, x)
    S = np.asarray(sigma2_x, float)
    if S.ndim == 2:
        return np.einsum("ni,ni,ni->n", w, S, w)
    return np.einsum("ni,nij,nj->n", w, S, w)


def information(p: ArrayLike, x: ArrayLike, sigma2_x: ArrayLike) -> Array:
    """Fisher information of p from n norm observations, ``sum J^T J / var``, shape (9, 9)."""
    _, J, _ = jacobians(p, x)
    var = residual_variance(p, x, sigma2_x)
    return (J / var[:, None]).T @ J


def k_row_variance(K: ArrayLike, x: ArrayLike, sigma2_x: ArrayLike) -> Array:
    """Variance of the algebraic residual ``rows(x) @ K - 1`` (eqs 7, 11) from the noise of the
    normalised outputs x, shape (n,). Its gradient in x is ``2 (A' x - g')``."""
    Ap, g = k_vector_to_ellipsoid(K)
    x = np.atleast_2d(np.asarray(x, float))
    grad = 2.0 * (x @ Ap - g)
    S = np.asarray(sigma2_x, float)
    if S.ndim == 2:
        return np.einsum("ni,ni,ni->n", grad, S, grad)
    return np.einsum("ni,nij,nj->n", grad, S, grad)
