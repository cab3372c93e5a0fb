"""Frame unification (section 2): the rotation between the gyro frame d and the body frame b,
the mounting angles theta4 / lambda4 and the outer-axis tilt, from the accelerometer and gyro
outputs compensated with their calibrated triads.

Variants (each result says which it used):
- ``table2-linear``: the paper's eqs 25-27 on raw outputs, first-order DCMs (eqs 13, 18, 22).
- ``table2-exact``: the Table 2 dwells solved exactly for theta4 and the tilt (least squares on
  the full chain), the two Table 2 rate runs solved exactly for C_d_k (a rotation fit).
  Turntable angular-position errors at these positions enter M_g directly.
- ``angle-free``: over whole outer revolutions the mean specific force (in b) and the mean rate
  (in d) both lie along the outer axis whatever the turntable's angles, so the rate runs give
  C_d_b by a rotation fit that uses no commanded angle; the lever arm's centripetal term
  ``-w^2 (I - u u^T) r_b`` is estimated with it. Needs rate runs about >= 3 non-coplanar axes.

Covariances propagate the output noise and the calibrated triads' covariances (treated as
independent of the unification segments) to first order, and, for the steps that trust the
turntable's angles, the angular-position scatter stated in the sidecar
(``turntable_angle_sigma_rad``; 0 when absent, i.e. the commanded angles are trusted).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import block_diag

from sysid.estimators.lsq import (
    gauss_newton,
    implicit_covariance,
    implicit_covariance_blocks,
    numeric_jacobian,
    propagate,
)
from sysid.estimators.triad import TriadFit
from sysid.model.chunk import RATE, STATIC
from sysid.model.earth import rate_norm
from sysid.model.errors import CalibrationError
from sysid.model.frames import Array, exp_so3, log_so3, rot_x, rot_y, rot_z, wahba
from sysid.model.sensors import TriadModel, mounting_dcm, skew_part
from sysid.stream.segments import SegmentArrays

VARIANTS = ("table2-linear", "table2-exact", "angle-free")
_TOL = np.deg2rad(0.01)
_T2_ALPHA = np.deg2rad([0.0, 90.0, 0.0, 90.0])
_T2_GAMMA = np.deg2rad([0.0, 0.0, 180.0, 180.0])


@dataclass
class Unification:
    """Result of a frame unification. Angles in rad; covariances of small-angle errors
    (``cov_C_d_b`` of the rotation vector of a left perturbation of C_d_b).

    theta4, lambda4: mounting angles (NaN if unknown); tilt: (tilt_x0, tilt_y0);
    lever_arm_b_m: estimated lever arm (angle-free only).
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


def _means(x: Array, var: Array, masks: list[np.ndarray], what: str,
           angle_sigma_rad: float = 0.0) -> tuple[Array, Array]:
    """Mean outputs over the segments of each mask and their variances. A turntable whose
    angular positions scatter by ``angle_sigma_rad`` (one sigma per position) turns each mean
    by that much: its variance adds ``sigma^2 (|x|^2 - x_i^2)`` per axis (the diagonal of the
    perpendicular projector) to the noise."""
    if not all(m.any() for m in masks):
        raise CalibrationError(f"frame unification: the session lacks the {what}")
    mean = np.array([x[m].mean(axis=0) for m in masks])
    noise = np.array([var[m].mean(axis=0) / m.sum() for m in masks])
    n = np.array([m.sum() for m in masks])[:, None]
    turn = angle_sigma_rad**2 * ((mean**2).sum(axis=1, keepdims=True) - mean**2) / n
    return mean, noise + turn


def _split(x: Array) -> tuple[TriadModel, TriadModel, Array]:
    return TriadModel.from_vector(x[:9]), TriadModel.from_vector(x[9:18]), x[18:]


def _inputs(accel: TriadFit, gyro: TriadFit, means: Array, var: Array) -> tuple[Array, Array]:
    x = np.concatenate([accel.model.to_vector(), gyro.model.to_vector(), means.reshape(-1)])
    cov = block_diag(accel.covariance, gyro.covariance, np.diag(var.reshape(-1)))
    return x, cov


