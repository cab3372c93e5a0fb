"""Shared fixtures: simulated sessions (seeded) reused across test modules.

Every sysid module and example script is imported here, before any test runs: Hypothesis
mixes constants it finds in the loaded local modules into its draws, so with lazy imports the
draws of a fuzz test would depend on which tests ran before it. With everything loaded up
front they depend only on the test itself, in any order (``pytest-randomly`` shuffles the
order; ``-p no:randomly`` keeps the file order; ``--randomly-seed=N`` replays).
"""

from __future__ import annotations

import importlib
import importlib.util
import pkgutil
import sys
from pathlib import Path

import numpy as np
import pytest

import sysid
from sysid.model.turntable import Turntable, TurntableErrors
from sysid.stream.segments import segment_stats
from sysid.stream.simulate import NoiseSpec, SimConfig, Simulator, paper2018_simulator


def _load_everything() -> None:
    for info in pkgutil.walk_packages(sysid.__path__, "sysid."):
        if not info.name.endswith("__main__"):
            importlib.import_module(info.name)
    for path in sorted((Path(__file__).resolve().parent.parent / "examples").glob("*.py")):
        name = f"examples_{path.stem}"  # the names tests/test_examples.py loads them under
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)


_load_everything()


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


def pytest_terminal_summary(terminalreporter, config) -> None:
    """The shuffled order's seed, also under -q (pytest-randomly prints it in the header)."""
    if config.pluginmanager.hasplugin("randomly") and getattr(config.option, "randomly_seed",
                                                             None) is not None:
        seed = config.option.randomly_seed
        terminalreporter.write_line(f"test order shuffled by pytest-randomly, seed {seed}; "
                                    f"replay: python -m pytest --randomly-seed={seed}")
