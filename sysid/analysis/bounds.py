"""The Cramer-Rao bound of the norm observation for any plan and noise level.

The bound is the inverse Fisher information of the 9 parameters of each triad from the segment
means, at the truth: ``I = sum J_i^T J_i / var_i`` with J the norm residual's Jacobian
(``measurement.jacobians``) and ``var_i = w_i^T Sigma_i w_i`` the residual variance of segment i
(white noise plus the 1/6 count^2 of quantisation when the counts are integers).
"""

from __future__ import annotations

import numpy as np

from sysid.io.calibration import SENSOR_PARAMETERS
from sysid.model.chunk import RATE, STATIC, SessionMeta
from sysid.model.frames import Array
from sysid.model.observation import information
from sysid.model.sensors import ImuModel
from sysid.model.units import DEG_PER_H
from sysid.stream.segments import NoiseEstimate, SegmentArrays, segment_stats
from sysid.stream.simulate import NoiseSpec, SimConfig, Simulator


def triad_bounds(seg: SegmentArrays, truth: ImuModel) -> tuple[Array, Array]:
    """CRB covariances (9x9, SI) of the accelerometer and gyro triads for these segments.

    ``seg`` carries the segment means and their variances (at the truth, noise-free means)."""
    st, rt = seg.mode == STATIC, seg.mode == RATE
    info_a = information(truth.accel.to_vector(), seg.acc[st], seg.acc_var[st])
    info_g = information(truth.gyro.to_vector(), seg.gyro[rt], seg.gyro_var[rt])
    # inv is stubbed as floating[Any]; float64 in, float64 out (asarray does not copy)
    return np.asarray(np.linalg.inv(info_a), np.float64), np.asarray(np.linalg.inv(info_g),
                                                                      np.float64)


def simulator_bounds(sim: Simulator, seed: int = 0) -> dict[str, float]:
    """One-sigma CRB of the 18 sensor parameters (document units, flat names) for the session
    that ``sim`` would produce: its plan, truth, turntable and noise densities. ``seed`` draws
    the angular-position errors (the geometry) of the noise-free session the bound is taken on."""
    c = sim.config
    quiet = Simulator(sim.plan, sim.truth, sim.turntable,
                      SimConfig(**{**vars(c), "noise": NoiseSpec(), "quantise": False}),
                      np.random.default_rng(seed))
    meta: SessionMeta = sim.meta
    segs = segment_stats(quiet.chunks(), meta.sample_rate_hz)
    for s in segs:
        s.quantised = c.quantise
    noise = NoiseEstimate.from_densities(c.noise.accel_density, c.noise.gyro_density, meta)
    seg = SegmentArrays.from_stats(segs, meta, noise)
    cov_a, cov_g = triad_bounds(seg, sim.truth)
    return bounds_by_name(cov_a, cov_g, meta.gravity_mps2)


def bounds_by_name(cov_a: Array, cov_g: Array, gravity_mps2: float) -> dict[str, float]:
    """Flat sensor-parameter names -> one-sigma in document units."""
    sa, sg = np.sqrt(np.diag(cov_a)), np.sqrt(np.diag(cov_g))
    sa[6:] /= gravity_mps2
    sg[6:] /= DEG_PER_H
    return dict(zip(SENSOR_PARAMETERS, np.concatenate([sa, sg]).tolist(), strict=True))
