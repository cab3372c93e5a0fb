"""The accelerometer of an unlabelled log, by the norm observation on its static poses.

Each static interval's mean is one position. Counts are normalised by a sphere fit (centre and
a common radius) so that the triad's dK and bias are small; the triad (eqs 3, 4: |T^-1 (x - b)|
= g) is fitted by Gauss-Newton on the orthogonal distance, started from the exact algebraic
solution (``estimators.norm.triad.exact_initial``), with the noise from the within-interval scatter
and any parameters fixed (``params``). A static norm far from g in the stated unit is a unit
mistake, and the error names the likely one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sysid.estimators.norm.triad import exact_initial
from sysid.estimators.shared.convergence import Iterations, refusal, step_sigma
from sysid.fieldlogs.detect import StaticInterval
from sysid.fieldlogs.forms import CountsTriad
from sysid.fieldlogs.params import check_determined
from sysid.io.calibration import Convergence, FitCheck
from sysid.model.errors import CalibrationError
from sysid.model.frames import Array
from sysid.model.observation import jacobians, residual, residual_variance
from sysid.model.sensors import MISALIGNMENT_INDEX, TriadModel

#: Samples further than this many robust sigmas from their interval's median are left out of
#: its mean (spikes).
OUTLIER_SIGMAS = 6.0


@dataclass
class SensorResult:
    """A calibrated triad: the raw-count (or SI) model, the covariance of ``model.vector()``
    (12x12, SI / counts), the residuals (accelerometer: the norm residual of each position, mg;
    gyro: the up-direction miss after each motion, deg), the chi-square test of the residuals
    against the noise model, the fit's other statistics and the convergence records of the
    fits that made it."""

    model: CountsTriad
    covariance: Array
    residuals: Array
    check: FitCheck
    stats: dict[str, Any] = field(default_factory=dict)
    convergence: list[Convergence] = field(default_factory=list)

    @property
    def sigma(self) -> Array:
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))


@dataclass
class AccelFit:
    """The triad in normalised units x = (c - c0) / s0: parameters p (9,), their covariance
    (9, 9; zero rows and columns for the fixed entries), the free indices, the position means
    x (m, 3) and their variances, gravity (m/s^2), the norm fit's check and its convergence
    record."""

    p: Array
    covariance: Array
    x: Array
    var_x: Array
    c0: Array
    s0: float
    free: NDArray[np.int_]
    gravity_mps2: float
    check: FitCheck
    convergence: Convergence

    @property
    def model(self) -> TriadModel:
        return TriadModel.from_vector(self.p)

    def norm_residuals(self, p: Array) -> Array:
        """Norm residuals |T^-1 (x - b)| - g at each position for the triad p (eq 3), m/s^2
        in normalised units."""
        return residual(p, self.x, self.gravity_mps2)


def chi2_sf(chi2: float, dof: int) -> float:
    """P(X > chi2) for X chi-square with dof degrees of freedom, by the Wilson-Hilferty cube
    root (within 0.002 of the exact value for dof >= 3; scipy.stats would cost this command
    a third of a second to import)."""
    z = ((chi2 / dof) ** (1.0 / 3.0) - (1.0 - 2.0 / (9.0 * dof))) / math.sqrt(2.0 / (9.0 * dof))
    return 0.5 * math.erfc(z / math.sqrt(2.0))


def noise_check(chi2: float, dof: int) -> tuple[float, FitCheck]:
    """Do the residuals agree with the noise model (two-sided 1 % chi-square test)? Returns the
    factor the covariance is scaled by (chi2/dof when the residuals are too large: the
    within-interval scatter misses low-frequency noise, or the model misses an error; the
    check's ``scale`` is its square root, the sigmas' factor) and the check."""
    if dof <= 0:
        return 1.0, FitCheck(chi2, dof)
    p = chi2_sf(chi2, dof)
    ok = 0.005 < p < 0.995
    factor = chi2 / dof if not ok and chi2 > dof else 1.0
    return factor, FitCheck(chi2, dof, p, ok, math.sqrt(factor))


def interval_means(x: Array, intervals: list[StaticInterval]) -> tuple[Array, Array, Array]:
    """Per interval: mean (m, 3), variance of the mean from the within-interval scatter (m, 3),
    and the sample count used (m,); samples beyond ``OUTLIER_SIGMAS`` robust sigmas (median
    absolute deviation) on any axis are left out."""
    mean, var, n = np.empty((len(intervals), 3)), np.empty((len(intervals), 3)), []
    for k, iv in enumerate(intervals):
        seg = x[iv.start:iv.stop]
        dev = np.abs(seg - np.median(seg, axis=0))
        mad = 1.4826 * np.median(dev, axis=0)
        keep = np.all((dev <= OUTLIER_SIGMAS * mad) | (mad == 0), axis=1)
        mean[k], var[k] = seg[keep].mean(axis=0), seg[keep].var(axis=0, ddof=1) / keep.sum()
        n.append(int(keep.sum()))
    return mean, var, np.array(n)


def sphere_fit(x: Array) -> tuple[Array, float]:
    """Centre (3,) and radius of the sphere through points x (m, 3), algebraic least squares."""
    A = np.column_stack([2.0 * x, np.ones(len(x))])
    sol, *_ = np.linalg.lstsq(A, np.sum(x * x, axis=1), rcond=None)
    c = sol[:3]
    return c, float(np.sqrt(sol[3] + c @ c))


def check_unit(norm_mps2: float, gravity_mps2: float, unit: str = "m/s^2") -> None:
    """Refuse static norms far from g: name the unit the numbers look like."""
    r = norm_mps2 / gravity_mps2
    if 0.8 <= r <= 1.25:
        return
    guess = ("g (give --accel-unit g)" if 0.08 <= r <= 0.13 else
             "m/s^2 read as g (give --accel-unit m/s^2)" if 8 <= r <= 12.5 else
             "raw counts (give --accel-unit counts, or --counts)" if r > 20 else
             "another unit or a badly scaled sensor")
    raise CalibrationError(f"accel: the static norm is {norm_mps2:.4g} m/s^2 as read in "
                           f"{unit}, {r:.3g} times gravity ({gravity_mps2:.5g} m/s^2): the log "
                           f"looks like {guess}")


def _fit_norm(x: Array, g: float, var_x: Array, fixed: dict[int, float]
              ) -> tuple[Array, Array, NDArray[np.int_], Convergence]:
    """Maximum-likelihood triad (9,) with the ``fixed`` entries held: Gauss-Newton on the
    norm residual weighted by its first-order variance, under the toolkit's stopping rule
    (``convergence``). Returns p, the covariance of the free entries (inf where the
    information is singular), the free indices and the convergence record (not refused
    here: the caller first names what the poses leave undetermined)."""
    free = np.array([i for i in range(9) if i not in fixed])
    try:
        p = exact_initial(x, np.full(len(x), g)).to_vector()
    except (CalibrationError, np.linalg.LinAlgError):
        p = np.zeros(9)
    for i, value in fixed.items():
        p[i] = value
    it = Iterations("accel: norm fit (Gauss-Newton)")
    while it.running():
        h, J, _ = jacobians(p, x)
        w = 1.0 / residual_variance(p, x, var_x)
        Jf = J[:, free]
        info = (Jf * w[:, None]).T @ Jf
        step = np.linalg.lstsq(info, -(Jf * w[:, None]).T @ (h - g), rcond=None)[0]
        p[free] += step
        sigma = np.sqrt(np.abs(np.diag(np.linalg.pinv(info))))
        it.step(step_sigma(step, sigma, 1e-15 * (np.abs(p[free]) + 1.0)))
    _, J, _ = jacobians(p, x)
    w = 1.0 / residual_variance(p, x, var_x)
    info = (J[:, free] * w[:, None]).T @ J[:, free]
    try:
        cov = np.asarray(np.linalg.inv(info), np.float64)  # stubs: floating
        if np.any(np.diag(cov) < 0) or np.linalg.cond(info) > 1e14:
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        cov = np.full((len(free), len(free)), np.inf)
    return p, cov, free, it.record(refuse=False)


def _accel_counts(p: Array, c0: Array, s0: float) -> Array:
    """Counts model vector [D, L, b_c] of the normalised triad p (x = (c - c0) / s0)."""
    T = TriadModel.from_vector(p).T
    D = s0 * np.diag(T)
    L = [T[i, j] / T[i, i] for i, j in MISALIGNMENT_INDEX]
    return np.concatenate([D, L, c0 + s0 * p[6:9]])


def _counts_jacobian(p: Array, s0: float) -> Array:
    """d _accel_counts / dp (9, 9), analytic: D_i = s0 (1 + dK_i), L_ij = T_ij / T_ii."""
    J = np.zeros((9, 9))
    J[0:3, 0:3] = s0 * np.eye(3)
    for k, (i, _) in enumerate(MISALIGNMENT_INDEX):
        Tii = 1.0 + p[i]
        J[3 + k, 3 + k] = 1.0 / Tii
        J[3 + k, i] = -p[3 + k] / Tii**2
    J[6:9, 6:9] = s0 * np.eye(3)
    return J


def calibrate_accel(acc: Array, intervals: list[StaticInterval], gravity_mps2: float,
                    counts: bool, fixed: dict[int, float] | None = None,
                    unit: str = "m/s^2") -> tuple[SensorResult, AccelFit]:
    """Accelerometer from the static intervals' means by the norm observation (module
    docstring); ``fixed``: {index in the triad vector: value}. Refuses a fit the positions do
    not determine (``params.check_determined``)."""
    fixed = fixed or {}
    mean, var, _ = interval_means(acc, intervals)
    if counts:
        c0, radius = sphere_fit(mean)
        s0 = radius / gravity_mps2
    else:
        check_unit(float(np.median(np.linalg.norm(mean, axis=1))), gravity_mps2, unit)
        c0, s0 = np.zeros(3), 1.0
    x = (mean - c0) / s0
    var_x = var / s0**2
    hint = ("fix them with --fix (for example accel.misalignment=0 for axis-aligned poses) or "
            "add poses")
    try:
        p, cov_free, free, record = _fit_norm(x, gravity_mps2, var_x, fixed)
    except (ValueError, np.linalg.LinAlgError):  # diverged: name what the poses leave open
        p0 = np.zeros(9)
        for i, value in fixed.items():
            p0[i] = value
        free = np.array([i for i in range(9) if i not in fixed])
        _, J, _ = jacobians(p0, x)
        w = 1.0 / residual_variance(p0, x, var_x)
        info = (J[:, free] * w[:, None]).T @ J[:, free]
        sig = np.sqrt(np.abs(np.diag(np.linalg.pinv(info))))
        check_determined("accel", free, np.where(sig > 0, sig, np.inf), len(x), hint)
        raise CalibrationError("accel: the norm fit diverged on these positions") from None
    res_n = residual(p, x, gravity_mps2) / np.sqrt(residual_variance(p, x, var_x))
    chi2, dof = float(res_n @ res_n), len(x) - len(free)
    factor, check = noise_check(chi2, dof)
    cov_free = cov_free * factor
    check_determined("accel", free, np.sqrt(np.diag(cov_free)), len(x), hint)
    if not record.converged:
        raise refusal(record)
    cov_p = np.zeros((9, 9))
    cov_p[np.ix_(free, free)] = cov_free
    fit = AccelFit(p, cov_p, x, var_x, c0, s0, free, gravity_mps2, check, record)
    return accel_result(fit), fit


def accel_result(fit: AccelFit) -> SensorResult:
    """The SensorResult of a fit: the raw-count (or SI) model, its covariance, the norm
    residuals (mg) and their statistics."""
    J = _counts_jacobian(fit.p, fit.s0)
    cov = np.zeros((12, 12))
    cov[:9, :9] = J @ fit.covariance @ J.T
    v = _accel_counts(fit.p, fit.c0, fit.s0)
    g = fit.gravity_mps2
    res_mg = fit.norm_residuals(fit.p) / g * 1e3
    stats = {"positions": len(fit.x), "free_parameters": len(fit.free),
             "iterations": fit.convergence.iterations,
             "norm_residual_rms_mg": float(np.sqrt(np.mean(res_mg**2))),
             "norm_residual_max_mg": float(np.max(np.abs(res_mg))),
             "norm_residual_mg": res_mg.tolist(), "gravity_mps2": g}
    return SensorResult(CountsTriad(v[0:3], v[3:6], v[6:9]), cov, res_mg, fit.check, stats,
                        [fit.convergence])


def up_directions(p: Array, x: Array, var_x: Array) -> tuple[Array, Array]:
    """Unit gravity-opposite (up) directions in b from normalised accel means x (m, 3) and the
    triad p; and their covariances (m, 3, 3) from the means' per-axis variances."""
    model = TriadModel.from_vector(p)
    y = model.compensate(x)
    r = np.linalg.norm(y, axis=1)
    u = y / r[:, None]
    Ti = np.linalg.inv(model.T)
    P = np.eye(3)[None] - u[:, :, None] * u[:, None, :]
    J = P @ Ti / r[:, None, None]
    return u, np.einsum("nij,nj,nkj->nik", J, var_x, J)


__all__ = ["OUTLIER_SIGMAS", "AccelFit", "SensorResult", "accel_result", "calibrate_accel",
           "check_unit", "interval_means", "noise_check", "sphere_fit", "up_directions"]
