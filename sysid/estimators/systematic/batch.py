"""``systematic-batch``: one joint Gauss-Newton fit of the strapdown solution through every
motion and of every rest (``sequence.Problem``), accelerometer and gyro together, the rests'
attitudes as nuisance unknowns (left perturbations in n).

Unknowns: x = [dp (P), psi_0 .. psi_K-1 (3 each)]; every residual whitened by its noise
covariance; the step and its convergence measured in sigmas of the estimate. The covariance of
p is the inverse normal matrix's block, scaled by the Birge ratio when the residuals scatter
more than the noise model says (``chi2_check``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from sysid.estimators.shared.convergence import Iterations, StoppingRule, step_sigma
from sysid.estimators.shared.fitcheck import chi2_check
from sysid.estimators.systematic.base import Chi2, SolvedOnDemand
from sysid.estimators.systematic.result import calibration_from
from sysid.estimators.systematic.sequence import (
    Problem,
    determined_inverse,
    normal_equations,
    retract,
    sequence_summary,
    unknown_names,
)
from sysid.io.calibration import JOINT_FIT_KEY, Calibration, Convergence, FitCheck
from sysid.model.errors import CalibrationError
from sysid.model.frames import Array


@dataclass(frozen=True)
class Solution:
    """p (P,), the rests' attitudes C_n_b, the covariance of every unknown (p, the attitudes'
    corrections, the counter fractions; unscaled), the fit check, the convergence record."""

    p: Array
    attitudes: list[Array]
    covariance: Array
    check: FitCheck
    convergence: Convergence

    @property
    def scaled_p_covariance(self) -> Array:
        n = len(self.p)
        return self.covariance[:n, :n] * self.check.scale**2


def solve(problem: Problem, p0: Array, attitudes: list[Array] | None = None,
          rule: StoppingRule | None = None, what: str = "systematic-batch") -> Solution:
    """Gauss-Newton from p0 (and the attitudes, or those carried from the first rest); the
    shared stopping rule (``shared.convergence``), a CalibrationError at its cap."""
    p = np.array(p0, float)
    C = problem.initial_attitudes(p) if attitudes is None else list(attitudes)
    P, K, B = len(p), len(C), problem.boundaries
    q = np.zeros((B, 6))
    it = Iterations(f"{what}: Gauss-Newton", rule)
    names = unknown_names(problem.layout, K, B)
    while it.running():
        N, g, _, _ = normal_equations(problem, p, C, q)
        cov = determined_inverse(N, what, names)
        dx = -cov @ g
        p = p + dx[:P]
        C = retract(C, dx[P:P + 3 * K])
        q = q + dx[P + 3 * K:].reshape(B, 6)
        it.step(step_sigma(dx, np.sqrt(np.diag(cov))))
    record = it.record()
    N, g, chi2, m = normal_equations(problem, p, C, q)
    cov = determined_inverse(N, what, names)
    return Solution(p, C, cov, chi2_check(Chi2(chi2, m - len(g))), record)


class SystematicBatchEstimator(SolvedOnDemand):
    """The batch fit in the streaming protocol: samples are kept as rests and motions; the
    fit runs at ``estimate()`` over the rests completed so far (``SolvedOnDemand``)."""

    name = "systematic-batch"

    def _solve(self) -> Calibration:
        try:
            problem = Problem(self.sequence, self.layout, self.site())
            sol = solve(problem, self.start(), what=self.name)
            self.last_p = sol.p
        except CalibrationError as exc:
            return self.not_determined(exc)
        return self.mark_unseen(calibration_from(
            self.name, sol.p, sol.scaled_p_covariance, self.layout, self.meta.gravity_mps2,
            self._diagnostics(problem, sol)), sol.scaled_p_covariance)

    def _diagnostics(self, problem: Problem, sol: Solution) -> dict[str, Any]:
        return {JOINT_FIT_KEY: sol.check, "convergence": [sol.convergence],
                "systematic": {"sequence": sequence_summary(problem.seq),
                               "noise_density": {"arw_rad_sqrt_s": problem.site.arw.tolist(),
                                                 "vrw_mps_sqrt_s": problem.site.vrw.tolist(),
                                                 "source": self.options.noise}}}
