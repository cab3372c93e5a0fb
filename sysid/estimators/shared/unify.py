"""Frame unification (section 2): the rotation between the gyro frame d and the body frame b,
the mounting angles theta4 / lambda4 and the outer-axis tilt, from the accelerometer and gyro
outputs compensated with their calibrated triads.

Definitions (docs/method.md): ``C_b_k = expm(-[theta4 x])`` and ``C_d_k = expm(-[lambda4 x])``
relate b and d to the fixture frame k of the turntable chain, the inner gimbal's frame with
every axis at its *true* zero (x_k along the middle axis, y_k along the inner axis, z_k along
the outer axis). The turntable's zero-position and perpendicularity errors are not estimated
(a zero error of the inner axis cannot be told from a mounting rotation about y_k by any
set of positions); the angles absorb them, and their sigmas carry them.

Variants (each result says which it used):
- ``table2-linear``: the paper's eqs 25-27 on raw outputs, first-order DCMs (eqs 13, 18, 22).
- ``table2-exact``: the Table 2 dwells solved exactly for theta4 and the tilt (least squares on
  the full chain), the two Table 2 rate runs solved exactly for C_d_k (a rotation fit).
  Turntable angular-position errors at these positions enter M_g directly.
- ``angle-free``: over whole outer revolutions the mean specific force (in b) and the mean rate
  (in d) both lie along the outer axis whatever the turntable's angles, so the rate runs give
  C_d_b by a rotation fit that uses no commanded angle; the lever arm's centripetal term
  ``-w^2 (I - u u^T) r_b`` is estimated with it. Needs rate runs about >= 3 non-coplanar axes.
  Analytic Jacobians throughout.

Covariances propagate to first order the output noise, the calibrated triads' covariances
(treated as independent of the unification segments) and, for the steps that trust the
turntable's angles, the turntable errors (``TurntableSigma``) as they act: the random
angular-position errors and the zero errors rotate a position about the middle and the inner
gimbal axes only, the perpendicularity errors about the axes between the gimbals; the
position errors are independent per position, the zero and perpendicularity errors common to
all positions. The angular scatter is the sidecar's ``turntable_angle_sigma_rad`` or, when
absent, estimated from the residuals of the commanded attitudes at every static dwell.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sysid.estimators.shared.convergence import Iterations, StoppingRule, step_sigma
from sysid.estimators.shared.lsq import gauss_newton, numeric_jacobian, propagate
from sysid.estimators.shared.triadfit import TriadFit
from sysid.io.calibration import Convergence, FitCheck
from sysid.model.chunk import RATE, STATIC
from sysid.model.earth import rate_norm
from sysid.model.errors import CalibrationError
from sysid.model.frames import (
    Array,
    block_diag,
    exp_so3,
    log_so3,
    rot_x,
    rot_y,
    rot_z,
    skew,
    wahba,
)
from sysid.model.observation import compensation
from sysid.model.sensors import TriadModel, mounting_dcm, skew_part
from sysid.model.units import ARCSEC
from sysid.stream.segments import SegmentArrays

VARIANTS = ("table2-linear", "table2-exact", "angle-free")
_TOL = np.deg2rad(0.01)
_T2_ALPHA = np.deg2rad([0.0, 90.0, 0.0, 90.0])
_T2_GAMMA = np.deg2rad([0.0, 0.0, 180.0, 180.0])

#: what theta4, lambda4 and the tilt are relative to (written into every calibration document)
DEFINITION = ("theta4, lambda4: rotation vectors of C_b_k = expm(-[theta4 x]) and C_d_k = "
              "expm(-[lambda4 x]), k the fixture frame of the turntable chain (inner gimbal) with "
              "every gimbal at its true zero: x_k middle axis, y_k inner axis, z_k outer axis "
              "(docs/method.md); the turntable's zero-position and perpendicularity errors are "
              "absorbed by them and carried in their sigmas. tilt_x0, tilt_y0: the outer axis's "
              "tilt from the local vertical, C_n_o = Rx(tilt_x0) Ry(tilt_y0)")
#: the largest turntable angular-position variance the data-driven estimate searches, rad^2
#: (1e-2: 5.7 deg RMS, far beyond any calibration table)
MAX_ANGLE_VAR_RAD2 = 1e-2
#: sidecar keys of the turntable's geometric error sigmas (rad), beside
#: ``turntable_angle_sigma_rad`` (the random angular-position error, per position and axis)
ZERO_SIGMA_KEY = "turntable_zero_sigma_rad"
PERPENDICULARITY_SIGMA_KEY = "turntable_perpendicularity_sigma_rad"
#: used when the sidecar is silent: the paper's section-4 turntable (5 arcsec each)
DEFAULT_GEOMETRY_SIGMA_RAD = 5.0 * ARCSEC


@dataclass(frozen=True)
class TurntableSigma:
    """One-sigma turntable errors the unification carries, rad (docs/method.md chain).

    angle_rad: random angular-position error of the middle and of the inner axis, one draw per
    position (None: estimate it from the static dwells, ``estimate_angle_sigma``);
    zero_rad: zero-position errors of the middle and inner axes; perpendicularity_rad:
    middle/outer and middle/inner non-perpendicularity; source: where each came from."""

    angle_rad: float | None = 0.0
    zero_rad: float = DEFAULT_GEOMETRY_SIGMA_RAD
    perpendicularity_rad: float = DEFAULT_GEOMETRY_SIGMA_RAD
    source: dict[str, str] = field(default_factory=dict)

    @classmethod
    def from_extra(cls, extra: dict[str, Any], angle_key: str) -> TurntableSigma:
        """From a sidecar's extra keys; the geometric errors default to 5 arcsec each."""
        def get(key: str) -> tuple[float, str]:
            if key in extra:
                return float(extra[key]), "stated"
            return DEFAULT_GEOMETRY_SIGMA_RAD, "default: 5 arcsec (paper section 4)"

        (z, zs), (p, ps) = get(ZERO_SIGMA_KEY), get(PERPENDICULARITY_SIGMA_KEY)
        angle = float(extra[angle_key]) if angle_key in extra else None
        return cls(angle, z, p, {"angle": "stated" if angle is not None else "estimated",
                                 "zero": zs, "perpendicularity": ps})

    def with_angle(self, angle_rad: float, note: str) -> TurntableSigma:
        return TurntableSigma(angle_rad, self.zero_rad, self.perpendicularity_rad,
                              {**self.source, "angle": note})

    def to_dict(self) -> dict[str, Any]:
        return {"angle_sigma_rad": self.angle_rad, "zero_sigma_rad": self.zero_rad,
                "perpendicularity_sigma_rad": self.perpendicularity_rad, "source": self.source}


