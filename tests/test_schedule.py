"""sysid.lab.schedule and ``sysid plan schedule``: the step table is the motion the simulator
makes (each step starts where the simulated session's segment does, to the samples' rounding
of every move), and its CSV reads back."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from sysid.cli.app import main
from sysid.lab.schedule import rest_to_rest_s, schedule
from sysid.model.errors import ConfigError
from sysid.model.plans import load_plan
from sysid.stream.simulate import paper2018_simulator


def test_rest_to_rest_is_a_trapezoid_or_a_triangle() -> None:
    assert rest_to_rest_s(90.0, 30.0, 30.0) == pytest.approx(90 / 30 + 1.0)
    assert rest_to_rest_s(-7.5, 30.0, 30.0) == pytest.approx(2 * np.sqrt(7.5 / 30))
    assert rest_to_rest_s(0.0, 30.0, 30.0) == 0.0


@pytest.mark.parametrize("plan", ["paper2018", "psins19"])
def test_the_schedule_is_the_simulated_motion(plan: str) -> None:
    sim = paper2018_simulator(np.random.default_rng(1), plan=plan)
    chunk = sim.run()
    rows = schedule(sim.plan)
    dt = 1.0 / sim.config.sample_rate_hz
    for k, r in enumerate(rows):
        first = np.flatnonzero(chunk.segment == k)[0]
        # every move is rounded to whole samples (half a sample each, four moves a step)
        assert abs(r.start_s - (chunk.t_s[first] - dt)) < 2 * dt * (k + 1)
        assert r.duration_s == pytest.approx(np.sum(chunk.segment == k) * dt, abs=dt)
        assert (r.turn != "") == (sim.plan.steps[k].mode == "turn")
        assert (r.middle_deg, r.inner_deg) == pytest.approx(
            (chunk.middle_deg[first], chunk.inner_deg[first]), abs=1e-9)
        # the simulator's spin-up is rounded to samples too: 0.1 deg at 10 deg/s, 30 deg/s^2
        assert abs((r.outer_deg - chunk.outer_deg[first] + 180) % 360 - 180) < 0.11


def test_plan_schedule_writes_the_csv(tmp_path, capsys) -> None:
    out = tmp_path / "schedule.csv"
    assert main(["plan", "schedule", "paper2018", "--slew-dps", "20", "--out", str(out)]) == 0
    assert "30 steps" in capsys.readouterr().out
    rows = list(csv.DictReader(out.open()))
    plan = load_plan("paper2018")
    assert [r["mode"] for r in rows] == [s.mode for s in plan.steps]
    assert [float(r["inner_deg"]) for r in rows] == [s.beta_deg for s in plan.steps]
    starts = [float(r["start_s"]) for r in rows]
    assert all(b > a for a, b in zip(starts, starts[1:], strict=False))
    assert float(rows[-1]["end_s"]) == pytest.approx(
        sum(float(r["slew_s"]) + float(r["duration_s"]) for r in rows))


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ConfigError, match="slew_dps must be > 0"):
        schedule(load_plan("paper2018"), slew_dps=0.0)
