"""Fitting one triad from per-segment mean outputs: the norm observation solved three ways
(the paper's linearisation, the exact algebraic solution refined to maximum likelihood) and
the traditional multi-position least squares that trusts the commanded attitudes.

Inputs are mean outputs ``x`` (n, 3) in SI, the input norm ``r0`` (n,) and the per-axis
variance of each mean ``var_x`` (n, 3).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from sysid.estimators.shared.convergence import Iterations, StoppingRule, step_sigma
from sysid.estimators.shared.lsq import numeric_jacobian
from sysid.estimators.shared.triadfit import TriadFit
from sysid.model.errors import CalibrationError
from sysid.model.frames import Array
from sysid.model.observation import information, jacobians, k_jacobians, residual_variance
from sysid.model.sensors import TRIAD_PARAMS, TriadModel, k_vector_rows

MIN_POSITIONS = 9


def _check_positions(x: Array, what: str) -> None:
    """Enough positions, spread so that all 9 parameters are observable (the information of
    the norm observation at the nominal model, from the directions of the outputs)."""
    if x.shape[0] < MIN_POSITIONS:
        raise CalibrationError(f"{what}: need at least {MIN_POSITIONS} usable positions, "
                               f"got {x.shape[0]}")
    u = x / np.linalg.norm(x, axis=1)[:, None]
    check_information(information(np.zeros(9), u, np.ones_like(u)), what)


def check_information(info: Array, what: str) -> None:
    """Refuse a (scaled) information matrix that leaves some parameter combination
    unobservable, naming the parameters that dominate the weakest direction."""
    ev, vec = np.linalg.eigh(info)
    if ev[0] <= ev[-1] * 1e-12:
        weak = vec[:, 0]
        names = [TRIAD_PARAMS[i] for i in np.argsort(-np.abs(weak))[:3] if abs(weak[i]) > 0.2]
        raise CalibrationError(
            f"{what}: rank-deficient plan (information condition "
            f"{ev[-1] / max(ev[0], 1e-300):.1e}); not observable: {', '.join(names)} "
            "(are all positions in one plane?)")


def algebraic_k(x: ArrayLike, r0: ArrayLike, weights: ArrayLike | None = None) -> Array:
    """Least squares of eqs 7/11 for K1..K9 with ``x / r0`` as the normalised outputs."""
    xn = np.asarray(x, float) / np.asarray(r0, float)[:, None]
    A = k_vector_rows(xn)
    w = np.ones(len(xn)) if weights is None else np.asarray(weights, float)
    sw = np.sqrt(w)
    K, *_ = np.linalg.lstsq(A * sw[:, None], sw, rcond=None)
    return K


# d rows(x) / dx_c of ``k_vector_rows``: the nine regressors' derivatives in x, y and z are
# linear in x: _ROW_SLOPE[c] @ [x, y, z, 1]
_ROW_SLOPE = np.array([
    [[2, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0], [0, -2, 0, 0], [0, 0, -2, 0], [0, 0, 0, 0],
     [0, 0, 0, -2], [0, 0, 0, 0], [0, 0, 0, 0]],
    [[0, 0, 0, 0], [0, 2, 0, 0], [0, 0, 0, 0], [-2, 0, 0, 0], [0, 0, 0, 0], [0, 0, -2, 0],
     [0, 0, 0, 0], [0, 0, 0, -2], [0, 0, 0, 0]],
    [[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 2, 0], [0, 0, 0, 0], [-2, 0, 0, 0], [0, -2, 0, 0],
     [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, -2]]], float)


def _algebraic_k_jacobian(K: Array, x: Array, r0: Array) -> Array:
    """dK/dx of the unweighted ``algebraic_k`` at its solution K, shape (9, 3n) over the
    flattened x (n, 3). From the normal equations A^T (A K - 1) = 0 with A = rows(x / r0):
    ``dK = -(A^T A)^-1 (dA^T r + A^T dA K)``, ``dA K`` being ``k_jacobians``' x-gradient."""
    xn = x / r0[:, None]
    r, A, grad = k_jacobians(K, xn)  # residual (n,), rows (n, 9), d(rows K)/dxn (n, 3)
    dA = np.einsum("cij,nj->nci", _ROW_SLOPE, np.column_stack([xn, np.ones(len(xn))]))
    rhs = dA * r[:, None, None] + A[:, None, :] * grad[:, :, None]  # (n, 3, 9)
    rhs /= r0[:, None, None]  # d/dx = d/dxn / r0
    return -np.linalg.solve(A.T @ A, rhs.reshape(-1, 9).T)


def fit_norm_linear(x: ArrayLike, r0: ArrayLike, var_x: ArrayLike) -> TriadFit:
    """The paper as printed: eqs 7/8 (11/12) by unweighted least squares, then the first-order
    recovery formulas. The covariance propagates the noise through both steps."""
    x, r0, var_x = np.asarray(x, float), np.asarray(r0, float), np.asarray(var_x, float)
    _check_positions(x, "norm-linear")
    rn = float(np.median(r0))
    K = algebraic_k(x, r0)
    model = TriadModel.from_k_vector_paper(K, rn)

    # dp/dx = dp/dK dK/dx; dp/dK of the recovery formulas by differences (nine scalars)
    J_p_K = numeric_jacobian(lambda k: TriadModel.from_k_vector_paper(k, rn).to_vector(), K)
    J = J_p_K @ _algebraic_k_jacobian(K, x, r0)
    cov = (J * var_x.reshape(-1)) @ J.T
    res = _normalised_residuals(model.to_vector(), x, r0, var_x)
    return TriadFit(model, cov, res, float(res @ res), len(x) - 9)


