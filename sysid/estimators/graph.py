"""The calibration as a GTSAM factor graph, solved in batch (Levenberg-Marquardt, covariance from
``gtsam.Marginals``) and incrementally (``gtsam.ISAM2`` fed as segments complete).

Variables (vector-valued keys, each held in *key units* so that every element is of order
1..1e4 with a one-sigma of order 0.1..10: the relinearisation threshold and the convergence
tolerance can then be one scalar):

- ``a0``: the accelerometer triad, ``TriadModel.to_vector()`` order; units 1e-6 (dK, rad) and
  1e-5 m/s^2 (bias, about 1 ug).
- ``g0``: the gyro triad; units 1e-6 (dK, rad) and 1e-8 rad/s (bias, about 2e-3 deg/h).
- ``u0``: the angle-free unification: a small rotation phi of C_d_b about the closed-form
  reference C0 (``C_d_b = exp(phi) C0``, unify.angle_free's convention; 1e-6 rad) and the lever
  arm r_b (1e-4 m).
- ``t0``: theta4 and the outer-axis tilt (1e-6 rad), from the Table 2 dwells when present.

Factors, all with analytic Jacobians (checked against central differences in the tests):

- one norm factor per completed segment (eqs 3, 4): the scalar residual ``h - r0`` and its
  Jacobian, ``observation.norm_error``, sigma from ``observation.residual_variance`` at the initial
  estimate; r0 = g for dwells, ``earth.rate_norm`` for rate runs. Optionally Huber-robust
  (``ReweightScheme.Scalar``).
- one angle-free factor per rate run: the residual of ``unify.angle_free``,
  ``a - g C_b_d u_d + w^2 (I - u u^T) r_b`` (keys a0, g0, u0), with the full first-order
  3x3 covariance of the segment means' noise as its noise model.
- one attitude factor per Table 2 dwell (keys a0, t0): compensated specific force minus the
  chain's ``C_b_k C_n_k^T e_z`` (unify.solve_attitude's residual, full 3x3 noise).
- datasheet priors (``ImuPrior``) on a0 and g0 (``PriorFactorVector``).

Formulations:

- two-stage (default; reproduces ``norm-exact``): stage 1 solves the triads from the norm
  factors and priors; stage 2 solves u0 and t0 from the unification and attitude factors with
  the stage-1 triads entering as Gaussian priors (``Marginals``, full covariance). The sensor
  parameters reported are stage 1's; the body values and their sigmas are stage 2's (they carry
  the triads' uncertainty through the priors). Stage 2 re-uses the four Table 2 dwells that
  stage 1 saw through their norms, as ``unify.solve_attitude`` does.
- joint (``joint=True``, batch only): one graph with every factor. The rate runs' accelerometer
  outputs then inform the accelerometer triad too, so its values and sigmas differ from
  ``norm-exact`` (smaller sigmas; not the paper's two-stage method).

Incremental estimator: one ISAM2 holding the two triad keys. Per-update cost is bounded by a
*summary* per key: the datasheet prior and every factor folded so far, kept as one Gaussian prior
(mean and full information, refreshed when factors are folded in), plus at most ``window`` live
norm factors (default 1; with the robust loss ``2 * MIN_POSITIONS``, because a folded factor's
Huber weight is frozen and needs redundant data around it to tell an outlier). A factor is
folded (linearised at the current estimate, with its sigma and Huber weight re-evaluated there)
only when the pending Gauss-Newton step is below 0.01 sigma and the linearisation error it can
still make is negligible: half the norm's curvature (about r0 per unit of relative parameter
error, bias relative to r0) times the squared distance the estimate may still move (three
posterior sigmas of every parameter, from the iSAM2 marginal) is below ``FOLD_ERROR`` of the
factor's sigma. Until the data make the triad observable that bound is huge (the datasheet
prior is loose), so the first factors stay live until then; a triad that the data never make
observable (a degenerate plan) folds anyway beyond ``MAX_LIVE`` live factors, counted in
``diagnostics["graph"]["forced_folds"]``. Each update is one ISAM2 update plus Gauss-Newton
re-updates while the step exceeds ``tol`` key units (iSAM2 takes one step per update);
``estimate()`` converges fully. The unification (stage 2) is solved on demand in
``estimate(body=True)`` from the stored segment statistics, never per segment.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import gtsam
import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import block_diag

from sysid.estimators import unify
from sysid.estimators.base import SegmentStreamMixin
from sysid.estimators.batch import chi2_check, nan_calibration, noise_for, set_body
from sysid.estimators.lsq import numeric_jacobian
from sysid.estimators.triad import MIN_POSITIONS, TriadFit, check_information, exact_initial
from sysid.io.calibration import (
    NOISE_WEIGHTS_FINAL,
    NOISE_WEIGHTS_PROVISIONAL,
    Calibration,
    Convergence,
    Rejection,
)
from sysid.model.chunk import RATE, STATIC, TURNTABLE_ANGLE_SIGMA_KEY, SessionMeta
from sysid.model.earth import rate_norm
from sysid.model.errors import CalibrationError
from sysid.model.frames import Array, exp_so3, log_so3, rot_x, rot_y, rot_z, skew, wahba
from sysid.model.observation import (
    compensation,
    information,
    norm_error,
    residual,
    residual_variance,
)
from sysid.model.sensors import ImuPrior, TriadModel, TriadPrior
from sysid.stream.segments import NoiseEstimate, SegmentArrays, SegmentStats

SENSORS = ("accel", "gyro")
KEYS = {"accel": gtsam.symbol("a", 0), "gyro": gtsam.symbol("g", 0)}
UNIFY_KEY = gtsam.symbol("u", 0)
ATTITUDE_KEY = gtsam.symbol("t", 0)
#: key units: SI value = key value * unit (module docstring)
UNITS = {"accel": np.array([1e-6] * 6 + [1e-5] * 3), "gyro": np.array([1e-6] * 6 + [1e-8] * 3)}
UNIFY_UNIT = np.array([1e-6] * 3 + [1e-4] * 3)
ATTITUDE_UNIT = np.full(5, 1e-6)
HUBER_K = 1.345
LM_MAX_ITERATIONS = 200
#: converged: the Gauss-Newton step still pending is below this many sigmas
CONVERGED_SIGMA = 1e-3
ESTIMATE_STEPS = 20  # iSAM2 re-updates estimate() may take to converge
FOLD_ERROR = 1e-3  # bound on a folded factor's linearisation error, in its sigmas
MAX_LIVE = 64  # live factors of a triad that no data make observable are folded anyway
LABEL = {"accel": "accelerometer", "gyro": "gyro"}
NEEDS_TRIADS = "frame unification: needs both triads"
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


def angle_free_error(pa: Array, pg: Array, q: Array, acc: Array, gyro: Array, rate: float,
                     C0: Array, gravity: float) -> tuple[Array, list[Array]]:
    """Residual of one rate run in ``unify.angle_free`` (unwhitened), shape (3,), m/s^2:
    ``a - (g u - w^2 (r - (u.r) u))`` with ``a = T_a^-1 (acc - b_a)``, ``u_d`` the unit
    compensated mean rate, ``u = C_b_d u_d``, ``C_d_b = exp(phi) C0``, ``q = [phi, r_b]``.
    Jacobians wrt pa (3, 9), pg (3, 9) and q (3, 6)."""
    a, Da, _ = compensation(pa, acc)
    v, Dv, _ = compensation(pg, gyro)
    nv = float(np.linalg.norm(v))
    ud = v / nv
    Dud = (np.eye(3) - np.outer(ud, ud)) / nv @ Dv
    E = exp_so3(-q[:3])
    u = C0.T @ E @ ud
    r, w2 = q[3:], rate**2
    pred = gravity * u - w2 * (r - (u @ r) * u)
    P = gravity * np.eye(3) + w2 * ((u @ r) * np.eye(3) + np.outer(u, r))  # d pred / d u
    du_dphi = C0.T @ E @ skew(ud) @ right_jacobian(-q[:3])
    H_q = np.hstack([-P @ du_dphi, w2 * (np.eye(3) - np.outer(u, u))])
    return a - pred, [Da, -P @ C0.T @ E @ Dud, H_q]


def attitude_error(pa: Array, v: Array, acc: Array, alpha: float, gamma: float,
                   gravity: float) -> tuple[Array, list[Array]]:
    """Residual of one Table 2 dwell (``unify.solve_attitude``, unwhitened, in g), shape (3,):
    ``T_a^-1 (acc - b_a) / g - C_b_k C_n_k^T e_z`` with ``C_b_k = exp(-[theta4 x])`` and
    ``C_n_k = Rx(tilt_x0) Ry(tilt_y0) Rz(gamma) Rx(alpha)``, ``v = [theta4, tilt]``.
    Jacobians wrt pa (3, 9) and v (3, 5)."""
    f, D, _ = compensation(pa, acc)
    th, (tx, ty) = v[:3], v[3:]
    B = rot_z(gamma) @ rot_x(alpha)
    s1 = rot_x(tx).T @ _EZ
    c = B.T @ rot_y(ty).T @ s1
    dRyT = np.array([[-np.sin(ty), 0.0, -np.cos(ty)], [0.0, 0.0, 0.0],
                     [np.cos(ty), 0.0, -np.sin(ty)]])
    dc = np.column_stack([B.T @ rot_y(ty).T @ np.array([0.0, np.cos(tx), -np.sin(tx)]),
                          B.T @ dRyT @ s1])
    E = exp_so3(-th)
    H_v = -np.hstack([E @ skew(c) @ right_jacobian(-th), E @ dc])
    return f / gravity - E @ c, [D / gravity, H_v]


def _output_covariance(pairs: list[tuple[Array, Array]]) -> Array:
    """First-order covariance of a residual from independent output means: ``sum H V H^T`` over
    (H = d residual / d mean, per-axis variances V); pairs is not empty."""
    rows = pairs[0][0].shape[0]
    return sum((H @ np.diag(var) @ H.T for H, var in pairs), np.zeros((rows, rows)))


# -- factors -------------------------------------------------------------------------------

def custom_factor(noise: gtsam.noiseModel.Base, keys: list[int], units: list[Array],
                  fn) -> gtsam.CustomFactor:
    """A CustomFactor on vector keys held in key units: ``fn(*si_values) -> (e, [dE/dSI])``.
    The Jacobians are scaled to key units and their shapes checked (gtsam silently accepts a
    too-narrow H and segfaults on a 1-D one)."""

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> Array:
        e, Hs = fn(*(values.atVector(k) * u for k, u in zip(keys, units, strict=True)))
        e = np.asarray(e, float).reshape(-1)
        if H is not None:
            for i, (Hi, u) in enumerate(zip(Hs, units, strict=True)):
                Hi = np.asarray(Hi, float)
                if Hi.shape != (e.size, u.size):
                    raise ValueError(f"factor Jacobian {i} has shape {Hi.shape}, expected "
                                     f"{(e.size, u.size)}")
                H[i] = Hi * u[None, :]
        return e

    return gtsam.CustomFactor(noise, keys, error)


def _norm_noise(sigma: float, huber_k: float | None) -> gtsam.noiseModel.Base:
    base = gtsam.noiseModel.Isotropic.Sigma(1, sigma)
    if huber_k is None:
        return base
    huber = gtsam.noiseModel.mEstimator.Huber.Create(
        huber_k, gtsam.noiseModel.mEstimator.Base.ReweightScheme.Scalar)
    return gtsam.noiseModel.Robust.Create(huber, base)


def norm_factor(sensor: str, x: Array, r0: float, sigma: float,
                huber_k: float | None = None) -> gtsam.CustomFactor:
    """The norm factor of one segment mean on the triad key of ``sensor``."""
    x = np.asarray(x, float)
    return custom_factor(_norm_noise(sigma, huber_k), [KEYS[sensor]], [UNITS[sensor]],
                         lambda p: norm_error(p, x, r0))


def prior_factor(key: int, mean: Array, info: Array) -> gtsam.PriorFactorVector:
    """Gaussian prior in key units with a full information matrix (``smart=False`` keeps the
    correlations)."""
    return gtsam.PriorFactorVector(key, np.asarray(mean, float),
                                   gtsam.noiseModel.Gaussian.Information(np.asarray(info, float),
                                                                         False))


def datasheet_prior(prior: TriadPrior, sensor: str) -> tuple[Array, Array]:
    """Mean and information of a datasheet prior in the key units of ``sensor``."""
    unit = UNITS[sensor]
    return prior.mean.to_vector() / unit, np.diag((unit / prior.sigma_vector) ** 2)


def huber_weight(r: ArrayLike, k: float | None) -> Array:
    """IRLS weight of whitened residuals under Huber's loss (1 inside +-k)."""
    r = np.abs(np.asarray(r, float))
    return np.ones_like(r) if k is None else np.minimum(1.0, k / np.maximum(r, 1e-300))


