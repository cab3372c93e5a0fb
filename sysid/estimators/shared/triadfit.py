"""``TriadFit``: one fitted triad, as every solver of the triad parameters returns it and the
frame unification and the calibration assembly consume it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sysid.io.calibration import Convergence
from sysid.model.frames import Array
from sysid.model.sensors import TriadModel


@dataclass
class TriadFit:
    """A fitted triad: model, covariance (9, 9) of its 9-vector (``sensors.TRIAD_PARAMS``
    order, SI), and the fit's statistics: ``residuals`` (n,) normalised by their sigma, ``chi2``
    their sum of squares on ``dof`` degrees of freedom (positions - unknowns); for an iterative
    fit its ``Convergence`` record."""

    model: TriadModel
    covariance: Array
    residuals: Array
    chi2: float
    dof: int
    iterations: int = 0
    convergence: Convergence | None = None

    @property
    def sigma(self) -> Array:
        """One-sigma of the 9-vector (9,)."""
        return np.sqrt(np.diag(self.covariance))
