"""The noise weights of a fit: the per-segment output noise, stated in the sidecar or estimated
from the data, and its densities as the calibration document records them.

``noise_for`` is the one rule for the noise source (``NOISE_SOURCES``); ``noise_or_reason`` is
the same for an estimate that may not be possible yet (a partial calibration mid-stream);
``noise_diagnostics`` is the document's ``diagnostics["noise"]``.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from sysid.io.calibration import NOISE_WEIGHTS_FINAL
from sysid.model.chunk import ACCEL_NOISE_KEY, GYRO_NOISE_KEY, SessionMeta
from sysid.model.errors import CalibrationError, ConfigError
from sysid.model.frames import Array
from sysid.model.units import ARCSEC
from sysid.stream.segments import NoiseEstimate, SegmentStats, estimate_jitter, estimate_noise

#: below this many degrees of freedom a noise from the data is said to be poorly determined
FEW_NOISE_DOF = 10
#: ``auto`` prefers the sidecar's densities when stated; ``data`` pools the within-segment
#: scatter; ``stated`` insists on the sidecar's
NOISE_SOURCES = ("auto", "data", "stated")


def check_noise_source(source: str) -> None:
    """Refuse an unknown noise source (an estimator option) with a ConfigError listing the
    choices."""
    if source not in NOISE_SOURCES:
        raise ConfigError(f"noise source must be one of {NOISE_SOURCES}, got {source!r}")


def noise_for(segments: list[SegmentStats], meta: SessionMeta,
              source: str = "auto") -> NoiseEstimate:
    """The noise model: densities stated in the sidecar (``stated``; ``auto`` prefers them when
    present) or the pooled within-segment scatter (``data``). The timing jitter is always
    estimated from the data. Raises CalibrationError when the source cannot give it."""
    check_noise_source(source)
    stated = meta.stated_noise
    if source == "stated" and stated is None:
        raise CalibrationError("noise 'stated': the sidecar states no noise densities")
    jitter = estimate_jitter(segments)
    if stated is not None and source in ("auto", "stated"):
        # with a jitter the weights change with the data: the filters re-weight at the end
        return replace(NoiseEstimate.from_densities(*stated, meta), jitter_var_s2=jitter,
                       source="stated, jitter from the data" if jitter else "stated")
    noise = estimate_noise(segments, jitter)
    if noise.acc_dof == 0 or noise.gyro_dof == 0:
        raise CalibrationError("noise: segments too short to estimate the noise from the data")
    return noise


def noise_or_reason(segments: list[SegmentStats], meta: SessionMeta,
                    source: str) -> tuple[NoiseEstimate | None, str]:
    """``noise_for``, or None and why not (the reason is "" when there is an estimate)."""
    try:
        return noise_for(segments, meta, source), ""
    except CalibrationError as exc:
        return None, str(exc)


def unknown_noise() -> NoiseEstimate:
    """A noise estimate with every variance NaN and no degrees of freedom (nothing known yet)."""
    return NoiseEstimate(np.full(3, np.nan), np.full(3, np.nan), 0, 0)


def density(var_counts2: Array, meta: SessionMeta, sensor: str) -> list[float]:
    """White-noise density per axis from the per-sample variance in pulses^2 (3,): m/s^2 sqrt(s)
    for ``sensor="acc"``, rad/s sqrt(s) for ``"gyro"``."""
    dt = 1.0 / meta.sample_rate_hz
    k = (meta.scale.accel_pps_per_g / meta.gravity_mps2 if sensor == "acc"
         else meta.scale.gyro_pulses_per_arcsec / ARCSEC)
    return (np.sqrt(var_counts2) / k / np.sqrt(dt)).tolist()


def noise_warnings(nm: NoiseEstimate) -> list[str]:
    """What a user should know of a noise taken from the data: a triad's white noise that the
    data determine on fewer than ``FEW_NOISE_DOF`` degrees of freedom (``estimate_noise``:
    the counter's quantisation, not the white noise, fills the within-segment scatter), and
    what it means for the sigmas (a variance on nu dof: its square root off by about
    1/sqrt(2 nu))."""
    out = []
    for name, dof, key in (("accelerometer", nm.acc_dof, ACCEL_NOISE_KEY),
                           ("gyro", nm.gyro_dof, GYRO_NOISE_KEY)):
        if nm.source == "data" and 0 < dof < FEW_NOISE_DOF:
            out.append(f"{name} white noise: the data determine it on {dof} degree"
                       f"{'s' if dof > 1 else ''} of freedom only (the counter's quantisation "
                       f"fills the scatter within each segment), so its sigmas are uncertain "
                       f"by about {100 / np.sqrt(2 * dof):.0f}%; state {key} in the sidecar, "
                       f"or give --noise FILE from `sysid noise` on a long rest")
    return out


def noise_diagnostics(nm: NoiseEstimate | None, meta: SessionMeta,
                      weights: str | None = NOISE_WEIGHTS_FINAL) -> dict[str, Any]:
    """The document's ``diagnostics["noise"]``: source, weights, densities, the degrees of
    freedom behind them (0: stated) and ``noise_warnings`` (None before there is a noise)."""
    if nm is None:
        return {"source": None, "weights": weights}
    return {"source": nm.source, "weights": weights,
            "accel_density_mps2_sqrt_s": density(nm.acc_var, meta, "acc"),
            "gyro_density_radps_sqrt_s": density(nm.gyro_var, meta, "gyro"),
            "dof": {"accel": int(nm.acc_dof), "gyro": int(nm.gyro_dof)},
            "warnings": noise_warnings(nm)}
