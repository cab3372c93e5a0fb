"""``systematic-graph`` and ``systematic-graph-incremental``: the rests and motions of
``sequence.Problem`` as a GTSAM factor graph, solved by Levenberg-Marquardt or by iSAM2 as the
rests complete.

Variables (vector keys in key units, ``shared.graphs.custom_factor``): the calibration p
(``P_KEY``, units ``key_units``: about one sigma of a navigation-grade IMU each), and per rest
k a left attitude correction psi_k (``attitude_key(k)``, 1e-6 rad) about the attitude C0_k it
was initialised at: C_n_b,k = exp([psi_k x]) C0_k. Factors: one per rest (its gravity and
Earth-rate residual) and one per motion (its attitude and velocity closure), each whitened by
its noise covariance at the current estimate, with the analytic Jacobians of
``sysid.model.strapdown``.
"""

from __future__ import annotations

from typing import Any

import gtsam
import numpy as np

from sysid.estimators.shared.convergence import Iterations, StoppingRule, refusal, step_sigma
from sysid.estimators.shared.fitcheck import chi2_check
from sysid.estimators.shared.graphs import (
    CONVERGED_SIGMA,
    custom_factor,
    joint_cov,
    optimize,
)
from sysid.estimators.systematic.base import (
    ATTITUDE_PRIOR_RAD,
    Chi2,
    SolvedOnDemand,
    SystematicStream,
    prior_sigma,
)
from sysid.estimators.systematic.result import calibration_from
from sysid.estimators.systematic.sequence import Problem, Run, sequence_summary, whiten
from sysid.io.calibration import JOINT_FIT_KEY, Calibration, Convergence, TriadModel
from sysid.model.errors import CalibrationError
from sysid.model.frames import Array, exp_so3
from sysid.model.strapdown import Layout, Residual, Rounding, right_jacobian

P_KEY = gtsam.symbol("s", 0)
ATTITUDE_UNIT = 1e-6
#: iSAM2 re-updates at the end of the stream until the pending step is within the tolerance
ESTIMATE_STEPS = 30


def attitude_key(k: int) -> int:
    return gtsam.symbol("q", k)


def fraction_key(b: int) -> int:
    """The counter fractions (pulses: gyro x y z, accelerometer x y z) at boundary b."""
    return gtsam.symbol("e", b)


def key_units(layout: Layout) -> Array:
    """Units of the calibration key (SI per key unit): 1e-6 for scale factors, misalignments
    and M_g - I, 1e-5 m/s^2 (1 ug) and 1e-8 rad/s (2e-3 deg/h) for the biases, 1e-7 /(m/s^2)
    for ka2 (1 ug/g^2), 1e-3 m for the lever arms, 1e-6 s for the time offset."""
    u = np.concatenate([np.full(6, 1e-6), np.full(3, 1e-5), np.full(9, 1e-6), np.full(3, 1e-8)])
    extra = {"quadratic": np.full(3, 1e-7), "lever_arms": np.full(6, 1e-3),
             "time_offset": np.full(1, 1e-6)}
    return np.concatenate([u, *[extra[e] for e in layout.extras]])


