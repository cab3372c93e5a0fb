"""Estimators of the SIMU parameters, all in the streaming protocol of ``base``.

Each depends on models, measurement and data only; never on the CLI, the viewer or each other.
``make_estimator(name, meta)`` builds one by method name.
"""

from __future__ import annotations

import inspect
from importlib import import_module
from typing import TYPE_CHECKING, Any

from sysid.model.errors import SysidError

if TYPE_CHECKING:
    from sysid.model.chunk import SessionMeta

#: method name -> "module:class" (imported on first use: gtsam and filterpy load only if asked)
METHODS: dict[str, str] = {
    "norm-exact": "sysid.estimators.norm.batch:BatchEstimator",
    "norm-linear": "sysid.estimators.norm.batch:BatchEstimator",
    "traditional": "sysid.estimators.norm.batch:BatchEstimator",
    "ekf": "sysid.estimators.norm.ekf:EkfEstimator",
    "graph": "sysid.estimators.norm.graph:GraphEstimator",
    "graph-incremental": "sysid.estimators.norm.graph:IncrementalGraphEstimator",
}
BATCH = ("norm-exact", "norm-linear", "traditional")
#: the norm-observation family (segment statistics) and the systematic family (samples:
#: the strapdown solution through the motions between rests, ``estimators.systematic``)
NORM_METHODS = tuple(METHODS)
SYSTEMATIC_METHODS = ("systematic-batch", "systematic-ekf", "systematic-graph",
                      "systematic-graph-incremental")
METHODS.update({
    "systematic-batch": "sysid.estimators.systematic.batch:SystematicBatchEstimator",
    "systematic-ekf": "sysid.estimators.systematic.ekf:SystematicEkfEstimator",
    "systematic-graph": "sysid.estimators.systematic.graph:SystematicGraphEstimator",
    "systematic-graph-incremental":
        "sysid.estimators.systematic.graph:SystematicIncrementalGraphEstimator",
})


def estimator_class(method: str) -> Any:
    if method not in METHODS:
        from sysid.model.errors import ConfigError

        raise ConfigError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    module, cls = METHODS[method].split(":")
    return getattr(import_module(module), cls)


def needs_samples(method: str) -> bool:
    """Does ``method`` read the samples (the systematic family) rather than the segment
    statistics? A shared pass must then keep its chunks (``runner.segment_pass``)."""
    return bool(getattr(estimator_class(method), "needs_samples", False))


def make_estimator(method: str, meta: SessionMeta, **options: Any):
    """A streaming estimator for ``method`` on a session with sidecar ``meta``. An option the
    method does not take is a ConfigError naming the ones it takes (a bad value of one it
    takes is the method's own ConfigError)."""
    cls = estimator_class(method)
    taken = [n for n in inspect.signature(cls).parameters if n not in ("meta", "method")]
    unknown = [k for k in options if k not in taken]
    if unknown:
        from sysid.model.errors import ConfigError

        raise ConfigError(f"method {method!r} takes no option {', '.join(map(repr, unknown))}; "
                          f"its options: {', '.join(taken)}")
    if method in BATCH:
        return cls(meta, method=method, **options)
    return cls(meta, **options)


def restore_estimator(state: dict[str, Any]):
    """Rebuild an estimator from ``get_state()`` output."""
    method = state.get("method")
    if not isinstance(method, str):
        raise SysidError(f"not an estimator state: 'method' is {method!r}")
    return estimator_class(method).from_state(state)
