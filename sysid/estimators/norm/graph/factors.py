"""GTSAM factors of the norm observation, on the two triad keys, and the helpers every graph
solver shares: custom factors with checked analytic Jacobians, noise models (Huber-robust
optionally), datasheet priors, Levenberg-Marquardt to a stated convergence and covariances
read from ``gtsam.Marginals``.

Variables (vector-valued keys, each held in *key units* so that every element is of order
1..1e4 with a one-sigma of order 0.1..10: the relinearisation threshold and the convergence
tolerance can then be one scalar):

- ``a0``: the accelerometer triad, ``TriadModel.to_vector()`` order; units 1e-6 (dK, rad) and
  1e-5 m/s^2 (bias, about 1 ug).
- ``g0``: the gyro triad; units 1e-6 (dK, rad) and 1e-8 rad/s (bias, about 2e-3 deg/h).

(The unification's keys u0 and t0 are in ``graph.unification``.)

Factors, all with analytic Jacobians (checked against central differences in the tests):

- one norm factor per completed segment (eqs 3, 4): the scalar residual ``h - r0`` and its
  Jacobian, ``observation.norm_error``, sigma from ``observation.residual_variance`` at the initial
  estimate; r0 = g for dwells, ``earth.rate_norm`` for rate runs. Optionally Huber-robust
  (``ReweightScheme.Scalar``).
- datasheet priors (``ImuPrior``) on a0 and g0 (``PriorFactorVector``).
"""

from __future__ import annotations

import gtsam
import numpy as np
from numpy.typing import ArrayLike

from sysid.estimators.shared.convergence import Iterations, StoppingRule, step_sigma
from sysid.io.calibration import Convergence, Rejection
from sysid.model.chunk import RATE, STATIC, SessionMeta
from sysid.model.earth import rate_norm
from sysid.model.frames import Array
from sysid.model.observation import norm_error
from sysid.model.sensors import TriadPrior
from sysid.stream.segments import SegmentArrays

SENSORS = ("accel", "gyro")
KEYS = {"accel": gtsam.symbol("a", 0), "gyro": gtsam.symbol("g", 0)}
#: key units: SI value = key value * unit (module docstring)
UNITS = {"accel": np.array([1e-6] * 6 + [1e-5] * 3), "gyro": np.array([1e-6] * 6 + [1e-8] * 3)}
HUBER_K = 1.345
LM_MAX_ITERATIONS = 200
#: converged: the Gauss-Newton step still pending is below this many sigmas
CONVERGED_SIGMA = 1e-3
LABEL = {"accel": "accelerometer", "gyro": "gyro"}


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


def huber_threshold(robust: bool, huber_k: float | None) -> float | None:
    """The Huber threshold of the norm factors: ``huber_k`` when given, else ``HUBER_K`` with
    the robust loss and None (least squares) without."""
    return float(huber_k) if huber_k is not None else HUBER_K if robust else None


def huber_weight(r: ArrayLike, k: float | None) -> Array:
    """IRLS weight of whitened residuals under Huber's loss (1 inside +-k)."""
    r = np.abs(np.asarray(r, float))
    return np.ones_like(r) if k is None else np.minimum(1.0, k / np.maximum(r, 1e-300))


def pending_step_sigma(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> float:
    """The Gauss-Newton step still pending at ``values`` in sigma units
    (``convergence.step_sigma``): each key's step (the linearised graph's solution) over its
    marginal sigma at ``values``, the largest over the keys."""
    lin = graph.linearize(values)
    d = lin.optimize()
    marginals = gtsam.Marginals(lin, values)
    keys = list(values.keys())
    step = np.concatenate([d.at(k) for k in keys])
    sigma = np.concatenate([np.sqrt(np.clip(np.diag(marginals.marginalCovariance(k)), 0.0, None))
                            for k in keys])
    return step_sigma(step, sigma)


def optimize(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
             what: str = "graph") -> tuple[gtsam.Values, Convergence]:
    """Levenberg-Marquardt under ``convergence.StoppingRule(CONVERGED_SIGMA,
    LM_MAX_ITERATIONS)``: LM's own error tolerances may stop it early, so it is restarted from
    where it stopped until the pending step (``pending_step_sigma``) is within the tolerance or
    the iterations reach the cap. Returns the values reached and the ``Convergence`` record
    (not converged at the cap: the caller refuses, ``convergence.refusal``, or records why)."""
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-10)  # the error is chi2/2 ~ n: steps below 1e-4 sigma
    params.setAbsoluteErrorTol(1e-10)
    it = Iterations(f"{what}: Levenberg-Marquardt",
                    StoppingRule(CONVERGED_SIGMA, LM_MAX_ITERATIONS))
    result = values
    while it.running():
        params.setMaxIterations(LM_MAX_ITERATIONS - it.iterations)
        opt = gtsam.LevenbergMarquardtOptimizer(graph, result, params)
        result = opt.optimize()
        it.step(pending_step_sigma(graph, result), max(int(opt.iterations()), 1))
    return result, it.record(refuse=False)


def scaled_cov(cov_z: Array, unit: Array) -> Array:
    return cov_z * np.outer(unit, unit)


def joint_cov(marginals: gtsam.Marginals, keys: list[int], units: list[Array]) -> Array:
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


def downweighted(rows: list[tuple[int, str, float, float]],
                  huber_k: float) -> list[Rejection]:
    """(segment, sensor, whitened residual, weight) -> ``Rejection`` records of the factors the
    Huber loss down-weighted, weakest first (``diagnostics["rejections"]``)."""
    out = [Rejection(int(s), sensor, "downweighted", "residual_sigma", float(r), huber_k,
                     float(w)) for s, sensor, r, w in rows if w < 1.0]
    return sorted(out, key=lambda r: r.weight or 0.0)