def pending_step_sigma(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> float:
    """Length of the Gauss-Newton step still pending at ``values``, in sigmas: ``sqrt(d^T H d)``
    of the linearised graph's solution d (twice its error decrease)."""
    lin = graph.linearize(values)
    d = lin.optimize()
    zero = gtsam.VectorValues(d)
    zero.setZero()
    return float(np.sqrt(max(2.0 * (lin.error(zero) - lin.error(d)), 0.0)))


def _optimize(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
              what: str = "graph") -> tuple[gtsam.Values, Convergence]:
    """Levenberg-Marquardt until the pending Gauss-Newton step is below ``CONVERGED_SIGMA``
    (LM's own error tolerances can stop it earlier: it is restarted from where it stopped), at
    most ``LM_MAX_ITERATIONS`` iterations. The returned record says whether it converged."""
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-10)  # the error is chi2/2 ~ n: steps below 1e-4 sigma
    params.setAbsoluteErrorTol(1e-10)
    iterations, result, step = 0, values, math.inf
    while iterations < LM_MAX_ITERATIONS:
        params.setMaxIterations(LM_MAX_ITERATIONS - iterations)
        opt = gtsam.LevenbergMarquardtOptimizer(graph, result, params)
        result = opt.optimize()
        iterations += max(int(opt.iterations()), 1)
        step = pending_step_sigma(graph, result)
        if step <= CONVERGED_SIGMA:
            break
    return result, Convergence(f"{what}: Levenberg-Marquardt", step <= CONVERGED_SIGMA,
                               iterations, step, CONVERGED_SIGMA)


