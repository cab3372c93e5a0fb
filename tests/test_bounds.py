"""``sysid.analysis.bounds`` against an independent numeric Fisher information.

The reference never touches the norm observation: each segment mean is modelled as
``x_i = T r0_i u_i + b`` with the direction u_i (two angles) a nuisance parameter, the Fisher
information of [p, angles] is taken by central differences of that forward model
(``TriadModel.apply``) under the segments' diagonal noise, and the bound on p is the p-block of
its inverse (the nuisance eliminated). To first order in the noise this equals the norm
observation's ``sum J^T J / (w^T Sigma w)``, so the two must agree closely.
"""

from __future__ import annotations

import numpy as np
import pytest

from sysid.analysis.bounds import simulator_bounds, triad_bounds
from sysid.model.chunk import RATE, STATIC
from sysid.model.earth import rate_norm
from sysid.model.sensors import TriadModel
from sysid.stream.segments import NoiseEstimate, SegmentArrays
from sysid.stream.simulate import paper2018_config, paper2018_simulator


def _direction(a: np.ndarray) -> np.ndarray:
    """Unit vectors from (azimuth, elevation), shape (n, 3)."""
    az, el = a[:, 0], a[:, 1]
    return np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def numeric_bound(truth: TriadModel, x: np.ndarray, r0: np.ndarray, var: np.ndarray) -> np.ndarray:
    """CRB of the 9 triad parameters from means x (n, 3) with per-axis variances var (n, 3)."""
    n = len(x)
    u = truth.compensate(x) / r0[:, None]
    angles = np.column_stack([np.arctan2(u[:, 1], u[:, 0]), np.arcsin(np.clip(u[:, 2], -1, 1))])
    theta0 = np.concatenate([truth.to_vector(), angles.reshape(-1)])

    def model(theta: np.ndarray) -> np.ndarray:
        tri = TriadModel.from_vector(theta[:9])
        return tri.apply(r0[:, None] * _direction(theta[9:].reshape(n, 2))).reshape(-1)

    J = np.empty((3 * n, len(theta0)))
    for k in range(len(theta0)):
        h = 1e-6 * max(1.0, abs(theta0[k])) if k >= 9 else 1e-7 * max(1e-3, abs(theta0[k]))
        e = np.zeros_like(theta0)
        e[k] = h
        J[:, k] = (model(theta0 + e) - model(theta0 - e)) / (2 * h)
    F = J.T @ (J / var.reshape(-1)[:, None])
    return np.linalg.inv(F)[:9, :9]


@pytest.fixture(scope="module")
def quiet():
    """Noise-free segment means of the paper's session (1' angle errors move the positions),
    with the variances of the paper's noise densities."""
    from conftest import ideal_simulator

    sim = ideal_simulator()
    from sysid.stream.segments import segment_stats

    segs = segment_stats(sim.chunks(), sim.meta.sample_rate_hz)
    noise = paper2018_config().noise
    nm = NoiseEstimate.from_densities(noise.accel_density, noise.gyro_density, sim.meta)
    for s in segs:
        s.quantised = False
    return sim, SegmentArrays.from_stats(segs, sim.meta, nm)


def test_bounds_equal_an_independent_numeric_fisher_information(quiet):
    sim, seg = quiet
    cov_a, cov_g = triad_bounds(seg, sim.truth)
    st, rt = seg.mode == STATIC, seg.mode == RATE
    ref_a = numeric_bound(sim.truth.accel, seg.acc[st], np.full(st.sum(), sim.meta.gravity_mps2),
                          seg.acc_var[st])
    ref_g = numeric_bound(sim.truth.gyro, seg.gyro[rt],
                          rate_norm(seg.rate[rt], sim.meta.latitude_rad), seg.gyro_var[rt])
    for got, ref in ((cov_a, ref_a), (cov_g, ref_g)):
        s_got, s_ref = np.sqrt(np.diag(got)), np.sqrt(np.diag(ref))
        np.testing.assert_allclose(s_got, s_ref, rtol=2e-3)
        corr = got / np.outer(s_got, s_got) - ref / np.outer(s_ref, s_ref)
        assert np.max(np.abs(corr)) < 5e-3


def test_bounds_scale_with_the_noise_and_match_the_documented_figures():
    """docs/method.md: accelerometer dK 7.1e-6, bias 5.0e-6 g (one sigma, default plan; its
    gyro figures, dK 2.0e-7 and bias 5.0e-3 deg/h, are low: the bound and the Monte Carlo
    spread agree on 2.3-2.7e-7 and 6.4-6.9e-3); the bound is linear in the noise density."""
    sim = paper2018_simulator(np.random.default_rng(0))
    b = simulator_bounds(sim)
    assert b["accel.dKx"] == pytest.approx(7.1e-6, rel=0.1)
    assert b["accel.bx"] == pytest.approx(5.0e-6, rel=0.1)
    # without quantisation (1/6 count^2 per sum, which does not scale) the bound is linear
    c = sim.config
    b1, b3 = (simulator_bounds(paper2018_simulator(
        np.random.default_rng(0), quantise=False, noise=type(c.noise)(
            k * c.noise.accel_density, k * c.noise.gyro_density))) for k in (1, 3))
    for name in ("accel.dKx", "accel.zy", "gyro.dKx", "gyro.bz"):
        assert b3[name] / b1[name] == pytest.approx(3.0, rel=1e-9), name
    # with it, the accelerometer's (a 10 s sum: 1.1 counts of noise, 0.41 of quantisation) less
    assert 2.7 < simulator_bounds(paper2018_simulator(np.random.default_rng(0), noise=type(
        c.noise)(3 * c.noise.accel_density, 3 * c.noise.gyro_density)))["accel.dKx"] \
        / b["accel.dKx"] < 2.95