@dataclass
class Unification:
    """Result of a frame unification. Angles in rad; covariances of small-angle errors
    (``cov_C_d_b`` of the rotation vector of a left perturbation of C_d_b).

    theta4, lambda4: mounting angles (NaN if unknown); tilt: (tilt_x0, tilt_y0);
    lever_arm_b_m: estimated lever arm (angle-free only); convergence: the records of the
    iterative fits it ran.
    """

    variant: str
    C_d_b: Array
    theta4: Array
    lambda4: Array
    tilt: Array
    cov_C_d_b: Array
    cov_theta4_tilt: Array
    cov_lambda4: Array
    lever_arm_b_m: Array | None = None
    diagnostics: dict = field(default_factory=dict)
    #: the ``Convergence`` records of its iterative fits (``shared.convergence``)
    convergence: list[Convergence] = field(default_factory=list)


def _near(a: Array, b: float) -> Array:
    return np.abs((a - b + np.pi) % (2 * np.pi) - np.pi) < _TOL


def table2_dwells(seg: SegmentArrays) -> list[np.ndarray]:
    """Masks of the Table 2 dwells (alpha, gamma) = (0,0), (90,0), (0,180), (90,180), beta = 0."""
    base = (seg.mode == STATIC) & _near(seg.beta, 0.0)
    return [base & _near(seg.alpha, a) & _near(seg.gamma, g)
            for a, g in zip(_T2_ALPHA, _T2_GAMMA, strict=True)]


def table2_runs(seg: SegmentArrays) -> list[np.ndarray]:
    """Masks of the unification rate runs at alpha = 0 and 90 deg, beta = 0."""
    base = (seg.mode == RATE) & _near(seg.beta, 0.0)
    return [base & _near(seg.alpha, 0.0), base & _near(seg.alpha, np.pi / 2)]