def _table2_inputs(seg: SegmentArrays, accel: TriadFit, gyro: TriadFit,
                   angle_sigma_rad: float) -> tuple[Array, Array, tuple, tuple]:
    """Inputs of the Table 2 variants: x = [accel p, gyro p, 4 dwell means, 2 run means] and its
    covariance, plus (run means, variances) and (dwell means, variances)."""
    A, vA = _means(seg.acc, seg.acc_var, table2_dwells(seg), "four Table 2 dwells",
                   angle_sigma_rad)
    G, vG = _means(seg.gyro, seg.gyro_var, table2_runs(seg), "two Table 2 rate runs",
                   angle_sigma_rad)
    x, cov_x = _inputs(accel, gyro, np.concatenate([A.reshape(-1), G.reshape(-1)]),
                       np.concatenate([vA.reshape(-1), vG.reshape(-1)]))
    return x, cov_x, (G, vG), (A, vA)


def _steps(x: Array, cov: Array) -> Array:
    return np.sqrt(np.clip(np.diag(cov), 0, None)) * 1e-2 + 1e-15 * (1 + np.abs(x))


def table2_linear(seg: SegmentArrays, accel: TriadFit, gyro: TriadFit, gravity: float,
                  latitude_rad: float, angle_sigma_rad: float = 0.0) -> Unification:
    """Eqs 25-27 as printed (docs/method.md reading) on raw outputs, first-order DCMs (eq 22)."""
    x, cov_x, _, _ = _table2_inputs(seg, accel, gyro, angle_sigma_rad)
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
                       cov[5:8, 5:8])


def _attitude(theta4: Array, tilt: Array) -> Array:
    """Unit specific force in b at the four Table 2 dwells, shape (4, 3)."""
    C_b_k = mounting_dcm(theta4)
    out = []
    for a, g in zip(_T2_ALPHA, _T2_GAMMA, strict=True):
        C_n_k = rot_x(tilt[0]) @ rot_y(tilt[1]) @ rot_z(g) @ rot_x(a)
        out.append(C_b_k @ C_n_k[2, :])
    return np.array(out)


def table2_exact(seg: SegmentArrays, accel: TriadFit, gyro: TriadFit, gravity: float,
                 latitude_rad: float, angle_sigma_rad: float = 0.0) -> Unification:
    """Compensated outputs; theta4, tilt and C_d_k solved jointly and exactly."""
    x, cov_x, (G, vG), (_, vA) = _table2_inputs(seg, accel, gyro, angle_sigma_rad)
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

    q = gauss_newton(res, np.zeros(8), x)
    cov_q = implicit_covariance(res, q, x, cov_x, _steps(x, cov_x))
    theta4, tilt = q[:3], q[3:5]
    C_d_k = exp_so3(q[5:8]) @ C0
    C_b_k = mounting_dcm(theta4)
    # C_d_b = C_d_k C_b_k^T; lambda4 = -log C_d_k: both as functions of q
    J_db = numeric_jacobian(lambda qq: log_so3(exp_so3(qq[5:8]) @ C0 @ mounting_dcm(qq[:3]).T
                                               @ (C_d_k @ C_b_k.T).T), q)
    J_lam = numeric_jacobian(lambda qq: -log_so3(exp_so3(qq[5:8]) @ C0), q)
    return Unification("table2-exact", C_d_k @ C_b_k.T, theta4, -log_so3(C_d_k), tilt,
                       J_db @ cov_q @ J_db.T, cov_q[:5, :5], J_lam @ cov_q @ J_lam.T)


def _compensated_t2(x: Array, gravity: float) -> tuple[Array, Array]:
    acc, gyr, m = _split(x)
    f = acc.compensate(m[:12].reshape(4, 3)) / gravity
    w = gyr.compensate(m[12:].reshape(2, 3))
    return f, w / np.linalg.norm(w, axis=1)[:, None]


