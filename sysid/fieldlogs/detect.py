"""Static intervals of an unlabelled log: where the IMU stood still.

Isolated spikes are first replaced by a short moving median (a Hampel filter over ``SPIKE_S``
either side: a motion, which that median follows, stays). Then a moving-variance test: the
variance about the moving mean over ``window_s``, in units of the noise reference, must stay
below ``threshold`` times its median over the reference, for the accelerometer and the gyro;
and the gyro's moving mean must stay near the reference mean, within a few sigmas or 1 % of
the log's peak rate (rejects constant-rate rotations, which pass a variance test).
``margin_s`` is trimmed from both ends and intervals shorter than ``min_static_s`` dropped.

The noise reference is the initial rest (its first ``rest_s`` seconds) when ``rest_s`` is given,
else the quietest ``QUIET_FRACTION`` of the log's windows (a log of short hand-placed poses has
no long rest; its poses are as quiet as a rest). Settings left at None adapt to the sample rate
(``StaticConfig.resolve``): a window of ``AUTO_WINDOW_S`` but at least ``MIN_WINDOW_SAMPLES``
samples, a margin of half a window, and poses down to ``AUTO_MIN_STATIC_S``. What was chosen
is returned (``Detection.settings``) for the CLI to print and the document to store.

Limitation: outputs so coarsely quantised that the counter step dominates the noise (a pulse
counter read every few pulses) make the variance test unreliable, as their quantisation
variance depends on each pose's fractional count rate; average such a log to a lower rate first.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from sysid.model.errors import CalibrationError
from sysid.model.frames import Array

#: Fraction of the windows, the quietest, that set the noise reference without a rest period.
QUIET_FRACTION = 0.1
AUTO_WINDOW_S = 0.5
MIN_WINDOW_SAMPLES = 10
AUTO_MIN_STATIC_S = 1.0
AUTO_THRESHOLD_RANGE = (4.0, 20.0)
#: Half-width of the despiking median, s, at least 2 samples (shorter bursts are spikes).
SPIKE_S = 0.025


@dataclass(frozen=True)
class StaticConfig:
    """Settings of the static-interval detector (times in s; None: chosen from the data).

    rest_s: the initial rest period that sets the noise reference (None: the quietest
    windows); window_s: moving window; threshold: allowed ratio of the moving variance
    (reference-noise units, mean over the axes) to its median over the reference (None: per
    sensor, ``auto_threshold``);
    rate_k, rate_fraction: the gyro's moving mean must stay within rate_k per-sample sigmas of
    the reference mean, or within rate_fraction of the log's peak rate (its 99.9th
    percentile), whichever is larger;
    margin_s: trimmed from both ends of an interval; min_static_s: shortest interval kept.
    """

    rest_s: float | None = None
    window_s: float | None = None
    threshold: float | None = None
    rate_k: float = 3.0
    rate_fraction: float = 0.01
    margin_s: float | None = None
    min_static_s: float | None = None

    def resolve(self, rate_hz: float) -> StaticConfig:
        """The settings with every None chosen for a log sampled at rate_hz."""
        w = self.window_s if self.window_s is not None else max(
            AUTO_WINDOW_S, MIN_WINDOW_SAMPLES / rate_hz)
        return replace(self, window_s=w,
                       margin_s=self.margin_s if self.margin_s is not None else 0.5 * w,
                       min_static_s=self.min_static_s if self.min_static_s is not None
                       else AUTO_MIN_STATIC_S)


@dataclass(frozen=True)
class StaticInterval:
    """Samples [start, stop) of a static interval and its time span (t_start_s is the time
    before its first sample, t_end_s its last sample's time)."""

    start: int
    stop: int
    t_start_s: float
    t_end_s: float

    @property
    def duration_s(self) -> float:
        return self.t_end_s - self.t_start_s

    @property
    def n(self) -> int:
        return self.stop - self.start


@dataclass
class Detection:
    """Per-sample static flags (n,), the intervals, and the settings used (with the sample
    rate, the noise reference and its per-sample sigmas)."""

    flags: np.ndarray
    intervals: list[StaticInterval]
    settings: dict[str, Any]


def sample_intervals(t_s: Array) -> Array:
    """Per-sample interval dt_k = t_k - t_(k-1), the first one the median interval, s."""
    dt = np.diff(t_s)
    return np.concatenate(([np.median(dt)], dt))


def moving_mean(x: Array, w: int) -> Array:
    """Centred moving mean over w samples along axis 0 (edges repeated), by cumulative sums."""
    pad = np.concatenate([np.repeat(x[:1], w // 2, 0), x, np.repeat(x[-1:], (w - 1) // 2, 0)])
    c = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(pad, axis=0)])
    return (c[w:] - c[:-w]) / w


def moving_median(x: Array, half: int) -> Array:
    """Centred moving median over 2 half + 1 samples along axis 0 (edges repeated), (n, 3)."""
    pad = np.concatenate([np.repeat(x[:1], half, 0), x, np.repeat(x[-1:], half, 0)])
    stack = np.stack([pad[k:k + len(x)] for k in range(2 * half + 1)])
    return np.partition(stack, half, axis=0)[half]


def despike(x: Array, half: int, sigma: Array, k: float = 6.0) -> Array:
    """Hampel filter: samples further than k sigmas (per axis, (3,)) from the centred moving
    median over 2 half + 1 samples are replaced by that median; returns the despiked x."""
    med = moving_median(x, half)
    return np.where(np.abs(x - med) > k * sigma, med, x)


def reference_sigma(x: Array, w: int, ref: np.ndarray) -> Array:
    """Per-axis per-sample noise sigma (3,): the median moving variance over the reference."""
    sigma = np.sqrt(np.median(_moving_var(x, w)[1][ref], axis=0))
    if np.any(sigma <= 0):
        raise CalibrationError("the noise reference shows no noise on some axis (a constant "
                               "or clipped signal?)")
    return sigma


def _moving_var(x: Array, w: int) -> tuple[Array, Array]:
    mean = moving_mean(x, w)
    return mean, moving_mean((x - mean) ** 2, w)


def auto_threshold(z: Array) -> float:
    """Threshold on the normalised moving variance z (n,) between the quiet and the moving
    samples: the geometric mean of the reference level (1) and Otsu's cut of log z (the split
    of its histogram that maximises the between-class variance), within
    ``AUTO_THRESHOLD_RANGE``. Hand-placed poses are noisier than a rest on a bench (the T265's
    poses by 5x); the cut follows the gap between them and the motions."""
    lz = np.log10(np.maximum(z, 1e-12))
    h, e = np.histogram(lz, bins=200)
    c, p = 0.5 * (e[:-1] + e[1:]), h / h.sum()
    w0, m = np.cumsum(p), np.cumsum(p * c)
    between = (m[-1] * w0 - m) ** 2 / np.maximum(w0 * (1.0 - w0), 1e-12)
    lo, hi = AUTO_THRESHOLD_RANGE
    return float(np.clip(10 ** (0.5 * c[int(np.argmax(between))]), lo, hi))


def _quietest(signals: list[Array], w: int) -> np.ndarray:
    """Samples whose windows are among the quietest QUIET_FRACTION of the log: the moving
    variance of every axis of every sensor, each relative to its own low quantile, summed."""
    score = np.zeros(len(signals[0]))
    for x in signals:
        _, v = _moving_var(x, w)
        score += (v / np.maximum(np.quantile(v, QUIET_FRACTION, axis=0), 1e-300)).sum(axis=1)
    return score <= np.quantile(score, QUIET_FRACTION)


def detect_static(t_s: ArrayLike, acc: ArrayLike, gyro: ArrayLike | None = None,
                  config: StaticConfig = StaticConfig()) -> Detection:
    """Static intervals of a log (module docstring). acc, gyro: (n, 3) in any unit."""
    t = np.asarray(t_s, float)
    fs = 1.0 / float(np.median(np.diff(t)))
    cfg = config.resolve(fs)
    window_s, margin_s, min_static_s = cfg.window_s, cfg.margin_s, cfg.min_static_s
    assert window_s is not None and margin_s is not None and min_static_s is not None  # resolved
    w = max(int(round(window_s * fs)), 5)
    signals = [np.asarray(x, float) for x in ([acc] if gyro is None else [acc, gyro])]
    if cfg.rest_s is not None:
        ref = t <= t[0] + cfg.rest_s
        if ref.sum() < 2 * w:
            raise CalibrationError(f"the log is shorter than the rest period ({cfg.rest_s} s) "
                                   "plus a window")
        reference = f"initial rest, first {cfg.rest_s:g} s"
    else:
        if len(t) < 10 * w:
            raise CalibrationError(f"the log has {len(t)} samples, fewer than 10 windows of "
                                   f"{cfg.window_s:g} s: too short to find static poses")
        ref = _quietest(signals, w)
        reference = f"quietest {QUIET_FRACTION:.0%} of the {cfg.window_s:g} s windows"
    still = np.ones(len(t), bool)
    sigmas, thresholds = [], []
    for k, x in enumerate(signals):
        sigma = reference_sigma(x, w, ref)
        x = despike(x, max(2, int(round(SPIKE_S * fs))), sigma)
        sigmas.append(sigma.tolist())
        mean, var = _moving_var(x, w)
        z = (var / sigma**2).mean(1)
        z /= np.median(z[ref])
        thresholds.append(cfg.threshold if cfg.threshold is not None else auto_threshold(z))
        still &= z <= thresholds[-1]
        if k == 1:  # the gyro's moving mean stays near the reference's: no constant-rate turn
            dev = np.abs(mean - np.median(x[ref], axis=0))
            tol = np.maximum(cfg.rate_k * sigma,
                             cfg.rate_fraction * np.percentile(dev.max(axis=1), 99.9))
            still &= np.all(dev <= tol, axis=1)
    edges = np.diff(np.concatenate(([0], still.astype(np.int8), [0])))
    margin = int(round(margin_s * fs))
    dt = sample_intervals(t)
    out = []
    for lo, hi in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True):
        lo, hi = lo + (margin if lo > 0 else 0), hi - (margin if hi < len(t) else 0)
        if hi - lo < 2:
            continue
        iv = StaticInterval(int(lo), int(hi), float(t[lo] - dt[lo]), float(t[hi - 1]))
        if iv.duration_s >= min_static_s:
            out.append(iv)
    if cfg.rest_s is not None:
        half_rest = cfg.rest_s / 2
        if not out or out[0].t_start_s > t[0] + half_rest or out[0].duration_s < half_rest:
            raise CalibrationError(f"the log does not start at rest: no static interval of "
                                   f"{half_rest:g} s or more begins in its first {half_rest:g} "
                                   "s (leave --rest-s unset to take the noise from the "
                                   "quietest windows)")
    if not out:
        raise CalibrationError(f"no static interval of {cfg.min_static_s:g} s or more found "
                               f"(window {cfg.window_s:g} s, thresholds {thresholds}): "
                               "try --min-static-s, --window-s or --threshold")
    flags = np.zeros(len(t), bool)
    for iv in out:
        flags[iv.start:iv.stop] = True
    settings = {**asdict(cfg), "thresholds": dict(zip(("accel", "gyro"), thresholds,
                                                                   strict=False)),
                "rate_hz": fs, "window_samples": w, "noise_reference": reference,
                "noise_sigma_per_sample": {"accel": sigmas[0]} | (
                    {"gyro": sigmas[1]} if len(sigmas) > 1 else {})}
    return Detection(flags, out, settings)


def format_intervals(intervals: list[StaticInterval]) -> str:
    """Text table: how many static intervals, and where."""
    lines = [f"{len(intervals)} static intervals:",
             f"{'#':>4}{'start s':>10}{'end s':>10}{'duration s':>12}{'samples':>9}"]
    for k, iv in enumerate(intervals):
        lines.append(f"{k:>4}{iv.t_start_s:>10.2f}{iv.t_end_s:>10.2f}{iv.duration_s:>12.2f}"
                     f"{iv.n:>9}")
    return "\n".join(lines)


__all__ = ["AUTO_MIN_STATIC_S", "AUTO_THRESHOLD_RANGE", "AUTO_WINDOW_S", "QUIET_FRACTION",
           "SPIKE_S", "Detection", "StaticConfig", "StaticInterval", "auto_threshold", "despike",
           "detect_static", "format_intervals", "moving_mean", "moving_median",
           "reference_sigma", "sample_intervals"]