def chain_axes_k(alpha: float, beta: float) -> Array:
    """Rotation axes in k of the chain's error angles at commanded (alpha, beta), shape (4, 3):
    rows middle (zero_mid, e_alpha), inner (zero_in, e_beta), perp_mo, perp_mi. A small error
    delta about axis a turns a vector v_k into ``v_k + delta v_k x a``."""
    Ryt = rot_y(beta).T
    return np.array([Ryt @ [1.0, 0, 0], [0, 1.0, 0], Ryt @ rot_x(alpha).T @ [0, 1.0, 0],
                     Ryt @ [0, 0, 1.0]])


def turntable_covariance(v: Array, alpha: Array, beta: Array, positions: Array,
                         ts: TurntableSigma) -> Array:
    """Covariance that the turntable's errors give the mean vectors ``v`` (shape (K, 3), in k or
    a frame a few arcmin from it) at commanded (alpha, beta) (shape (K,)), each the mean of
    ``positions`` independent positions: shape (3K, 3K). Angular-position errors act per
    position about the middle and inner axes; zero and perpendicularity errors are common."""
    K = len(v)
    J = np.array([np.cross(v[i], chain_axes_k(alpha[i], beta[i])) for i in range(K)])  # (K,4,3)
    cov = np.zeros((3 * K, 3 * K))
    s2 = (ts.angle_rad or 0.0) ** 2
    for i in range(K):
        Ji = J[i, :2].T
        cov[3 * i:3 * i + 3, 3 * i:3 * i + 3] = s2 / positions[i] * Ji @ Ji.T
    G = J.transpose(0, 2, 1).reshape(3 * K, 4)  # columns: zero_mid, zero_in, perp_mo, perp_mi
    g2 = np.array([ts.zero_rad, ts.zero_rad, ts.perpendicularity_rad,
                   ts.perpendicularity_rad]) ** 2
    return cov + (G * g2) @ G.T


def _means(x: Array, var: Array, masks: list[np.ndarray],
           what: str) -> tuple[Array, Array, Array]:
    """Mean outputs over the segments of each mask, their noise variances (shape (K, 3)) and
    the number of segments behind each."""
    if not all(m.any() for m in masks):
        raise CalibrationError(f"frame unification: the session lacks the {what}")
    n = np.array([m.sum() for m in masks], float)
    mean = np.array([x[m].mean(axis=0) for m in masks])
    noise = np.array([var[m].mean(axis=0) / m.sum() for m in masks])
    return mean, noise, n


def _angles(seg: SegmentArrays, masks: list[np.ndarray]) -> tuple[Array, Array]:
    return (np.array([seg.alpha[m][0] for m in masks]),
            np.array([seg.beta[m][0] for m in masks]))


def _split(x: Array) -> tuple[TriadModel, TriadModel, Array]:
    return TriadModel.from_vector(x[:9]), TriadModel.from_vector(x[9:18]), x[18:]


def _table2_inputs(seg: SegmentArrays, accel: TriadFit, gyro: TriadFit,
                   ts: TurntableSigma) -> tuple[Array, Array, tuple, tuple]:
    """Inputs of the Table 2 variants: x = [accel p, gyro p, 4 dwell means, 2 run means] and its
    covariance (noise, triads, turntable errors common to dwells and runs), plus
    (run means, variances) and (dwell means, variances)."""
    dm, rm = table2_dwells(seg), table2_runs(seg)
    A, vA, nA = _means(seg.acc, seg.acc_var, dm, "four Table 2 dwells")
    G, vG, nG = _means(seg.gyro, seg.gyro_var, rm, "two Table 2 rate runs")
    (aa, ba), (ar, br) = _angles(seg, dm), _angles(seg, rm)
    # dwells and runs share the zero and perpendicularity errors (each mean in its own unit)
    cov_m = (np.diag(np.concatenate([vA.reshape(-1), vG.reshape(-1)]))
             + turntable_covariance(np.vstack([A, G]), np.r_[aa, ar], np.r_[ba, br],
                                    np.r_[nA, nG], ts))
    x = np.concatenate([accel.model.to_vector(), gyro.model.to_vector(), A.reshape(-1),
                        G.reshape(-1)])
    cov_x = block_diag(accel.covariance, gyro.covariance, cov_m)
    return x, cov_x, (G, vG), (A, vA)


def _steps(x: Array, cov: Array) -> Array:
    return np.sqrt(np.clip(np.diag(cov), 0, None)) * 1e-2 + 1e-15 * (1 + np.abs(x))


