"""The angle-free frame unification on the factor graph (stage 2 of the two-stage
formulation, or part of the joint graph): C_d_b and the lever arm from the rate runs, theta4
and the outer-axis tilt from the Table 2 dwells, as ``unify.angle_free`` and
``unify.solve_attitude`` solve them, with full (not diagonal) noise models.

Variables (key units, as the triads' in ``graph.factors``):

- ``u0``: a small rotation phi of C_d_b about the closed-form reference C0 (``C_d_b = exp(phi)
  C0``, unify.angle_free's convention; 1e-6 rad) and the lever arm r_b (1e-4 m).
- ``t0``: theta4 and the outer-axis tilt (1e-6 rad), from the Table 2 dwells when present.

Factors, with analytic Jacobians (checked against central differences in the tests):

- the angle-free factor of the rate runs: per run the residual of ``unify.angle_free``,
  ``a - g C_b_d u_d + w^2 (I - u u^T) r_b`` (keys a0, g0, u0), whitened by the full
  first-order 3x3 covariance of its segment means' noise; all runs in one factor (vectorised,
  unit noise model), as they share their keys.
- the attitude factor of the four Table 2 dwells (keys a0, t0): compensated specific force
  minus the chain's ``C_b_k C_n_k^T e_z`` (unify.solve_attitude's residual), whitened by the
  12x12 covariance of the noise and the turntable's errors.

Formulations:

- two-stage (default; reproduces ``norm-exact``): stage 1 solves the triads from the norm
  factors and priors (``graph.batch``); stage 2 (``two_stage_unification``) solves u0 and t0
  from the unification and attitude factors with the stage-1 triads entering as Gaussian
  priors (``Marginals``, full covariance). The sensor parameters reported are stage 1's; the
  body values and their sigmas are stage 2's (they carry the triads' uncertainty through the
  priors). Stage 2 re-uses the four Table 2 dwells that stage 1 saw through their norms, as
  ``unify.solve_attitude`` does.
- joint (``joint=True``, batch only; ``joint_unification``): one graph with every factor. The
  rate runs' accelerometer outputs then inform the accelerometer triad too, so its values and
  sigmas differ from ``norm-exact`` (smaller sigmas; not the paper's two-stage method).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np
from numpy.typing import ArrayLike

from sysid.estimators.norm.graph.factors import KEYS, UNITS
from sysid.estimators.shared import unify
from sysid.estimators.shared.convergence import refusal
from sysid.estimators.shared.graphs import custom_factor, joint_cov, optimize
from sysid.estimators.shared.lsq import numeric_jacobian
from sysid.estimators.shared.triadfit import TriadFit
from sysid.io.calibration import Convergence, FitCheck
from sysid.model.chunk import RATE, TURNTABLE_ANGLE_SIGMA_KEY, SessionMeta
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
from sysid.model.sensors import TriadModel
from sysid.stream.segments import SegmentArrays

UNIFY_KEY = gtsam.symbol("u", 0)
ATTITUDE_KEY = gtsam.symbol("t", 0)
UNIFY_UNIT = np.array([1e-6] * 3 + [1e-4] * 3)
ATTITUDE_UNIT = np.full(5, 1e-6)
_EZ = np.array([0.0, 0.0, 1.0])


# -- residuals and their analytic Jacobians (SI) -------------------------------------------

def right_jacobian(phi: Array) -> Array:
    """Right Jacobian of SO(3): ``exp(phi + d) = exp(phi) exp(J_r(phi) d)`` to first order."""
    phi = np.asarray(phi, float)
    th = float(np.linalg.norm(phi))
    K = skew(phi)
    if th < 1e-6:
        return np.eye(3) - K / 2 + K @ K / 6
    return np.eye(3) - (1 - np.cos(th)) / th**2 * K + (th - np.sin(th)) / th**3 * K @ K


def angle_free_error(pa: Array, pg: Array, q: Array, acc: Array, gyro: Array,
                     rate: ArrayLike, C0: Array, gravity: float) -> tuple[Array, list[Array]]:
    """Residuals of rate runs in ``unify.angle_free`` (unwhitened), m/s^2:
    ``a - (g u - w^2 (r - (u.r) u))`` with ``a = T_a^-1 (acc - b_a)``, ``u_d`` the unit
    compensated mean rate, ``u = C_b_d u_d``, ``C_d_b = exp(phi) C0``, ``q = [phi, r_b]``.
    One run (acc, gyro (3,), rate scalar): residual (3,), Jacobians wrt pa (3, 9), pg (3, 9)
    and q (3, 6); n runs (acc, gyro (n, 3), rate (n,)): the same with a leading n."""
    one = np.ndim(acc) == 1
    a, Da, _ = compensation(pa, np.atleast_2d(acc))
    v, Dv, _ = compensation(pg, np.atleast_2d(gyro))
    w2 = np.atleast_1d(np.asarray(rate, float)) ** 2
    nv = np.linalg.norm(v, axis=1)
    ud = v / nv[:, None]
    eye = np.eye(3)
    Dud = (eye - ud[:, :, None] * ud[:, None, :]) / nv[:, None, None] @ Dv
    M = C0.T @ exp_so3(-q[:3])  # u = M u_d
    u = ud @ M.T
    r = q[3:]
    ur = u @ r
    pred = gravity * u - w2[:, None] * (r - ur[:, None] * u)
    # d pred / d u = g I + w^2 ((u.r) I + u r^T)
    P = gravity * eye + w2[:, None, None] * (ur[:, None, None] * eye + u[:, :, None] * r)
    du_dphi = M @ skew(ud) @ right_jacobian(-q[:3])
    H_q = np.concatenate([-P @ du_dphi, w2[:, None, None] * (eye - u[:, :, None] * u[:, None, :])],
                         axis=2)
    e, H = a - pred, [Da, -P @ M @ Dud, H_q]
    return (e[0], [h[0] for h in H]) if one else (e, H)


def attitude_error(pa: Array, v: Array, acc: Array, alpha: ArrayLike, gamma: ArrayLike,
                   gravity: float) -> tuple[Array, list[Array]]:
    """Residuals of Table 2 dwells (``unify.solve_attitude``, unwhitened, in g):
    ``T_a^-1 (acc - b_a) / g - C_b_k C_n_k^T e_z`` with ``C_b_k = exp(-[theta4 x])`` and
    ``C_n_k = Rx(tilt_x0) Ry(tilt_y0) Rz(gamma) Rx(alpha)``, ``v = [theta4, tilt]``.
    One dwell (acc (3,), scalar angles): residual (3,), Jacobians wrt pa (3, 9) and v (3, 5);
    n dwells (acc (n, 3), angles (n,)): the same with a leading n."""
    one = np.ndim(acc) == 1
    f, D, _ = compensation(pa, np.atleast_2d(acc))
    th, (tx, ty) = v[:3], v[3:]
    B_T = np.swapaxes(rot_z(np.atleast_1d(gamma)) @ rot_x(np.atleast_1d(alpha)), 1, 2)
    s1 = rot_x(tx).T @ _EZ
    c = B_T @ (rot_y(ty).T @ s1)  # (n, 3)
    dRyT = np.array([[-np.sin(ty), 0.0, -np.cos(ty)], [0.0, 0.0, 0.0],
                     [np.cos(ty), 0.0, -np.sin(ty)]])
    dc = np.stack([B_T @ (rot_y(ty).T @ np.array([0.0, np.cos(tx), -np.sin(tx)])),
                   B_T @ (dRyT @ s1)], axis=2)  # (n, 3, 2)
    E = exp_so3(-th)
    H_v = -np.concatenate([E @ skew(c) @ right_jacobian(-th), E @ dc], axis=2)
    e, H = f / gravity - c @ E.T, [D / gravity, H_v]
    return (e[0], [h[0] for h in H]) if one else (e, H)


def _mean_noise(H: Array, var: Array) -> Array:
    """First-order covariances of residual blocks from independent output means, ``H V H^T``
    per block: H (n, 3, 3) = d residual / d mean, V = diag(var), var (n, 3) -> (n, 3, 3)."""
    return (H * var[:, None, :]) @ np.swapaxes(H, 1, 2)


# -- frame unification (stage 2) ------------------------------------------------------------

@dataclass
class _Observation:
    """Unification observations stacked: their unification keys, ``fn(pa, pg, *free) -> (e,
    [dE/dpa, dE/dpg, dE/dfree...])`` (SI, e of shape (m,)) and ``white`` (b, d, d), b = m / d
    blocks: the inverse Cholesky factors of the blocks of e's covariance from the output noise
    (the rate runs are independent: one 3x3 block each; the four Table 2 dwells share the
    turntable's errors: one 12x12 block). ``whitened`` applies them, so one factor with a unit
    noise model carries every rate run (a factor per run cost a Python call each)."""

    keys: tuple[int, ...]
    fn: Callable[..., tuple[Array, list[Array]]]
    white: Array

    @classmethod
    def with_covariance(cls, keys: tuple[int, ...], fn: Callable[..., tuple[Array, list[Array]]],
                        cov_blocks: Array) -> _Observation:
        """From the covariance blocks (b, d, d) of e."""
        return cls(keys, fn, np.linalg.inv(np.linalg.cholesky(cov_blocks)))

    def whitened(self, *args: Array) -> tuple[Array, list[Array]]:
        e, H = self.fn(*args)
        b, d, _ = self.white.shape
        return ((self.white @ e.reshape(b, d, 1)).reshape(-1),
                [(self.white @ h.reshape(b, d, -1)).reshape(h.shape) for h in H])


FREE_UNITS = {UNIFY_KEY: UNIFY_UNIT, ATTITUDE_KEY: ATTITUDE_UNIT}


def observation_factor(o: _Observation, triads: tuple[Array, Array] | None) -> gtsam.CustomFactor:
    """The factor of an observation: on the triad keys too (``triads=None``, joint graph) or
    conditional on fixed triads (pa, pg)."""
    noise = gtsam.noiseModel.Unit.Create(o.white.shape[0] * o.white.shape[1])
    units = [FREE_UNITS[k] for k in o.keys]
    if triads is None:
        return custom_factor(noise, [KEYS["accel"], KEYS["gyro"], *o.keys],
                             [UNITS["accel"], UNITS["gyro"], *units], o.whitened)
    pa, pg = triads

    def fn(*free: Array) -> tuple[Array, list[Array]]:
        e, H = o.whitened(pa, pg, *free)
        return e, H[2:]

    return custom_factor(noise, list(o.keys), units, fn)


class Unifier:
    """The angle-free observations of the rate runs and the attitude observations of the Table 2
    dwells, with the closed-form reference C0. pa, pg: triads (SI) at which C0 and the noise
    models are evaluated; the attitude noise adds the turntable's stated angular-position
    scatter (sidecar ``turntable_angle_sigma_rad``, as unify does). Raises CalibrationError when
    the rate runs cannot give C_d_b."""

    def __init__(self, seg: SegmentArrays, meta: SessionMeta, pa: Array, pg: Array) -> None:
        if not unify.angle_free_axes_ok(seg):
            raise CalibrationError("angle-free unification: needs rate runs about at least three "
                                   "non-coplanar axes")
        g = meta.gravity_mps2
        r = seg.select(seg.mode == RATE)
        a0 = TriadModel.from_vector(pa).compensate(r.acc)
        w0 = TriadModel.from_vector(pg).compensate(r.gyro)
        self.C0 = wahba(w0 / np.linalg.norm(w0, axis=1)[:, None],
                        a0 / np.linalg.norm(a0, axis=1)[:, None])
        self.rate_runs = len(r)
        self.convergence: list[Convergence] = []  # of the fits it ran
        acc, gyro, rate, C0 = r.acc, r.gyro, r.rate, self.C0

        def runs(a: Array, b: Array, q: Array) -> tuple[Array, list[Array]]:
            e, H = angle_free_error(a, b, q, acc, gyro, rate, C0, g)
            return e.reshape(-1), [h.reshape(-1, h.shape[-1]) for h in H]

        _, H = angle_free_error(pa, pg, np.zeros(6), acc, gyro, rate, C0, g)
        # the residual's noise from the means': d e / d acc = -T_a^-1, likewise for gyro
        cov = _mean_noise(H[0][:, :, 6:], r.acc_var) + _mean_noise(H[1][:, :, 6:], r.gyro_var)
        self.runs = [_Observation.with_covariance((UNIFY_KEY,), runs, cov)]
        masks = unify.table2_dwells(seg)
        self.turntable = unify.TurntableSigma.from_extra(meta.extra, TURNTABLE_ANGLE_SIGMA_KEY)
        self.dwells: list[_Observation] = []
        if all(m.any() for m in masks):
            self.dwells.append(self._attitude(seg, masks, pa, g))

    def _attitude(self, seg: SegmentArrays, masks: list[np.ndarray], pa: Array,
                  g: float) -> _Observation:
        """One attitude observation of the four Table 2 dwell means (residual (12,), in g),
        with the noise and the turntable's errors as they act (``unify.turntable_covariance``:
        angular position per gimbal axis, zero and perpendicularity errors common to the four;
        the angular scatter estimated from the dwells when the sidecar does not state it, as
        norm-exact does)."""
        ts = self.turntable
        if ts.angle_rad is None:
            fit = TriadFit(TriadModel.from_vector(pa), np.zeros((9, 9)), np.zeros(0), 0.0, 0)
            sigma, dof, conv = unify.estimate_angle_sigma(seg, fit, g)
            self.convergence.append(conv)
            ts = self.turntable = ts.with_angle(
                sigma, f"estimated from the static dwells' attitude residuals ({dof} dof)")
        n = np.array([m.sum() for m in masks], float)
        acc = np.array([seg.acc[m].mean(axis=0) for m in masks])
        var = np.array([seg.acc_var[m].mean(axis=0) / m.sum() for m in masks])
        alphas, betas, gammas = (np.array([float(angle[m][0]) for m in masks])
                                 for angle in (seg.alpha, seg.beta, seg.gamma))

        def dwells(a: Array, b: Array, v: Array) -> tuple[Array, list[Array]]:
            e, (Ha, Hv) = attitude_error(a, v, acc, alphas, gammas, g)
            return e.reshape(-1), [Ha.reshape(12, 9), np.zeros((12, 9)), Hv.reshape(12, 5)]

        _, (H_a, _) = attitude_error(pa, np.zeros(5), acc, alphas, gammas, g)
        noise = block_diag(*_mean_noise(H_a[:, :, 6:], var))
        f_b = compensation(pa, acc)[0]  # SI; the turntable turns the input itself
        turn = unify.turntable_covariance(f_b, alphas, betas, n, ts) / g**2
        return _Observation.with_covariance((ATTITUDE_KEY,), dwells, (noise + turn)[None])

    def add_runs(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
        """The angle-free factors on the triad keys (joint graph)."""
        for o in self.runs:
            graph.add(observation_factor(o, None))
        values.insert(UNIFY_KEY, np.zeros(6))

    def conditional(self, obs: list[_Observation], pa: Array, pg: Array,
                    P: Array) -> tuple[dict[int, Array], Array, Array]:
        """MAP of the observations' keys with the triads held at (pa, pg), as norm-exact's
        two-stage unification does. Covariance (SI, keys in order): the noise part from
        Marginals plus the triads' part ``D P D^T``, ``D = -C_n sum H_q^T W H_p`` (P: covariance
        of [pa, pg], 18x18). Returns (values, covariance, D)."""
        keys = list(dict.fromkeys(k for o in obs for k in o.keys))
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for o in obs:
            graph.add(observation_factor(o, (pa, pg)))
        for k in keys:
            values.insert(k, np.zeros(FREE_UNITS[k].size))
        result, conv = optimize(graph, values, "frame unification")
        self.convergence.append(conv)
        if not conv.converged:
            raise refusal(conv)
        unit = np.concatenate([FREE_UNITS[k] for k in keys])
        Cn = joint_cov(gtsam.Marginals(graph, result), keys, [FREE_UNITS[k] for k in keys])
        vals = {k: result.atVector(k) * FREE_UNITS[k] for k in keys}
        start = dict(zip(keys, np.cumsum([0] + [FREE_UNITS[k].size for k in keys]), strict=False))
        Lqp = np.zeros((unit.size, 18))
        for o in obs:
            e, H = o.whitened(pa, pg, *(vals[k] for k in o.keys))
            Hq = np.zeros((e.size, unit.size))
            for k, Hk in zip(o.keys, H[2:], strict=True):
                Hq[:, start[k]:start[k] + Hk.shape[1]] = Hk
            Lqp += Hq.T @ np.hstack(H[:2])
        D = -Cn @ Lqp
        return vals, Cn + D @ P @ D.T, D

    @staticmethod
    def chi2(obs: list[_Observation], pa: Array, pg: Array, vals: dict[int, Array]) -> float:
        out = 0.0
        for o in obs:
            e, _ = o.whitened(pa, pg, *(vals[k] for k in o.keys))
            out += float(e @ e)
        return out

    def result(self, q: Array, v: Array | None, cov: Array,
               diag: dict[str, Any]) -> unify.Unification:
        """The Unification of q = [phi, r_b] and v = [theta4, tilt] (None without Table 2
        dwells) with their joint covariance (SI, 6 or 11 square)."""
        C_d_b = exp_so3(q[:3]) @ self.C0
        diag = {**diag, "rate_runs": self.rate_runs, "attitude_dwells": 4 * len(self.dwells),
                "turntable": self.turntable.to_dict()}
        diag["fit"] = FitCheck(diag.pop("chi2"), 3 * self.rate_runs - 6)  # not tested here
        if v is None:
            nan3 = np.full(3, np.nan)
            diag["attitude"] = "frame unification: the session lacks the four Table 2 dwells"
            return unify.Unification("graph-angle-free", C_d_b, nan3, nan3, np.full(2, np.nan),
                                     cov[:3, :3], np.full((5, 5), np.nan),
                                     np.full((3, 3), np.nan), q[3:], diag,
                                     list(self.convergence))

        def lam(s: Array) -> Array:  # lambda4 = -log(C_d_b C_b_k) of [phi, r_b, theta4, tilt]
            return -log_so3(exp_so3(s[:3]) @ self.C0 @ exp_so3(-s[6:9]))

        s0 = np.concatenate([q, v])
        J = numeric_jacobian(lam, s0)
        return unify.Unification("graph-angle-free", C_d_b, v[:3], lam(s0), v[3:], cov[:3, :3],
                                 cov[6:, 6:], J @ cov @ J.T, q[3:], diag,
                                 list(self.convergence))


def two_stage_unification(seg: SegmentArrays, meta: SessionMeta,
                           fits: dict[str, TriadFit]) -> unify.Unification:
    """Stage 2: the unification keys conditional on the stage-1 triads, whose covariance enters
    through ``D P D^T`` (norm-exact's two-stage method)."""
    pa, pg = fits["accel"].model.to_vector(), fits["gyro"].model.to_vector()
    un = Unifier(seg, meta, pa, pg)
    P = block_diag(fits["accel"].covariance, fits["gyro"].covariance)
    vals, cov, _ = un.conditional(un.runs + un.dwells, pa, pg, P)
    diag = {"formulation": "two-stage", "chi2": un.chi2(un.runs, pa, pg, vals)}
    if un.dwells:
        diag["attitude_chi2"] = un.chi2(un.dwells, pa, pg, vals)
    return un.result(vals[UNIFY_KEY], vals.get(ATTITUDE_KEY), cov, diag)


def joint_unification(un: Unifier, result: gtsam.Values, marginals: gtsam.Marginals,
                       fits: dict[str, TriadFit]) -> unify.Unification:
    """Joint graph: u0 from the joint solution (Marginals give its covariance with the triads);
    theta4 and the tilt conditional on the joint accelerometer triad."""
    pa, pg = fits["accel"].model.to_vector(), fits["gyro"].model.to_vector()
    q = result.atVector(UNIFY_KEY) * UNIFY_UNIT
    C = joint_cov(marginals, [KEYS["accel"], KEYS["gyro"], UNIFY_KEY],
                   [UNITS["accel"], UNITS["gyro"], UNIFY_UNIT])
    diag = {"formulation": "joint", "chi2": un.chi2(un.runs, pa, pg, {UNIFY_KEY: q})}
    if not un.dwells:
        return un.result(q, None, C[18:, 18:], diag)
    vals, cov_v, D = un.conditional(un.dwells, pa, pg, C[:18, :18])
    diag["attitude_chi2"] = un.chi2(un.dwells, pa, pg, vals)
    cross = C[18:, :18] @ D.T  # cov(q, v) through the shared triads
    cov = np.block([[C[18:, 18:], cross], [cross.T, cov_v]])
    return un.result(q, vals[ATTITUDE_KEY], cov, diag)

