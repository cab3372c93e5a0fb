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


def unstated_session(seed: int, plan: str = "paper2018"):
    """(meta, chunks) of a session whose sidecar states no noise densities (the estimators
    estimate the noise from the data) and whose truth is a random draw (seeded) from the
    datasheet priors, mounting angles 3e-3 rad: not the defaults the code was tuned on."""
    import dataclasses

    from sysid.model.chunk import ACCEL_NOISE_KEY, GYRO_NOISE_KEY
    from sysid.model.sensors import ImuModel, ImuPrior

    rng = np.random.default_rng(seed)
    prior = ImuPrior()
    truth = ImuModel(prior.accel.draw(rng), prior.gyro.draw(rng), rng.normal(0, 3e-3, 3),
                     rng.normal(0, 3e-3, 3))
    sim = paper2018_simulator(rng, truth=truth, plan=plan)
    extra = {k: v for k, v in sim.meta.extra.items() if k not in (ACCEL_NOISE_KEY,
                                                                   GYRO_NOISE_KEY)}
    meta = dataclasses.replace(sim.meta, extra=extra)
    assert meta.stated_noise is None
    return meta, list(sim.chunks(5000))


@pytest.fixture(scope="session", params=[(0, "paper2018"), (1, "paper2018"),
                                         (2, "dodecahedron20")], ids=lambda p: f"{p[1]}-{p[0]}")
def unstated(request):
    """An unstated-noise, random-truth session and its norm-exact calibration."""
    from sysid.estimators import make_estimator
    from sysid.estimators.runner import run_estimator

    meta, chunks = unstated_session(*request.param)
    ref = run_estimator(make_estimator("norm-exact", meta), chunks, guard=False).calibration
    return meta, chunks, ref


def pytest_terminal_summary(terminalreporter, config) -> None:
    """The shuffled order's seed, also under -q (pytest-randomly prints it in the header)."""
    if config.pluginmanager.hasplugin("randomly") and getattr(config.option, "randomly_seed",
                                                             None) is not None:
        seed = config.option.randomly_seed
        terminalreporter.write_line(f"test order shuffled by pytest-randomly, seed {seed}; "
                                    f"replay: python -m pytest --randomly-seed={seed}")
