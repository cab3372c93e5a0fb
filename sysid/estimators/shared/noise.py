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
from sysid.model.chunk import SessionMeta
from sysid.model.errors import CalibrationError, ConfigError
from sysid.model.frames import Array
from sysid.model.units import ARCSEC
from sysid.stream.segments import NoiseEstimate, SegmentStats, estimate_jitter, estimate_noise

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


def noise_diagnostics(nm: NoiseEstimate, meta: SessionMeta,
                      weights: str = NOISE_WEIGHTS_FINAL) -> dict[str, Any]:
    """The document's ``diagnostics["noise"]``: source, weights and densities."""
    return {"source": nm.source, "weights": weights,
            "accel_density_mps2_sqrt_s": density(nm.acc_var, meta, "acc"),
            "gyro_density_radps_sqrt_s": density(nm.gyro_var, meta, "gyro")}
