"""The gyro of an unlabelled log, without a rate table, fitted together with the
accelerometer (the pose method's joint fit, ``calibrate_pose``).

Model ``x = M w_b + b + G f_b``: M full (``= T_g C_d_b``, eq 24), G the g-sensitivity (on by
default: a MEMS gyro's bias moves with attitude, by up to 0.16 (deg/s)/g on the Xsens
recording, which alone turns 0.13 deg of direction residual into 0.5 deg). The rate
compensated with (M, b, G; f from the calibrated accelerometer) is integrated over each motion
between consecutive static poses (``motions``); each motion contributes what it carries:
- its rotation must carry pose i's calibrated gravity (up) direction into pose i+1's (two
  residuals; the accelerometer's direction noise at both poses and the angle random walk over
  the motion, consecutive motions correlated through the pose they share, whitened together);
- a whole turn about the vertical (``Motion.turns``) must turn by that whole number of turns
  about the vertical (one residual, sigma ``TURN_SIGMA_DEG``: how well a hand turn returns to
  its start), the Ferraris protocol's constraint on the scale.
The static gyro means (the longest, usually the first, weighs most) fix b and G. The Earth rate
is modelled at ``latitude`` (each pose's attitude is chained through the motions and
re-levelled on its gravity direction; the initial heading is a nuisance parameter).

Joint fit: the up directions and the static forces come from the accelerometer triad, so its
direction parameters are seen by the motions too; fitted with the gyro alone held, an error in
them lands in M (on PSINS's 19-position sequence the norms of near-axis poses give the
accelerometer misalignment to 8-11", and the gyro's M12, M13 took as much). So both are solved
in one least squares (``_PoseFit``): the norm residuals of the poses (eq 3) and the gyro
residuals above, the accelerometer's parameters free in both. Each group is weighted by its
variance factor (1, or chi2/dof when its residuals reject the noise model: a MEMS log's hand
motions): first those of the separate fits, then those of the first joint pass; each group's
chi-square is tested on its share of the degrees of freedom (its count less its leverages).
The accelerometer fit alone still decides what the norms leave undetermined (``params``).

Solver: Levenberg-Marquardt with analytic Jacobians, stopped by the toolkit's rule
(``estimators.shared.convergence``). A perturbation dw_j of sample j's rate turns the motion's
rotation R = P_L by ``R^T P_j J_r(phi_j) dt_j dw_j`` (right perturbation; P_j the running
product, J_r the right Jacobian of exp, to first order), and w = M^-1 (x - b - G f) is linear in
b, G and in M^-1; the chained attitude of each pose enters only through the Earth rate and is
held fixed in the Jacobian (its effect is the Earth rate times the motion's duration, 1e-4 of
the terms kept). The heading's column is a difference of the cheap chain with the rotations
integrated once; the accelerometer's columns are central differences through the up
directions and static forces. For raw counts the nominal scale comes from a one-dimensional
search first (which also catches a rate in the wrong unit, ``_scale_search``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from sysid.estimators.shared.convergence import Iterations, StoppingRule, refusal, step_sigma
from sysid.estimators.shared.lsq import numeric_jacobian
from sysid.fieldlogs.accel import (
    AccelFit,
    SensorResult,
    accel_result,
    interval_means,
    noise_check,
    up_directions,
)
from sysid.fieldlogs.detect import StaticInterval, sample_intervals
from sysid.fieldlogs.forms import CountsTriad
from sysid.fieldlogs.motions import (
    BLOCK,
    Motion,
    classify_motions,
    compose_blocks,
    compose_increments,
    motion_blocks,
    prefix_products,
    rotvec_matrix,
    rotvec_quat,
)
from sysid.fieldlogs.params import check_determined
from sysid.io.calibration import Convergence
from sysid.model.earth import earth_rate_n
from sysid.model.errors import CalibrationError
from sysid.model.frames import Array, rot_z
from sysid.model.observation import jacobians, residual_variance
from sysid.model.sensors import TriadModel

_E_Z = np.array([0.0, 0.0, 1.0])
#: Gyro fit parameters q: vec(M - I) (9), bias b (3), g-sensitivity vec(G) (9), heading (1).
_Q_SIZE, _HEADING = 22, 21
_Q_MB, _Q_G = np.arange(12), np.arange(12, 21)
#: How well a whole turn by hand returns to its start heading (one sigma).
TURN_SIGMA_DEG = 1.0
HEADING_PRIOR_RAD = math.pi


@dataclass
class _GyroProblem:
    """The data of the gyro fit, in normalised units x = (c - c_ref) / s0."""

    X: Array  # (n, 3) gyro over the motions in the layout of ``motion_blocks``, zero-padded
    F: Array  # (n, 3) calibrated specific force (m/s^2) over the motions, same layout
    DT: Array  # (n,) sample intervals, zero in the padding
    table: np.ndarray  # the block table of ``motion_blocks``
    means: Array  # (k, 3) static gyro means
    mean_sigma: Array  # (k, 3)
    arw_var: Array  # (m,) variance of the rotation error from the gyro noise over each motion
    w_ie_n: Array
    earth: Array  # (m, 3, 3) the Earth's rotation over each motion, exp([w_ie x] span)
    acc_x: Array  # (k, 3) normalised accel means
    acc_var: Array  # (k, 3)
    use: np.ndarray  # (m,) motions that carry a direction (not across a clock gap)
    turns: np.ndarray  # (m,) whole turns about the vertical, 0 where none is claimed

    def block_sums(self, v: Array) -> Array:
        """Per-motion sums of v (n_flat, ...) in the flat layout: (m, ...)."""
        b = v.reshape((-1, BLOCK) + v.shape[1:]).sum(axis=1)
        b = np.concatenate([b, np.zeros((1,) + b.shape[1:])])
        return b[self.table].sum(axis=1)


def _gyro_problem(t: Array, x: Array, f: Array, intervals: list[StaticInterval], sigma: Array,
                  latitude_rad: float, acc_x: Array, acc_var: Array, gaps: np.ndarray
                  ) -> tuple[_GyroProblem, list[tuple[int, int]]]:
    """x: normalised gyro (n, 3); f: calibrated specific force (n, 3); sigma: the gyro's
    per-sample reference sigma (3,) in x's unit; gaps: per-sample clock-gap flags."""
    dt = sample_intervals(t)
    spans = [(a.stop, b.start) for a, b in zip(intervals[:-1], intervals[1:], strict=True)]
    offsets, table = motion_blocks([hi - lo for lo, hi in spans])
    X = np.zeros(((table.max() + 1) * BLOCK, 3))
    F, DT = np.zeros_like(X), np.zeros(len(X))
    span, dt2 = np.zeros(len(spans)), np.zeros(len(spans))
    use = np.ones(len(spans), bool)
    for k, (lo, hi) in enumerate(spans):
        sl = slice(offsets[k], offsets[k] + hi - lo)
        X[sl], F[sl], DT[sl] = x[lo:hi], f[lo:hi], dt[lo:hi]
        span[k], dt2[k] = t[hi - 1] - t[lo - 1], np.sum(dt[lo:hi] ** 2)
        use[k] = not gaps[lo:hi + 1].any()
    means, _, n = interval_means(x, intervals)
    w_ie = earth_rate_n(latitude_rad)
    E = rotvec_matrix(np.outer(span, w_ie))
    return _GyroProblem(X, F, DT, table, means, sigma[None, :] / np.sqrt(n)[:, None],
                        np.mean(sigma**2) * dt2, w_ie, E, acc_x, acc_var, use,
                        np.zeros(len(spans), int)), spans