def _scaled_cov(cov_z: Array, unit: Array) -> Array:
    return cov_z * np.outer(unit, unit)


def _joint_cov(marginals: gtsam.Marginals, keys: list[int], units: list[Array]) -> Array:
    """Joint marginal covariance (SI) of keys in the given order (``fullMatrix`` orders the
    blocks by key value, so the blocks are read one by one)."""
    jm = marginals.jointMarginalCovariance(gtsam.KeyVector(keys))
    return np.block([[_scaled_cov_pair(jm.at(a, b), ua, ub) for b, ub in zip(keys, units,
                                                                              strict=True)]
                     for a, ua in zip(keys, units, strict=True)])


def _scaled_cov_pair(block: Array, ua: Array, ub: Array) -> Array:
    return block * np.outer(ua, ub)


# -- observations --------------------------------------------------------------------------

def norm_observations(seg: SegmentArrays, sensor: str,
                      meta: SessionMeta) -> tuple[Array, Array, Array, Array]:
    """Norm observations of one triad: means x (n, 3), norms r0 (n,), variances (n, 3) and the
    segment ids (n,). Dwells for the accelerometers, rate runs for the gyros."""
    if sensor == "accel":
        m = seg.mode == STATIC
        return seg.acc[m], np.full(int(m.sum()), meta.gravity_mps2), seg.acc_var[m], seg.segment[m]
    m = seg.mode == RATE
    return (seg.gyro[m], rate_norm(seg.rate[m], meta.latitude_rad), seg.gyro_var[m],
            seg.segment[m])


def _observability(sensor: str, x: Array, r0: Array, var: Array, p: Array) -> str | None:
    """Why the data cannot give the triad (None when they can)."""
    if sensor == "gyro" and len(x) == 0:
        return ("gyro: the session has no rate runs (the gyro norm observation needs the outer "
                "axis turning)")
    if len(x) < MIN_POSITIONS:
        what = "static segments" if sensor == "accel" else "rate runs"
        return f"{LABEL[sensor]}: need at least {MIN_POSITIONS} {what}, got {len(x)}"
    info = information(p, x, var)
    try:
        check_information(info / np.max(np.diag(info)), LABEL[sensor])
    except CalibrationError as exc:
        return str(exc)
    return None


def _initial(x: Array, r0: Array, prior: TriadPrior) -> Array:
    try:
        return exact_initial(x, r0).to_vector()
    except (CalibrationError, ValueError):  # not an ellipsoid: start from the datasheet
        return prior.mean.to_vector()


def _downweighted(rows: list[tuple[int, str, float, float]],
                  huber_k: float) -> list[dict[str, Any]]:
    """(segment, sensor, whitened residual, weight) -> ``Rejection`` records of the factors the
    Huber loss down-weighted, weakest first (``diagnostics["rejections"]``)."""
    out = [Rejection(int(s), sensor, "downweighted", "residual_sigma", float(r), huber_k,
                     float(w)) for s, sensor, r, w in rows if w < 1.0]
    return [asdict(r) for r in sorted(out, key=lambda r: r.weight or 0.0)]


# -- frame unification (stage 2) ------------------------------------------------------------

@dataclass
class _Observation:
    """One unification observation: its unification keys, ``fn(pa, pg, *free) -> (e, [dE/dpa,
    dE/dpg, dE/dfree...])`` (SI) and the covariance of e from the output noise."""

    keys: tuple[int, ...]
    fn: Callable[..., tuple[Array, list[Array]]]
    cov: Array


FREE_UNITS = {UNIFY_KEY: UNIFY_UNIT, ATTITUDE_KEY: ATTITUDE_UNIT}


def _observation_factor(o: _Observation, triads: tuple[Array, Array] | None) -> gtsam.CustomFactor:
    """The factor of an observation: on the triad keys too (``triads=None``, joint graph) or
    conditional on fixed triads (pa, pg)."""
    noise = gtsam.noiseModel.Gaussian.Covariance(o.cov, False)
    units = [FREE_UNITS[k] for k in o.keys]
    if triads is None:
        return custom_factor(noise, [KEYS["accel"], KEYS["gyro"], *o.keys],
                             [UNITS["accel"], UNITS["gyro"], *units], o.fn)
    pa, pg = triads

    def fn(*free: Array) -> tuple[Array, list[Array]]:
        e, H = o.fn(pa, pg, *free)
        return e, H[2:]

    return custom_factor(noise, list(o.keys), units, fn)


