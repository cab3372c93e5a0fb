"""Shared fixtures: simulated sessions (seeded) reused across test modules."""

from __future__ import annotations

import numpy as np
import pytest

from sysid.model.turntable import Turntable, TurntableErrors
from sysid.stream.segments import segment_stats
from sysid.stream.simulate import NoiseSpec, SimConfig, Simulator, paper2018_simulator


def ideal_simulator(plan: str = "paper2018", seed: int = 0, **config) -> Simulator:
    """paper2018 truth on an error-free turntable, no noise, no quantisation."""
    sim = paper2018_simulator(np.random.default_rng(seed), plan=plan)
    cfg = SimConfig(**{**vars(sim.config), "noise": NoiseSpec(), "quantise": False, **config})
    return Simulator(sim.plan, sim.truth, Turntable(TurntableErrors()), cfg,
                     np.random.default_rng(seed))


@pytest.fixture(scope="session")
def paper_session():
    """(simulator, segment statistics) of the default paper2018 session, seed 0."""
    sim = paper2018_simulator(np.random.default_rng(0))
    return sim, segment_stats(sim.chunks(), sim.meta.sample_rate_hz)


@pytest.fixture(scope="session")
def ideal_session():
    sim = ideal_simulator()
    return sim, segment_stats(sim.chunks(), sim.meta.sample_rate_hz)