def _unpack(q: Array) -> tuple[Array, Array, Array, float]:
    return (np.eye(3) + q[:9].reshape(3, 3), q[9:12], q[12:21].reshape(3, 3),
            float(q[_HEADING]))


def _rates(prob: _GyroProblem, q: Array) -> tuple[Array, Array]:
    """Compensated rates w = M^-1 (x - b - G f) (n_flat, 3) and N = M^-1."""
    M, b, G, _ = _unpack(q)
    N = np.asarray(np.linalg.inv(M), np.float64)  # stubs: floating
    return (prob.X - b - prob.F @ G.T) @ N.T, N


def _align_up(v: Array) -> Array:
    """The smallest rotation that takes the unit vector v to e_z (Rodrigues)."""
    x, y, c = float(v[0]), float(v[1]), float(v[2])
    if c < -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    k = 1.0 / (1.0 + c)  # I + K + K^2 / (1 + c), K = [v x e_z]x
    return np.array([[1.0 - k * x * x, -k * x * y, -x],
                     [-k * x * y, 1.0 - k * y * y, -y],
                     [x, y, 1.0 - k * (x * x + y * y)]])


def _chain(prob: _GyroProblem, R: Array, u: Array, heading: float) -> tuple[Array, Array]:
    """Predicted up directions at poses 1..k-1 (k-1, 3) and every pose's C_b_n (k, 3, 3),
    chained through the motions (C_n_b(t1) = exp(-[w_ie x] dt) C_n_b(t0) R) and re-levelled on
    the measured up direction at each pose."""
    C_n_b = rot_z(heading) @ _align_up(u[0])
    Cs = np.empty((len(u), 3, 3))
    Cs[0] = C_n_b.T
    pred = np.empty((len(R), 3))
    for i, (Ri, E) in enumerate(zip(R, prob.earth, strict=True)):
        pred[i] = Ri.T @ (C_n_b.T @ (E @ _E_Z))
        C_n_b = E.T @ C_n_b @ Ri
        C_n_b = _align_up(C_n_b @ u[i + 1]) @ C_n_b
        Cs[i + 1] = C_n_b.T
    return pred, Cs


