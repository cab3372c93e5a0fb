"""The Cramer-Rao bounds of both families for any plan and noise level: the norm observation
(``simulator_bounds``) and the systematic model (``systematic_bounds``).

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
from sysid.model.units import ARCSEC, DEG_PER_H
from sysid.stream.segments import NoiseEstimate, SegmentArrays, segment_stats
from sysid.stream.simulate import NoiseSpec, SimConfig, Simulator


def triad_bounds(seg: SegmentArrays, truth: ImuModel) -> tuple[Array, Array]:
    """CRB covariances (9x9, SI) of the accelerometer and gyro triads for these segments.

    ``seg`` carries the segment means and their variances (at the truth, noise-free means)."""
    st, rt = seg.mode == STATIC, seg.mode == RATE
    info_a = information(truth.accel.to_vector(), seg.acc[st], seg.acc_var[st])
    info_g = information(truth.gyro.to_vector(), seg.gyro[rt], seg.gyro_var[rt])
    return _inverse_or_nan(info_a), _inverse_or_nan(info_g)


def _inverse_or_nan(info: Array) -> Array:
    """The covariance of an information matrix; NaN where the plan does not determine the
    triad (no dwells, no rate runs, or too few directions)."""
    d = np.sqrt(np.diag(info))
    if not np.all(d > 0):
        return np.full(info.shape, np.nan)
    w = np.linalg.eigvalsh(info / np.outer(d, d))
    if w[0] <= w[-1] * 1e-12:
        return np.full(info.shape, np.nan)
    # inv is stubbed as floating[Any]; float64 in, float64 out (asarray does not copy)
    return np.asarray(np.linalg.inv(info), np.float64)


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


def systematic_bounds(sim: Simulator, extras: tuple[str, ...] = (),
                      seed: int = 0) -> dict[str, float]:
    """One-sigma CRB of the systematic model (``sysid.model.strapdown``: every rest and every
    motion between rests, the rests' attitudes unknown) for the session ``sim`` would produce,
    by the flat names of the calibration document (document units; the gyro triad in d and the
    body-frame M_g off-diagonals as the estimators report them). The information is taken on the
    noise-free session at the truth with ``sim``'s white-noise densities (quantisation is not in
    the model). NaN everywhere when the sequence does not determine every parameter."""
    from sysid.estimators.systematic.base import SystematicStream
    from sysid.estimators.systematic.result import calibration_from
    from sysid.estimators.systematic.sequence import (
        Problem,
        Site,
        determined_inverse,
        normal_equations,
        unknown_names,
    )
    from sysid.model.errors import CalibrationError
    from sysid.model.strapdown import Layout

    c = sim.config
    quiet = Simulator(sim.plan, sim.truth, sim.turntable,
                      SimConfig(**{**vars(c), "noise": NoiseSpec(), "quantise": False}),
                      np.random.default_rng(seed))
    meta: SessionMeta = quiet.meta
    stream = SystematicStream(meta, extras)
    for chunk in quiet.chunks():
        stream.update(chunk)
    stream.finish()
    layout = Layout(tuple(extras))
    site = Site.of(meta, np.full(3, c.noise.gyro_density), np.full(3, c.noise.accel_density))
    problem = Problem(stream.sequence, layout, site)
    p = truth_vector(sim.truth, layout)
    C = problem.initial_attitudes(p)
    try:
        cov = determined_inverse(normal_equations(problem, p, C)[0], "bound",
                                 unknown_names(layout, len(C)))
    except CalibrationError:
        return dict.fromkeys(SENSOR_PARAMETERS, float("nan"))
    cal = calibration_from("bound", p, cov[:layout.size, :layout.size], layout,
                           meta.gravity_mps2, {})
    return cal.sigmas()


def truth_vector(truth: ImuModel, layout) -> Array:
    """The systematic parameter vector p (``strapdown.Layout``, SI) of a SIMU truth."""
    ex = truth.accel_extras
    parts = {"quadratic": ex.quadratic_per_mps2, "lever_arms": ex.lever_arms_b_m[:2].ravel(),
             "time_offset": np.array([ex.time_offset_s])}
    return np.concatenate([truth.accel.to_vector(), (truth.gyro_matrix - np.eye(3)).ravel(),
                           truth.gyro.bias, *[parts[e] for e in layout.extras]])


#: The groups the bounds are summarised by: (label, document unit scale, flat names).
BOUND_GROUPS: tuple[tuple[str, float, tuple[str, ...]], ...] = (
    ("accel scale, ppm", 1e6, ("accel.dKx", "accel.dKy", "accel.dKz")),
    ("accel misalignment, arcsec", 1.0 / ARCSEC, ("accel.yx", "accel.zx", "accel.zy")),
    ("accel bias, ug", 1e6, ("accel.bx", "accel.by", "accel.bz")),
    ("gyro scale, ppm", 1e6, ("gyro.dKx", "gyro.dKy", "gyro.dKz")),
    ("gyro misalignment, arcsec", 1.0 / ARCSEC, ("gyro.yx", "gyro.zx", "gyro.zy")),
    ("gyro bias, deg/h", 1.0, ("gyro.bx", "gyro.by", "gyro.bz")),
)


def group_rms(values: dict[str, float]) -> list[float]:
    """The RMS of each ``BOUND_GROUPS`` group of flat values (document units), in the group's
    unit (NaN where any member is)."""
    return [float(np.sqrt(np.mean([values[n] ** 2 for n in names]))) * k
            for _, k, names in BOUND_GROUPS]


def plan_bounds_table(plan, arw_deg_per_sqrt_h: float = 0.001, vrw_ug_per_sqrt_hz: float = 10.0,
                      latitude_deg: float = 45.0, sample_rate_hz: float = 100.0) -> str:
    """Both families' bounds for ``plan`` with a nominal sensor on an ideal table, per
    ``BOUND_GROUPS`` group (RMS over its three parameters), as text."""
    from sysid.model.earth import normal_gravity_mps2
    from sysid.model.turntable import Turntable, TurntableErrors
    from sysid.model.units import DEG, HOUR

    g = normal_gravity_mps2(latitude_deg * DEG)
    noise = NoiseSpec(accel_density=vrw_ug_per_sqrt_hz * 1e-6 * g,
                      gyro_density=arw_deg_per_sqrt_h * DEG / np.sqrt(HOUR))
    sim = Simulator(plan, ImuModel(), Turntable(TurntableErrors(angle_error_rad=0.0)),
                    SimConfig(latitude_deg=latitude_deg, sample_rate_hz=sample_rate_hz,
                              noise=noise, quantise=False), np.random.default_rng(0))
    norm, sysb = group_rms(simulator_bounds(sim)), group_rms(systematic_bounds(sim))
    test_s = sum(s.duration_s for s in plan.steps)
    lines = [f"Cramer-Rao bound (1 sigma) at ARW {arw_deg_per_sqrt_h:g} deg/sqrt(h), VRW "
             f"{vrw_ug_per_sqrt_hz:g} ug/sqrt(Hz), {sample_rate_hz:g} Hz, latitude "
             f"{latitude_deg:g} deg, nominal sensor, ideal table ({test_s:.0f} s of dwells, "
             "runs and turns, moves not counted); RMS over each group's three parameters, "
             "'-': not determined by the plan",
             f"{'group':<28}{'norm observation':>18}{'systematic':>14}"]
    for (label, _, _), a, b in zip(BOUND_GROUPS, norm, sysb, strict=True):
        lines.append(f"{label:<28}{_cell(a):>18}{_cell(b):>14}")
    return "\n".join(lines)


def _cell(x: float) -> str:
    return "-" if not np.isfinite(x) else f"{x:.3g}"
