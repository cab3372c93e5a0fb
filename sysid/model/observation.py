"""The norm observation (eqs 3, 4): residual, Jacobians and covariance, written once and used by
every estimator (batch least squares, the EKF, the factor graph) and by the Cramer-Rao bound.

For one triad with parameter vector p = [dK(3), misalignment(3), bias(3)] (models.TRIAD_PARAMS)
and a mean output x (SI) whose true input has norm r0:

    y = T^-1 (x - b),  h(p; x) = |y|,  residual = h - r0.

With u = y / |y| and w = T^-T u:  dh/db = -w,  dh/dT_ij = -w_i y_j,  dh/dx = w.
To first order in the noise the residual's variance is ``w^T Sigma_x w``, and
``(h - r0) / |w|`` is the orthogonal distance to the ellipsoid (the ML residual, docs/method.md).

Users: ``estimators.norm.triad`` (Gauss-Newton of the batch fits, their covariance and
residuals), ``estimators.norm.graph`` (the norm ``CustomFactor`` is ``norm_error``; the
unification factors take ``compensation``'s Jacobians), ``estimators.norm.ekf`` (the same
observation in the paper's K form, ``k_jacobians`` / ``k_row_variance``),
``estimators.shared.unify``, ``analysis.bounds``. Every Jacobian here is analytic and
checked against central differences in ``tests/test_observation.py``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from sysid.model.frames import Array
from sysid.model.sensors import (
    MISALIGNMENT_INDEX,
    k_vector_rows,
    k_vector_to_ellipsoid,
)

# (i, j) of the dK and misalignment parameters in T: p[0:3] diagonal, p[3:6] MISALIGNMENT_INDEX
_ROW_I = np.array([0, 1, 2] + [i for i, _ in MISALIGNMENT_INDEX])
_COL_J = np.array([0, 1, 2] + [j for _, j in MISALIGNMENT_INDEX])


def _inverse_T(p: Array) -> tuple[Array, Array]:
    """T^-1 (3, 3) and b (3,) of a triad vector p (9,), the lower-triangular inverse written
    out (this runs inside every factor evaluation: no model object, no general inverse)."""
    if p.shape != (9,):
        raise ValueError(f"a triad parameter vector has 9 elements, got shape {p.shape}")
    a, b_, c = 1.0 + p[0:3]
    d, e, f = p[3:6]
    Ti = np.array([[1.0 / a, 0.0, 0.0],
                   [-d / (a * b_), 1.0 / b_, 0.0],
                   [(d * f - b_ * e) / (a * b_ * c), -f / (b_ * c), 1.0 / c]])
    return Ti, p[6:9]


def compensation(p: ArrayLike, x: ArrayLike) -> tuple[Array, Array, Array]:
    """Compensated input ``y = T^-1 (x - b)`` of triad p (9,) for outputs x, and its analytic
    Jacobians ``dy/dp`` and ``dy/dx = T^-1`` (``dy/db = -T^-1``).

    x: shape (n, 3) -> y (n, 3), dy/dp (n, 3, 9), dy/dx (3, 3); or one output (3,) -> y (3,),
    dy/dp (3, 9), dy/dx (3, 3). With ``dT/dT_ij = E_ij``: ``dy/dT_ij = -T^-1 E_ij y``.
    """
    x = np.asarray(x, float)
    Ti, b = _inverse_T(np.asarray(p, float))
    y = (x - b) @ Ti.T
    # dy/dT_ij = -T^-1[:, i] y_j for the 3 diagonal and 3 misalignment (i, j): one product
    D = np.empty(x.shape[:-1] + (3, 9))
    D[..., :6] = -Ti[:, _ROW_I] * y[..., None, _COL_J]
    D[..., 6:] = -Ti
    return y, D, Ti


def jacobians(p: ArrayLike, x: ArrayLike) -> tuple[Array, Array, Array]:
    """h = |y|, dh/dp and dh/dx of the norm observation: shapes (n,), (n, 9) and (n, 3).

    With ``u = y / |y|`` and ``w = T^-T u``: ``dh/dT_ij = -w_i y_j``, ``dh/db = -w``,
    ``dh/dx = w`` (``u^T dy/dp`` written out: no (n, 3, 9) array)."""
    X = np.atleast_2d(np.asarray(x, float))
    Ti, b = _inverse_T(np.asarray(p, float))
    y = (X - b) @ Ti.T
    h = np.sqrt(np.einsum("ni,ni->n", y, y))
    w = (y / h[:, None]) @ Ti
    return h, _dh_dp(w, y), w


def _dh_dp(w: Array, y: Array) -> Array:
    """dh/dp = -[w_i y_j over the (i, j) of dK and the misalignments, w], shape (..., 9), from
    ``w = T^-T u`` and y, each (..., 3)."""
    return -np.concatenate([w[..., _ROW_I] * y[..., _COL_J], w], axis=-1)


def predicted_norm(p: ArrayLike, x: ArrayLike) -> Array:
    """h = |T^-1 (x - b)| for mean outputs x, shape (n, 3) -> (n,)."""
    y = compensation(p, np.atleast_2d(np.asarray(x, float)))[0]
    return np.linalg.norm(y, axis=1)


def residual(p: ArrayLike, x: ArrayLike, r0: ArrayLike) -> Array:
    """Norm residual ``h - r0``, shape (n,); r0 scalar or shape (n,), same unit as x."""
    return predicted_norm(p, x) - np.asarray(r0, float)


def norm_error(p: ArrayLike, x: ArrayLike, r0: float) -> tuple[Array, list[Array]]:
    """One segment mean x (3,): the residual ``h - r0`` (1,) and ``[dh/dp]`` (1, 9), the form
    a GTSAM ``CustomFactor`` takes (``estimators.norm.graph.norm_factor``); ``jacobians`` for one
    vector, without its batch overhead (this runs in every factor evaluation)."""
    Ti, b = _inverse_T(np.asarray(p, float))
    y = Ti @ (np.asarray(x, float) - b)
    h = math.sqrt(float(y @ y))
    w = (y / h) @ Ti
    return np.array([h - r0]), [_dh_dp(w, y)[None]]


def residual_variance(p: ArrayLike, x: ArrayLike, sigma2_x: ArrayLike) -> Array:
    """First-order variance of the residual from the output noise, shape (n,).

    sigma2_x: per-axis variances of x, shape (n, 3), or full covariances, shape (n, 3, 3).
    """
    return _quadratic(jacobians(p, x)[2], sigma2_x)


def information(p: ArrayLike, x: ArrayLike, sigma2_x: ArrayLike) -> Array:
    """Fisher information of p from n norm observations, ``sum J^T J / var``, shape (9, 9)."""
    _, J, _ = jacobians(p, x)
    var = residual_variance(p, x, sigma2_x)
    return (J / var[:, None]).T @ J


def k_jacobians(K: ArrayLike, x: ArrayLike) -> tuple[Array, Array, Array]:
    """The norm observation in the paper's K form (eqs 7, 11), exactly linear in K:
    residual ``rows(x) @ K - 1`` (n,), its Jacobian in K, ``rows(x)`` (n, 9) (the EKF's H), and
    in the normalised outputs x, ``2 (A' x - g')`` (n, 3)."""
    Ap, g = k_vector_to_ellipsoid(K)
    x = np.atleast_2d(np.asarray(x, float))
    H = k_vector_rows(x)
    return H @ np.asarray(K, float) - 1.0, H, 2.0 * (x @ Ap - g)


def k_row_variance(K: ArrayLike, x: ArrayLike, sigma2_x: ArrayLike) -> Array:
    """Variance of the algebraic residual ``rows(x) @ K - 1`` (eqs 7, 11) from the noise of the
    normalised outputs x, shape (n,), first order through ``k_jacobians``' x-gradient.

    sigma2_x: per-axis variances of x, shape (n, 3), or full covariances, shape (n, 3, 3)."""
    return _quadratic(k_jacobians(K, x)[2], sigma2_x)


def _quadratic(g: Array, sigma2_x: ArrayLike) -> Array:
    """``g_n^T S_n g_n`` per row, S per-axis variances (n, 3) or covariances (n, 3, 3)."""
    S = np.asarray(sigma2_x, float)
    if S.ndim == 2:
        return np.einsum("ni,ni,ni->n", g, S, g)
    return np.einsum("ni,nij,nj->n", g, S, g)