def _stacked_whitener(u_next: Array, cov: Array, cross: Array, use: np.ndarray
                      ) -> tuple[Array, Array]:
    """Tangent bases E (m, 2, 3) at the unit vectors u_next (a residual r_i at u_next[i]
    projects to E_i r_i) and the whitener (2m, 2m) of the stacked projections, from the
    residuals' covariances (m, 3, 3) and the cross-covariances of consecutive motions
    (m - 1, 3, 3: the pose between them is the end of one and the start of the next); the
    rows and columns of the motions not used are zero."""
    m = len(u_next)
    E = np.empty((m, 2, 3))
    for i, v in enumerate(u_next):
        a = np.cross(v, [1.0, 0.0, 0.0] if abs(v[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        E[i] = [a, np.cross(v, a)]
    S = np.zeros((2 * m, 2 * m))
    for i in range(m):
        S[2 * i:2 * i + 2, 2 * i:2 * i + 2] = E[i] @ cov[i] @ E[i].T
        if i + 1 < m:
            S[2 * i:2 * i + 2, 2 * i + 2:2 * i + 4] = E[i] @ cross[i] @ E[i + 1].T
            S[2 * i + 2:2 * i + 4, 2 * i:2 * i + 2] = S[2 * i:2 * i + 2, 2 * i + 2:2 * i + 4].T
    keep = np.repeat(use, 2)
    L = np.linalg.cholesky(S[np.ix_(keep, keep)])
    out = np.zeros_like(S)
    out[np.ix_(keep, keep)] = np.linalg.solve(L, np.eye(len(L)))
    return E, out


class _GyroFit:
    """The whitened residuals of the gyro fit and their Jacobian, as functions of q
    (``_unpack``) and of the accelerometer triad p (which gives the up directions)."""

    def __init__(self, prob: _GyroProblem, p_accel: Array) -> None:
        self.prob = prob
        m = len(prob.acc_x) - 1
        self.E, self.L = np.zeros((m, 2, 3)), np.zeros((2 * m, 2 * m))
        self.turn = np.flatnonzero(prob.turns)
        self.turn_sigma = np.zeros(len(self.turn))
        self.set_accel(p_accel)

    def set_accel(self, p_accel: Array) -> None:
        """Take the up directions (and their covariances) and the static forces from the
        accelerometer triad p_accel (9,)."""
        self.p_accel = p_accel
        self.u, self.P = up_directions(p_accel, self.prob.acc_x, self.prob.acc_var)
        self.f_static = TriadModel.from_vector(p_accel).compensate(self.prob.acc_x)

    def observed(self) -> np.ndarray:
        """Which residuals observe something (the motions across a gap weigh 0; the heading's
        prior is not an observation), (r,) bool."""
        k = len(self.prob.means)
        return np.concatenate([np.repeat(self.prob.use, 2), np.ones(len(self.turn) + 3 * k, bool),
                               [False]])

    def reweight(self, q: Array) -> None:
        """Weights of the direction residuals at q: the accel direction noise at both poses
        (motion i's miss u_(i+1) - R_i^T u_i shares pose i+1's noise n with the next one's:
        their covariance is -P_(i+1) R_(i+1)) and the gyro's angle random walk over the
        motion; motions across a gap weigh 0."""
        w, _ = _rates(self.prob, q)
        R = compose_increments(w * self.prob.DT[:, None], self.prob.table)
        u, P = self.u, self.P
        cov = P[1:] + np.einsum("nji,njk,nkl->nil", R, P[:-1], R)
        tang = np.eye(3)[None] - u[1:, :, None] * u[1:, None, :]
        self.E, self.L = _stacked_whitener(u[1:], cov + self.prob.arw_var[:, None, None] * tang,
                                           -P[1:-1] @ R[1:], self.prob.use)
        self.turn_sigma = np.sqrt(math.radians(TURN_SIGMA_DEG) ** 2
                                  + self.prob.arw_var[self.turn])

    def turn_axes(self, u: Array) -> Array:
        a = u[self.turn] + u[self.turn + 1]
        return a / np.linalg.norm(a, axis=1)[:, None]

    def residual(self, q: Array, p_accel: Array | None = None, R: Array | None = None,
                 wsum: Array | None = None) -> Array:
        """Whitened residuals: the up-direction misses of the motions (2 each), the whole-turn
        angles, the static gyro means (3 each), and a weak prior on the heading. R, wsum: the
        motions' rotations and rate integrals if already integrated with q."""
        M, b, G, heading = _unpack(q)
        prob = self.prob
        u = self.u if p_accel is None else up_directions(p_accel, prob.acc_x, prob.acc_var)[0]
        if R is None or wsum is None:
            w, _ = _rates(prob, q)
            R = compose_increments(w * prob.DT[:, None], prob.table)
            wsum = prob.block_sums(w * prob.DT[:, None])
        pred, Cs = _chain(prob, R, u, heading)
        r_move = self.L @ np.einsum("nij,nj->ni", self.E, u[1:] - pred).ravel()
        theta = np.einsum("ni,ni->n", self.turn_axes(u), wsum[self.turn])
        r_turn = (theta - 2 * math.pi * prob.turns[self.turn]) / self.turn_sigma
        f = self.static_force(p_accel)
        model = np.einsum("nij,j->ni", Cs, prob.w_ie_n) @ M.T + b + f @ G.T
        r_static = ((prob.means - model) / prob.mean_sigma).ravel()
        return np.concatenate([r_move, r_turn, r_static, [heading / HEADING_PRIOR_RAD]])

    def jacobian(self, q: Array) -> tuple[Array, Array, Array, Array]:
        """Residuals (r,), their analytic Jacobian (r, 22) (module docstring), and the
        motions' rotations and rate integrals at q."""
        prob = self.prob
        M, b, G, heading = _unpack(q)
        w, N = _rates(prob, q)
        phi = w * prob.DT[:, None]
        P, R = prefix_products(phi, prob.table)
        wsum = prob.block_sums(phi)
        r = self.residual(q, R=R, wsum=wsum)
        m, k, nt = len(R), len(prob.means), len(self.turn)
        J = np.zeros((len(r), _Q_SIZE))
        # d(rho)/d(theta) of each motion: sums of A_j = R^T P_j J_r(phi_j) weighted by dt,
        # dt w_c and dt f_c
        A = P - 0.5 * np.cross(P, phi[:, None, :])  # row i of P [phi x] is P_i x phi
        wts = np.concatenate([prob.DT[:, None], phi, prob.F * prob.DT[:, None]], axis=1)
        blocks = np.matmul(wts.reshape(-1, BLOCK, 7).transpose(0, 2, 1),
                           A.reshape(-1, BLOCK, 9))  # per block: sum_j wts_jc A_j
        S = np.concatenate([blocks, np.zeros((1, 7, 9))])[prob.table].sum(axis=1)
        S = S.reshape(m, 7, 3, 3)
        S = np.einsum("mba,mcbd->mcad", R, S)  # R^T S
        d_b = -S[:, 0] @ N  # (m, 3, 3)
        d_M = -np.einsum("mcab,br->marc", S[:, 1:4], N).reshape(m, 3, 9)
        d_G = -np.einsum("mcab,br->marc", S[:, 4:7], N).reshape(m, 3, 9)
        pred, _ = _chain(prob, R, self.u, heading)
        Wp = -np.einsum("nij,njk->nik", self.E, skew_batch(pred))  # (m, 2, 3)
        rows = slice(0, 2 * m)
        J[rows, 0:9] = self.L @ np.einsum("nij,njk->nik", Wp, d_M).reshape(2 * m, 9)
        J[rows, 9:12] = self.L @ np.einsum("nij,njk->nik", Wp, d_b).reshape(2 * m, 3)
        J[rows, 12:21] = self.L @ np.einsum("nij,njk->nik", Wp, d_G).reshape(2 * m, 9)
        # whole turns: theta = a^T N Y, Y = sum dt y
        if nt:
            aN = self.turn_axes(self.u) @ N  # (nt, 3): a^T N
            s = 1.0 / self.turn_sigma[:, None, None]
            Y = prob.block_sums(prob.DT)[self.turn]
            Fs = prob.block_sums(prob.F * prob.DT[:, None])[self.turn]
            t_rows = slice(2 * m, 2 * m + nt)
            J[t_rows, 0:9] = -(s * aN[:, :, None] * wsum[self.turn][:, None, :]).reshape(nt, 9)
            J[t_rows, 9:12] = -aN * Y[:, None] / self.turn_sigma[:, None]
            J[t_rows, 12:21] = -(s * aN[:, :, None] * Fs[:, None, :]).reshape(nt, 9)
        # static means: model = (C_b_n w_ie) M^T + b + f G^T. C_b_n of pose k moves with the
        # motions before it through its heading only (the re-levelling takes the tilt): a
        # rotation error d_rho_i of motion i turns the heading of every later pose by
        # u_(i+1) . d_rho_i, which turns C_b_n w_ie by -eta C_b_n (e_z x w_ie).
        _, Cs = _chain(prob, R, self.u, heading)
        cw = np.einsum("nij,j->ni", Cs, prob.w_ie_n)
        f = self.static_force(None)
        sig = prob.mean_sigma
        s_rows = slice(2 * m + nt, 2 * m + nt + 3 * k)
        Js = np.zeros((k, 3, _Q_SIZE))
        for i in range(3):
            Js[:, i, 3 * i:3 * i + 3] = -cw / sig[:, i:i + 1]
            Js[:, i, 9 + i] = -1.0 / sig[:, i]
            Js[:, i, 12 + 3 * i:15 + 3 * i] = -f / sig[:, i:i + 1]
        d_rho = np.zeros((m, 3, _Q_SIZE))
        d_rho[:, :, 0:9], d_rho[:, :, 9:12], d_rho[:, :, 12:21] = d_M, d_b, d_G
        d_eta = np.zeros((k, _Q_SIZE))
        d_eta[1:] = np.cumsum(np.einsum("mi,mij->mj", self.u[1:], d_rho), axis=0)
        Mv = np.einsum("ij,nj->ni", M, Cs @ np.cross(_E_Z, prob.w_ie_n))
        Js += (Mv / sig)[:, :, None] * d_eta[:, None, :]
        J[s_rows] = Js.reshape(3 * k, _Q_SIZE)
        h = 1e-6
        qh = q.copy()
        qh[_HEADING] += h
        J[:, _HEADING] = (self.residual(qh, R=R, wsum=wsum) - r) / h
        return r, J, R, wsum

    def static_force(self, p_accel: Array | None) -> Array:
        """Calibrated specific force of the static means, m/s^2, (k, 3)."""
        if p_accel is None:
            return self.f_static
        return TriadModel.from_vector(p_accel).compensate(self.prob.acc_x)

    def best_heading(self, q: Array) -> Array:
        """q with the heading that minimises the cost for q's other parameters: a grid, then
        finer grids about the best point (the rotations are integrated once)."""
        w, _ = _rates(self.prob, q)
        R = compose_increments(w * self.prob.DT[:, None], self.prob.table)
        wsum = self.prob.block_sums(w * self.prob.DT[:, None])

        def cost(h: float) -> float:
            qq = q.copy()
            qq[_HEADING] = h
            return float(np.sum(self.residual(qq, R=R, wsum=wsum) ** 2))

        h = _grid_minimum(cost, np.arange(-math.pi, math.pi, 2 * math.pi / 16), levels=3)
        out = q.copy()
        out[_HEADING] = (h + math.pi) % (2 * math.pi) - math.pi
        return out


def skew_batch(v: Array) -> Array:
    """Cross-product matrices (n, 3, 3) of vectors v (n, 3)."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return out


class _PoseFit:
    """The joint fit (module docstring) over z = [p (9), q (22)]: the accelerometer's norm
    residuals at the poses (eq 3, weighted by their first-order variance at p_weights) and
    the gyro fit's residuals with the up directions and static forces from p, each group's
    weights divided by its variance factor (``factors``: accel, gyro). The motions' rates
    keep the specific force of the accelerometer fit the pass starts from (it enters only
    through the g-sensitivity, G times the accelerometer's correction: below 1e-5 of the
    terms kept)."""

    def __init__(self, gyro: _GyroFit, accel: AccelFit, p_weights: Array,
                 factors: tuple[float, float]) -> None:
        self.gyro, self.accel = gyro, accel
        self.sd_a = np.sqrt(residual_variance(p_weights, accel.x, accel.var_x) * factors[0])
        self.k_g = 1.0 / math.sqrt(factors[1])
        self.gyro_rows = np.concatenate([np.zeros(len(accel.x), bool), gyro.observed()])
        self.accel_rows = np.zeros(len(self.gyro_rows), bool)
        self.accel_rows[:len(accel.x)] = True

    def _scale(self, r_g: Array) -> Array:
        r_g = r_g.copy()
        r_g[:-1] *= self.k_g  # the heading's prior keeps its weight
        return r_g

    def residual(self, z: Array) -> Array:
        """Whitened residuals: the poses' norms (m), then the gyro fit's (``_GyroFit``)."""
        p, q = z[:9], z[9:]
        return np.concatenate([self.accel.norm_residuals(p) / self.sd_a,
                               self._scale(self.gyro.residual(q, p))])

    def jacobian(self, z: Array) -> tuple[Array, Array, Array, Array]:
        """Residuals, their Jacobian (r, 31): the norms' analytic (``jacobians``), the gyro's
        analytic in q (``_GyroFit.jacobian``) and central differences in p (through the up
        directions and static forces only, the motions integrated once), and the motions'
        rotations and rate integrals."""
        p, q = z[:9], z[9:]
        self.gyro.set_accel(p)
        r_g, J_q, R, wsum = self.gyro.jacobian(q)
        _, J_h, _ = jacobians(p, self.accel.x)
        J_p = numeric_jacobian(lambda pa: self.gyro.residual(q, pa, R=R, wsum=wsum), p, 1e-7)
        m = len(self.accel.x)
        J = np.zeros((m + len(r_g), 9 + _Q_SIZE))
        J[:m, :9] = J_h / self.sd_a[:, None]
        J[m:, :9], J[m:, 9:] = J_p, J_q
        J[m:-1] *= self.k_g
        r = np.concatenate([self.accel.norm_residuals(p) / self.sd_a, self._scale(r_g)])
        return r, J, R, wsum


def _inverse(H: Array) -> Array:
    """H^-1 of an information matrix; inf throughout when H is singular."""
    try:
        if np.linalg.cond(H) > 1e14:
            raise np.linalg.LinAlgError
        return np.asarray(np.linalg.inv(H), np.float64)  # stubs: floating
    except np.linalg.LinAlgError:
        return np.full_like(H, np.inf)


class _Residuals(Protocol):
    def residual(self, q: Array) -> Array: ...

    def jacobian(self, q: Array) -> tuple[Array, Array, Array, Array]: ...


def _levenberg_marquardt(fit: _Residuals, q: Array, free: np.ndarray, what: str,
                         rule: StoppingRule | None = None) -> tuple[Array, int, Convergence]:
    """Minimise |r(q)|^2 over q[free] with the analytic Jacobian (trial steps cost a residual
    only), under the toolkit's stopping rule (``convergence``: each accepted step measured in
    the sigmas of the Gauss-Newton information). Along a direction the data barely see (the
    heading of a MEMS log) Gauss-Newton converges only linearly, by about half a step each
    time on the Xsens recording, so the last step bounds the error left to about that step. A
    step that no damping makes downhill leaves q at the minimum to rounding (a step of 0).
    Returns q, the evaluations and the convergence record (not refused: ``refusal``)."""
    it = Iterations(what, rule)
    r, J, _, _ = fit.jacobian(q)
    cost, lam, nfev = float(r @ r), 1e-6, 1
    while it.running():
        Jf = J[:, free]
        A, g = Jf.T @ Jf, Jf.T @ r
        d = np.diag(A).copy()
        for _ in range(10):
            step = np.linalg.solve(A + lam * np.diag(d), -g)
            qn = q.copy()
            qn[free] += step
            rn = fit.residual(qn)
            nfev += 1
            cn = float(rn @ rn)
            if cn <= cost:
                break
            lam *= 4.0
        else:
            it.step(0.0)
            break
        it.step(step_sigma(step, np.sqrt(np.abs(np.diag(np.linalg.pinv(A))))))
        q, cost, lam = qn, cn, max(lam / 4.0, 1e-9)
        if it.running():
            r, J, _, _ = fit.jacobian(q)
    return q, nfev, it.record(refuse=False)


#: Samples summed into one increment of the coarse scale search.
_COARSE = 8


def _scale_search(prob: _GyroProblem, u: Array) -> float:
    """Common gyro scale (relative to the normalisation) that best carries each pose's up
    direction into the next, ignoring everything else; on increments summed over ``_COARSE``
    samples (a coarse search: the fit refines it).

    The end directions alone alias: a turn by theta read at scale k lands where a turn by
    theta / k does, so quarter turns read 21 times too far (5 turns and a quarter) land as
    well as the right ones. So first the track: the up direction carried through each motion
    must follow the accelerometer's direction all along it (no whole extra turns; linear
    accelerations blur it, a hand log's by tens of percent), a log grid over rates from 0.05
    to 30 rad/s at the log's peak; then the end directions within a factor ``2`` of the track's
    scale (the nearest alias of a quarter turn is 5 times off, of a half turn 3 times)."""
    peak = float(np.max(np.linalg.norm(prob.X, axis=1)))
    phi = prob.X * prob.DT[:, None]
    V = phi.reshape(-1, BLOCK // _COARSE, _COARSE, 3).sum(axis=2)
    # the track on whole blocks: per block its rotation vector and mean specific force
    Vb, dtb = phi.reshape(-1, BLOCK, 3).sum(axis=1), prob.DT.reshape(-1, BLOCK).sum(axis=1)
    fb = (prob.F * prob.DT[:, None]).reshape(-1, BLOCK, 3).sum(axis=1)[dtb > 0]
    u_meas = fb / np.linalg.norm(fb, axis=1)[:, None]
    motion = np.empty(len(Vb), int)  # the motion of each block
    for m, row in enumerate(prob.table):
        motion[row[row >= 0]] = m
    motion = motion[dtb > 0]
    use, track_use = prob.use, prob.use[motion]

    def track(log_k: float) -> float:
        P, _ = prefix_products(Vb * math.exp(-log_k), prob.table, 1)
        pred = np.einsum("nji,nj->ni", P[dtb > 0], u[motion])
        return float(np.sum((u_meas - pred)[track_use] ** 2))

    def ends(log_k: float) -> float:
        R = compose_blocks(rotvec_quat(V * math.exp(-log_k)), prob.table)
        miss = u[1:] - np.einsum("nji,nj->ni", R, u[:-1])
        return float(np.sum(miss[use] ** 2))

    k0 = _grid_minimum(track, np.arange(math.log(peak / 30.0), math.log(peak / 0.05), 0.2),
                       levels=1)
    return math.exp(_grid_minimum(ends, np.arange(k0 - math.log(2.0), k0 + math.log(2.0), 0.1),
                                  levels=3))


def _grid_minimum(cost: Callable[[float], float], grid: Array, levels: int) -> float:
    """Minimum of a scalar function: the best point of the grid, then ``levels - 1`` grids of
    9 points spanning the neighbours of the best point, then the vertex of the parabola
    through the best point and its neighbours."""
    step = float(grid[1] - grid[0])
    for _ in range(levels):
        c = np.array([cost(float(g)) for g in grid])
        k = int(np.argmin(c))
        if 0 < k < len(grid) - 1:
            best, lo, hi = c[k], c[k - 1], c[k + 1]
        x = float(grid[k])
        grid = x + np.linspace(-step, step, 9)
        step /= 4
    curv = lo - 2 * best + hi
    step *= 4
    return x + 0.5 * step * (lo - hi) / curv if curv > 0 else x


def check_gyro_unit(scale: float, unit: str) -> None:
    """Refuse a nominal gyro scale (SI log: the factor between the rates as read and the ones
    that carry the gravity directions) far from 1: name the likely unit mistake."""
    if 0.5 <= scale <= 2.0:
        return
    deg = 180.0 / math.pi
    guess = ("deg/s (give --gyro-unit deg/s)" if 0.6 * deg <= scale <= 1.6 * deg else
             "rad/s read as deg/s (give --gyro-unit rad/s)" if 0.6 / deg <= scale <= 1.6 / deg
             else "raw counts (give --gyro-unit counts, or --counts)" if scale > 200 else
             "another unit or a badly scaled gyro")
    raise CalibrationError(f"gyro: the rates as read in {unit} turn the gravity direction "
                           f"{scale:.3g} times too far between the poses: the log looks like "
                           f"{guess}")


def calibrate_pose(t: Array, gyro: Array, intervals: list[StaticInterval], accel: AccelFit,
                   acc: Array, counts: bool, latitude_rad: float,
                   fixed: dict[int, float] | None = None, gaps: np.ndarray | None = None,
                   unit: str = "rad/s") -> tuple[SensorResult, SensorResult, list[Motion]]:
    """The accelerometer and the gyro together (module docstring): gyro matrix M (= D (I + L)
    C_d_b), bias, the g-sensitivity G (unless fixed) and the initial heading from the motions
    between consecutive static poses and the static gyro means, the accelerometer ``accel``
    (its norm fit: the start, its fixed entries held) refined by the same motions; ``fixed``:
    {index in q: value} (``params``). Returns the accelerometer's and the gyro's results and
    the motions with what each carried. Refuses a gyro fit the motions do not determine
    (``params.check_determined``)."""
    fixed = fixed or {}
    if len(intervals) < 4:
        raise CalibrationError(f"gyro: need at least 4 static poses (3 motions), got "
                               f"{len(intervals)}")
    gaps = np.zeros(len(t), bool) if gaps is None else gaps
    ref = max(intervals, key=lambda iv: iv.n)  # the longest rest sets the noise and centre
    c_ref = gyro[ref.start:ref.stop].mean(axis=0)
    sigma = gyro[ref.start:ref.stop].std(axis=0, ddof=1)
    xa = (acc - accel.c0) / accel.s0
    f = accel.model.compensate(xa)

    def problem(s0: float) -> tuple[_GyroProblem, list[tuple[int, int]]]:
        return _gyro_problem(t, (gyro - c_ref) / s0, f, intervals, sigma / s0, latitude_rad,
                             accel.x, accel.var_x, gaps)

    u0 = up_directions(accel.p, accel.x, accel.var_x)[0]
    prob, spans = problem(1.0)
    s0 = _scale_search(prob, u0)
    if counts:
        prob, spans = problem(s0)
    else:
        check_gyro_unit(s0, unit)
        s0 = 1.0
    w_nominal = (gyro - c_ref) / s0
    motions = classify_motions(spans, t, u0, w_nominal, gaps)
    prob.turns = np.array([mo.turns for mo in motions])
    fit = _GyroFit(prob, accel.p)
    q = np.zeros(_Q_SIZE)
    for i, value in fixed.items():
        q[i] = value
    q[9:12] = prob.means[0] - q[12:21].reshape(3, 3) @ fit.static_force(None)[0]
    free = np.array([i for i in range(_HEADING) if i not in fixed])
    fit.reweight(q)
    q = fit.best_heading(q)
    # The heading enters only through the Earth rate (on a MEMS log it is all but
    # unobservable): a grid search gives it a start, then the gyro alone, then both sensors
    # together, twice, each group weighted by its variance factor: first those of the
    # separate fits (upper bounds: each sees the other's errors as its own), then those of
    # the first joint pass, reweighted at its solution.
    est = np.append(free, _HEADING)
    q, nfev, start = _levenberg_marquardt(fit, q, est, "gyro: start (Levenberg-Marquardt)",
                                          StoppingRule(1.0, 30))
    fit.reweight(q)
    q, n, alone = _levenberg_marquardt(fit, q, est, "gyro: alone (Levenberg-Marquardt)")
    nfev += n
    records = [start, alone]
    r_g = fit.residual(q)[fit.observed()]
    z = np.concatenate([accel.p, q])
    z_free = np.concatenate([accel.free, 9 + est])
    n_a = len(accel.free)
    factors = (accel.check.scale**2, noise_check(float(r_g @ r_g), len(r_g) - len(free))[0])
    for k in (1, 2):
        used = factors
        fit.set_accel(z[:9])
        fit.reweight(z[9:])
        pose = _PoseFit(fit, accel, z[:9], used)
        z, n, record = _levenberg_marquardt(
            pose, z, z_free, f"pose: accel and gyro, pass {k} (Levenberg-Marquardt)")
        nfev += n
        records.append(record)
        res, J, R, wsum = pose.jacobian(z)
        # each group's chi-square against its own noise model, on its share of the degrees
        # of freedom (its count less its leverages: both groups see the accelerometer)
        Jf = J[:, z_free]
        leverage = np.einsum("ij,jk,ik->i", Jf, _inverse(Jf.T @ Jf), Jf)
        checks = [noise_check(float(np.sum(res[rows] ** 2) * k),
                              int(round(rows.sum() - leverage[rows].sum())))
                  for rows, k in ((pose.accel_rows, used[0]), (pose.gyro_rows, used[1]))]
        factors = (checks[0][0], checks[1][0])
    check_a, check_g = checks[0][1], checks[1][1]
    # the covariance with the last checks' variance factors
    w = np.ones(len(res))
    w[pose.accel_rows] = used[0] / factors[0]
    w[pose.gyro_rows] = used[1] / factors[1]
    cov_z = _inverse((Jf * w[:, None]).T @ Jf)
    sig_z = np.sqrt(np.clip(np.diag(cov_z), 0, None)) if np.all(np.isfinite(cov_z)) else \
        np.full(len(z_free), np.inf)
    q = z[9:]
    n_obs = int(pose.gyro_rows.sum())
    check_determined("gyro", free, sig_z[n_a:-1], n_obs, "fix them with --fix (for example "
                     "gyro.misalignment=0 or gyro.g_sensitivity=0) or add motions that turn "
                     "about other axes")
    cov_p = np.zeros((9, 9))
    cov_p[np.ix_(accel.free, accel.free)] = cov_z[:n_a, :n_a]
    if not records[-1].converged:
        raise refusal(records[-1])
    accel_out = replace(accel, p=z[:9], covariance=cov_p, check=check_a)
    cov_q = cov_z[n_a:, n_a:]

    def counts_vector(x: Array) -> Array:
        qq = q.copy()
        qq[est] = x
        M, b, G, heading = _unpack(qq)
        tri = CountsTriad.from_matrix(s0 * M, c_ref + s0 * b)
        return np.concatenate([tri.vector(), (s0 * G).ravel(), [heading]])

    v = counts_vector(q[est])
    Jv = numeric_jacobian(counts_vector, q[est], 1e-7)
    cov = Jv @ cov_q @ Jv.T
    model = CountsTriad(v[0:3], v[3:6], v[6:9], rotvec_matrix(v[9:12]))
    pred, _ = _chain(prob, R, fit.u, q[_HEADING])
    miss = np.degrees(np.arccos(np.clip(np.einsum("ni,ni->n", pred, fit.u[1:]), -1.0, 1.0)))
    axes = fit.turn_axes(fit.u)
    theta = np.degrees(np.einsum("ni,ni->n", axes, wsum[fit.turn]))
    turn_res = theta - 360.0 * prob.turns[fit.turn]
    # the rate integral off the vertical: a hand turn's wobble (not fitted: a wobbling turn's
    # rate integral is not its net rotation, which the direction residual already checks)
    off_axis = np.degrees(np.linalg.norm(wsum[fit.turn] - np.radians(theta)[:, None] * axes,
                                         axis=1))
    sig = np.sqrt(np.clip(np.diag(cov), 0, None))
    carried = miss[prob.use]
    stats: dict[str, Any] = {
        "motions": len(motions), "motions_used": int(prob.use.sum()), "turns": len(fit.turn),
        "nominal_scale": s0, "direction_residual_rms_deg": float(np.sqrt(np.mean(carried**2))),
        "direction_residual_max_deg": float(np.max(carried)),
        "turn_residual_rms_deg": float(np.sqrt(np.mean(turn_res**2))) if len(turn_res) else None,
        "heading_rad": float(v[21]), "heading_sigma_rad": float(sig[21]),
        "latitude_deg": math.degrees(latitude_rad), "nfev": int(nfev),
        "g_sensitivity": not all(int(i) in fixed and fixed[int(i)] == 0 for i in _Q_G),
        "free_parameters": len(free)}
    per_motion = []
    k_turn = {int(i): float(r) for i, r in zip(fit.turn, turn_res, strict=True)}
    k_off = {int(i): float(r) for i, r in zip(fit.turn, off_axis, strict=True)}
    for mo, d in zip(motions, miss, strict=True):
        per_motion.append({"pose_from": mo.i, "t_start_s": mo.t_start_s, "t_end_s": mo.t_end_s,
                           "kind": mo.kind, "tilt_deg": mo.tilt_deg,
                           "vertical_turn_deg": mo.vertical_deg, "turns": mo.turns,
                           "direction_miss_deg": float(d) if prob.use[mo.i] else None,
                           "turn_residual_deg": k_turn.get(mo.i),
                           "turn_off_axis_deg": k_off.get(mo.i)})
    stats["per_motion"] = per_motion
    if stats["g_sensitivity"]:  # in the log's unit (counts or rad/s) per m/s^2
        stats["g_sensitivity_per_mps2"] = v[12:21].reshape(3, 3).tolist()
        stats["g_sensitivity_sigma_per_mps2"] = sig[12:21].reshape(3, 3).tolist()
    return (accel_result(accel_out),
            SensorResult(model, cov[:12, :12], miss, check_g, stats, records), motions)


__all__ = ["HEADING_PRIOR_RAD", "TURN_SIGMA_DEG", "calibrate_pose", "check_gyro_unit",
           "skew_batch"]
