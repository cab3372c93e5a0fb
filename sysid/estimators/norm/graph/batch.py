"""The batch factor graph: ``calibrate_graph`` (Levenberg-Marquardt on the norm factors and
datasheet priors of ``graph.factors``, covariance from ``gtsam.Marginals``, then the frame
unification of ``graph.unification``, two-stage or joint), its options ``GraphOptions`` and
``GraphEstimator``, the same in the streaming protocol. Also the calibration assembly the
incremental graph shares (NaN where unobservable, the reason in ``diagnostics``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import gtsam
import numpy as np

from sysid.estimators.base import SegmentStreamMixin
from sysid.estimators.norm.graph.factors import (
    KEYS,
    LABEL,
    SENSORS,
    UNITS,
    datasheet_prior,
    downweighted,
    huber_threshold,
    huber_weight,
    norm_factor,
    norm_observations,
    scaled_cov,
)
from sysid.estimators.norm.graph.unification import (
    Unifier,
    joint_unification,
    two_stage_unification,
)
from sysid.estimators.norm.triad import MIN_POSITIONS, check_information, exact_initial
from sysid.estimators.shared.body import set_body
from sysid.estimators.shared.fitcheck import chi2_check
from sysid.estimators.shared.graphs import optimize, prior_factor
from sysid.estimators.shared.noise import check_noise_source, noise_diagnostics, noise_or_reason
from sysid.estimators.shared.partial import finish_partial, nan_calibration
from sysid.estimators.shared.triadfit import TriadFit
from sysid.io.calibration import Calibration
from sysid.model.chunk import RATE, STATIC, SessionMeta
from sysid.model.errors import CalibrationError, ConfigError
from sysid.model.frames import Array
from sysid.model.observation import information, residual, residual_variance
from sysid.model.sensors import ImuPrior, TriadModel, TriadPrior
from sysid.stream.segments import SegmentArrays, SegmentStats

NEEDS_TRIADS = "frame unification: needs both triads"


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



# -- calibration assembly ------------------------------------------------------------------

def assemble_calibration(method: str, meta: SessionMeta, fits: dict[str, TriadFit],
                         why: dict[str, str], diag: dict[str, Any]) -> Calibration:
    """The calibration of the fitted triads ``fits`` (sensor -> fit; NaN for the others, the
    reasons ``why`` recorded), each fit's chi-square check in ``diag``."""
    cal = nan_calibration(method, meta, diag, why)
    for sensor, fit in fits.items():
        setattr(cal, sensor, fit.model)
        cal.set_triad_sigma(sensor, fit.covariance)
        diag[f"{sensor}_fit"] = chi2_check(fit)
    return cal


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
    nm, reason = noise_or_reason(segments, meta, noise)
    diag: dict[str, Any] = {"graph": {"formulation": "joint" if joint else "two-stage",
                                      "huber_k": huber_k}}
    why: dict[str, str] = {}
    if nm is None:
        why["noise"] = reason
        return finish_partial(assemble_calibration(method, meta, {}, why, diag), why, partial)
    seg = SegmentArrays.from_stats(segments, meta, nm)
    diag["segments"] = {"static": int(np.sum(seg.mode == STATIC)),
                        "rate": int(np.sum(seg.mode == RATE))}
    diag["noise"] = noise_diagnostics(nm, meta)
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
            un = Unifier(seg, meta, values.atVector(KEYS["accel"]) * UNITS["accel"],
                          values.atVector(KEYS["gyro"]) * UNITS["gyro"])
            un.add_runs(graph, values)
        except CalibrationError as exc:
            why["body"] = str(exc)
    if not obs:
        if body:
            why["body"] = NEEDS_TRIADS
        return finish_partial(assemble_calibration(method, meta, {}, why, diag), why, partial)
    result, conv = optimize(graph, values)
    iters = conv.iterations
    marginals = gtsam.Marginals(graph, result)
    diag["graph"].update({"factors": int(graph.size()), "lm_iterations": iters})
    diag["convergence"] = [conv]
    if not conv.converged:
        why["convergence"] = conv.message()
    fits, rows = {}, []
    for sensor, (x, r0, sig, ids) in obs.items():
        unit = UNITS[sensor]
        p = result.atVector(KEYS[sensor]) * unit
        res = residual(p, x, r0) / sig
        fits[sensor] = TriadFit(TriadModel.from_vector(p),
                                scaled_cov(marginals.marginalCovariance(KEYS[sensor]), unit),
                                res, float(res @ res), len(x) - MIN_POSITIONS, iters)
        rows += [(s, sensor, r, w) for s, r, w in zip(ids, res, huber_weight(res, huber_k),
                                                        strict=True)]
    if huber_k is not None:
        diag["rejections"] = downweighted(rows, huber_k)
    cal = assemble_calibration(method, meta, fits, why, diag)
    if body and len(fits) == 2:
        try:
            u = joint_unification(un, result, marginals, fits) if un is not None else \
                two_stage_unification(seg, meta, fits)
            set_body(cal, u, fits["gyro"])
        except CalibrationError as exc:
            why["body"] = str(exc)
    elif body:
        why.setdefault("body", NEEDS_TRIADS)
    return finish_partial(cal, why, partial)