def _implicit(res, q: Array, x: Array, cov_x: Array) -> tuple[Array, Array]:
    """dq/dx of the least-squares solution of whitened residuals ``res(q, x)`` (numeric) and
    the covariance of q."""
    Jq = numeric_jacobian(lambda qq: res(qq, x), q)
    Jx = numeric_jacobian(lambda xx: res(q, xx), x, _steps(x, cov_x))
    D = np.asarray(-np.linalg.solve(Jq.T @ Jq, Jq.T @ Jx), np.float64)  # stubs: floating
    return D, D @ cov_x @ D.T


def _resolve(seg: SegmentArrays, accel: TriadFit, gravity: float, ts: TurntableSigma,
             records: list[Convergence]) -> TurntableSigma:
    if ts.angle_rad is not None:
        return ts
    sigma, dof, conv = estimate_angle_sigma(seg, accel, gravity)
    records.append(conv)
    return ts.with_angle(sigma, f"estimated from the static dwells' attitude residuals "
                                f"({dof} dof)")


def table2_linear(seg: SegmentArrays, accel: TriadFit, gyro: TriadFit, gravity: float,
                  latitude_rad: float, turntable: TurntableSigma | None = None) -> Unification:
    """Eqs 25-27 as printed (docs/method.md reading) on raw outputs, first-order DCMs (eq 22)."""
    records: list[Convergence] = []
    ts = _resolve(seg, accel, gravity, turntable or TurntableSigma(), records)
    x, cov_x, _, _ = _table2_inputs(seg, accel, gyro, ts)
    w = rate_norm(np.array([seg.rate[m].mean() for m in table2_runs(seg)]), latitude_rad)

    def solve(x: Array) -> Array:
        acc, gyr, m = _split(x)
        Na, Ng = m[:12].reshape(4, 3) / gravity, m[12:].reshape(2, 3)
        ba, bg = acc.bias / gravity, gyr.bias
        th = np.array([(Na[0, 1] + Na[2, 1]) / 2 - ba[1], -(Na[0, 0] + Na[2, 0]) / 2 + ba[0],
                       (Na[1, 0] + Na[3, 0]) / 2 - ba[0]])  # eq 25
        tilt = np.array([(Na[0, 1] - Na[2, 1] + Na[3, 2] - Na[1, 2]) / 4,
                         (Na[2, 0] - Na[0, 0] + Na[3, 0] - Na[1, 0]) / 4])  # eq 26
        lam = np.array([(Ng[0, 1] - bg[1]) / w[0], -(Ng[0, 0] - bg[0]) / w[0],
                        (Ng[1, 0] - bg[0]) / w[1]])  # eq 27, per unit revolution angle
        return np.concatenate([th, tilt, lam])

    out = solve(x)
    cov = propagate(solve, x, cov_x, _steps(x, cov_x))
    th, tilt, lam = out[:3], out[3:5], out[5:8]
    C_d_b = skew_part(lam) @ skew_part(th).T  # eq 22 (first order, as printed)
    # small-angle error of C_d_b is d(lambda) - d(theta) to first order
    D = np.hstack([-np.eye(3), np.zeros((3, 2)), np.eye(3)])
    return Unification("table2-linear", C_d_b, th, lam, tilt, D @ cov @ D.T, cov[:5, :5],
                       cov[5:8, 5:8], diagnostics={"turntable": ts.to_dict()},
                       convergence=records)


def _up_b(theta4: Array, tilt: Array, alpha: Array, beta: Array, gamma: Array) -> Array:
    """Unit specific force in b at rest at the commanded angles, shape (n, 3) (the chain without
    its zero, perpendicularity and position errors, with the outer-axis tilt)."""
    C_b_k = mounting_dcm(theta4)
    T = rot_x(tilt[0]) @ rot_y(tilt[1])
    return np.array([C_b_k @ (T @ rot_z(g) @ rot_x(a) @ rot_y(b))[2, :]
                     for a, b, g in zip(alpha, beta, gamma, strict=True)])


def _attitude(theta4: Array, tilt: Array) -> Array:
    """Unit specific force in b at the four Table 2 dwells, shape (4, 3)."""
    return _up_b(theta4, tilt, _T2_ALPHA, np.zeros(4), _T2_GAMMA)