def _normalised_residuals(p: Array, x: Array, r0: Array, var_x: Array) -> Array:
    h, _, _ = jacobians(p, x)
    return (h - r0) / np.sqrt(residual_variance(p, x, var_x))


def exact_initial(x: ArrayLike, r0: ArrayLike) -> TriadModel:
    """The exact algebraic solution (docs/method.md): eqs 7/11 solved, then the exact recovery."""
    x, r0 = np.asarray(x, float), np.asarray(r0, float)
    rn = float(np.median(r0))
    try:
        K = algebraic_k(x * (rn / r0)[:, None], np.full(len(x), rn))
        return TriadModel.from_k_vector(K, rn)
    except np.linalg.LinAlgError:
        raise CalibrationError("the outputs do not lie on an ellipsoid (is the data static "
                               "and the plan spread over the sphere?)") from None


def fit_norm_exact(x: ArrayLike, r0: ArrayLike, var_x: ArrayLike, max_iter: int = 30,
                   tol: float = 1e-6, init: TriadModel | None = None,
                   what: str = "norm-exact") -> TriadFit:
    """Exact algebraic initialisation, then maximum likelihood by Gauss-Newton on the
    orthogonal distance (the norm residual weighted by its first-order variance).

    Stops by ``shared.convergence``: a step of at most ``tol`` sigma (1e-6: far below any
    reported digit, and well above the rounding floor of a step, eps * r0 over the residual's
    sigma, about 1e-9 sigma), a step below the rounding floor itself counting as zero (1e-12;
    bias: 1e-12 r0; for noise-free data the sigmas are at that floor); ``max_iter`` steps
    without converging raise CalibrationError naming ``what`` and the last step."""
    x, r0, var_x = np.asarray(x, float), np.asarray(r0, float), np.asarray(var_x, float)
    _check_positions(x, what)
    if np.any(~np.isfinite(var_x)) or np.any(var_x <= 0):
        raise CalibrationError(f"{what}: the noise variance of the outputs is unknown or zero")
    p = (init or exact_initial(x, r0)).to_vector()
    floor = 1e-12 * np.concatenate([np.ones(6), np.full(3, float(np.median(r0)))])
    it = Iterations(f"{what}: Gauss-Newton", StoppingRule(tol, max_iter))
    while it.running():
        h, J, _ = jacobians(p, x)
        w = 1.0 / residual_variance(p, x, var_x)
        info = (J * w[:, None]).T @ J
        step = np.linalg.solve(info, -(J * w[:, None]).T @ (h - r0))
        p = p + step
        it.step(step_sigma(step, np.sqrt(np.diag(np.linalg.inv(info))), floor))
    convergence = it.record()
    _, J, _ = jacobians(p, x)
    w = 1.0 / residual_variance(p, x, var_x)
    cov = np.asarray(np.linalg.inv((J * w[:, None]).T @ J), np.float64)  # stubs: floating
    res = _normalised_residuals(p, x, r0, var_x)
    return TriadFit(TriadModel.from_vector(p), cov, res, float(res @ res), len(x) - 9,
                    convergence.iterations, convergence)


def fit_traditional(x: ArrayLike, u_k: ArrayLike, var_x: ArrayLike,
                    lower: bool) -> tuple[Array, Array, list[Array], Array]:
    """The 'previous method': outputs regressed on the commanded inputs ``u_k`` (n, 3, SI), the
    fixture frame taken as the sensor frame. Returns (M, b, cov, residuals) with M the full 3x3
    matrix (``lower=True`` constrains it to lower-triangular, the accelerometer model) and cov
    the per-row covariances of [M row entries used, b_i]."""
    x, u, var_x = np.asarray(x, float), np.asarray(u_k, float), np.asarray(var_x, float)
    n = len(x)
    if 3 * n < (9 if lower else 12) + 3:
        raise CalibrationError(f"traditional: need more positions, got {n}")
    M = np.zeros((3, 3))
    b = np.zeros(3)
    covs, res = [], np.zeros_like(x)
    for i in range(3):
        cols = list(range(i + 1)) if lower else [0, 1, 2]
        A = np.column_stack([u[:, cols], np.ones(n)])
        if np.linalg.matrix_rank(A) < A.shape[1]:
            raise CalibrationError(f"traditional: the commanded attitudes of {n} positions do "
                                   f"not determine the {'xyz'[i]} axis (rank-deficient plan)")
        sw = 1.0 / np.sqrt(var_x[:, i])
        coef, *_ = np.linalg.lstsq(A * sw[:, None], x[:, i] * sw, rcond=None)
        M[i, cols], b[i] = coef[:-1], coef[-1]
        covs.append(np.linalg.inv((A * sw[:, None] ** 2).T @ A))
        res[:, i] = (x[:, i] - A @ coef) * sw
    return M, b, covs, res
