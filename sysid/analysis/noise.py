"""IMU noise identification from a rest: overlapping Allan deviations per axis, the fit of white
noise N, bias instability B and rate random walk K, the Allan plot, the ``sysid-noise/1``
document (``sysid noise``).

Allan variance model (IEEE Std 952-1997, annex C; El-Sheimy, Hou, Niu 2008)::

    AVAR(tau) = N^2 / tau + (2 ln 2 / pi) B^2 + K^2 tau / 3

N: white-noise density (the "angle / velocity random walk"; unit * sqrt(s), equal to the
unit/sqrt(Hz) density Kalibr and OpenVINS state); B: bias instability (unit; the flat floor
of the Allan deviation is 0.664 B); K: rate random walk (unit / sqrt(s), Kalibr's
``random_walk``). The deviations and their equivalent degrees of freedom come from
``allantools`` (``oadev``, ``edf_greenhall`` with the noise type of the dominant term at each
tau, ``confidence_interval``: chi-square, 68.3 %). The fit is a non-negative weighted least
squares on AVAR in the three squared coefficients (``scipy.optimize.nnls``): generalised,
with the covariance of the overlapping estimates at the fitted model (octave taus of one record
are strongly correlated; ``_avar_covariance``), started from a weighted fit. Each coefficient
has 2-sigma bounds on the squared scale, its sigma taken at the bound itself (``_bounds``); it
is ``resolved`` when its lower bound is above 0, else its upper bound stands in where a
positive figure is needed. docs/noise.md gives the bounds' measured coverage.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import nnls

from sysid.io.exports import ACCEL_RANDOM_WALK_KEY, GYRO_RANDOM_WALK_KEY, NOISE_FORMAT
from sysid.model.chunk import ACCEL_NOISE_KEY, GYRO_NOISE_KEY
from sysid.model.errors import CalibrationError, ConfigError
from sysid.model.frames import Array

#: AVAR of bias instability: C_B B^2 (IEEE 952 annex C).
C_B = 2.0 * math.log(2.0) / math.pi
#: Fewest samples for an Allan analysis (a dozen octaves of tau need far more).
MIN_SAMPLES = 64
TERMS = ("N", "B", "K")
#: allantools noise exponent alpha (frequency data) of each term's dominant region.
_ALPHA = (0, -1, -2)


@dataclass
class AllanCurve:
    """Overlapping Allan deviation of one axis: tau_s (m,), adev (m,), its 68.3 % confidence
    bounds lo, hi (m,), the equivalent degrees of freedom edf (m,)."""

    tau_s: Array
    adev: Array
    lo: Array
    hi: Array
    edf: Array


@dataclass
class AxisNoise:
    """The fitted N, B, K of one axis (unit*sqrt(s), unit, unit/sqrt(s)), their one-sigmas,
    whether each is resolved, the curve they were fitted to and its first tau fitted (s)."""

    N: float
    B: float
    K: float
    sigma: dict[str, float]
    resolved: dict[str, bool]
    curve: AllanCurve
    fit_from_tau_s: float = math.nan
    lower_bound: dict[str, float] = field(default_factory=dict)
    upper_bound: dict[str, float] = field(default_factory=dict)

    def upper(self, term: str) -> float:
        """The 2-sigma upper bound of N, B or K (``fit_allan``)."""
        return self.upper_bound[term]

    def lower(self, term: str) -> float:
        """The 2-sigma lower bound (0 where the term is not resolved)."""
        return self.lower_bound[term]

    def figure(self, term: str) -> float:
        """The value if resolved, else its 2-sigma upper bound (where a figure is needed)."""
        return getattr(self, term) if self.resolved[term] else self.upper(term)

    def model_adev(self, tau_s: ArrayLike) -> Array:
        t = np.asarray(tau_s, float)
        return np.sqrt(self.N**2 / t + C_B * self.B**2 + self.K**2 * t / 3.0)


def _allantools() -> Any:
    try:
        import allantools
    except ImportError:  # the extra is not installed
        raise ConfigError("the Allan deviation needs the noise extra: pip install "
                          "'sysid[noise]'") from None
    return allantools


def allan_curve(x: ArrayLike, rate_hz: float) -> AllanCurve:
    """Overlapping Allan deviation of the rate samples x (n,) at octave-spaced tau, with
    Greenhall's edf for white FM noise (refined by ``fit_allan``) and 68.3 % bounds."""
    allantools = _allantools()

    x = np.asarray(x, float)
    if x.ndim != 1 or len(x) < MIN_SAMPLES:
        raise CalibrationError(f"Allan deviation needs at least {MIN_SAMPLES} samples of one "
                               f"axis, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise CalibrationError("Allan deviation: the samples are not all finite")
    tau, adev, _, _ = allantools.oadev(x, rate=rate_hz, data_type="freq", taus="octave")
    tau, adev = np.asarray(tau, float), np.asarray(adev, float)
    keep = adev > 0
    if keep.sum() < 3:
        raise CalibrationError("Allan deviation: the rest shows no noise (a constant signal)")
    tau, adev = tau[keep], adev[keep]
    curve = AllanCurve(tau, adev, adev, adev, np.ones_like(tau))
    _set_edf(curve, len(x), rate_hz, np.zeros(len(tau), int))
    return curve


def _set_edf(curve: AllanCurve, n: int, rate_hz: float, alphas: np.ndarray) -> None:
    allantools = _allantools()

    m = np.rint(curve.tau_s * rate_hz).astype(int)
    edf = np.array([allantools.edf_greenhall(alpha=int(a), d=2, m=int(mi), N=n + 1,
                                             overlapping=True) for a, mi in zip(alphas, m,
                                                                                strict=True)])
    curve.edf = np.maximum(edf, 1.0)
    lo, hi = np.array([allantools.confidence_interval(d, e)
                       for d, e in zip(curve.adev, curve.edf, strict=True)]).T
    curve.lo, curve.hi = lo, hi


def _basis(tau: Array) -> Array:
    return np.column_stack([1.0 / tau, np.full_like(tau, C_B), tau / 3.0])


#: Octaves skipped past a hump at the shortest taus (the curve joins its -1/2 slope slowly).
HUMP_OCTAVES = 2


def fit_start(adev: Array) -> int:
    """Index of the first tau fitted. White noise peaks at the first tau: fit from there. A
    low-pass or sample-and-hold output (e.g. an accelerometer sampled slower than it is
    published) correlates neighbouring samples and bends the curve up at the shortest taus,
    where the three-term model does not apply: then start ``HUMP_OCTAVES`` past the largest
    deviation among the shorter half of the taus."""
    peak = int(np.argmax(adev[: max(len(adev) // 2, 1)]))
    return 0 if peak == 0 else min(peak + HUMP_OCTAVES, len(adev) - 3)


def fit_allan(curve: AllanCurve, n: int, rate_hz: float) -> AxisNoise:
    """Fit N, B, K to one axis's curve from ``fit_start`` on (module docstring); n: the
    samples behind it."""
    k0 = fit_start(curve.adev)
    X = _basis(curve.tau_s)[k0:]
    avar = curve.adev[k0:] ** 2
    ref = avar
    coef = np.zeros(3)
    for _ in range(2):  # weighted least squares: a start for the correlated fit
        w = np.sqrt(curve.edf[k0:] / 2.0) / ref
        coef, _ = nnls(X * w[:, None], avar * w)
        ref = np.maximum(X @ coef, 1e-300)
        _set_edf(curve, n, rate_hz, _alphas(curve.tau_s, coef))
    avar_cov = _AvarCovariance(curve.tau_s, n, rate_hz, k0)
    for _ in range(2):  # generalised least squares with the estimates' covariance
        L = np.linalg.cholesky(avar_cov(coef))
        coef, _ = nnls(np.linalg.solve(L, X), np.linalg.solve(L, avar))
    _set_edf(curve, n, rate_hz, _alphas(curve.tau_s, coef))
    cov = _coef_covariance(X, avar_cov(coef))
    sig2 = np.sqrt(np.clip(np.diag(cov), 0.0, None))  # one-sigma of N^2, B^2, K^2
    vals = np.sqrt(coef)
    sigma, resolved, lower, upper = {}, {}, {}, {}
    for k, t in enumerate(TERMS):
        lo2, hi2 = _bounds(k, X, avar_cov, coef)
        # sigma of the coefficient from that of its square (delta method; at 0 the square's)
        sigma[t] = float(sig2[k] / (2.0 * vals[k])) if vals[k] > 0 else math.inf
        sigma[t + "2"] = float(sig2[k])
        lower[t], upper[t] = math.sqrt(lo2), math.sqrt(hi2)
        resolved[t] = bool(lo2 > 0)
    return AxisNoise(float(vals[0]), float(vals[1]), float(vals[2]), sigma, resolved, curve,
                     float(curve.tau_s[k0]), lower, upper)


def _alphas(tau: Array, coef: Array) -> np.ndarray:
    """allantools' noise exponent of the term that dominates AVAR at each tau."""
    return np.array(_ALPHA)[np.argmax(_basis(tau) * coef[None, :], axis=1)]


class _AvarCovariance:
    """Covariance of the overlapping AVAR estimates at ``tau`` (m,) of n samples of a model
    ``coef`` = (N^2, B^2, K^2), shape (m, m) (``__call__``): each estimate's variance
    2 AVAR^2 / edf (Greenhall's edf of the dominant term) and the correlations between the taus
    from the spectral (Whittle) form of the estimates, AVAR(tau_i) ~ sum_f 2 H_i(f) P(f) / T
    with P the periodogram (var S^2), H = sin^4(pi f tau) / (pi f tau)^2, one-sided PSD S =
    2 N^2 + B^2 / (pi f) + K^2 / (2 pi^2 f^2). Octave taus of one record share most of its
    data: neighbouring estimates correlate 0.6-0.9, most at the longest taus, where K is read."""

    def __init__(self, tau: Array, n: int, rate_hz: float, k0: int = 0) -> None:
        """The covariance of the estimates at ``tau[k0:]`` (the sums cover every tau: the
        axes of a rest share them)."""
        self.f, M = _spectral_sums(tuple(map(float, tau)), n, rate_hz)
        self.M = M[:, k0:, k0:]
        self.tau, self.n = tau[k0:], n
        self.m = np.rint(self.tau * rate_hz).astype(int)
        self._edf: dict[tuple[int, int], float] = {}

    def edf(self, alpha: int, m: int) -> float:
        key = (alpha, m)
        if key not in self._edf:
            self._edf[key] = max(float(_allantools().edf_greenhall(
                alpha=alpha, d=2, m=m, N=self.n + 1, overlapping=True)), 1.0)
        return self._edf[key]

    def __call__(self, coef: Array) -> Array:
        f = self.f
        S = 2.0 * coef[0] + coef[1] / (math.pi * f) + coef[2] / (2.0 * math.pi**2 * f**2)
        C = np.tensordot(S**2, self.M, axes=1)
        d = np.sqrt(np.diag(C))
        R = C / np.outer(d, d)
        model = np.maximum(_basis(self.tau) @ coef, 1e-300)
        edf = np.array([self.edf(int(a), int(mi))
                        for a, mi in zip(_alphas(self.tau, coef), self.m, strict=True)])
        sd = model * np.sqrt(2.0 / edf)
        return R * np.outer(sd, sd) + np.diag(1e-12 * sd**2)


@functools.lru_cache(maxsize=2)  # the accelerometer's and the gyro's axes share one
def _spectral_sums(tau: tuple[float, ...], n: int, rate_hz: float) -> tuple[Array, Array]:
    """``_AvarCovariance``'s frequency bins of n samples: each bin's mean frequency (k,) and
    its sums of H_i H_j over the taus (k, m, m), read-only."""
    T = n / rate_hz
    f = np.arange(1, n // 2 + 1) / T
    x = math.pi * f[:, None] * np.asarray(tau)[None, :]
    G = np.sin(x) ** 4 / x**2  # (frequency, tau): a bin is a contiguous block of rows
    # the sum over frequencies in bins: every frequency up to the 512th, then 1% wide
    # bins (S varies by under 4% across one), each bin's sum of G_i G_j kept (m, m)
    edges = np.unique(np.concatenate([np.arange(min(512, len(f))), np.geomspace(
        min(512, len(f) - 1) or 1, len(f), 700).astype(int)]))
    edges = edges[edges < len(f)]
    bins = list(zip(edges, np.append(edges[1:], len(f)), strict=True))
    f_bins = np.array([f[a:b].mean() for a, b in bins])
    M = np.stack([G[a:b].T @ G[a:b] for a, b in bins])
    f_bins.flags.writeable = M.flags.writeable = False
    return f_bins, M


def _coef_covariance(X: Array, C: Array) -> Array:
    """Covariance (3, 3) of the GLS coefficients (N^2, B^2, K^2) for the estimates'
    covariance C."""
    Xw = np.linalg.solve(np.linalg.cholesky(C), X)
    return np.linalg.pinv(Xw.T @ Xw)


#: Bounds: +-2 sigma, the sigma taken at the bound (an estimate's spread grows with its value,
#: so a sigma taken at a low estimate gives an upper bound that falls short of the truth).
BOUND_SIGMAS = 2.0
_BOUND_ITERATIONS = 4


def _bounds(k: int, X: Array, cov: _AvarCovariance, coef: Array) -> tuple[float, float]:
    """(lower, upper) of the k-th squared coefficient: coef[k] -+ BOUND_SIGMAS sigma, each
    sigma evaluated at the model with coef[k] at that bound (fixed point), lower at least 0."""
    out = []
    for sign in (-1.0, 1.0):
        b = coef[k] + sign * BOUND_SIGMAS * math.sqrt(max(
            _coef_covariance(X, cov(coef))[k, k], 0.0))
        for _ in range(_BOUND_ITERATIONS):
            at = coef.copy()
            at[k] = max(b, 0.0)
            if sign < 0 and at[k] == 0.0:
                break
            b = coef[k] + sign * BOUND_SIGMAS * math.sqrt(max(
                _coef_covariance(X, cov(at))[k, k], 0.0))
        out.append(max(b, 0.0))
    return out[0], out[1]


@dataclass
class SensorNoise:
    """Three axes of one sensor (x, y, z of its frame) and the unit of its samples."""

    unit: str
    axes: list[AxisNoise]

    def rms(self, term: str, upper: bool = False) -> float:
        """The axes' root mean square of N, B or K (``upper``: unresolved ones at their bound)
        -- the one isotropic figure the estimators and VIO configurations take."""
        v = [a.figure(term) if upper else getattr(a, term) for a in self.axes]
        return float(np.sqrt(np.mean(np.square(v))))


@dataclass
class NoiseReport:
    """Noise of a rest: accelerometer and (optionally) gyro, the sample rate, the span used
    (t0, t1 in s), where the samples came from, and whether they are SI (``si``: m/s^2 and
    rad/s in the frame of the calibration used) or raw."""

    accel: SensorNoise
    gyro: SensorNoise | None
    rate_hz: float
    span_s: tuple[float, float]
    samples: int
    source: str
    si: bool
    notes: list[str] = field(default_factory=list)

    def document(self, curves: bool = True) -> dict[str, Any]:
        """The ``sysid-noise/1`` document: top-level sidecar keys (SI only) the estimators read
        and Kalibr's random walks, then per sensor and axis N, B, K (sigmas, resolved, and
        ``*_lower``, ``*_upper``: the 2-sigma bounds) and, with ``curves``,
        the Allan curves."""
        doc: dict[str, Any] = {"format": NOISE_FORMAT, "source": self.source,
                               "sample_rate_hz": self.rate_hz, "span_s": list(self.span_s),
                               "samples": self.samples, "si": self.si,
                               "model": "AVAR = N^2/tau + (2 ln2/pi) B^2 + K^2 tau/3 "
                                        "(IEEE 952); sidecar figures: RMS over the axes"}
        if self.si:
            doc[ACCEL_NOISE_KEY] = self.accel.rms("N")
            doc[ACCEL_RANDOM_WALK_KEY] = self.accel.rms("K", upper=True)
            if self.gyro is not None:
                doc[GYRO_NOISE_KEY] = self.gyro.rms("N")
                doc[GYRO_RANDOM_WALK_KEY] = self.gyro.rms("K", upper=True)
        for name, s in (("accel", self.accel), ("gyro", self.gyro)):
            if s is None:
                continue
            d: dict[str, Any] = {"unit": s.unit}
            for t in TERMS:
                d[t] = [getattr(a, t) for a in s.axes]
                d[f"{t}_sigma"] = [_finite(a.sigma[t]) for a in s.axes]
                d[f"{t}_resolved"] = [a.resolved[t] for a in s.axes]
                d[f"{t}_lower"] = [a.lower(t) for a in s.axes]
                d[f"{t}_upper"] = [a.upper(t) for a in s.axes]
            d["fit_from_tau_s"] = [a.fit_from_tau_s for a in s.axes]
            if curves:
                d["tau_s"] = s.axes[0].curve.tau_s.tolist()
                for key in ("adev", "lo", "hi"):
                    d[key] = [getattr(a.curve, key).tolist() for a in s.axes]
            doc[name] = d
        if self.notes:
            doc["notes"] = list(self.notes)
        return doc

    def summary(self) -> str:
        """Per axis N, B, K with one-sigma ('<' marks an unresolved figure: its bound)."""
        span = f", {self.span_s[0]:.2f} .. {self.span_s[1]:.2f} s" \
            if all(map(math.isfinite, self.span_s)) else ""
        lines = [f"{self.samples} samples at {self.rate_hz:.4g} Hz{span}",
                 f"{'sensor':<7}{'axis':>5}{'N unit*sqrt(s)':>24}{'B unit':>24}"
                 f"{'K unit/sqrt(s)':>24}"]
        for name, s in (("accel", self.accel), ("gyro", self.gyro)):
            if s is None:
                continue
            for ax, a in zip("xyz", s.axes, strict=True):
                cells = []
                for t in TERMS:
                    if a.resolved[t]:
                        cells.append(f"{getattr(a, t):.4g} +- {a.sigma[t]:.2g}")
                    else:
                        cells.append(f"< {a.upper(t):.4g}")
                lines.append(f"{name:<7}{ax:>5}" + "".join(f"{c:>24}" for c in cells))
            taus = [f"{a.fit_from_tau_s:.3g}" for a in s.axes]
            starts = taus[0] if len(set(taus)) == 1 else " / ".join(taus) + " (x / y / z)"
            lines.append(f"{'':<7}{'':>5}  unit: {s.unit}; N, B, K fitted to the Allan "
                         f"deviation at averaging times of {starts} s and up")
        return "\n".join(lines + [f"note: {n}" for n in self.notes])


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def identify_noise(acc: ArrayLike, gyro: ArrayLike | None, rate_hz: float,
                   units: tuple[str, str] = ("m/s^2", "rad/s"), si: bool = True,
                   span_s: tuple[float, float] = (math.nan, math.nan),
                   source: str = "") -> NoiseReport:
    """Allan analysis of a rest: acc, gyro (n, 3) at rate_hz (each axis separately)."""
    a = np.asarray(acc, float)
    g = None if gyro is None else np.asarray(gyro, float)
    if a.ndim != 2 or a.shape[1] != 3 or (g is not None and g.shape != a.shape):
        raise CalibrationError(f"noise: acc and gyro must be (n, 3) of one length, got "
                               f"{a.shape} and {None if g is None else g.shape}")
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise CalibrationError(f"noise: sample rate {rate_hz!r} Hz is not positive")

    def sensor(x: Array, unit: str) -> SensorNoise:
        return SensorNoise(unit, [fit_allan(allan_curve(c, rate_hz), len(c), rate_hz)
                                  for c in x.T])

    report = NoiseReport(sensor(a, units[0]), None if g is None else sensor(g, units[1]),
                         float(rate_hz), (float(span_s[0]), float(span_s[1])), len(a), source, si)
    for name, s in (("accel", report.accel), ("gyro", report.gyro)):
        if s is not None and not all(ax.resolved["K"] for ax in s.axes):
            report.notes.append(f"{name}: random walk K not resolved on every axis (rest of "
                                f"{len(a) / rate_hz:.0f} s); its 2-sigma bound is reported")
    return report


def rest_span(t_s: ArrayLike, acc: ArrayLike, gyro: ArrayLike | None = None) -> slice:
    """The samples of the longest static interval ``sysid.fieldlogs.detect.detect_static``
    finds with its default settings (noise reference: the quietest windows): the initial rest
    of a log that starts with one, else its longest pose. acc, gyro: (n, 3), any unit."""
    from sysid.fieldlogs.detect import detect_static

    intervals = detect_static(t_s, acc, gyro).intervals
    if not intervals:
        raise CalibrationError("noise: the static detector finds no rest in the log: give "
                               "--span T0:T1")
    iv = max(intervals, key=lambda v: v.duration_s)
    return slice(iv.start, iv.stop)


def simulate_noise(rng: np.random.Generator, n: int, rate_hz: float, N: float, B: float,
                   K: float) -> Array:
    """n rate samples (n,) of white noise N, flicker noise B and rate random walk K.

    White: N sqrt(rate) per sample. Flicker: white noise shaped by FFT to the two-sided PSD
    ``B^2 / (2 pi f)`` (IEEE 952 C.1). Random walk: cumulative sum of K sqrt(dt) steps."""
    dt = 1.0 / rate_hz
    white = N * math.sqrt(rate_hz) * rng.standard_normal(n)
    f = np.fft.rfftfreq(n, dt)
    shape = np.zeros_like(f)
    shape[1:] = np.sqrt(B**2 / (2.0 * math.pi * f[1:]) * rate_hz)
    flicker = np.fft.irfft(np.fft.rfft(rng.standard_normal(n)) * shape, n)
    walk = np.cumsum(K * math.sqrt(dt) * rng.standard_normal(n))
    return white + flicker + walk


def plot_allan(report: NoiseReport, path: str | Path) -> Path:
    """The Allan deviations with their 68.3 % bounds, the fitted model and its three slopes
    (-1/2: N at tau = 1 s; 0: 0.664 B; +1/2: K at tau = 3 s), one panel per sensor (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sensors = [(n, s) for n, s in (("accelerometer", report.accel), ("gyro", report.gyro))
               if s is not None]
    fig, axs = plt.subplots(1, len(sensors), figsize=(6.5 * len(sensors), 5), squeeze=False)
    colors = ("tab:red", "tab:green", "tab:blue")
    for ax, (name, s) in zip(axs[0], sensors, strict=True):
        for k, (a, c) in enumerate(zip(s.axes, colors, strict=True)):
            cv = a.curve
            ax.fill_between(cv.tau_s, cv.lo, cv.hi, color=c, alpha=0.15, lw=0)
            ax.loglog(cv.tau_s, cv.adev, "o", ms=3, color=c, label=f"{'xyz'[k]}")
            t = np.geomspace(cv.tau_s[0], cv.tau_s[-1], 200)
            ax.loglog(t, a.model_adev(t), "-", color=c, lw=1)
            if a.N > 0:
                ax.loglog(t, a.N / np.sqrt(t), ":", color=c, lw=0.8)
            if a.B > 0:
                ax.loglog(t, np.full_like(t, math.sqrt(C_B) * a.B), "--", color=c, lw=0.8)
            if a.K > 0:
                ax.loglog(t, a.K * np.sqrt(t / 3.0), "-.", color=c, lw=0.8)
        ax.set_xlabel("tau (s)")
        ax.set_ylabel(f"Allan deviation ({s.unit})")
        ax.set_title(f"{name}: dots data (68% band), line fit; "
                     "slopes -1/2 N, 0 B, +1/2 K", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"{report.source}  ({report.samples} samples, {report.rate_hz:.4g} Hz)",
                 fontsize=9)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


__all__ = ["AllanCurve", "AxisNoise", "C_B", "NoiseReport", "SensorNoise", "allan_curve",
           "fit_allan", "identify_noise", "plot_allan", "rest_span", "simulate_noise"]