class GraphModel:
    """Factors of a problem's rests and motions on the keys above; ``C0``: the attitudes
    the corrections are taken about."""

    def __init__(self, problem: Problem, C0: list[Array]) -> None:
        self.problem, self.C0 = problem, list(C0)
        self.units = key_units(problem.layout)
        self._noise = gtsam.noiseModel.Unit.Create(6)

    def attitude(self, k: int, psi: Array) -> Array:
        return exp_so3(psi) @ self.C0[k]

    @property
    def rounded(self) -> bool:
        return self.problem.site.rounding is not None

    def _whitened(self, res: Residual, psis: tuple[Array, ...],
                  qs: tuple[Array, ...]) -> tuple[Array, list[Array]]:
        r, Jp, Ja, Jq = whiten(res)
        for Jb, qb in zip(Jq, qs, strict=True):
            r = r + Jb @ qb
        # a correction psi moves C by exp(J_l(psi) d psi): J_l(psi) = J_r(-psi)
        return r, [Jp, *[J @ right_jacobian(-psi) for J, psi in zip(Ja, psis, strict=True)],
                   *Jq]

    def _factor(self, rests: tuple[int, ...], ends: tuple[int, int],
                residual) -> gtsam.CustomFactor:
        """A factor on p, the attitude corrections of ``rests`` and, for whole pulses, the
        counter fractions at ``ends``; ``residual(p, attitudes)`` gives the Residual."""
        n = len(rests)
        keys = [P_KEY, *map(attitude_key, rests)]
        units = [self.units, *[np.full(3, ATTITUDE_UNIT)] * n]
        if self.rounded:
            keys += [fraction_key(b) for b in ends]
            units += [np.ones(6)] * 2

        def fn(p: Array, *rest: Array) -> tuple[Array, list[Array]]:
            psis, qs = rest[:n], rest[n:]
            C = [self.attitude(k, psi) for k, psi in zip(rests, psis, strict=True)]
            return self._whitened(residual(p, C), psis, qs)

        return custom_factor(self._noise, keys, units, _last_call(fn))

    def rest_factor(self, k: int) -> gtsam.CustomFactor:
        return self._factor((k,), (2 * k, 2 * k + 1),
                            lambda p, C: self.problem.rest(k, p, C[0]))

    def motion_factor(self, k: int) -> gtsam.CustomFactor:
        return self._factor((k, k + 1), (2 * k + 1, 2 * k + 2),
                            lambda p, C: self.problem.motion(k, p, C[0], C[1]))

    def factors_of_rest(self, k: int) -> gtsam.NonlinearFactorGraph:
        """Rest k's factor, that of the motion that led to it, and the priors of its counter
        fractions."""
        g = gtsam.NonlinearFactorGraph()
        g.add(self.rest_factor(k))
        if k > 0:
            g.add(self.motion_factor(k - 1))
        if self.rounded:
            noise = gtsam.noiseModel.Isotropic.Sigma(6, np.sqrt(Rounding.VARIANCE))
            for b in (2 * k, 2 * k + 1):
                g.add(gtsam.PriorFactorVector(fraction_key(b), np.zeros(6), noise))
        return g

    def insert_fractions(self, values: gtsam.Values, k: int) -> None:
        if self.rounded:
            for b in (2 * k, 2 * k + 1):
                values.insert(fraction_key(b), np.zeros(6))

    def residual_count(self, rests: int) -> int:
        """Rows of the rests' and motions' residuals and of the fractions' priors."""
        return 6 * (2 * rests - 1) + (12 * rests if self.rounded else 0)

    def solution(self, values: gtsam.Values, marginals: gtsam.Marginals,
                 graph: gtsam.NonlinearFactorGraph) -> tuple[Array, Array, Chi2]:
        """p (SI), its covariance (SI) and the fit's chi-square."""
        p = values.atVector(P_KEY) * self.units
        cov = joint_cov(marginals, [P_KEY], [self.units])
        K = len(self.C0)
        n = len(p) + 3 * K + (12 * K if self.rounded else 0)
        return p, cov, Chi2(2.0 * graph.error(values), self.residual_count(K) - n)


def _last_call(fn):
    """``fn`` remembering its last arguments and result: GTSAM evaluates a factor's error and
    then linearises it at the same values, and a motion's integration is the costly part."""
    last: list = [None, None]

    def cached(*args: Array):
        key = b"".join(np.asarray(a, float).tobytes() for a in args)
        if last[0] != key:
            last[0], last[1] = key, fn(*args)
        return last[1]

    return cached


def initial_values(model: GraphModel, n_rests: int, p0: Array) -> gtsam.Values:
    """p0 (SI) and zero corrections about the model's attitudes and fractions."""
    v = gtsam.Values()
    v.insert(P_KEY, p0 / model.units)
    for k in range(n_rests):
        v.insert(attitude_key(k), np.zeros(3))
        model.insert_fractions(v, k)
    return v


class SystematicGraphEstimator(SolvedOnDemand):
    """Levenberg-Marquardt over every rest and motion at ``estimate()``
    (``SolvedOnDemand``)."""

    name = "systematic-graph"

    def _solve(self) -> Calibration:
        key = len(self.sequence.rests)
        try:
            problem = Problem(self.sequence, self.layout, self.site())
            p0 = self.start()
            C0 = problem.initial_attitudes(p0)
            problem.require_determined(p0, C0, self.name)  # before GTSAM meets a singular one
        except CalibrationError as exc:
            return self.not_determined(exc)
        model = GraphModel(problem, C0)
        graph = gtsam.NonlinearFactorGraph()
        for k in range(len(self.sequence.rests)):
            graph.push_back(model.factors_of_rest(k))
        try:
            values, conv = optimize(graph, initial_values(model, key, p0), self.name)
            if not conv.converged:
                raise refusal(conv)
            p, cov, chi2 = model.solution(values, gtsam.Marginals(graph, values), graph)
            self.last_p = p
        except RuntimeError as exc:  # GTSAM's IndeterminantLinearSystemException
            if "Indeterminate" not in str(exc):
                raise
            return self.not_determined(CalibrationError(
                f"{self.name}: the rests so far do not determine every parameter (GTSAM found "
                "the linearised system indeterminate)"))
        return _calibration(self, problem, p, cov, chi2, conv)


