"""The factor graph solved incrementally: ``IncrementalGraphEstimator``, one ``gtsam.ISAM2``
holding the two triad keys of ``graph.factors``, fed one norm factor (eqs 3, 4) as each segment
completes.

Per-update cost is bounded by a *summary* per key: the datasheet prior and every factor folded
so far, linearised by GTSAM into one ``HessianFactor`` (in the graph a ``LinearContainerFactor``,
``_Track``; refreshed when factors are folded in), plus at most ``window`` live norm factors
(default 1; with the robust loss ``2 * MIN_POSITIONS``, because a folded factor's Huber weight
is frozen and needs redundant data around it to tell an outlier). A factor is folded
(linearised at the current estimate, with its sigma and Huber weight re-evaluated there) only
when the pending Gauss-Newton step is below 0.01 sigma and the linearisation error it can
still make is negligible: half the norm's curvature (about r0 per unit of relative parameter
error, bias relative to r0) times the squared distance the estimate may still move (three
posterior sigmas of every parameter, from the iSAM2 marginal) is below ``FOLD_ERROR`` of the
factor's sigma. Until the data make the triad observable that bound is huge (the datasheet
prior is loose), so the first factors stay live until then; a triad that the data never make
observable (a degenerate plan) folds anyway beyond ``MAX_LIVE`` live factors, counted in
``diagnostics["graph"]["forced_folds"]``. Each update is one ISAM2 update plus Gauss-Newton
re-updates while the step exceeds the stopping rule's ``CONVERGED_SIGMA`` (iSAM2 takes one
step per update);
``estimate()`` converges fully on a copy of the graph, leaving the iSAM2 as it is, so that
neither an observer nor a checkpoint (``get_state``) changes the run. The unification
(stage 2, ``graph.unification``) is solved on demand in ``estimate(body=True)`` from the stored
segment statistics, never per segment.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from sysid.estimators.base import SegmentStreamMixin
from sysid.estimators.norm.graph.batch import NEEDS_TRIADS, GraphOptions, assemble_calibration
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
from sysid.estimators.norm.graph.unification import two_stage_unification
from sysid.estimators.norm.triad import MIN_POSITIONS, check_information
from sysid.estimators.shared.body import set_body
from sysid.estimators.shared.convergence import Iterations, StoppingRule, step_sigma
from sysid.estimators.shared.graphs import CONVERGED_SIGMA, prior_factor
from sysid.estimators.shared.noise import noise_diagnostics, noise_or_reason
from sysid.estimators.shared.partial import finish_partial
from sysid.estimators.shared.triadfit import TriadFit
from sysid.io.calibration import (
    NOISE_WEIGHTS_FINAL,
    NOISE_WEIGHTS_PROVISIONAL,
    Calibration,
    Convergence,
)
from sysid.model.chunk import RATE, STATIC, SessionMeta
from sysid.model.errors import CalibrationError
from sysid.model.frames import Array
from sysid.model.observation import norm_error, residual, residual_variance
from sysid.model.sensors import ImuPrior, TriadModel, TriadPrior
from sysid.stream.segments import NoiseEstimate, SegmentArrays, SegmentStats

ESTIMATE_STEPS = 20  # iSAM2 re-updates estimate() may take to converge
FOLD_ERROR = 1e-3  # bound on a folded factor's linearisation error, in its sigmas
MAX_LIVE = 64  # live factors of a triad that no data make observable are folded anyway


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
    ``window`` live factors; relinearisation threshold ``tol`` in key units, relinearise
    every update)."""

    name = "graph-incremental"

    def __init__(self, meta: SessionMeta, noise: str = "auto", robust: bool = False,
                 huber_k: float | None = None, prior: ImuPrior | None = None,
                 window: int | None = None, tol: float = 1e-4, max_steps: int = 5,
                 block_samples: int = 100) -> None:
        self.options = o = GraphOptions(noise, huber_threshold(robust, huber_k), False,
                                        prior or ImuPrior(), window, tol, max_steps,
                                        block_samples)
        self.noise, self.huber_k, self.prior = o.noise, o.huber_k, o.prior
        self.window, self.tol, self.max_steps = int(o.window or 1), o.tol, o.max_steps
        self._init_stream(meta, block_samples)
        self._pending: list[int] = []
        self._pool: dict[int, SegmentStats] = {}
        self._observed: dict[int, tuple[tuple, tuple[str, Array, float, Array]]] = {}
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
        """Gauss-Newton re-updates (at most max_steps: a budget per segment, not a refusal)
        until the pending step of ``sensors`` is within the stopping rule's tolerance,
        ``CONVERGED_SIGMA`` (``_pending_step_sigma``)."""
        for _ in range(max_steps):
            if self._pending_step_sigma(sensors) <= CONVERGED_SIGMA:
                return
            self._isam.update()

    def _noise(self) -> NoiseEstimate | None:
        return noise_or_reason(list(self._pool.values()), self.meta, self.noise)[0]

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
        """(sensor, mean x, norm r0, variances of x) of the segment at ``pos`` under ``nm``;
        kept per segment with the noise estimate it was made under, as folding it and copying
        the graph ask again (its arrays are shared: not to be changed)."""
        noise = (tuple(nm.acc_var), tuple(nm.gyro_var), nm.acc_dof, nm.gyro_dof, nm.source,
                 nm.jitter_var_s2)
        kept = self._observed.get(pos)
        if kept is not None and kept[0] == noise:
            return kept[1]
        arr = SegmentArrays.from_stats([self._segments[pos]], self.meta, nm)
        sensor = "accel" if arr.mode[0] == STATIC else "gyro"
        x, r0, var, _ = norm_observations(arr, sensor, self.meta)
        out = sensor, x[0], float(r0[0]), var[0]
        self._observed[pos] = (noise, out)
        return out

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
        new, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        remove: list[int] = []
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
            assert tr.prior_index is not None  # the triad is in the graph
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
        """The converged solution of the current graph, read without changing the iSAM2 (an
        observer or a checkpoint does not change the run it observes): the summaries and the
        live factors copied into a graph and solved from the iSAM2 estimate to the stopping
        rule (``_solve_copy``), the triads' covariances at the solution, and (``body=True``)
        the unification solved on the stored statistics."""
        nm, reason = noise_or_reason(list(self._pool.values()), self.meta, self.noise)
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
            return finish_partial(assemble_calibration(self.name, self.meta, {}, why, diag), why,
                                  partial)
        diag["noise"] = noise_diagnostics(nm, self.meta, NOISE_WEIGHTS_FINAL
                                          if nm.source == "stated" or self._final_weights
                                          else NOISE_WEIGHTS_PROVISIONAL)
        values, covs, conv = self._solve_copy(*self._graph_copy(nm))
        if conv is not None:
            diag["convergence"] = [conv]
            if not conv.converged:
                why["convergence"] = conv.message()
        fits, rows = {}, []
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
            cov = scaled_cov(covs[KEYS[sensor]], unit)
            fits[sensor] = TriadFit(TriadModel.from_vector(p), cov, np.zeros(0), chi2,
                                    tr.n_data - MIN_POSITIONS)
        if self.huber_k is not None:
            diag["rejections"] = downweighted(rows, self.huber_k)
        cal = assemble_calibration(self.name, self.meta, fits, why, diag)
        if body and len(fits) == 2:
            try:
                seg = SegmentArrays.from_stats(self._segments, self.meta, nm)
                set_body(cal, two_stage_unification(seg, self.meta, fits), fits["gyro"])
            except CalibrationError as exc:
                why["body"] = str(exc)
        elif body:
            why.setdefault("body", NEEDS_TRIADS)
        return finish_partial(cal, why, partial)

    def _graph_copy(self, nm: NoiseEstimate) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        """The iSAM2's factors (each triad's summary and live norm factors) as a new graph, and
        the iSAM2 estimate of its keys: the iSAM2 itself is left as it is."""
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        estimate = self._isam.calculateEstimate()
        for sensor in SENSORS:
            if not self._in_graph(sensor):
                continue
            tr = self._tracks[sensor]
            values.insert(KEYS[sensor], estimate.atVector(KEYS[sensor]))
            graph.add(tr.summary)
            for _, pos, sigma in tr.live:
                graph.add(self._factor(pos, sigma, nm))
        return graph, values

    def _solve_copy(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values
                    ) -> tuple[gtsam.Values, dict[int, Array], Convergence | None]:
        """Gauss-Newton on a copy of the graph (``_graph_copy``) under
        ``StoppingRule(CONVERGED_SIGMA, ESTIMATE_STEPS)``, dense (at most 18 unknowns; solved
        in numpy: the datasheet prior is 1e-8 of the data's information, too ill-conditioned
        for GTSAM's Cholesky, which is why the iSAM2 factorises by QR). Returns the values, each
        key's covariance (key units) at them, and the record (None: an empty graph)."""
        keys = [int(k) for k in values.keys()]
        if not keys:
            return values, {}, None
        order = gtsam.Ordering()
        for k in keys:
            order.push_back(k)
        edges = np.cumsum([0] + [values.atVector(k).size for k in keys])
        it = Iterations(f"{self.name}: Gauss-Newton", StoppingRule(CONVERGED_SIGMA, ESTIMATE_STEPS))
        while it.running():
            H, eta = graph.linearize(values).hessian(order)  # J^T W J and J^T W b
            d = np.linalg.solve(H, eta)
            step = gtsam.VectorValues()
            for k, a, b in zip(keys, edges[:-1], edges[1:], strict=True):
                step.insert(k, d[a:b])
            values = values.retract(step)
            it.step(step_sigma(d, np.sqrt(np.diag(np.linalg.inv(H)))))
        cov = np.asarray(np.linalg.inv(graph.linearize(values).hessian(order)[0]), np.float64)
        return values, {k: cov[a:b, a:b] for k, a, b in zip(keys, edges[:-1], edges[1:],
                                                            strict=True)}, it.record(refuse=False)

    def _pending_step_sigma(self, sensors: tuple[str, ...] = SENSORS) -> float:
        """The iSAM2 solution's pending Gauss-Newton step in sigma units (``getDelta`` over the
        marginal sigmas, ``convergence.step_sigma``), the largest over ``sensors`` in the
        graph."""
        steps, sigmas = [], []
        delta = self._isam.getDelta()
        for sensor in sensors:
            if self._in_graph(sensor):
                steps.append(delta.at(KEYS[sensor]))
                sigmas.append(np.sqrt(np.diag(self._isam.marginalCovariance(KEYS[sensor]))))
        return step_sigma(np.concatenate(steps), np.concatenate(sigmas)) if steps else 0.0

    def _converge_fully(self) -> Convergence:
        """iSAM2 re-updates under ``StoppingRule(CONVERGED_SIGMA, ESTIMATE_STEPS)``; the
        record (not converged at the cap: the caller records why)."""
        it = Iterations("graph-incremental: iSAM2", StoppingRule(CONVERGED_SIGMA, ESTIMATE_STEPS))
        it.step(self._pending_step_sigma(), iterations=0)
        while it.running():
            self._isam.update()
            it.step(self._pending_step_sigma())
        return it.record(refuse=False)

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
        """The checkpoint: summaries, live factors, the estimate, the pooled noise statistics
        and the stream. Reading it leaves the run as it is; ``from_state`` rebuilds the iSAM2
        at the saved estimate, so a resumed run continues from the same graph but its own
        linearisation points (iSAM2 keeps them, a checkpoint does not): it agrees with the
        uninterrupted run to rounding (not necessarily bit for bit)."""
        from sysid.io.session import meta_to_dict

        values = self._isam.calculateEstimate()
        est = {s: values.atVector(KEYS[s]).tolist() for s in SENSORS if self._in_graph(s)}
        return {"estimator": "graph-incremental", "method": self.name,
                "options": self.options.to_dict(), "meta": meta_to_dict(self.meta),
                "tracks": {s: t.to_dict() for s, t in self._tracks.items()}, "estimate": est,
                "pending": list(self._pending), "final_weights": self._final_weights,
                "pool": {str(k): v.to_dict() for k, v in self._pool.items()},
                **self._stream_state()}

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
        self._converge_fully()
        self._final_weights = True

