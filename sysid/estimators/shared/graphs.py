"""GTSAM glue every factor graph shares (the norm family's and the systematic family's):
custom factors on vector keys held in key units with checked analytic Jacobians, Gaussian
priors, Levenberg-Marquardt to the shared stopping rule, and covariances read from
``gtsam.Marginals``."""

from __future__ import annotations

import gtsam
import numpy as np

from sysid.estimators.shared.convergence import Iterations, StoppingRule, step_sigma
from sysid.io.calibration import Convergence
from sysid.model.frames import Array

LM_MAX_ITERATIONS = 200
#: converged: the Gauss-Newton step still pending is below this many sigmas
CONVERGED_SIGMA = 1e-3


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


def prior_factor(key: int, mean: Array, info: Array) -> gtsam.PriorFactorVector:
    """Gaussian prior in key units with a full information matrix (``smart=False`` keeps the
    correlations)."""
    return gtsam.PriorFactorVector(key, np.asarray(mean, float),
                                   gtsam.noiseModel.Gaussian.Information(np.asarray(info, float),
                                                                         False))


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


def joint_cov(marginals: gtsam.Marginals, keys: list[int], units: list[Array]) -> Array:
    """Joint marginal covariance (SI) of keys in the given order (``fullMatrix`` orders the
    blocks by key value, so the blocks are read one by one)."""
    jm = marginals.jointMarginalCovariance(gtsam.KeyVector(keys))
    return np.block([[_scaled_cov_pair(jm.at(a, b), ua, ub) for b, ub in zip(keys, units,
                                                                              strict=True)]
                     for a, ua in zip(keys, units, strict=True)])


def _scaled_cov_pair(block: Array, ua: Array, ub: Array) -> Array:
    return block * np.outer(ua, ub)


__all__ = ["CONVERGED_SIGMA", "LM_MAX_ITERATIONS", "custom_factor", "joint_cov", "optimize",
           "pending_step_sigma", "prior_factor"]