def solve_attitude(seg: SegmentArrays, accel: TriadFit, gravity: float,
                   angle_sigma_rad: float = 0.0) -> tuple[Array, Array, Array]:
    """theta4 and the tilt from the Table 2 dwells alone (exact chain). Returns
    (theta4, tilt, covariance of [theta4, tilt])."""
    A, vA = _means(seg.acc, seg.acc_var, table2_dwells(seg), "four Table 2 dwells",
                   angle_sigma_rad)
    x = np.concatenate([accel.model.to_vector(), A.reshape(-1)])
    cov_x = block_diag(accel.covariance, np.diag(vA.reshape(-1)))
    s_f = np.sqrt(vA.reshape(-1)) / gravity

    def res(q: Array, xx: Array) -> Array:
        f = TriadModel.from_vector(xx[:9]).compensate(xx[9:].reshape(4, 3)) / gravity
        return (f - _attitude(q[:3], q[3:5])).reshape(-1) / s_f

    q = gauss_newton(res, np.zeros(5), x)
    return q[:3], q[3:5], implicit_covariance(res, q, x, cov_x, _steps(x, cov_x))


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
               latitude_rad: float, angle_sigma_rad: float = 0.0,
               estimate_lever_arm: bool = True) -> Unification:
    """C_d_b from the rate runs without any turntable angle; theta4 and the tilt from the Table 2
    dwells when the session has them (NaN otherwise)."""
    if not angle_free_axes_ok(seg):
        raise CalibrationError("angle-free unification: needs rate runs about at least three "
                               "non-coplanar axes")
    rm = seg.mode == RATE
    n = int(rm.sum())
    rate2 = seg.rate[rm] ** 2
    shared = np.concatenate([accel.model.to_vector(), gyro.model.to_vector()])
    cov_shared = block_diag(accel.covariance, gyro.covariance)
    blocks = np.hstack([seg.acc[rm], seg.gyro[rm]])  # per run: mean N_a, mean N_g
    var_blocks = np.hstack([seg.acc_var[rm], seg.gyro_var[rm]])

    def compensated(sh: Array, bl: Array) -> tuple[Array, Array]:
        a = TriadModel.from_vector(sh[:9]).compensate(bl[:, :3])
        w = TriadModel.from_vector(sh[9:]).compensate(bl[:, 3:])
        return a, w / np.linalg.norm(w, axis=1)[:, None]

    a0, u_d0 = compensated(shared, blocks)
    C0 = wahba(u_d0, a0 / np.linalg.norm(a0, axis=1)[:, None])  # C_d_b, no lever arm
    Ta = np.linalg.inv(accel.model.T)
    var_a = np.einsum("ij,nj,ij->ni", Ta, seg.acc_var[rm], Ta)
    var_u = seg.gyro_var[rm].sum(axis=1) / np.linalg.norm(seg.gyro[rm], axis=1) ** 2
    sw = 1.0 / np.sqrt(var_a + gravity**2 * var_u[:, None] / 3)
    k = 6 if estimate_lever_arm else 3

    def predict(q: Array, u_d: Array) -> Array:
        u = u_d @ (exp_so3(q[:3]) @ C0)  # rows: C_b_d u_d
        r_b = q[3:6] if estimate_lever_arm else np.zeros(3)
        return gravity * u - rate2[:, None] * (r_b - (u @ r_b)[:, None] * u)

    def res_blocks(q: Array, sh: Array, bl: Array) -> Array:
        a, u_d = compensated(sh, bl)
        return (a - predict(q, u_d)) * sw

    q = gauss_newton(lambda qq, _: res_blocks(qq, shared, blocks).reshape(-1), np.zeros(k), None)
    cov_q = implicit_covariance_blocks(res_blocks, q, shared, cov_shared, blocks, var_blocks)
    C_d_b = exp_so3(q[:3]) @ C0
    r = res_blocks(q, shared, blocks).reshape(-1)
    diag = {"rate_runs": n, "chi2": float(r @ r), "dof": int(3 * n - k)}
    try:
        theta4, tilt, cov_tt = solve_attitude(seg, accel, gravity, angle_sigma_rad)
        C_d_k = C_d_b @ mounting_dcm(theta4)
        lam = -log_so3(C_d_k)
        cov_lam = cov_q[:3, :3] + C_d_k @ cov_tt[:3, :3] @ C_d_k.T
    except CalibrationError:
        theta4, tilt, cov_tt = np.full(3, np.nan), np.full(2, np.nan), np.full((5, 5), np.nan)
        lam, cov_lam = np.full(3, np.nan), np.full((3, 3), np.nan)
    return Unification("angle-free", C_d_b, theta4, lam, tilt, cov_q[:3, :3], cov_tt, cov_lam,
                       q[3:6] if estimate_lever_arm else None, diag)


UNIFIERS = {"table2-linear": table2_linear, "table2-exact": table2_exact,
            "angle-free": angle_free}
