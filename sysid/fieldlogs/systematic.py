"""The systematic methods of ``sysid calibrate-log``: an unlabelled log through the
navigation-error family (``sysid.estimators.systematic``), as ``methods.Method``s.

The log becomes a sysid stream: a ``SessionMeta`` (the sample rate from the time stamps, the
site's latitude and gravity, no plan) with a ``PulseScale`` for which one pulse is
``PULSE_SI`` of an SI increment (1e-9 m/s of delta-v, 1e-9 rad of delta-theta), and chunks
whose samples are static inside the detected intervals (segment: the interval's index) and
moves elsewhere (segment -1). The commanded angles are zero: these estimators do not read
them. The estimator runs under the stream guard (which checks the rests: a spike there is
replaced, reported under ``diagnostics["faults"]``) and the final checks
(``runner.run_estimator``).

The whole log is at hand, so its white-noise densities are estimated once, from the pooled
scatter of all its static intervals (``shared.noise.noise_for``, source ``data``), and stated
in the metadata: every method weights by the same densities (the filter and iSAM2 would
otherwise weight by the rests seen when they start), so they differ by their solvers only.

The systematic model linearises about a unit scale, so a log in raw counts is refused (give
it in SI units), and so is ``--fix`` (the estimators hold no parameter), a log without a
gyro, and a clock gap in a motion (a gap at rest only shortens the rest's mean).
"""

from __future__ import annotations

from collections.abc import Iterator
from functools import partial

import numpy as np

from sysid.estimators import SYSTEMATIC_METHODS, make_estimator
from sysid.estimators.runner import run_estimator, segment_pass
from sysid.estimators.shared.noise import noise_for
from sysid.estimators.systematic.base import densities
from sysid.fieldlogs.detect import sample_intervals
from sysid.fieldlogs.methods import LogData
from sysid.io.calibration import Calibration
from sysid.model.chunk import (
    ACCEL_NOISE_KEY,
    GYRO_NOISE_KEY,
    MOVE,
    STATIC,
    Chunk,
    SessionMeta,
)
from sysid.model.errors import CalibrationError, ConfigError
from sysid.model.sensors import PulseScale
from sysid.model.units import ARCSEC

#: the noise source recorded in ``diagnostics["systematic"]["noise_density"]``
LOG_NOISE_SOURCE = "stated from the pooled scatter of the log's static intervals"
#: SI increment per pulse (m/s of delta-v, rad of delta-theta): far below the noise of any
#: sample, so that the stream guard's floor of one pulse (its quantisation step) does not
#: blind its spike test (1 m/s per pulse would: a navigation-grade sample scatters by 1e-5 m/s)
PULSE_SI = 1e-9
#: samples per chunk fed to the estimator
CHUNK_SAMPLES = 10_000


def log_meta(data: LogData) -> SessionMeta:
    """The session metadata of a log in SI: 1/median sample interval, the site, a pulse
    scale of one pulse per ``PULSE_SI`` SI increment (accel pulses per (m/s^2 s) =
    1/PULSE_SI: accel_pps_per_g = g/PULSE_SI; gyro pulses per rad = 1/PULSE_SI:
    gyro_pulses_per_arcsec = one arcsec in rad / PULSE_SI), and the
    log's white-noise densities (``ACCEL_NOISE_KEY``, ``GYRO_NOISE_KEY``: the RMS over the
    axes of those of the pooled static scatter)."""
    rate_hz = 1.0 / float(np.median(np.diff(data.t_s)))
    scale = PulseScale(np.full(3, data.gravity_mps2 / PULSE_SI), np.full(3, ARCSEC / PULSE_SI))
    meta = SessionMeta(data.latitude_deg, data.gravity_mps2, rate_hz, scale,
                       description="unlabelled log (sysid calibrate-log)")
    arw, vrw = densities(noise_for(segment_pass(meta, log_chunks(data)).segments, meta,
                                   "data"), meta)
    meta.extra.update({ACCEL_NOISE_KEY: float(np.sqrt(np.mean(vrw**2))),
                       GYRO_NOISE_KEY: float(np.sqrt(np.mean(arw**2)))})
    return meta


def log_chunks(data: LogData, size: int = CHUNK_SAMPLES) -> Iterator[Chunk]:
    """The log as chunks of at most ``size`` samples: increments acc * dt (m/s) and
    gyro * dt (rad) per sample (``methods.LogData``) in pulses of ``PULSE_SI``; STATIC with
    the interval's index inside the detected intervals, MOVE with segment -1 elsewhere."""
    assert data.gyro is not None
    n = len(data.t_s)
    dt = sample_intervals(data.t_s)[:, None]
    segment = np.full(n, -1, np.int64)
    for k, iv in enumerate(data.intervals):
        segment[iv.start:iv.stop] = k
    mode = np.where(segment >= 0, STATIC, MOVE).astype(np.int8)
    zero = np.zeros(n)
    whole = Chunk(data.t_s, segment, mode, zero, zero, zero, zero, data.acc * dt / PULSE_SI,
                  data.gyro * dt / PULSE_SI)
    for a in range(0, n, size):
        yield whole[a:a + size]


def calibrate(data: LogData, method: str) -> Calibration:
    """Calibrate ``data`` with systematic ``method`` (a name of
    ``estimators.SYSTEMATIC_METHODS``), estimating the extras ``data.extras`` too."""
    if method not in SYSTEMATIC_METHODS:
        raise ConfigError(f"{method!r} is not a systematic method; choose from "
                          f"{', '.join(SYSTEMATIC_METHODS)}")
    if data.counts:
        raise CalibrationError(f"{method}: the systematic model linearises about a unit "
                               "scale: give the log in SI units (--accel-unit m/s^2 or g, "
                               "--gyro-unit rad/s or deg/s), not raw counts")
    if data.gyro is None:
        raise CalibrationError(f"{method}: needs a gyro log (--gyro)")
    moving = np.ones(len(data.t_s), bool)
    for iv in data.intervals:
        moving[iv.start:iv.stop] = False
    lost = np.flatnonzero(data.gaps & moving)
    if len(lost):
        raise CalibrationError(f"{method}: {len(lost)} clock gap(s) in the motions (the first "
                               f"before t = {data.t_s[lost[0]] - data.t_s[0]:.3f} s): the "
                               "strapdown solution through a motion needs every sample")
    if data.fixes:
        raise CalibrationError(f"{method}: cannot hold {', '.join(sorted(data.fixes))}: the "
                               "systematic methods estimate every parameter (drop --fix)")
    meta = log_meta(data)
    est = make_estimator(method, meta, extras=data.extras)
    cal = run_estimator(est, log_chunks(data)).calibration
    cal.diagnostics.setdefault("systematic", {})["noise_density"] = {
        "arw_rad_sqrt_s": [meta.extra[GYRO_NOISE_KEY]] * 3,
        "vrw_mps_sqrt_s": [meta.extra[ACCEL_NOISE_KEY]] * 3, "source": LOG_NOISE_SOURCE}
    return cal


batch = partial(calibrate, method="systematic-batch")
ekf = partial(calibrate, method="systematic-ekf")
graph = partial(calibrate, method="systematic-graph")
graph_incremental = partial(calibrate, method="systematic-graph-incremental")

__all__ = ["CHUNK_SAMPLES", "LOG_NOISE_SOURCE", "PULSE_SI", "batch", "calibrate", "ekf", "graph",
           "graph_incremental", "log_chunks", "log_meta"]
