"""Sensor noise for the simulator: the spec (``NoiseSpec``) and its streaming generator.

Every process is stated per output in SI units, in the name: the white noise is the velocity
random walk (accelerometer, m/s^2 sqrt(s) = m/s/sqrt(s)) and the angle random walk (gyro,
rad/s sqrt(s) = rad/sqrt(s)); on top of it, each off by default (zero):

- bias instability (flicker, the Allan floor): a sum of first-order Gauss-Markov processes with
  correlation times log-spaced over ``bias_instability_band_s``, two per decade, whose summed
  two-sided rate PSD is B^2 / (2 pi f) inside the band (IEEE Std 952 form, in which the white
  rate PSD is N^2); the overlapping Allan deviation then bottoms out at 0.664 B (measured
  0.65-0.66 B at 30 s with the default band) for averaging times well inside the band;
- rate random walk (bias random walk K): the bias integrates white noise, continuous across
  segments, sigma K sqrt(t) after t seconds;
- a temperature drift: the temperature ramps at ``temperature_rate_K_per_h`` from the start and
  each bias moves by its coefficient per kelvin (a scalar for all three axes, or one per axis);
- sample-time jitter: each sample boundary is off its nominal time by a Gaussian error of RMS
  ``sample_jitter_s`` (clipped at 3 sigma); the pulses count over the true intervals, the stamps
  say the nominal times;
- heavy tails: the white noise is Student-t with ``student_t_dof`` degrees of freedom, scaled
  to the same RMS (0 means Gaussian).

All biases equal the truth's at t = 0 (the drift processes start at zero there; the flicker
processes start from their stationary distribution). Randomness comes only from the Generator
passed in, drawn per plan step, so the output does not depend on the chunk size.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.signal import lfilter

from sysid.model.errors import ConfigError
from sysid.model.frames import Array
from sysid.model.units import DEG_PER_H

#: Flicker processes per decade of correlation time: the PSD ripple is a few percent at two.
FLICKER_PER_DECADE = 2

Triple = float | tuple[float, float, float]


@dataclass(frozen=True)
class NoiseSpec:
    """What the simulated sensors add to the ideal output (module docstring for each model).

    accel_density: velocity random walk, white accelerometer noise density, m/s^2 sqrt(s).
    gyro_density: angle random walk, white gyro noise density, rad/s sqrt(s) (= rad/sqrt(s)).
    *_bias_instability_*: flicker coefficient B, m/s^2 and rad/s.
    bias_instability_band_s: correlation times (shortest, longest) over which it is flicker, s.
    *_bias_rw_*: rate random walk K, m/s^2/sqrt(s) and rad/s/sqrt(s).
    temperature_rate_K_per_h: temperature ramp from the start, K/h.
    *_temp_coeff_*: bias change per kelvin, m/s^2/K and rad/s/K (scalar or per axis).
    sample_jitter_s: RMS error of each sample boundary's time, s.
    student_t_dof: degrees of freedom of the white noise (> 2), 0 for Gaussian.
    """

    accel_density: float = 0.0
    gyro_density: float = 0.0
    accel_bias_instability_mps2: float = 0.0
    gyro_bias_instability_radps: float = 0.0
    bias_instability_band_s: tuple[float, float] = (1.0, 1000.0)
    accel_bias_rw_mps2_per_sqrt_s: float = 0.0
    gyro_bias_rw_radps_per_sqrt_s: float = 0.0
    temperature_rate_K_per_h: float = 0.0
    accel_temp_coeff_mps2_per_K: Triple = 0.0
    gyro_temp_coeff_radps_per_K: Triple = 0.0
    sample_jitter_s: float = 0.0
    student_t_dof: float = 0.0

    def __post_init__(self) -> None:
        for name in ("accel_density", "gyro_density", "accel_bias_instability_mps2",
                     "gyro_bias_instability_radps", "accel_bias_rw_mps2_per_sqrt_s",
                     "gyro_bias_rw_radps_per_sqrt_s", "sample_jitter_s"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0.0):
                raise ConfigError(f"noise: {name} must be finite and >= 0, got {value}")
        lo, hi = self.bias_instability_band_s
        if not 0.0 < lo < hi < np.inf:
            raise ConfigError(f"noise: bias_instability_band_s must be 0 < shortest < longest, "
                              f"got {self.bias_instability_band_s}")
        if self.student_t_dof != 0.0 and not self.student_t_dof > 2.0:
            raise ConfigError(f"noise: student_t_dof must be > 2 (finite variance) or 0 for "
                              f"Gaussian, got {self.student_t_dof}")
        for name in ("temperature_rate_K_per_h", "accel_temp_coeff_mps2_per_K",
                     "gyro_temp_coeff_radps_per_K"):
            if not np.all(np.isfinite(getattr(self, name))) or np.shape(getattr(self, name)) \
                    not in ((), (3,)):
                raise ConfigError(f"noise: {name} must be finite, one value or three")

    @classmethod
    def position_sigma(cls, accel_g: float, accel_dwell_s: float, gyro_dph: float,
                       gyro_run_s: float, gravity_mps2: float, **others: Any) -> NoiseSpec:
        """White noise given as the sigma of a position's mean (the paper's reading): accel_g
        over a dwell of accel_dwell_s, gyro_dph (deg/h) over a rate run of gyro_run_s; the
        other fields as keywords."""
        return cls(accel_g * gravity_mps2 * np.sqrt(accel_dwell_s),
                   gyro_dph * DEG_PER_H * np.sqrt(gyro_run_s), **others)

    @property
    def jitter(self) -> bool:
        return self.sample_jitter_s > 0.0

    def flicker_taus_s(self) -> Array:
        """Correlation times of the bias-instability processes, s, shape (m,)."""
        lo, hi = self.bias_instability_band_s
        n = int(np.ceil(FLICKER_PER_DECADE * np.log10(hi / lo))) + 1
        return np.geomspace(lo, hi, n)


class _Triad:
    """The noise state of one triad (accel or gyro), advanced sample by sample."""

    def __init__(self, spec: NoiseSpec, density: float, instability: float, rw: float,
                 temp_coeff: Triple, rng: np.random.Generator) -> None:
        self.spec, self.density, self.rw, self.rng = spec, density, rw, rng
        self.temp_slope = np.broadcast_to(np.asarray(temp_coeff, float), (3,)) \
            * spec.temperature_rate_K_per_h / 3600.0  # bias units per s
        self.taus = spec.flicker_taus_s() if instability > 0 else np.zeros(0)
        # equal variance q per process: the two-sided PSDs 2 q T / (1 + (2 pi f T)^2), m per
        # e-fold of T, sum to q m / (2 f), = B^2 / (2 pi f) for q = B^2 / (pi m)
        m = FLICKER_PER_DECADE / np.log(10.0)
        self.gm_sigma = instability / np.sqrt(np.pi * m)
        self.gm = rng.standard_normal((len(self.taus), 3)) * self.gm_sigma
        self.walk = np.zeros(3)

    def white(self, shape: tuple[int, int]) -> Array:
        dof = self.spec.student_t_dof
        if dof == 0.0:
            return self.rng.standard_normal(shape)
        return self.rng.standard_t(dof, shape) * np.sqrt((dof - 2.0) / dof)

    def increments(self, tb: Array, dt_nominal: float) -> Array:
        """Integral of the added error over each sample interval, shape (n, 3), for sample
        boundaries tb (s, shape (n+1,)): the white part in m/s or rad and each bias times dt."""
        dt = np.diff(tb)
        n = len(dt)
        # drawn even at zero density, so adding a model leaves the other draws as they were
        out = self.white((n, 3)) * np.sqrt(dt)[:, None] * self.density
        if n == 0:
            return out
        if len(self.taus) or self.rw > 0.0:
            bias = np.zeros((n, 3))
            for i, tau in enumerate(self.taus):  # exact discretisation at the nominal rate
                phi = np.exp(-dt_nominal / tau)
                w = self.rng.standard_normal((n, 3)) * self.gm_sigma * np.sqrt(1.0 - phi**2)
                x, _ = lfilter([1.0], [1.0, -phi], w, axis=0, zi=phi * self.gm[i][None, :])
                bias += x
                self.gm[i] = x[-1]
            if self.rw > 0.0:
                walk = self.walk + np.cumsum(self.rng.standard_normal((n, 3))
                                             * (self.rw * np.sqrt(dt))[:, None], axis=0)
                bias += walk
                self.walk = walk[-1]
            out += bias * dt[:, None]
        if np.any(self.temp_slope):  # integral of slope * t over the interval
            out += np.outer(0.5 * (tb[1:] ** 2 - tb[:-1] ** 2), self.temp_slope)
        return out


class NoiseSource:
    """The streaming generator of a ``NoiseSpec``: call ``boundaries`` for the true sample
    boundaries of each piece, then ``accel`` and ``gyro`` for its error integrals."""

    def __init__(self, spec: NoiseSpec, dt_s: float, rng: np.random.Generator) -> None:
        self.spec, self.dt, self.rng = spec, dt_s, rng
        if 3 * spec.sample_jitter_s >= 0.5 * dt_s:
            raise ConfigError(f"noise: sample_jitter_s {spec.sample_jitter_s} s must be below "
                              f"a sixth of the sample interval ({dt_s / 6:.3g} s)")
        self.acc = _Triad(spec, spec.accel_density, spec.accel_bias_instability_mps2,
                          spec.accel_bias_rw_mps2_per_sqrt_s, spec.accel_temp_coeff_mps2_per_K,
                          rng)
        self.gyro = _Triad(spec, spec.gyro_density, spec.gyro_bias_instability_radps,
                           spec.gyro_bias_rw_radps_per_sqrt_s, spec.gyro_temp_coeff_radps_per_K,
                           rng)
        self._offset = 0.0  # time error of the last boundary, s (continuous across pieces)

    def boundaries(self, tb_nominal: Array) -> Array:
        """True sample boundaries for nominal ones (s, shape (n+1,)); the first shares the
        previous piece's last."""
        if not self.spec.jitter or len(tb_nominal) < 2:
            return tb_nominal + self._offset
        s = self.spec.sample_jitter_s
        e = np.clip(self.rng.standard_normal(len(tb_nominal) - 1) * s, -3 * s, 3 * s)
        off = np.concatenate([[self._offset], e])
        self._offset = float(e[-1])
        return tb_nominal + off