def table2_exact(seg: SegmentArrays, accel: TriadFit, gyro: TriadFit, gravity: float,
                 latitude_rad: float, turntable: TurntableSigma | None = None) -> Unification:
    """Compensated outputs; theta4, tilt and C_d_k solved jointly and exactly."""
    records: list[Convergence] = []
    ts = _resolve(seg, accel, gravity, turntable or TurntableSigma(), records)
    x, cov_x, (G, vG), (_, vA) = _table2_inputs(seg, accel, gyro, ts)
    sign = np.array([np.sign(seg.rate[m].mean()) for m in table2_runs(seg)])
    u_k = sign[:, None] * np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    _, w0 = _compensated_t2(x, gravity)
    C0 = wahba(w0, u_k)  # C_d_k
    s_f = np.sqrt(vA.reshape(-1)) / gravity
    s_w = np.sqrt(np.repeat(vG.sum(axis=1), 3)) / np.linalg.norm(G, axis=1).repeat(3)

    def res(q: Array, xx: Array) -> Array:
        f, w = _compensated_t2(xx, gravity)
        r_f = (f - _attitude(q[:3], q[3:5])).reshape(-1) / s_f
        r_w = (w - u_k @ (exp_so3(q[5:8]) @ C0).T).reshape(-1) / s_w
        return np.concatenate([r_f, r_w])

    q, conv = gauss_newton(res, np.zeros(8), x, what="frame unification: table2-exact "
                                                     "Gauss-Newton")
    records.append(conv)
    _, cov_q = _implicit(res, q, x, cov_x)
    theta4, tilt = q[:3], q[3:5]
    C_d_k = exp_so3(q[5:8]) @ C0
    C_b_k = mounting_dcm(theta4)
    # C_d_b = C_d_k C_b_k^T; lambda4 = -log C_d_k: both as functions of q
    J_db = numeric_jacobian(lambda qq: log_so3(exp_so3(qq[5:8]) @ C0 @ mounting_dcm(qq[:3]).T
                                               @ (C_d_k @ C_b_k.T).T), q)
    J_lam = numeric_jacobian(lambda qq: -log_so3(exp_so3(qq[5:8]) @ C0), q)
    return Unification("table2-exact", C_d_k @ C_b_k.T, theta4, -log_so3(C_d_k), tilt,
                       J_db @ cov_q @ J_db.T, cov_q[:5, :5], J_lam @ cov_q @ J_lam.T,
                       diagnostics={"turntable": ts.to_dict()}, convergence=records)


def _compensated_t2(x: Array, gravity: float) -> tuple[Array, Array]:
    acc, gyr, m = _split(x)
    f = acc.compensate(m[:12].reshape(4, 3)) / gravity
    w = gyr.compensate(m[12:].reshape(2, 3))
    return f, w / np.linalg.norm(w, axis=1)[:, None]


