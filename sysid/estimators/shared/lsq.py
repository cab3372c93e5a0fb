"""Small least-squares tools shared by the solvers: Gauss-Newton with a numerical Jacobian for
problems of a few unknowns (the stopping rule and refusal of ``shared.convergence``), and
first-order covariance propagation (explicit and implicit)."""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import numpy as np

from sysid.estimators.shared.convergence import (
    TOLERANCE_SIGMA,
    Iterations,
    StoppingRule,
    step_sigma,
)
from sysid.io.calibration import Convergence
from sysid.model.frames import Array

Residual = Callable[[Array, Array], Array]
X = TypeVar("X")  # the fixed data a residual is evaluated at (an array, or None)


def _as_cov(cov_x: Array) -> Array:
    cov_x = np.asarray(cov_x, float)
    return np.diag(cov_x.reshape(-1)) if cov_x.ndim != 2 or cov_x.shape[0] != cov_x.shape[1] \
        or cov_x.size == 1 else cov_x


def numeric_jacobian(f: Callable[[Array], Array], x: Array, step: Array | float = 1e-7) -> Array:
    """Central-difference Jacobian of f at x, shape (f.size, x.size)."""
    x = np.asarray(x, float)
    steps = np.broadcast_to(np.asarray(step, float), x.shape)
    cols = []
    for k in range(x.size):
        e = np.zeros(x.size)
        e[k] = steps[k]
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))).reshape(-1) / (2 * steps[k]))
    return np.column_stack(cols)


def gauss_newton(res: Callable[[Array, X], Array], q0: Array, x: X, max_iter: int = 100,
                 floor: float = 1e-13, sigma_tol: float = TOLERANCE_SIGMA,
                 what: str = "Gauss-Newton") -> tuple[Array, Convergence]:
    """Minimise |res(q, x)|^2 over q (whitened residuals), numerical Jacobian, stopping by
    ``convergence.StoppingRule(sigma_tol, max_iter)``: the step over the sigmas of q (from
    ``(J^T J)^-1``, residuals being whitened), steps below ``floor`` (absolute, q's units: the
    rounding floor) counting as zero. Returns q and the ``Convergence`` record; raises
    CalibrationError naming ``what`` and the last step when it does not converge."""
    q = np.asarray(q0, float).copy()
    it = Iterations(what, StoppingRule(sigma_tol, max_iter))
    while it.running():
        r = res(q, x)
        J = numeric_jacobian(lambda qq: res(qq, x), q)
        step = np.linalg.lstsq(J, -r, rcond=None)[0]
        q += step
        sigma = np.sqrt(np.clip(np.diag(np.linalg.pinv(J.T @ J)), 0.0, None))
        it.step(step_sigma(step, sigma, floor))
    return q, it.record()


def implicit_covariance(res: Residual, q: Array, x: Array, cov_x: Array,
                        x_step: Array | float = 1e-7) -> Array:
    """Covariance of the least-squares solution q(x) of whitened residuals ``res(q, x)`` when x
    has covariance cov_x (full matrix or per-element variances): dq/dx = -(Jq^T Jq)^-1 Jq^T Jx."""
    Jq = numeric_jacobian(lambda qq: res(qq, x), q)
    Jx = numeric_jacobian(lambda xx: res(q, xx), x, x_step)
    D = -np.linalg.solve(Jq.T @ Jq, Jq.T @ Jx)
    return D @ _as_cov(cov_x) @ D.T


def propagate(f: Callable[[Array], Array], x: Array, cov_x: Array,
              x_step: Array | float | None = None) -> Array:
    """First-order covariance of ``f(x)`` for x (any shape) with covariance cov_x (full matrix
    over the flattened x, or per-element variances), by central differences."""
    x = np.asarray(x, float)
    cov = _as_cov(cov_x)
    step = np.sqrt(np.clip(np.diag(cov), 0, None)) * 1e-2 + 1e-15 if x_step is None else x_step
    J = numeric_jacobian(lambda xf: f(xf.reshape(x.shape)), x.reshape(-1), step)
    return J @ cov @ J.T


def implicit_covariance_blocks(res: Callable[[Array, Array, Array], Array], q: Array,
                               shared: Array, cov_shared: Array, blocks: Array,
                               var_blocks: Array) -> Array:
    """``implicit_covariance`` for residuals made of independent blocks: ``res(q, shared,
    blocks)`` returns shape (n, r), row i depending only on ``blocks[i]`` (shape (n, m), with
    per-element variances ``var_blocks``) and on ``shared`` (covariance ``cov_shared``).
    Perturbing column j of every block at once gives all their derivatives in one evaluation,
    so the cost is linear in n (a dense ``implicit_covariance`` would be quadratic)."""
    n, m = blocks.shape
    Jq = numeric_jacobian(lambda qq: res(qq, shared, blocks), q)
    Js = numeric_jacobian(lambda ss: res(q, ss, blocks), shared,
                          np.sqrt(np.clip(np.diag(cov_shared), 0, None)) * 1e-2 + 1e-15)
    step = np.sqrt(var_blocks) * 1e-2 + 1e-15
    Jb_cols: list[Array] = []
    for j in range(m):
        e = np.zeros_like(blocks)
        e[:, j] = step[:, j]
        diff = res(q, shared, blocks + e) - res(q, shared, blocks - e)
        Jb_cols.append(diff / (2 * step[:, j:j + 1]))
    Jb = np.stack(Jb_cols, axis=2)  # (n, r, m)
    H_inv = np.linalg.inv(Jq.T @ Jq)
    A_s = -H_inv @ Jq.T @ Js
    cov = A_s @ cov_shared @ A_s.T
    Jq_b = Jq.reshape(n, -1, Jq.shape[1])  # (n, r, k)
    A_b = -np.einsum("kl,nrl,nrm->nkm", H_inv, Jq_b, Jb)  # (n, k, m)
    return cov + np.einsum("nkm,nm,nlm->kl", A_b, var_blocks, A_b)
