"""The one stopping rule of the iterative fits (sysid.estimators.shared.convergence)."""

import math

import numpy as np
import pytest

from sysid.estimators.shared.convergence import Iterations, StoppingRule, refusal, step_sigma
from sysid.estimators.shared.lsq import gauss_newton
from sysid.model.errors import CalibrationError, ConfigError


def test_step_in_sigma_units_is_the_largest_ratio_and_ignores_the_rounding_floor():
    assert step_sigma([1e-3, -4e-3], [1.0, 2.0]) == pytest.approx(2e-3)
    assert step_sigma([1e-14, 1e-3], [1e-15, 1.0], floor=1e-13) == pytest.approx(1e-3)
    assert step_sigma([1e-14], [0.0], floor=1e-13) == 0.0
    assert step_sigma([1e-3], [0.0]) == math.inf
    assert step_sigma([np.nan], [1.0]) == math.inf


def test_iterations_stop_at_the_tolerance_or_refuse_at_the_cap():
    it = Iterations("demo: Newton", StoppingRule(1e-3, 3))
    for s in (1.0, 1e-2):
        assert it.running()
        it.step(s)
    it.step(5e-4)
    assert not it.running()
    rec = it.record()
    assert rec.converged and rec.iterations == 3 and rec.last_step_sigma == 5e-4
    it = Iterations("demo: Newton", StoppingRule(1e-3, 2))
    while it.running():
        it.step(0.5)
    assert it.iterations == 2
    msg = ("demo: Newton did not converge in 2 iterations (pending step 0.5 sigma, "
           "tolerance 0.001)")
    assert not it.record(refuse=False).converged
    assert str(refusal(it.record(refuse=False))) == msg
    with pytest.raises(CalibrationError) as exc:
        it.record()
    assert str(exc.value) == msg


def test_a_bad_rule_is_a_config_error():
    with pytest.raises(ConfigError, match="tolerance_sigma must be finite and > 0, got 0"):
        StoppingRule(0.0)
    with pytest.raises(ConfigError, match="max_iterations must be >= 1, got 0"):
        StoppingRule(1e-3, 0)


def test_gauss_newton_converges_and_refuses_at_its_cap():
    t = np.linspace(0.0, 1.0, 20)
    y = 2.0 * np.exp(-1.5 * t)

    def res(q, x):
        return (q[0] * np.exp(-q[1] * x) - y) / 1e-3

    q, rec = gauss_newton(res, np.array([1.0, 1.0]), t, what="decay: Gauss-Newton")
    assert q == pytest.approx([2.0, 1.5], abs=1e-9) and rec.converged and rec.iterations >= 3
    with pytest.raises(CalibrationError, match=r"^decay: Gauss-Newton did not converge in 1 "
                                               r"iterations \(pending step"):
        gauss_newton(res, np.array([1.0, 1.0]), t, max_iter=1, what="decay: Gauss-Newton")
