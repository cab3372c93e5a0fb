"""The calibration as a GTSAM factor graph, solved in batch (Levenberg-Marquardt, covariance from
``gtsam.Marginals``) and incrementally (``gtsam.ISAM2`` fed as segments complete).

Modules, each importing only those above it:

- ``factors``: the triad keys a0, g0 in key units, the norm factor (eqs 3, 4), datasheet
  priors, noise models and the Huber loss, Levenberg-Marquardt to a stated convergence,
  covariances from ``Marginals``.
- ``unification``: the angle-free and attitude factors (keys u0, t0) and the frame
  unification on the graph, two-stage (default; reproduces ``norm-exact``) or joint.
- ``batch``: ``calibrate_graph``, ``GraphOptions`` and ``GraphEstimator``.
- ``incremental``: ``IncrementalGraphEstimator`` (iSAM2 with a bounded summary per triad).
"""

from sysid.estimators.norm.graph.batch import (
    NEEDS_TRIADS,
    GraphEstimator,
    GraphOptions,
    calibrate_graph,
)
from sysid.estimators.norm.graph.factors import (
    HUBER_K,
    KEYS,
    LABEL,
    SENSORS,
    UNITS,
    datasheet_prior,
    huber_weight,
    norm_factor,
    norm_observations,
)
from sysid.estimators.norm.graph.incremental import (
    ESTIMATE_STEPS,
    FOLD_ERROR,
    MAX_LIVE,
    IncrementalGraphEstimator,
)
from sysid.estimators.norm.graph.unification import (
    ATTITUDE_KEY,
    ATTITUDE_UNIT,
    FREE_UNITS,
    UNIFY_KEY,
    UNIFY_UNIT,
    angle_free_error,
    attitude_error,
    right_jacobian,
)
from sysid.estimators.shared.graphs import (
    CONVERGED_SIGMA,
    LM_MAX_ITERATIONS,
    custom_factor,
    pending_step_sigma,
    prior_factor,
)

__all__ = ["ATTITUDE_KEY", "ATTITUDE_UNIT", "CONVERGED_SIGMA", "ESTIMATE_STEPS", "FOLD_ERROR",
           "FREE_UNITS", "HUBER_K", "KEYS", "LABEL", "LM_MAX_ITERATIONS", "MAX_LIVE",
           "NEEDS_TRIADS", "SENSORS", "UNIFY_KEY", "UNIFY_UNIT", "UNITS", "GraphEstimator",
           "GraphOptions", "IncrementalGraphEstimator", "angle_free_error", "attitude_error",
           "calibrate_graph", "custom_factor", "datasheet_prior", "huber_weight", "norm_factor",
           "norm_observations", "pending_step_sigma", "prior_factor", "right_jacobian"]