class _Unifier:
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
        self.runs: list[_Observation] = []
        for i in range(len(r)):
            args = (r.acc[i], r.gyro[i], float(r.rate[i]), self.C0, g)

            def run(a: Array, b: Array, q: Array, args=args) -> tuple[Array, list[Array]]:
                return angle_free_error(a, b, q, *args)

            _, H = run(pa, pg, np.zeros(6))
            cov = _output_covariance([(-H[0][:, 6:], r.acc_var[i]), (-H[1][:, 6:], r.gyro_var[i])])
            self.runs.append(_Observation((UNIFY_KEY,), run, cov))
        masks = unify.table2_dwells(seg)
        self.turntable = unify.TurntableSigma.from_extra(meta.extra, TURNTABLE_ANGLE_SIGMA_KEY)
        self.dwells: list[_Observation] = []
        if all(m.any() for m in masks):
            self.dwells.append(self._attitude(seg, masks, pa, g))

    def _attitude(self, seg: SegmentArrays, masks: list[Array], pa: Array,
                  g: float) -> _Observation:
        """One attitude observation of the four Table 2 dwell means (residual (12,), in g),
        with the noise and the turntable's errors as they act (``unify.turntable_covariance``:
        angular position per gimbal axis, zero and perpendicularity errors common to the four;
        the angular scatter estimated from the dwells when the sidecar does not state it, as
        norm-exact does)."""
        ts = self.turntable
        if ts.angle_rad is None:
            fit = TriadFit(TriadModel.from_vector(pa), np.zeros((9, 9)), np.zeros(0), 0.0, 0)
            sigma, dof = unify.estimate_angle_sigma(seg, fit, g)
            ts = self.turntable = ts.with_angle(
                sigma, f"estimated from the static dwells' attitude residuals ({dof} dof)")
        n = np.array([m.sum() for m in masks], float)
        acc = np.array([seg.acc[m].mean(axis=0) for m in masks])
        var = np.array([seg.acc_var[m].mean(axis=0) / m.sum() for m in masks])
        angles = [(float(seg.alpha[m][0]), float(seg.beta[m][0]), float(seg.gamma[m][0]))
                  for m in masks]

        def dwells(a: Array, b: Array, v: Array) -> tuple[Array, list[Array]]:
            es, has, hvs = [], [], []
            for x, (alpha, _, gamma) in zip(acc, angles, strict=True):
                e, (Ha, Hv) = attitude_error(a, v, x, alpha, gamma, g)
                es.append(e)
                has.append(Ha)
                hvs.append(Hv)
            return np.concatenate(es), [np.vstack(has), np.zeros((12, 9)), np.vstack(hvs)]

        _, H = dwells(pa, np.zeros(9), np.zeros(5))
        noise = block_diag(*[_output_covariance([(-H[0][3 * i:3 * i + 3, 6:], var[i])])
                             for i in range(4)])
        f_b = compensation(pa, acc)[0]  # SI; the turntable turns the input itself
        turn = unify.turntable_covariance(f_b, np.array([a for a, _, _ in angles]),
                                          np.array([b for _, b, _ in angles]), n, ts) / g**2
        return _Observation((ATTITUDE_KEY,), dwells, noise + turn)

    def add_runs(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
        """The angle-free factors on the triad keys (joint graph)."""
        for o in self.runs:
            graph.add(_observation_factor(o, None))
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
            graph.add(_observation_factor(o, (pa, pg)))
        for k in keys:
            values.insert(k, np.zeros(FREE_UNITS[k].size))
        result, conv = _optimize(graph, values, "frame unification")
        if not conv.converged:
            raise CalibrationError(conv.message())
        unit = np.concatenate([FREE_UNITS[k] for k in keys])
        Cn = _joint_cov(gtsam.Marginals(graph, result), keys, [FREE_UNITS[k] for k in keys])
        vals = {k: result.atVector(k) * FREE_UNITS[k] for k in keys}
        start = dict(zip(keys, np.cumsum([0] + [FREE_UNITS[k].size for k in keys]), strict=False))
        Lqp = np.zeros((unit.size, 18))
        for o in obs:
            e, H = o.fn(pa, pg, *(vals[k] for k in o.keys))
            Hq = np.zeros((e.size, unit.size))
            for k, Hk in zip(o.keys, H[2:], strict=True):
                Hq[:, start[k]:start[k] + Hk.shape[1]] = Hk
            Lqp += Hq.T @ np.linalg.solve(o.cov, np.hstack(H[:2]))
        D = -Cn @ Lqp
        return vals, Cn + D @ P @ D.T, D

    @staticmethod
    def chi2(obs: list[_Observation], pa: Array, pg: Array, vals: dict[int, Array]) -> float:
        out = 0.0
        for o in obs:
            e, _ = o.fn(pa, pg, *(vals[k] for k in o.keys))
            out += float(e @ np.linalg.solve(o.cov, e))
        return out

    def result(self, q: Array, v: Array | None, cov: Array,
               diag: dict[str, Any]) -> unify.Unification:
        """The Unification of q = [phi, r_b] and v = [theta4, tilt] (None without Table 2
        dwells) with their joint covariance (SI, 6 or 11 square)."""
        C_d_b = exp_so3(q[:3]) @ self.C0
        diag = {**diag, "rate_runs": len(self.runs), "dof": 3 * len(self.runs) - 6,
                "attitude_dwells": 4 * len(self.dwells), "turntable": self.turntable.to_dict()}
        if v is None:
            nan3 = np.full(3, np.nan)
            diag["attitude"] = "frame unification: the session lacks the four Table 2 dwells"
            return unify.Unification("graph-angle-free", C_d_b, nan3, nan3, np.full(2, np.nan),
                                     cov[:3, :3], np.full((5, 5), np.nan),
                                     np.full((3, 3), np.nan), q[3:], diag)

        def lam(s: Array) -> Array:  # lambda4 = -log(C_d_b C_b_k) of [phi, r_b, theta4, tilt]
            return -log_so3(exp_so3(s[:3]) @ self.C0 @ exp_so3(-s[6:9]))

        s0 = np.concatenate([q, v])
        J = numeric_jacobian(lam, s0)
        return unify.Unification("graph-angle-free", C_d_b, v[:3], lam(s0), v[3:], cov[:3, :3],
                                 cov[6:, 6:], J @ cov @ J.T, q[3:], diag)


def _two_stage_unification(seg: SegmentArrays, meta: SessionMeta,
                           fits: dict[str, TriadFit]) -> unify.Unification:
    """Stage 2: the unification keys conditional on the stage-1 triads, whose covariance enters
    through ``D P D^T`` (norm-exact's two-stage method)."""
    pa, pg = fits["accel"].model.to_vector(), fits["gyro"].model.to_vector()
    un = _Unifier(seg, meta, pa, pg)
    P = block_diag(fits["accel"].covariance, fits["gyro"].covariance)
    vals, cov, _ = un.conditional(un.runs + un.dwells, pa, pg, P)
    diag = {"formulation": "two-stage", "chi2": un.chi2(un.runs, pa, pg, vals)}
    if un.dwells:
        diag["attitude_chi2"] = un.chi2(un.dwells, pa, pg, vals)
    return un.result(vals[UNIFY_KEY], vals.get(ATTITUDE_KEY), cov, diag)


def _joint_unification(un: _Unifier, result: gtsam.Values, marginals: gtsam.Marginals,
                       fits: dict[str, TriadFit]) -> unify.Unification:
    """Joint graph: u0 from the joint solution (Marginals give its covariance with the triads);
    theta4 and the tilt conditional on the joint accelerometer triad."""
    pa, pg = fits["accel"].model.to_vector(), fits["gyro"].model.to_vector()
    q = result.atVector(UNIFY_KEY) * UNIFY_UNIT
    C = _joint_cov(marginals, [KEYS["accel"], KEYS["gyro"], UNIFY_KEY],
                   [UNITS["accel"], UNITS["gyro"], UNIFY_UNIT])
    diag = {"formulation": "joint", "chi2": un.chi2(un.runs, pa, pg, {UNIFY_KEY: q})}
    if not un.dwells:
        return un.result(q, None, C[18:, 18:], diag)
    vals, cov_v, D = un.conditional(un.dwells, pa, pg, C[:18, :18])
    diag["attitude_chi2"] = un.chi2(un.dwells, pa, pg, vals)
    cross = C[18:, :18] @ D.T  # cov(q, v) through the shared triads
    cov = np.block([[C[18:, 18:], cross], [cross.T, cov_v]])
    return un.result(q, vals[ATTITUDE_KEY], cov, diag)


# -- calibration assembly ------------------------------------------------------------------

def _calibration(method: str, meta: SessionMeta, fits: dict[str, TriadFit],
                 why: dict[str, str], diag: dict[str, Any]) -> Calibration:
    cal = nan_calibration(method, meta, diag, why)
    for sensor, fit in fits.items():
        setattr(cal, sensor, fit.model)
        cal.set_triad_sigma(sensor, fit.covariance)
        diag[f"{sensor}_fit"] = chi2_check(fit)
    return cal


def _finish(cal: Calibration, why: dict[str, str], partial: bool) -> Calibration:
    if why and not partial:
        raise CalibrationError("; ".join(f"{k}: {v}" for k, v in why.items()))
    if not why:
        cal.diagnostics.pop("unobservable", None)
    return cal


def _noise_or_reason(segments: list[SegmentStats], meta: SessionMeta,
                     source: str) -> tuple[NoiseEstimate | None, str]:
    """The noise estimate, or None and why not (the reason is "" when there is one)."""
    try:
        return noise_for(segments, meta, source), ""
    except CalibrationError as exc:
        return None, str(exc)


def calibrate_graph(segments: list[SegmentStats], meta: SessionMeta, noise: str = "auto",
                    huber_k: float | None = None, joint: bool = False,
                    prior: ImuPrior | None = None, body: bool = True, partial: bool = True,
                    method: str = "graph") -> Calibration:
    """Batch factor-graph calibration of the segments (LM, covariance from Marginals).

    huber_k: Huber threshold (whitened units) on the norm factors, None for plain least
    squares; joint: one graph for triads and unification (module docstring). Unobservable parts
    are NaN with the reason in ``diagnostics['unobservable']`` (``partial=False`` raises
    CalibrationError instead)."""
    prior = prior or ImuPrior()
    nm, reason = _noise_or_reason(segments, meta, noise)
    diag: dict[str, Any] = {"graph": {"formulation": "joint" if joint else "two-stage",
                                      "huber_k": huber_k}}
    why: dict[str, str] = {}
    if nm is None:
        why["noise"] = reason
        return _finish(_calibration(method, meta, {}, why, diag), why, partial)
    seg = SegmentArrays.from_stats(segments, meta, nm)
    diag["segments"] = {"static": int(np.sum(seg.mode == STATIC)),
                        "rate": int(np.sum(seg.mode == RATE))}
    diag["noise"] = {"source": nm.source, "weights": NOISE_WEIGHTS_FINAL}
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    obs: dict[str, tuple] = {}
    for sensor in SENSORS:
        tp = getattr(prior, sensor)
        x, r0, var, ids = norm_observations(seg, sensor, meta)
        p0 = _initial(x, r0, tp) if len(x) >= MIN_POSITIONS else tp.mean.to_vector()
        bad = _observability(sensor, x, r0, var, p0)
        if bad:
            why[sensor] = bad
            continue
        sig = np.sqrt(residual_variance(p0, x, var))
        graph.add(prior_factor(KEYS[sensor], *datasheet_prior(tp, sensor)))
        for i in range(len(x)):
            graph.add(norm_factor(sensor, x[i], float(r0[i]), float(sig[i]), huber_k))
        values.insert(KEYS[sensor], p0 / UNITS[sensor])
        obs[sensor] = (x, r0, sig, ids)
    un = None
    if body and joint and len(obs) == 2:
        try:
            un = _Unifier(seg, meta, values.atVector(KEYS["accel"]) * UNITS["accel"],
                          values.atVector(KEYS["gyro"]) * UNITS["gyro"])
            un.add_runs(graph, values)
        except CalibrationError as exc:
            why["body"] = str(exc)
    if not obs:
        if body:
            why["body"] = NEEDS_TRIADS
        return _finish(_calibration(method, meta, {}, why, diag), why, partial)
    result, conv = _optimize(graph, values)
    iters = conv.iterations
    marginals = gtsam.Marginals(graph, result)
    diag["graph"].update({"factors": int(graph.size()), "lm_iterations": iters})
    diag["convergence"] = [asdict(conv)]
    if not conv.converged:
        why["convergence"] = conv.message()
    fits, rows = {}, []
    for sensor, (x, r0, sig, ids) in obs.items():
        unit = UNITS[sensor]
        p = result.atVector(KEYS[sensor]) * unit
        res = residual(p, x, r0) / sig
        fits[sensor] = TriadFit(TriadModel.from_vector(p),
                                _scaled_cov(marginals.marginalCovariance(KEYS[sensor]), unit),
                                res, float(res @ res), len(x) - MIN_POSITIONS, iters)
        rows += [(s, sensor, r, w) for s, r, w in zip(ids, res, huber_weight(res, huber_k),
                                                        strict=True)]
    if huber_k is not None:
        diag["rejections"] = _downweighted(rows, huber_k)
    cal = _calibration(method, meta, fits, why, diag)
    if body and len(fits) == 2:
        try:
            u = _joint_unification(un, result, marginals, fits) if un is not None else \
                _two_stage_unification(seg, meta, fits)
            set_body(cal, u, fits["gyro"])
        except CalibrationError as exc:
            why["body"] = str(exc)
    elif body:
        why.setdefault("body", NEEDS_TRIADS)
    return _finish(cal, why, partial)


# -- streaming estimators ------------------------------------------------------------------

@dataclass(frozen=True)
class GraphOptions:
    """Options of the factor-graph estimators, validated; in their checkpoints and, with
    ``to_dict``, in ``diagnostics["graph"]["options"]``. huber_k: Huber threshold of the norm
    factors (None: least squares); joint: one graph for triads and unification (batch only);
    window, tol, max_steps: the incremental graph's live factors, iSAM2 tolerance (key units)
    and Gauss-Newton re-updates per segment (window None: 1, or 2 x 9 with the robust loss)."""

    noise: str = "auto"
    huber_k: float | None = None
    joint: bool = False
    prior: ImuPrior = field(default_factory=ImuPrior)
    window: int | None = None
    tol: float = 1e-4
    max_steps: int = 5
    block_samples: int = 100

    def __post_init__(self) -> None:
        if self.huber_k is not None and not self.huber_k > 0:
            raise ValueError(f"huber_k must be positive, got {self.huber_k}")
        window = self.window
        if window is None:
            window = 1 if self.huber_k is None else 2 * MIN_POSITIONS
            object.__setattr__(self, "window", window)
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable (``dataclasses.asdict``, the prior by its own serialiser)."""
        return {**asdict(self), "prior": self.prior.to_dict()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GraphOptions:
        return cls(**{**d, "prior": ImuPrior.from_dict(d["prior"])})

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> GraphOptions:
        """From a checkpoint, also one written before the options were typed (flat keys)."""
        if "options" in state:
            return cls.from_dict(state["options"])
        keys = ("noise", "huber_k", "joint", "window", "tol", "max_steps")
        return cls(**{k: state[k] for k in keys if k in state},
                   prior=ImuPrior.from_dict(state["prior"]),
                   block_samples=state["accumulator"]["block_samples"])


def _huber(robust: bool, huber_k: float | None) -> float | None:
    return float(huber_k) if huber_k is not None else HUBER_K if robust else None


class GraphEstimator(SegmentStreamMixin):
    """The batch factor graph in the streaming protocol: ``estimate()`` solves the graph of the
    segments completed so far (``calibrate_graph``)."""

    name = "graph"

    def __init__(self, meta: SessionMeta, noise: str = "auto", robust: bool = False,
                 huber_k: float | None = None, joint: bool = False,
                 prior: ImuPrior | None = None, block_samples: int = 100) -> None:
        self.options = GraphOptions(noise, _huber(robust, huber_k), bool(joint),
                                    prior or ImuPrior(), block_samples=block_samples)
        self.noise, self.huber_k, self.joint = noise, self.options.huber_k, self.options.joint
        self.prior = self.options.prior
        self._init_stream(meta, block_samples)

    def _on_segment(self, seg: SegmentStats) -> None:
        pass  # the graph is built from the stored statistics on demand

    def estimate(self, body: bool = True, partial: bool = True) -> Calibration:
        cal = calibrate_graph(self._segments, self.meta, self.noise, self.huber_k, self.joint,
                              self.prior, body, partial, self.name)
        cal.diagnostics["graph"]["options"] = self.options.to_dict()
        return cal

    def get_state(self) -> dict[str, Any]:
        from sysid.io.session import meta_to_dict

        return {"estimator": "graph", "method": self.name, "options": self.options.to_dict(),
                "meta": meta_to_dict(self.meta), **self._stream_state()}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> GraphEstimator:
        from sysid.io.session import meta_from_dict

        o = GraphOptions.from_state(state)
        est = cls(meta_from_dict(state["meta"], "<state>"), o.noise, huber_k=o.huber_k,
                  joint=o.joint, prior=o.prior, block_samples=o.block_samples)
        est._restore_stream(state)
        return est


def _summary_factor(key: int, hessian: gtsam.HessianFactor, point: Array
                    ) -> gtsam.LinearContainerFactor:
    values = gtsam.Values()
    values.insert(key, np.asarray(point, float))
    return gtsam.LinearContainerFactor(hessian, values)


@dataclass
class _Track:
    """Bookkeeping of one triad key in the iSAM2 graph (key units).

    hessian, point: the summary of the past, GTSAM's linearisation of the datasheet prior and
    every folded norm factor (``NonlinearFactorGraph.linearize`` combined into one
    ``gtsam.HessianFactor``) and the point it was linearised at; in the graph it is a
    ``gtsam.LinearContainerFactor``. live: [factor index, segment position, sigma] of the norm
    factors still in the graph; folded: rows (segment, whitened residual, weight) of the folded
    factors that were down-weighted."""

    hessian: gtsam.HessianFactor
    point: Array
    prior_index: int | None = None
    live: list[list] = field(default_factory=list)
    n_data: int = 0
    forced: int = 0
    folded: list[list] = field(default_factory=list)

    @classmethod
    def datasheet(cls, prior: TriadPrior, sensor: str) -> _Track:
        """The track before any data: the summary is the datasheet prior, linearised at its
        mean."""
        mean, info = datasheet_prior(prior, sensor)
        return cls(_linearised([prior_factor(KEYS[sensor], mean, info)], KEYS[sensor], mean),
                   mean)

    @property
    def summary(self) -> gtsam.LinearContainerFactor:
        return _summary_factor(self.prior_key, self.hessian, self.point)

    @property
    def prior_key(self) -> int:
        return int(self.hessian.keys()[0])

    def to_dict(self) -> dict[str, Any]:
        h = self.hessian
        return {"summary": {"point": self.point.tolist(), "information": h.information().tolist(),
                            "linear": h.linearTerm().reshape(-1).tolist(),
                            "constant": float(h.constantTerm())},
                "live": [[int(p), float(s)] for _, p, s in self.live], "n_data": self.n_data,
                "forced": self.forced, "folded": self.folded}

    @classmethod
    def from_dict(cls, key: int, d: dict[str, Any]) -> _Track:
        sm = d["summary"]
        h = gtsam.HessianFactor(key, np.asarray(sm["information"], float),
                                np.asarray(sm["linear"], float)[:, None], float(sm["constant"]))
        return cls(h, np.asarray(sm["point"], float), n_data=int(d["n_data"]),
                   forced=int(d["forced"]), folded=d["folded"])


def _linearised(factors: list[gtsam.NonlinearFactor], key: int, z: Array) -> gtsam.HessianFactor:
    """GTSAM's linearisation of ``factors`` at z (key units), combined into one HessianFactor
    (its constant term keeps their chi2 at the linearisation point)."""
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for f in factors:
        graph.add(f)
    values.insert(key, np.asarray(z, float))
    return gtsam.HessianFactor(graph.linearize(values))


class IncrementalGraphEstimator(SegmentStreamMixin):
    """The factor graph solved by iSAM2 as segments complete (module docstring: bounded cost
    by GTSAM's linearised summary of the past per triad, a ``LinearContainerFactor``, plus
    ``window`` live factors; relinearisation threshold and convergence tolerance ``tol`` in key
    units, relinearise every update)."""

    name = "graph-incremental"

    def __init__(self, meta: SessionMeta, noise: str = "auto", robust: bool = False,
                 huber_k: float | None = None, prior: ImuPrior | None = None,
                 window: int | None = None, tol: float = 1e-4, max_steps: int = 5,
                 block_samples: int = 100) -> None:
        self.options = o = GraphOptions(noise, _huber(robust, huber_k), False,
                                        prior or ImuPrior(), window, tol, max_steps,
                                        block_samples)
        self.noise, self.huber_k, self.prior = o.noise, o.huber_k, o.prior
        self.window, self.tol, self.max_steps = int(o.window or 1), o.tol, o.max_steps
        self._init_stream(meta, block_samples)
        self._pending: list[int] = []
        self._pool: dict[int, SegmentStats] = {}
        self._reset()

    def _reset(self) -> None:
        self._tracks = {s: _Track.datasheet(getattr(self.prior, s), s) for s in SENSORS}
        self._final_weights = False
        self._new_isam()

    # -- iSAM2 plumbing -------------------------------------------------------------------
    def _new_isam(self) -> None:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.tol)
        params.relinearizeSkip = 1
        params.findUnusedFactorSlots = True  # removed factors free their slots: bounded graph
        params.setFactorization("QR")  # the datasheet prior is 1e-8 of the data's information
        self._isam = gtsam.ISAM2(params)

    def _in_graph(self, sensor: str) -> bool:
        return self._tracks[sensor].prior_index is not None

    def _current(self, sensor: str) -> Array:
        """Current estimate of the triad, key units."""
        if not self._in_graph(sensor):
            return self._tracks[sensor].point.copy()
        return self._isam.calculateEstimate().atVector(KEYS[sensor])

    def _converge(self, sensors: tuple[str, ...], max_steps: int) -> None:
        """Gauss-Newton re-updates (at most max_steps) until the pending step is below ``tol``
        key units."""
        keys = [KEYS[s] for s in sensors if self._in_graph(s)]
        for _ in range(max_steps):
            delta = self._isam.getDelta()
            if all(np.max(np.abs(delta.at(k))) < self.tol for k in keys):
                return
            self._isam.update()

    def _noise(self) -> NoiseEstimate | None:
        return _noise_or_reason(list(self._pool.values()), self.meta, self.noise)[0]

    def _pool_add(self, seg: SegmentStats) -> None:
        """Pooled block statistics (additive), so the data noise estimate costs O(1)."""
        if seg.block_dof <= 0:
            return
        mode = RATE if seg.mode == RATE else STATIC
        p = self._pool.setdefault(mode, SegmentStats(-1, mode, block_samples=seg.block_samples))
        p.block_dof += seg.block_dof
        p.acc_rss = p.acc_rss + seg.acc_rss
        p.gyro_rss = p.gyro_rss + seg.gyro_rss
        p.quant_rss += seg.quant_rss
        p.jitter_sums = p.jitter_sums + seg.jitter_sums
        p.acc_endpoint_r2 = p.acc_endpoint_r2 + seg.acc_endpoint_r2
        p.gyro_endpoint_r2 = p.gyro_endpoint_r2 + seg.gyro_endpoint_r2

    def _observation(self, pos: int, nm: NoiseEstimate) -> tuple[str, Array, float, Array]:
        arr = SegmentArrays.from_stats([self._segments[pos]], self.meta, nm)
        sensor = "accel" if arr.mode[0] == STATIC else "gyro"
        x, r0, var, _ = norm_observations(arr, sensor, self.meta)
        return sensor, x[0], float(r0[0]), var[0]

    def _factor(self, pos: int, sigma: float, nm: NoiseEstimate) -> gtsam.CustomFactor:
        sensor, x, r0, _ = self._observation(pos, nm)
        return norm_factor(sensor, x, r0, sigma, self.huber_k)

    # -- streaming ------------------------------------------------------------------------
    def _on_segment(self, seg: SegmentStats) -> None:
        if seg.mode not in (STATIC, RATE):
            return
        self._final_weights = False
        self._pool_add(seg)
        self._pending.append(len(self._segments) - 1)
        nm = self._noise()
        if nm is None:
            return  # weights unknown until the noise is: keep the segment pending
        pending, self._pending = self._pending, []
        for pos in pending:
            self._add(pos, nm)

    def _add(self, pos: int, nm: NoiseEstimate) -> None:
        sensor, x, r0, var = self._observation(pos, nm)
        tr, key = self._tracks[sensor], KEYS[sensor]
        new, values, remove = gtsam.NonlinearFactorGraph(), gtsam.Values(), []
        z = self._current(sensor)
        if not self._in_graph(sensor):
            values.insert(key, z)
            new.add(tr.summary)
        elif len(tr.live) >= self.window and (
                self._foldable(sensor, tr.live[:len(tr.live) + 1 - self.window], r0)
                or len(tr.live) >= MAX_LIVE):
            tr.forced += len(tr.live) >= MAX_LIVE
            fold = tr.live[:len(tr.live) + 1 - self.window]
            tr.live = tr.live[len(fold):]
            self._fold(sensor, [p for _, p, _ in fold], z, nm)
            remove = [tr.prior_index] + [i for i, _, _ in fold]
            new.add(tr.summary)
        sigma = float(np.sqrt(residual_variance(z * UNITS[sensor], x[None], var[None])[0]))
        new.add(norm_factor(sensor, x, r0, sigma, self.huber_k))
        idx = list(self._isam.update(new, values, remove).getNewFactorsIndices())
        if len(idx) == 2:
            tr.prior_index = idx[0]
        tr.live.append([idx[-1], pos, sigma])
        tr.n_data += 1
        self._converge((sensor,), self.max_steps)

    def _foldable(self, sensor: str, fold: list[list], r0: float) -> bool:
        """May these factors be folded now? The pending Gauss-Newton step is below 0.01 sigma
        (the estimate is converged) and the linearisation error they can still make is below
        FOLD_ERROR of their sigmas (module docstring)."""
        Pz = self._isam.marginalCovariance(KEYS[sensor])
        step = np.abs(self._isam.getDelta().at(KEYS[sensor]))
        if np.any(step > 0.01 * np.sqrt(np.diag(Pz))):
            return False
        rel = UNITS[sensor] * np.concatenate([np.ones(6), np.full(3, 1.0 / r0)])
        spread = 9.0 * float(np.trace(Pz * np.outer(rel, rel)))  # (3 sigma)^2, every parameter
        return 0.5 * r0 * spread < FOLD_ERROR * min(sigma for _, _, sigma in fold)

    def _fold(self, sensor: str, positions: list[int], z: Array, nm: NoiseEstimate) -> None:
        """Fold norm factors into the summary of the past: the summary and the factors (sigma
        and Huber weight re-evaluated at z, key units) linearised by GTSAM at z and combined
        into one HessianFactor (``_linearised``)."""
        tr, unit, key = self._tracks[sensor], UNITS[sensor], KEYS[sensor]
        factors: list[gtsam.NonlinearFactor] = [tr.summary]
        for pos in positions:
            _, x, r0, var = self._observation(pos, nm)
            p = z * unit
            sigma = float(np.sqrt(residual_variance(p, x[None], var[None])[0]))
            factors.append(norm_factor(sensor, x, r0, sigma, self.huber_k))
            r = float(residual(p, x[None], r0)[0]) / sigma
            w = float(huber_weight(r, self.huber_k))
            if w < 1.0:
                tr.folded.append([int(self._segments[pos].segment), r, w])
        tr.hessian, tr.point = _linearised(factors, key, z), z.copy()

    # -- estimate -------------------------------------------------------------------------
    def estimate(self, body: bool = True, partial: bool = True) -> Calibration:
        """Converge the iSAM2 solution, read the triads and their marginal covariances, and
        (``body=True``) solve the unification on the stored statistics."""
        self._converge(SENSORS, ESTIMATE_STEPS)
        nm, reason = _noise_or_reason(list(self._pool.values()), self.meta, self.noise)
        diag: dict[str, Any] = {"graph": {"formulation": "two-stage", "incremental": True,
                                          "options": self.options.to_dict(),
                                          "huber_k": self.huber_k, "window": self.window,
                                          "live_factors": {s: len(t.live) for s, t in
                                                           self._tracks.items()},
                                          "forced_folds": {s: t.forced for s, t in
                                                           self._tracks.items()}}}
        why: dict[str, str] = {}
        if nm is None:
            why["noise"] = reason
            return _finish(_calibration(self.name, self.meta, {}, why, diag), why, partial)
        diag["noise"] = {"source": nm.source, "weights": NOISE_WEIGHTS_FINAL
                         if nm.source == "stated" or self._final_weights
                         else NOISE_WEIGHTS_PROVISIONAL}
        conv = self._convergence()
        diag["convergence"] = [asdict(conv)]
        if not conv.converged:
            why["convergence"] = conv.message()
        fits, rows = {}, []
        values = self._isam.calculateEstimate()
        for sensor in SENSORS:
            tr, unit = self._tracks[sensor], UNITS[sensor]
            if not self._in_graph(sensor):
                what = "static segments" if sensor == "accel" else "rate runs"
                why[sensor] = f"{LABEL[sensor]}: need at least {MIN_POSITIONS} {what}, got 0"
                continue
            z = values.atVector(KEYS[sensor])
            p = z * unit
            m0, info0 = datasheet_prior(getattr(self.prior, sensor), sensor)
            # the folded factors: the summary's information and chi2 less the datasheet's
            data_info = tr.summary.linearize(values).information() - info0
            chi2 = 2.0 * tr.summary.error(values) - float((z - m0) @ info0 @ (z - m0))
            for _, pos, sigma in tr.live:
                _, x, r0, _ = self._observation(pos, nm)
                e, (J,) = norm_error(p, x, r0)
                Jz, r = J[0] * unit / sigma, float(e[0]) / sigma
                w = float(huber_weight(r, self.huber_k))
                data_info = data_info + w * np.outer(Jz, Jz)
                chi2 += w * r * r
                rows.append((self._segments[pos].segment, sensor, r, w))
            rows += [(s, sensor, r, w) for s, r, w in tr.folded]
            bad = self._unobservable(sensor, tr.n_data, data_info / np.outer(unit, unit))
            if bad:
                why[sensor] = bad
                continue
            cov = _scaled_cov(self._isam.marginalCovariance(KEYS[sensor]), unit)
            fits[sensor] = TriadFit(TriadModel.from_vector(p), cov, np.zeros(0), chi2,
                                    tr.n_data - MIN_POSITIONS)
        if self.huber_k is not None:
            diag["rejections"] = _downweighted(rows, self.huber_k)
        cal = _calibration(self.name, self.meta, fits, why, diag)
        if body and len(fits) == 2:
            try:
                seg = SegmentArrays.from_stats(self._segments, self.meta, nm)
                set_body(cal, _two_stage_unification(seg, self.meta, fits), fits["gyro"])
            except CalibrationError as exc:
                why["body"] = str(exc)
        elif body:
            why.setdefault("body", NEEDS_TRIADS)
        return _finish(cal, why, partial)

    def _convergence(self) -> Convergence:
        """The iSAM2 solution's pending Gauss-Newton step in sigmas (``getDelta`` over the
        marginal sigmas), after ``estimate()``'s re-updates."""
        step = 0.0
        for sensor in SENSORS:
            if self._in_graph(sensor):
                sigma = np.sqrt(np.diag(self._isam.marginalCovariance(KEYS[sensor])))
                step = max(step, float(np.max(np.abs(self._isam.getDelta().at(KEYS[sensor]))
                                              / sigma)))
        return Convergence("graph-incremental: iSAM2", step <= CONVERGED_SIGMA,
                           ESTIMATE_STEPS, step, CONVERGED_SIGMA)

    @staticmethod
    def _unobservable(sensor: str, n: int, info_si: Array) -> str | None:
        if n < MIN_POSITIONS:
            what = "static segments" if sensor == "accel" else "rate runs"
            return f"{LABEL[sensor]}: need at least {MIN_POSITIONS} {what}, got {n}"
        try:
            check_information(info_si / np.max(np.diag(info_si)), LABEL[sensor])
        except CalibrationError as exc:
            return str(exc)
        return None

    # -- state ----------------------------------------------------------------------------
    def get_state(self) -> dict[str, Any]:
        from sysid.io.session import meta_to_dict

        values = self._isam.calculateEstimate()
        est = {s: values.atVector(KEYS[s]).tolist() for s in SENSORS if self._in_graph(s)}
        state = {"estimator": "graph-incremental", "method": self.name,
                "options": self.options.to_dict(), "meta": meta_to_dict(self.meta),
                "tracks": {s: t.to_dict() for s, t in self._tracks.items()}, "estimate": est,
                "pending": list(self._pending), "final_weights": self._final_weights,
                "pool": {str(k): v.to_dict() for k, v in self._pool.items()},
                **self._stream_state()}
        # re-base this iSAM2 at the saved estimate as from_state does, so that the run and a
        # run resumed from the checkpoint continue bit for bit alike (iSAM2 keeps its own
        # linearisation points, which a checkpoint does not hold)
        self._rebuild(json.loads(json.dumps(state)))
        return state

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> IncrementalGraphEstimator:
        """Rebuild the iSAM2 graph (summary priors and live factors) at the saved estimate."""
        from sysid.io.session import meta_from_dict

        o = GraphOptions.from_state(state)
        est = cls(meta_from_dict(state["meta"], "<state>"), o.noise, huber_k=o.huber_k,
                  prior=o.prior, window=o.window, tol=o.tol, max_steps=o.max_steps,
                  block_samples=o.block_samples)
        est._restore_stream(state)
        est._pending = [int(p) for p in state["pending"]]
        est._pool = {int(k): SegmentStats.from_dict(v) for k, v in state["pool"].items()}
        est._final_weights = bool(state.get("final_weights", False))
        est._rebuild(state)
        return est

    def _rebuild(self, state: dict[str, Any]) -> None:
        """A fresh iSAM2 holding a checkpoint's summaries and live factors at its estimate."""
        self._new_isam()
        nm = self._noise()
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        order: list[tuple[str, int | None, float | None]] = []
        for s in SENSORS:
            tr = self._tracks[s] = _Track.from_dict(KEYS[s], state["tracks"][s])
            if s not in state["estimate"]:
                continue
            values.insert(KEYS[s], np.asarray(state["estimate"][s], float))
            graph.add(tr.summary)
            order.append((s, None, None))
            for pos, sigma in state["tracks"][s]["live"]:
                # a live factor was made under a noise estimate of the (restored) pool
                assert nm is not None
                graph.add(self._factor(pos, sigma, nm))
                order.append((s, pos, sigma))
        self._insert(graph, values, order)

    def _insert(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                order: list[tuple[str, int | None, float | None]]) -> None:
        """Add a rebuilt graph (summaries and live factors, ``order`` naming each factor: sensor,
        segment position and sigma, None for a summary) to the empty iSAM2."""
        if not graph.size():
            return
        idx = list(self._isam.update(graph, values).getNewFactorsIndices())
        for i, (s, pos, sigma) in zip(idx, order, strict=True):
            if pos is None:
                self._tracks[s].prior_index = i
            else:
                self._tracks[s].live.append([i, pos, sigma])

    # -- end of stream --------------------------------------------------------------------
    def finish(self) -> list[SegmentStats]:
        """End of stream: close the open segment, then re-weight every norm factor with the
        final noise estimate when the noise comes from the data (module docstring)."""
        done = super().finish()
        self.reweight()
        return done

    def reweight(self) -> None:
        """Rebuild the iSAM2 graph from the kept segment statistics: the datasheet priors and
        every norm factor live, its sigma from the noise estimated from all segments at the
        current estimate (nothing to do with stated densities)."""
        nm = self._noise()
        if nm is None or nm.source == "stated":
            return
        z = {s: self._current(s) for s in SENSORS if self._in_graph(s)}
        positions = [i for i, seg in enumerate(self._segments) if seg.mode in (STATIC, RATE)]
        self._pending = []
        self._reset()
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        order: list[tuple[str, int | None, float | None]] = []
        for pos in positions:
            sensor, x, _, var = self._observation(pos, nm)
            if sensor not in z:
                z[sensor] = self._current(sensor)
            if not values.exists(KEYS[sensor]):
                values.insert(KEYS[sensor], z[sensor])
                graph.add(self._tracks[sensor].summary)
                order.append((sensor, None, None))
            sigma = float(np.sqrt(residual_variance(z[sensor] * UNITS[sensor], x[None],
                                                    var[None])[0]))
            graph.add(self._factor(pos, sigma, nm))
            order.append((sensor, pos, sigma))
            self._tracks[sensor].n_data += 1
        self._insert(graph, values, order)
        self._converge(SENSORS, ESTIMATE_STEPS)
        self._final_weights = True
