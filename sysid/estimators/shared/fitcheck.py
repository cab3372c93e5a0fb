"""Fit checks: do a fit's residuals agree with the noise model? ``chi2_check`` is the one test
(chi-square with the noise stated, F with the noise estimated from the data) and gives the
Birge ratio by which the fit's sigmas are scaled when the data scatter more than the model says;
``pooled_noise_dof`` is the noise's degrees of freedom for a fit whose residuals carry several
noise estimates.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from sysid.io.calibration import FitCheck
from sysid.model.frames import Array

#: significance of the noise-model test (each tail); a chi2 in the upper tail scales the sigmas
NOISE_TEST_P = 0.01


class FitStatistic(Protocol):
    """What ``chi2_check`` reads of a fit: its chi2 (None when not computed) and its dof."""

    @property
    def chi2(self) -> float | None: ...

    @property
    def dof(self) -> int: ...


def chi2_check(fit: FitStatistic, noise_dof: int = 0) -> FitCheck:
    """Do a fit's residuals agree with the noise model? ``fit.chi2`` of the residuals normalised
    by the model's noise, ``fit.dof`` their degrees of freedom (positions - unknowns). Noise
    stated (``noise_dof = 0``) chi2 ~ chi-square(dof); with the noise estimated from the data
    on ``noise_dof`` degrees of freedom, chi2 / dof ~ F(dof, noise_dof). Two-sided test at
    ``NOISE_TEST_P`` per tail. In the upper tail the data scatter more than the model says (a
    drifting bias, unmodelled noise): a warning, and ``scale`` is the Birge ratio
    sqrt(chi2 / dof) by which the sigmas are inflated; otherwise ``scale`` is 1 (scaling
    whenever chi2 > dof would cost 7% of sigma at 5 dof on data that fit)."""
    dof = int(fit.dof)
    chi2 = None if fit.chi2 is None else float(fit.chi2)
    untested = FitCheck(chi2, dof, noise_dof=int(noise_dof))
    if chi2 is None or dof <= 0 or not np.isfinite(chi2):
        return untested
    ratio = chi2 / dof
    if noise_dof > 0:
        from scipy import special  # fdtrc: the F tail without scipy.stats (0.4 s to import)

        p = float(special.fdtrc(dof, noise_dof, ratio))
    else:
        p = chi2_sf(chi2, dof)
    check = replace(untested, p_value=p, consistent=bool(NOISE_TEST_P < p < 1.0 - NOISE_TEST_P))
    if p <= NOISE_TEST_P:
        scale = float(np.sqrt(ratio))
        return replace(check, scale=scale, warning=(
            f"residuals disagree with the noise model: chi2 = {chi2:.3g} for {dof} dof (p = "
            f"{p:.2g}); sigmas scaled by the Birge ratio {scale:.3g}"))
    if p >= 1.0 - NOISE_TEST_P:
        return replace(check, warning=(
            f"residuals smaller than the noise model says: chi2 = {chi2:.3g} for {dof} dof (p = "
            f"{1.0 - p:.2g} low tail); the stated noise may be too large"))
    return check


def chi2_sf(chi2: float, dof: int) -> float:
    """P(X > chi2) for X ~ chi-square(dof): the regularised upper incomplete gamma
    Q(dof / 2, chi2 / 2), by its series below dof / 2 + 1 and its continued fraction (modified
    Lentz) above, as in Numerical Recipes 6.2. Relative to scipy's chdtrc within 1e-13 up to
    100 dof, 1e-10 at 1e5 (the rounding of lgamma); chdtrc costs 0.3 s to import
    (scipy.special) on a path that needs nothing else of scipy."""
    a, x = 0.5 * dof, 0.5 * chi2
    if x <= 0.0:
        return 1.0
    front = math.exp(a * math.log(x) - x - math.lgamma(a))
    if x < a + 1.0:  # P(a, x) = front * sum_n x^n / (a (a + 1) ... (a + n))
        term = total = 1.0 / a
        n = a
        while term > 1e-17 * total:
            n += 1.0
            term *= x / n
            total += term
        return max(0.0, 1.0 - front * total)
    tiny = 1e-300
    b = x + 1.0 - a
    c, d = 1.0 / tiny, 1.0 / b
    h = d
    for i in range(1, 100_000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = b + an / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        if abs(d * c - 1.0) < 1e-16:
            break
    return front * h


def pooled_noise_dof(shares: ArrayLike, dofs: ArrayLike) -> int:
    """Degrees of freedom of a residual variance that mixes several noise estimates (the
    Welch-Satterthwaite approximation): ``shares`` (k,) the fraction of the variance each
    noise contributes, ``dofs`` (k,) each estimate's degrees of freedom (0: stated, exact).
    ``(sum w)^2 / sum(w^2 / dof)`` over the estimated ones, ``round``ed; 0 (stated) when none
    is estimated or every share is zero. A share of stated noise adds variance without
    estimation error, so it raises the dof."""
    w, d = np.asarray(shares, float), np.asarray(dofs, float)
    est = (d > 0) & (w > 0)
    if not np.any(est):
        return 0
    return max(1, round(float(np.sum(w) ** 2 / np.sum(w[est] ** 2 / d[est]))))


def scaled_covariance(cov: Array, check: FitCheck) -> Array:
    """``cov`` inflated by the check's Birge ratio squared (unchanged when the fit agrees)."""
    return cov * check.scale ** 2