def estimate_angle_sigma(seg: SegmentArrays, accel: TriadFit,
                         gravity: float) -> tuple[float, int, Convergence]:
    """The turntable's angular-position scatter (rad, one sigma per axis and position) from the
    residuals of the commanded attitudes at every static dwell, its degrees of freedom and the
    convergence of the attitude fit.

    The compensated specific force f_i of dwell i is fitted with theta4 and the tilt (first
    order about a noise-weighted fit) under the covariance ``N_i + s^2 A_i`` (noise plus the
    middle- and inner-axis rotations, ``A_i = sum_a (f x a)(f x a)^T``); s^2 solves
    chi^2(s^2) = 3n - 5 - 9 (the radial components are the residuals of the triad's own fit to
    the same dwells, 9 parameters; 0 when the noise alone explains the residuals)."""
    st = seg.select(seg.mode == STATIC)
    n = len(st)
    if n < 8:
        raise CalibrationError("frame unification: too few static dwells to estimate the "
                               "turntable's angular scatter; state turntable_angle_sigma_rad")
    Ti = np.linalg.inv(accel.model.T)
    f = accel.model.compensate(st.acc) / gravity
    N = np.einsum("ij,nj,kj->nik", Ti, st.acc_var, Ti) / gravity**2
    s_n = np.sqrt(np.einsum("nii->ni", N)).reshape(-1)

    def res(q: Array, _: Any) -> Array:
        return (f - _up_b(q[:3], q[3:], st.alpha, st.beta, st.gamma)).reshape(-1) / s_n

    q, conv = gauss_newton(res, np.zeros(5), None,
                           what="frame unification: dwell attitudes Gauss-Newton")
    r0 = res(q, None) * s_n
    Jq = numeric_jacobian(lambda qq: res(qq, None), q) * s_n[:, None]
    A = np.array([(lambda J: J.T @ J)(np.cross(f[i], chain_axes_k(st.alpha[i], st.beta[i])[:2]))
                  for i in range(n)])
    dof = 3 * n - 5 - 9  # the norms (radial components) already fitted the triad's 9

    def excess(s2: float) -> float:
        W = np.linalg.inv(N + s2 * A)
        Wb = block_diag(*W)
        dq = np.linalg.solve(Jq.T @ Wb @ Jq, -Jq.T @ Wb @ r0)
        r = r0 + Jq @ dq
        return float(r @ Wb @ r) - dof

    excess_at_0 = excess(0.0)
    if excess_at_0 <= 0.0:
        return 0.0, dof, conv
    # here: scipy.optimize costs 0.3 s to import, and only a session without a stated
    # turntable scatter needs it
    from scipy.optimize import brentq

    hi = 1e-6
    while excess(hi) > 0.0:
        if hi >= MAX_ANGLE_VAR_RAD2:
            raise CalibrationError(
                f"frame unification: the dwells scatter about their attitudes more than the "
                f"accelerometer noise and a turntable angular scatter up to "
                f"{np.degrees(np.sqrt(hi)):.1f} deg explain (chi2 {excess_at_0 + dof:.4g} for "
                f"{dof} dof); state turntable_angle_sigma_rad or the accelerometer noise")
        hi *= 10.0
    return float(np.sqrt(brentq(excess, 0.0, hi, rtol=1e-6))), dof, conv


def solve_attitude(seg: SegmentArrays, accel: TriadFit, gravity: float,
                   turntable: TurntableSigma | None = None
                   ) -> tuple[Array, Array, Array, Array, Convergence]:
    """theta4 and the tilt from the Table 2 dwells alone (exact chain). Returns
    (theta4, tilt, covariance of [theta4, tilt], d[theta4, tilt]/d accel parameters (5, 9),
    the fit's ``Convergence``)."""
    ts = turntable or TurntableSigma()
    masks = table2_dwells(seg)
    A, vA, nA = _means(seg.acc, seg.acc_var, masks, "four Table 2 dwells")
    alpha, beta = _angles(seg, masks)
    cov_x = block_diag(accel.covariance,
                       np.diag(vA.reshape(-1)) + turntable_covariance(A, alpha, beta, nA, ts))
    s_f = np.sqrt(vA.reshape(-1)) / gravity

    y, Jy_p, Ti = compensation(accel.model.to_vector(), A)
    f = (y / gravity).reshape(-1)

    def res(q: Array, _: Any) -> Array:
        return (f - _attitude(q[:3], q[3:5]).reshape(-1)) / s_f

    q, conv = gauss_newton(res, np.zeros(5), None,
                           what="frame unification: Table 2 attitude Gauss-Newton")
    Jq = numeric_jacobian(lambda qq: res(qq, None), q)
    # d res / d [accel p, dwell means]: the compensation's analytic Jacobians
    Jx = np.hstack([Jy_p.reshape(12, 9), block_diag(*[Ti] * 4)]) / gravity / s_f[:, None]
    D = np.asarray(-np.linalg.solve(Jq.T @ Jq, Jq.T @ Jx), np.float64)  # stubs: floating
    return q[:3], q[3:5], D @ cov_x @ D.T, D[:, :9], conv


def angle_free_axes_ok(seg: SegmentArrays) -> bool:
    """True when the rate runs turn about >= 3 non-coplanar axis directions (judged from the
    measured mean rates, no commanded angle needed)."""
    g = seg.gyro[seg.mode == RATE]
    if len(g) < 3:
        return False
    u = g / np.linalg.norm(g, axis=1)[:, None]
    s = np.linalg.svd(u, compute_uv=False)
    return bool(s[-1] > 0.1 * s[0])


