"""GTSAM factors of the norm observation, on the two triad keys, and what the norm graph
solvers share: noise models (Huber-robust optionally), datasheet priors, the observations.
The GTSAM glue of every graph (checked custom factors, Levenberg-Marquardt to a stated
convergence, marginal covariances) is ``sysid.estimators.shared.graphs``.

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

from sysid.estimators.shared.graphs import (
    custom_factor,
)
from sysid.io.calibration import Rejection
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
LABEL = {"accel": "accelerometer", "gyro": "gyro"}


# -- factors -------------------------------------------------------------------------------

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


def scaled_cov(cov_z: Array, unit: Array) -> Array:
    return cov_z * np.outer(unit, unit)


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