# -- streaming estimators ------------------------------------------------------------------

@dataclass(frozen=True)
class GraphOptions:
    """Options of the factor-graph estimators, validated; in their checkpoints and, with
    ``to_dict``, in ``diagnostics["graph"]["options"]``. huber_k: Huber threshold of the norm
    factors (None: least squares); joint: one graph for triads and unification (batch only);
    window, tol, max_steps: the incremental graph's live factors, iSAM2 relinearisation
    threshold (key units) and Gauss-Newton re-updates per segment (window None: 1, or 2 x 9
    with the robust loss)."""

    noise: str = "auto"
    huber_k: float | None = None
    joint: bool = False
    prior: ImuPrior = field(default_factory=ImuPrior)
    window: int | None = None
    tol: float = 1e-4
    max_steps: int = 5
    block_samples: int = 100

    def __post_init__(self) -> None:
        check_noise_source(self.noise)
        if self.huber_k is not None and not self.huber_k > 0:
            raise ConfigError(f"huber_k must be positive, got {self.huber_k}")
        window = self.window
        if window is None:
            window = 1 if self.huber_k is None else 2 * MIN_POSITIONS
            object.__setattr__(self, "window", window)
        if window < 1:
            raise ConfigError(f"window must be >= 1, got {window}")
        if not (math.isfinite(self.tol) and self.tol > 0):
            raise ConfigError(f"tol must be finite and > 0, got {self.tol}")
        if int(self.max_steps) < 0:
            raise ConfigError(f"max_steps must be >= 0, got {self.max_steps}")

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


class GraphEstimator(SegmentStreamMixin):
    """The batch factor graph in the streaming protocol: ``estimate()`` solves the graph of the
    segments completed so far (``calibrate_graph``)."""

    name = "graph"

    def __init__(self, meta: SessionMeta, noise: str = "auto", robust: bool = False,
                 huber_k: float | None = None, joint: bool = False,
                 prior: ImuPrior | None = None, block_samples: int = 100) -> None:
        self.options = GraphOptions(noise, huber_threshold(robust, huber_k), bool(joint),
                                    prior or ImuPrior(), block_samples=block_samples)
        self.noise, self.huber_k, self.joint = noise, self.options.huber_k, self.options.joint
        self.prior = self.options.prior
        self._init_stream(meta, block_samples)

    def _on_segment(self, seg: SegmentStats) -> None:
        pass  # the graph is built from the stored statistics on demand

    def estimate(self, body: bool = True, partial: bool = True) -> Calibration:
        """``calibrate_graph`` on the completed segments, solved once per segment completed
        (``_solve_once``)."""

        def solve() -> Calibration:
            cal = calibrate_graph(self._segments, self.meta, self.noise, self.huber_k,
                                  self.joint, self.prior, body, partial, self.name)
            cal.diagnostics["graph"]["options"] = self.options.to_dict()
            return cal

        return self._solve_once((body, partial), solve)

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