def angle_free(seg: SegmentArrays, accel: TriadFit, gyro: TriadFit, gravity: float,
               latitude_rad: float, turntable: TurntableSigma | None = None,
               estimate_lever_arm: bool = True, rule: StoppingRule | None = None) -> Unification:
    """C_d_b from the rate runs without any turntable angle; theta4 and the tilt from the Table 2
    dwells when the session has them (NaN otherwise).

    Per rate run i: ``r_i = a_i - g u_i + w_i^2 (r_b - (u_i . r_b) u_i)`` with a_i the compensated
    mean specific force, ``u_i = C_b_d u_d,i`` the compensated mean rate's direction in b; solved
    by Gauss-Newton on ``C_d_b = exp(delta) C`` (re-centred each step) and r_b, stopping by
    ``rule`` (``shared.convergence``; default ``StoppingRule(max_iterations=30)``)."""
    rule = rule or StoppingRule(max_iterations=30)
    if not angle_free_axes_ok(seg):
        raise CalibrationError("angle-free unification: needs rate runs about at least three "
                               "non-coplanar axes")
    rm = seg.mode == RATE
    n = int(rm.sum())
    s = seg.rate[rm] ** 2
    Na, Ng = seg.acc[rm], seg.gyro[rm]
    a, Ja_p, Ta_i = compensation(accel.model.to_vector(), Na)
    y, Jy_p, Tg_i = compensation(gyro.model.to_vector(), Ng)
    ny = np.linalg.norm(y, axis=1)
    u_d = y / ny[:, None]
    C = wahba(u_d, a / np.linalg.norm(a, axis=1)[:, None])  # C_d_b, no lever arm
    var_a = np.einsum("ij,nj,ij->ni", Ta_i, seg.acc_var[rm], Ta_i)
    var_u = seg.gyro_var[rm].sum(axis=1) / np.linalg.norm(Ng, axis=1) ** 2
    sw = 1.0 / np.sqrt(var_a + gravity**2 * var_u[:, None] / 3)
    k = 6 if estimate_lever_arm else 3
    r_b = np.zeros(3)
    eye = np.eye(3)

    def linearise(C: Array, r_b: Array) -> tuple[Array, Array, Array]:
        """Whitened residuals (n, 3), d/d[delta, r_b] (n, 3, k) and d/du_d (n, 3, 3)."""
        u = u_d @ C  # rows: C_b_d u_d
        ur = u @ r_b
        pred = gravity * u - s[:, None] * (r_b - ur[:, None] * u)
        # d pred / du = g I + s (u r^T + (u.r) I); du/ddelta = C^T [u_d x]; du/du_d = C^T
        P = gravity * eye + s[:, None, None] * (np.einsum("ni,j->nij", u, r_b)
                                               + ur[:, None, None] * eye)
        PC = P @ C.T
        Jq = np.empty((n, 3, k))
        Jq[:, :, :3] = -np.einsum("nij,njk->nik", PC, skew(u_d))
        if estimate_lever_arm:
            Jq[:, :, 3:] = s[:, None, None] * (eye - np.einsum("ni,nj->nij", u, u))
        return (a - pred) * sw, Jq * sw[:, :, None], -PC * sw[:, :, None]

    it = Iterations("frame unification: angle-free Gauss-Newton", rule)
    while it.running():
        r, Jq, _ = linearise(C, r_b)
        Jk = Jq.reshape(-1, k)
        step = np.linalg.lstsq(Jk, -r.reshape(-1), rcond=None)[0]
        C = exp_so3(step[:3]) @ C
        if estimate_lever_arm:
            r_b = r_b + step[3:]
        sigma = np.sqrt(np.clip(np.diag(np.linalg.pinv(Jk.T @ Jk)), 0.0, None))
        it.step(step_sigma(step, sigma, floor=1e-13))  # floor: the steps' rounding, rad and m
    records = [it.record()]
    r, Jq, Ju = linearise(C, r_b)
    # u_d = y / |y|: du_d/dy = (I - u_d u_d^T) / |y|
    Juy = np.einsum("nij,njk->nik", Ju, (eye - np.einsum("ni,nj->nij", u_d, u_d))
                    / ny[:, None, None])
    J_shared = np.concatenate([sw[:, :, None] * Ja_p, np.einsum("nij,njk->nik", Juy, Jy_p)],
                              axis=2).reshape(-1, 18)
    J_blocks = np.concatenate([sw[:, :, None] * Ta_i, Juy @ Tg_i], axis=2)  # (n, 3, 6)
    Jf = Jq.reshape(-1, k)
    cov_shared = block_diag(accel.covariance, gyro.covariance)
    H_inv = np.linalg.inv(Jf.T @ Jf)
    A_s = -H_inv @ Jf.T @ J_shared
    A_b = -np.einsum("kl,nrl,nrm->nkm", H_inv, Jq, J_blocks)
    var_blocks = np.hstack([seg.acc_var[rm], seg.gyro_var[rm]])
    cov_q = A_s @ cov_shared @ A_s.T + np.einsum("nkm,nm,nlm->kl", A_b, var_blocks, A_b)
    C_d_b = C
    # chi2 under the residuals' own covariance: output noise per run, the triads' errors
    # common to all runs, after the fit's projection (the weights above are approximate)
    blocks = np.einsum("nrm,nm,nsm->nrs", J_blocks, var_blocks, J_blocks)
    chi2 = projected_chi2(r.reshape(-1), Jf, blocks, J_shared, cov_shared)
    # the test of this chi2 against the noise model is the caller's: its residuals carry both
    # triads' output noise, in these shares of their variance (fitcheck.pooled_noise_dof)
    part = [np.einsum("nrm,nm,nrm->", J_blocks[:, :, i], var_blocks[:, i], J_blocks[:, :, i])
            for i in (slice(0, 3), slice(3, 6))]
    diag: dict[str, Any] = {"rate_runs": n, "fit": FitCheck(chi2, int(3 * n - k)),
                            "noise_shares": {"accel": float(part[0] / sum(part)),
                                             "gyro": float(part[1] / sum(part))}}
    try:
        ts = _resolve(seg, accel, gravity, turntable or TurntableSigma(), records)
        theta4, tilt, cov_tt, D_a, conv = solve_attitude(seg, accel, gravity, ts)
        records.append(conv)
        diag["turntable"] = ts.to_dict()
        # lambda4 = -log(C_d_b C_b_k): d lambda4 = -d phi + C_d_b d theta4 (first order); phi
        # and theta4 share the accelerometer triad
        C_d_k = C_d_b @ mounting_dcm(theta4)
        lam = -log_so3(C_d_k)
        cross = A_s[:3, :9] @ accel.covariance @ D_a[:3].T @ C_d_b.T
        cov_lam = cov_q[:3, :3] + C_d_b @ cov_tt[:3, :3] @ C_d_b.T - cross - cross.T
    except CalibrationError as exc:
        diag["attitude"] = str(exc)
        theta4, tilt, cov_tt = np.full(3, np.nan), np.full(2, np.nan), np.full((5, 5), np.nan)
        lam, cov_lam = np.full(3, np.nan), np.full((3, 3), np.nan)
    return Unification("angle-free", C_d_b, theta4, lam, tilt, cov_q[:3, :3], cov_tt, cov_lam,
                       r_b if estimate_lever_arm else None, diag, records)


