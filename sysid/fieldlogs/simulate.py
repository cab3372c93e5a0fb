"""Unlabelled logs made by the simulator, with the truth that was dropped (for tests)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from sysid.fieldlogs.forms import CountsTriad
from sysid.model.frames import Array


@dataclass
class SimulatedLog:
    """An unlabelled log made by the simulator: times t_s (n,), acc and gyro (n, 3) as pulses
    per second (counts-like: accel ``accel_scale`` counts per m/s^2, gyro ``gyro_scale``
    counts per rad/s), and the labels that were dropped (``mode``, for checks only)."""

    t_s: Array
    acc: Array
    gyro: Array
    mode: np.ndarray
    sim: Any

    @property
    def accel_scale(self) -> Array:
        return self.sim.config.scale.accel_pps_per_g / self.sim.g

    @property
    def gyro_scale(self) -> Array:
        return self.sim.config.scale.gyro_pulses_per_rad()

    def truth(self, counts: bool = True) -> tuple[CountsTriad, CountsTriad]:
        """The true accelerometer and gyro in the model of this log's counts (or of the SI
        values ``acc / accel_scale``, ``gyro / gyro_scale``); b = the accelerometer frame."""
        tr = self.sim.truth
        ka = self.accel_scale if counts else np.ones(3)
        kg = self.gyro_scale if counts else np.ones(3)
        return (CountsTriad.from_matrix(np.diag(ka) @ tr.accel.T, ka * tr.accel.bias),
                CountsTriad.from_matrix(np.diag(kg) @ tr.gyro_matrix, kg * tr.gyro.bias))


def unlabelled_log(sim: Any) -> SimulatedLog:
    """The unlabelled log of a simulator's session (a ``stream.simulate.Simulator``: every
    plan, e.g. ``psins19_simulator``): the pulse increments over each sample interval as pulses
    per second, the labels dropped."""
    run = sim.run()
    dt = np.diff(run.t_s, prepend=0.0)
    return SimulatedLog(run.t_s, run.acc / dt[:, None], run.gyro / dt[:, None], run.mode, sim)


def simulated_log(rng: np.random.Generator, rest_s: float = 30.0, **sim_overrides: Any
                  ) -> SimulatedLog:
    """An unlabelled log from the paper2018 simulator: an initial rest of ``rest_s``, then the
    paper's plan (statics, moves between them, constant-rate outer-axis runs), labels
    dropped; ``sim_overrides`` go to ``paper2018_simulator`` (e.g. ``quantise=False``)."""
    from sysid.model.plans import Plan, Step, load_plan
    from sysid.stream.simulate import paper2018_simulator

    plan = load_plan("paper2018")
    plan = Plan(plan.name + "+rest", (Step("static", 0.0, 0.0, 0.0, dwell_s=rest_s),
                                      *plan.steps), plan.description)
    return unlabelled_log(paper2018_simulator(rng, plan=plan, **sim_overrides))


__all__ = ["SimulatedLog", "simulated_log", "unlabelled_log"]