class SystematicIncrementalGraphEstimator(SystematicStream):
    """iSAM2: each completed rest adds its factor and its motion's, one update each; the
    estimate re-updates until the pending step is within the stopping rule's tolerance."""

    name = "systematic-graph-incremental"

    def __init__(self, meta: Any, extras: tuple[str, ...] | list[str] = (),
                 noise: str = "auto") -> None:
        super().__init__(meta, extras, noise)
        params = gtsam.ISAM2Params()
        # parameters of 1e-6..1e-3 in SI are O(1) in key units: relinearise below 0.01 sigma
        params.setRelinearizeThreshold(1e-2)
        params.relinearizeSkip = 1
        # QR: the first rests leave directions known only through the broad priors, whose
        # information is 1e-10 of the data's (Cholesky calls that indeterminate)
        params.setFactorization("QR")
        self._isam = gtsam.ISAM2(params)
        self._graph = gtsam.NonlinearFactorGraph()
        self._model: GraphModel | None = None
        self._added = 0

    def on_run(self, run: Run) -> None:
        if run.kind == "rest" and run.closes:
            self._add_rests()

    def _add_rests(self) -> None:
        seq = self.sequence
        if self._model is None:
            if not seq.rests:
                return
            problem = Problem(seq, self.layout, self.site())
            self._model = GraphModel(problem, [])
        model = self._model
        while self._added < len(seq.rests):
            k = self._added
            new = gtsam.Values()
            factors = model.factors_of_rest(k)
            if k == 0:
                model.C0.append(model.problem.initial_attitudes(np.zeros(self.layout.size))[0])
                new.insert(P_KEY, np.zeros(self.layout.size))
                # iSAM2 solves every update: broad priors keep the first rests determinate
                sigma = prior_sigma(self.layout) / model.units
                factors.add(gtsam.PriorFactorVector(P_KEY, np.zeros(self.layout.size),
                                                    gtsam.noiseModel.Diagonal.Sigmas(sigma)))
                factors.add(gtsam.PriorFactorVector(
                    attitude_key(0), np.zeros(3), gtsam.noiseModel.Diagonal.Sigmas(
                        np.asarray(ATTITUDE_PRIOR_RAD) / ATTITUDE_UNIT)))
            else:
                est = self._isam.calculateEstimate()
                p = est.atVector(P_KEY) * model.units
                C_prev = model.attitude(k - 1, est.atVector(attitude_key(k - 1)) * ATTITUDE_UNIT)
                model.C0.append(model.problem.carry(k - 1, p, C_prev))
            new.insert(attitude_key(k), np.zeros(3))
            model.insert_fractions(new, k)
            self._graph.push_back(factors)
            self._isam.update(factors, new)
            self._added += 1

    def estimate(self, body: bool = True) -> Calibration:
        self._add_rests()
        if self._model is None or not self._added:
            cal = Calibration(self.name, TriadModel.unknown(), TriadModel.unknown(),
                              gravity_mps2=self.meta.gravity_mps2)
            cal.set_unobservable({"sensors": "no rest completed yet"})
            return cal
        site = self.site()  # the noise from every segment so far: relinearise every factor
        force = not (np.array_equal(site.arw, self._model.problem.site.arw)
                     and np.array_equal(site.vrw, self._model.problem.site.vrw))
        self._model.problem.site = site
        it = Iterations(f"{self.name}: iSAM2", StoppingRule(CONVERGED_SIGMA, ESTIMATE_STEPS))
        while it.running():
            before = self._isam.calculateEstimate()
            params = gtsam.ISAM2UpdateParams()
            params.force_relinearize = force
            self._isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), params)
            force = False
            after = self._isam.calculateEstimate()
            keys = [P_KEY, *[attitude_key(k) for k in range(self._added)]]
            step = np.concatenate([after.atVector(k) - before.atVector(k) for k in keys])
            sig = np.concatenate([np.sqrt(np.diag(self._isam.marginalCovariance(k)))
                                  for k in keys])
            it.step(step_sigma(step, sig))
        conv = it.record()
        values = self._isam.calculateEstimate()
        model = self._model
        p = values.atVector(P_KEY) * model.units
        cov = self._isam.marginalCovariance(P_KEY) * np.outer(model.units, model.units)
        # the broad priors' terms are below 1e-8 of chi2
        n = len(p) + 3 * self._added + (12 * self._added if model.rounded else 0)
        chi2 = Chi2(2.0 * self._graph.error(values), model.residual_count(self._added) - n)
        return _calibration(self, model.problem, p, cov, chi2, conv)


def _calibration(est: SystematicStream, problem: Problem, p: Array, cov: Array, chi2: Chi2,
                 conv: Convergence) -> Calibration:
    check = chi2_check(chi2)
    cov = cov * check.scale**2
    return est.mark_unseen(calibration_from(
        est.name, p, cov, est.layout, est.meta.gravity_mps2,
        {JOINT_FIT_KEY: check, "convergence": [conv],
         "systematic": {"sequence": sequence_summary(problem.seq)}}), cov)


__all__ = ["ATTITUDE_UNIT", "P_KEY", "SystematicGraphEstimator",
           "SystematicIncrementalGraphEstimator", "attitude_key", "key_units"]