def projected_chi2(r: Array, J: Array, blocks: Array, S: Array, cov_s: Array) -> float:
    """``r^T (R V R)^+ r`` for least-squares residuals r (3n,) of a fit with Jacobian J (3n, k),
    R = I - J (J^T J)^-1 J^T, under the covariance ``V = blockdiag(blocks) + S cov_s S^T``
    ((n, 3, 3) blocks, S (3n, m)) in O(n): (R V R)^+ = Q = V^-1 - V^-1 J (J^T V^-1 J)^-1
    J^T V^-1 (R r = r), V^-1 by Woodbury (the dense 3n-square pseudo-inverse grew as n^3)."""
    B_inv = np.linalg.inv(blocks)

    def solve_B(X: Array) -> Array:  # blockdiag(blocks)^-1 X, X (3n, c)
        return (B_inv @ X.reshape(len(blocks), 3, -1)).reshape(X.shape)

    BiS = solve_B(S)
    inner = np.eye(len(cov_s)) + S.T @ BiS @ cov_s

    def solve_V(X: Array) -> Array:  # V^-1 X by Woodbury
        BX = solve_B(X)
        return BX - BiS @ (cov_s @ np.linalg.solve(inner, S.T @ BX))

    Vr, VJ = solve_V(r[:, None])[:, 0], solve_V(J)
    g = J.T @ Vr
    return float(r @ Vr - g @ np.linalg.solve(J.T @ VJ, g))


UNIFIERS = {"table2-linear": table2_linear, "table2-exact": table2_exact,
            "angle-free": angle_free}
