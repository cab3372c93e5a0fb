"""Convergence: the one stopping rule of every iterative fit, its one refusal and its record.

The rule (``StoppingRule``): a fit has converged when its last step, measured in sigma units
(``step_sigma``: each parameter's step over the current estimate's one-sigma of that parameter,
the largest over the parameters), is at most ``tolerance_sigma``; it may take at most
``max_iterations`` iterations. Reaching the cap is the refusal: ``CalibrationError`` naming the
fit and its last step (``Convergence.message``). Every fit reports a ``Convergence`` record
(``sysid.io.calibration``), which the calibration document keeps in
``diagnostics["convergence"]`` (a list, one record per fit).

Use, for a fit that takes one step at a time::

    it = Iterations("accelerometer: Gauss-Newton", StoppingRule(1e-6, 30))
    while it.running():
        step, sigma = ...                    # one iteration: the step taken, the one-sigma
        it.step(step_sigma(step, sigma))     # of the estimate, both (n,) in the same units
    record = it.record()                     # Convergence; CalibrationError at the cap

or, for a solver that runs several iterations per call (a Levenberg-Marquardt library call),
``it.step(s, iterations=k)``. ``it.running()`` is False once the last step is within the
tolerance or the cap is reached. ``refusal(record)`` is the CalibrationError of a record that
did not converge (for a caller that collects the reason instead of raising it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from sysid.io.calibration import Convergence
from sysid.model.errors import CalibrationError, ConfigError

#: default tolerance: a step of 1e-3 sigma changes no reported digit (Gauss-Newton converges
#: quadratically: the error left after such a step is of order 1e-6 sigma)
TOLERANCE_SIGMA = 1e-3
#: default cap on the iterations of one fit
MAX_ITERATIONS = 50


@dataclass(frozen=True)
class StoppingRule:
    """When an iterative fit stops: its step in sigma units at most ``tolerance_sigma``
    (converged), or ``max_iterations`` iterations taken (refused)."""

    tolerance_sigma: float = TOLERANCE_SIGMA
    max_iterations: int = MAX_ITERATIONS

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tolerance_sigma) and self.tolerance_sigma > 0):
            raise ConfigError(f"tolerance_sigma must be finite and > 0, got "
                              f"{self.tolerance_sigma}")
        if int(self.max_iterations) < 1:
            raise ConfigError(f"max_iterations must be >= 1, got {self.max_iterations}")

    def converged(self, step_sigma: float) -> bool:
        return bool(step_sigma <= self.tolerance_sigma)


def step_sigma(step: ArrayLike, sigma: ArrayLike, floor: ArrayLike = 0.0) -> float:
    """A step in sigma units: ``max_i |step_i| / sigma_i`` over the parameters (step and sigma
    (n,), the same units). A step at most ``floor_i`` (scalar or (n,), the same units: the
    rounding floor of the parameter) counts as zero, so that a fit to noise-free data, whose
    sigmas are at that floor, converges. A NaN step, or a step over a zero sigma above the
    floor, is infinite."""
    step = np.abs(np.asarray(step, float)).reshape(-1)
    sigma = np.broadcast_to(np.asarray(sigma, float), step.shape)
    floor = np.broadcast_to(np.asarray(floor, float), step.shape)
    if step.size == 0:
        return 0.0
    if not np.all(np.isfinite(step)):
        return math.inf
    big = step > floor
    if not np.any(big):
        return 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = step[big] / sigma[big]
    ratio = np.where(np.isfinite(ratio), ratio, math.inf)
    return float(np.max(ratio))


def refusal(record: Convergence) -> CalibrationError:
    """The refusal of a fit that did not converge: names the fit, its iterations and last
    step."""
    return CalibrationError(record.message())


class Iterations:
    """The iterations of one fit under a ``StoppingRule`` (module docstring). ``what`` names
    the fit in its record and its refusal, e.g. ``"gyro: Gauss-Newton"``."""

    def __init__(self, what: str, rule: StoppingRule | None = None) -> None:
        self.what = what
        self.rule = rule or StoppingRule()
        self.iterations = 0
        self.last_step_sigma = math.inf

    @property
    def converged(self) -> bool:
        return self.rule.converged(self.last_step_sigma)

    def running(self) -> bool:
        """True while another iteration is due: not converged and under the cap."""
        return not self.converged and self.iterations < self.rule.max_iterations

    def step(self, step_sigma: float, iterations: int = 1) -> bool:
        """Count ``iterations`` iterations ending with a step of ``step_sigma``; True when it
        is within the tolerance."""
        self.iterations += int(iterations)
        self.last_step_sigma = float(step_sigma)
        return self.converged

    def record(self, refuse: bool = True) -> Convergence:
        """The fit's ``Convergence`` record; with ``refuse`` (default) a fit that did not
        converge raises its CalibrationError instead."""
        rec = Convergence(self.what, self.converged, self.iterations, self.last_step_sigma,
                          self.rule.tolerance_sigma)
        if refuse and not rec.converged:
            raise refusal(rec)
        return rec
