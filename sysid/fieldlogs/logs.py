"""Unlabelled IMU logs: import, static-interval detection, and calibration without a turntable
(an accelerometer by the norm observation on the static poses, a gyro from the rotations between
them). The ``sysid calibrate-log`` command.

Input
    Plain-text or CSV logs, one sample per line: time (s, strictly increasing) and three axes.
    Fields are separated by whitespace, commas, semicolons or tabs; blank lines and lines
    starting with ``#`` or ``%`` are skipped; the first line may be a header (no numeric field).
    Values are SI (m/s^2, rad/s) or raw counts (``counts=True``). As for sessions, a value is
    read as the mean over the interval that ends at its time stamp. An accelerometer and a gyro
    log must have the same time stamps. Every defect raises ``SessionError`` with one line
    ``FILE:LINE: what is wrong``.

Static intervals
    Isolated spikes are first replaced by a short moving median (a Hampel filter over
    ``spike_s`` either side: a motion, which that median follows, stays). Then a moving-variance
    test: the variance about the moving mean over ``window_s``, in units of the noise of the
    initial rest period (the first ``rest_s`` seconds), must stay below ``threshold`` times its
    value at rest, for the accelerometer and the gyro; and the gyro's moving mean must stay
    near the rest mean, within a few rest sigmas or 1 % of the log's peak rate (rejects
    constant-rate rotations, which pass a variance test). ``margin_s`` is trimmed from both
    ends and intervals shorter than ``min_duration_s`` are dropped. The first interval is the
    rest. Spikes inside an interval are also left out of its mean (``interval_means``).
    Limitation: outputs so coarsely quantised that the counter step dominates the noise (a
    pulse counter read every few pulses) make the rest-relative variance test unreliable, as
    their quantisation variance depends on each pose's fractional count rate; average such a
    log to a lower rate first.

Raw-count model (what a ``counts=True`` calibration document states)
    ``c = D (I + L) C u + b_c``: u the input (specific force in m/s^2 in the body frame b, or
    the rate in rad/s in b), C a rotation (C_d_b for the gyro, identity for the
    accelerometer, whose axes define b), then the lower-triangular misalignment
    ``L = [[0,0,0],[yx,0,0],[zx,zy,0]]`` (rad), then the diagonal scale ``D`` (counts per
    m/s^2 or per rad/s; ``scale_counts_per_mps2``, ``scale_counts_per_radps``), then the bias
    ``b_c`` in counts (``bias_counts``). Dividing by D gives the toolkit's triad
    ``N = D^-1 c = T u + b`` with ``T = I + L``: the document's usual keys hold that triad
    (``scale_factor_error`` 0 by construction, its sigma the relative sigma of D;
    ``misalignment_rad`` = L; bias = D^-1 b_c) and ``body.gyro_matrix`` = ``(I + L_g) C_d_b``.
    ``model_matrix`` / ``lower_form`` convert to and from the full 3x3 matrix ``M = D (I+L) C``;
    ``upper_form`` / ``from_upper_form`` to and from the compensation form used by IMU-TK,
    ``u' = (I + U) K (c - b_c)`` with U strictly upper triangular, K diagonal (SI per count)
    and ``u' = R u`` in that form's own frame.

Accelerometer
    Each static interval's mean is one position. Counts are normalised by a sphere fit (centre
    and a common radius) so that the triad's dK and bias are small, fitted by
    ``estimators.triad.fit_norm_exact`` with the local gravity as the norm (eqs 3, 4; the
    measurement model of ``sysid.measurement``), noise from the within-interval scatter.

Gyro (no rate table)
    ``x = M w_b + b + G f_b``: M full (``= T_g C_d_b``, eq 24), G the g-sensitivity (on by
    default: a MEMS gyro's bias moves with attitude, by up to 0.16 (deg/s)/g on the Xsens
    recording, which alone turns 0.13 deg of direction residual into 0.5 deg). The rate
    compensated with (M, b, G; f from the calibrated accelerometer) is integrated over each
    motion between consecutive static poses (per-sample rotation vectors composed as
    quaternions); the rotation must carry pose i's calibrated gravity direction into pose
    i+1's. The static gyro means (the initial rest weighs most) fix b and G. The Earth rate is
    modelled at ``latitude`` (each pose's attitude is chained through the motions and
    re-levelled on its gravity direction; the initial heading is a nuisance parameter). Least
    squares by ``scipy.optimize.least_squares``; for raw counts the nominal scale comes from a
    one-dimensional search first. The covariance includes the accelerometer calibration's;
    both are scaled by chi2/dof when the residuals reject the noise model.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.ndimage import median_filter, uniform_filter1d
from scipy.optimize import least_squares, minimize_scalar
from scipy.spatial.transform import Rotation

from sysid.estimators.batch import chi2_check
from sysid.estimators.lsq import implicit_covariance, numeric_jacobian
from sysid.estimators.triad import TriadFit, fit_norm_exact
from sysid.io.atomic import atomic_open, atomic_write_text
from sysid.io.calibration import M_INDEX, M_KEYS, Calibration
from sysid.model.earth import earth_rate_n, normal_gravity_mps2
from sysid.model.errors import CalibrationError, ConfigError, SessionError
from sysid.model.frames import Array, lower_times_rotation, rot_z
from sysid.model.observation import residual
from sysid.model.sensors import MISALIGNMENT_INDEX, TriadModel
from sysid.model.units import DEG

LOG_COLUMNS = ("t", "x", "y", "z")
_SEPARATORS = b",;\t\r\v\f"
_SPACE, _NEWLINE = 32, 10
_MAX_FIELD = 64  # characters; no number is longer
_E_Z = np.array([0.0, 0.0, 1.0])

MODEL_COUNTS = ("c = D (I + L) C u + b_c: u in b (m/s^2 or rad/s); C = C_d_b (gyro), identity "
                "(accel); L = [[0,0,0],[yx,0,0],[zx,zy,0]] rad (lower triangular, applied "
                "after C); D = diag(scale_counts_per_mps2 | scale_counts_per_radps); b_c = "
                "bias_counts. The usual triad keys describe N = D^-1 c = (I + L) C u + D^-1 b_c "
                "(scale_factor_error 0 by construction; its sigma is the relative sigma of D); "
                "body.gyro_matrix = (I + L_g) C_d_b")


# ---------------------------------------------------------------------------------- reading


@dataclass
class ImuLog:
    """One sensor's log: sample times t_s (s, shape (n,)), values (n, 3) in the log's unit
    (SI or counts), and each sample's 1-based line in the file (for messages)."""

    path: Path
    t_s: Array
    values: Array
    lines: np.ndarray

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


def read_log(path: str | Path) -> ImuLog:
    """Read a ``t x y z`` log (any of the delimiters in the module docstring), vectorised."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise SessionError(f"{p}: log file not found") from None
    except OSError as e:
        raise SessionError(f"{p}: cannot read: {e.strerror}") from None
    raw = raw.removeprefix(b"\xef\xbb\xbf")
    buf = np.frombuffer(raw.translate(bytes.maketrans(_SEPARATORS, b" " * len(_SEPARATORS))),
                        np.uint8).copy()
    is_nl = buf == _NEWLINE
    is_sep = is_nl | (buf == _SPACE)
    line_of = np.cumsum(is_nl) - is_nl  # 0-based line of every byte
    n_lines = int(line_of[-1]) + 1 if len(buf) else 0
    starts = np.flatnonzero(~is_sep & np.concatenate(([True], is_sep[:-1])))
    tok_line = line_of[starts]
    fields = np.bincount(tok_line, minlength=n_lines)
    first = starts[np.diff(tok_line, prepend=-1) != 0]  # each line's first field
    data = fields > 0
    data[line_of[first][np.isin(buf[first], np.frombuffer(b"#%", np.uint8))]] = False
    data_lines = np.flatnonzero(data)
    if len(data_lines) and _is_header(_line_text(buf, is_nl, data_lines[0])):
        data[data_lines[0]] = False
        data_lines = data_lines[1:]
    if not len(data_lines):
        raise SessionError(f"{p}: empty log: no samples")
    bad = fields[data_lines] != len(LOG_COLUMNS)
    if bad.any():
        k = data_lines[bad.argmax()]
        raise SessionError(f"{p}:{k + 1}: found {fields[k]} fields, expected "
                           f"{len(LOG_COLUMNS)} ({' '.join(LOG_COLUMNS)})")
    sep = np.flatnonzero(is_sep)
    width = np.append(sep, len(buf))[np.searchsorted(sep, starts)] - starts
    long = (width > _MAX_FIELD) & data[tok_line]
    if long.any():  # a corrupt file: keep the token array small
        i = int(long.argmax())
        raise SessionError(f"{p}:{tok_line[i] + 1}: not a number: a field of {width[i]} "
                           "characters")
    buf[~data[line_of] & ~is_nl] = _SPACE  # blank the header and comments: split() sees data only
    tokens = np.array(buf.tobytes().split())
    try:
        values = tokens.astype(np.float64)
    except ValueError:
        j = _first_bad_token(tokens)
        k = data_lines[j // 4]
        raise SessionError(f"{p}:{k + 1}: column {LOG_COLUMNS[j % 4]!r}: not a number: "
                           f"{tokens[j].decode(errors='replace')!r}") from None
    values = values.reshape(-1, 4)
    lines = data_lines + 1
    finite = np.isfinite(values)
    if not finite.all():
        j = int(np.flatnonzero(~finite.ravel())[0])
        raise SessionError(f"{p}:{lines[j // 4]}: column {LOG_COLUMNS[j % 4]!r}: value "
                           f"{float(values.ravel()[j])!r} is not finite")
    t = values[:, 0]
    back = np.flatnonzero(np.diff(t) <= 0)
    if len(back):
        i = int(back[0]) + 1
        raise SessionError(f"{p}:{lines[i]}: time not strictly increasing: {float(t[i])!r} "
                           f"after {float(t[i - 1])!r} on line {lines[i - 1]}")
    return ImuLog(p, t.copy(), values[:, 1:].copy(), lines)


def _line_text(buf: np.ndarray, is_nl: np.ndarray, line: int) -> bytes:
    """The bytes of 0-based line ``line``."""
    nl = np.flatnonzero(is_nl)
    lo = int(nl[line - 1]) + 1 if line > 0 else 0
    hi = int(nl[line]) if line < len(nl) else len(buf)
    return buf[lo:hi].tobytes()


def _parses(s: bytes) -> bool:
    try:
        np.array([s]).astype(np.float64)
    except ValueError:
        return False
    return True


def _first_bad_token(tokens: np.ndarray, block: int = 1024) -> int:
    """Index of the first token that does not read as a number (vectorised per block)."""
    for lo in range(0, len(tokens), block):
        try:
            tokens[lo:lo + block].astype(np.float64)
        except ValueError:
            return lo + next(i for i, s in enumerate(tokens[lo:lo + block]) if not _parses(s))
    raise AssertionError("no bad token")


def _is_header(line: bytes) -> bool:
    """A header line has no field that reads as a number."""
    return not any(_parses(s) for s in line.split())


def read_logs(accel_path: str | Path, gyro_path: str | Path | None = None
              ) -> tuple[ImuLog, ImuLog | None]:
    """Read an accelerometer log and, optionally, a gyro log with the same time stamps (to 1 %
    of the sample interval)."""
    acc = read_log(accel_path)
    if gyro_path is None:
        return acc, None
    gyr = read_log(gyro_path)
    n = min(len(acc), len(gyr))
    tol = 0.01 * float(np.median(np.diff(acc.t_s))) if len(acc) > 1 else 1e-9
    off = np.flatnonzero(np.abs(acc.t_s[:n] - gyr.t_s[:n]) > tol)
    if len(off):
        i = int(off[0])
        raise SessionError(f"{gyr.path}:{gyr.lines[i]}: time {float(gyr.t_s[i])!r} does not "
                           f"match {acc.path}:{acc.lines[i]} ({float(acc.t_s[i])!r}): the accel "
                           "and gyro time stamps must match")
    if len(acc) != len(gyr):
        raise SessionError(f"{gyr.path}: {len(gyr)} samples, {acc.path} has {len(acc)}: the "
                           "accel and gyro time stamps must match")
    return acc, gyr


def write_log(path: str | Path, t_s: ArrayLike, values: ArrayLike, delimiter: str = " ",
              header: str | None = None) -> None:
    """Write a ``t x y z`` log atomically (17 significant digits, so a read gives back the
    same numbers)."""
    data = np.column_stack([np.asarray(t_s, float), np.asarray(values, float)])
    with atomic_open(path) as f:
        np.savetxt(f, data, fmt="%.17g", delimiter=delimiter,
                   header=header or "", comments="")


# ---------------------------------------------------------------------------------- static


@dataclass(frozen=True)
class StaticConfig:
    """Settings of the static-interval detector (times in s).

    rest_s: the initial rest period that sets the noise reference; window_s: moving window;
    threshold: allowed ratio of the moving variance (rest-noise units, mean over the axes) to
    its median over the rest period;
    rate_k, rate_fraction: the gyro's moving mean must stay within rate_k per-sample rest
    sigmas of the rest mean, or within rate_fraction of the log's peak rate (its 99.9th
    percentile: scale-free, and wide enough for the Earth-rate and g-sensitivity differences
    between poses of a gyro quieter than those), whichever is larger; spike_s: half-width of the
    despiking median (shorter bursts count as spikes);
    margin_s: trimmed from both ends of an interval; min_duration_s: shortest interval kept.
    """

    rest_s: float = 30.0
    window_s: float = 1.0
    threshold: float = 4.0
    rate_k: float = 3.0
    rate_fraction: float = 0.01
    spike_s: float = 0.1
    margin_s: float = 0.3
    min_duration_s: float = 2.0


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


def sample_intervals(t_s: Array) -> Array:
    """Per-sample interval dt_k = t_k - t_(k-1), the first one the median interval, s."""
    dt = np.diff(t_s)
    return np.concatenate(([np.median(dt)], dt))


def despike(x: Array, half: int, rest: np.ndarray, k: float = 6.0) -> tuple[Array, Array]:
    """Hampel filter: samples further than k robust rest sigmas from the centred moving median
    over 2 half + 1 samples are replaced by that median (isolated spikes go, motions, which
    the short median follows, stay). Returns the despiked x (n, 3) and the per-axis
    per-sample rest sigma (3,)."""
    med = np.column_stack([median_filter(c, size=2 * half + 1, mode="nearest") for c in x.T])
    dev = np.abs(x - med)
    sigma = np.median(dev[rest], axis=0) / 0.6745
    # a coarse counter (mostly one value at rest) has no median deviation: use the RMS
    sigma = np.where(sigma > 0, sigma, np.sqrt(np.mean(dev[rest] ** 2, axis=0)))
    if np.any(sigma <= 0):
        raise CalibrationError("the initial rest period shows no noise on some axis (a constant "
                               "or clipped signal?)")
    return np.where(dev > k * sigma, med, x), sigma


def detect_static(t_s: ArrayLike, acc: ArrayLike, gyro: ArrayLike | None = None,
                  config: StaticConfig = StaticConfig()
                  ) -> tuple[np.ndarray, list[StaticInterval]]:
    """Static intervals of a log: per-sample flags (n,) and the intervals, the first being the
    initial rest. acc, gyro: (n, 3) in any unit (SI or counts)."""
    t = np.asarray(t_s, float)
    fs = 1.0 / float(np.median(np.diff(t)))
    w = max(int(round(config.window_s * fs)), 5)
    rest = t <= t[0] + config.rest_s
    if rest.sum() < 2 * w:
        raise CalibrationError(f"the log is shorter than the rest period ({config.rest_s} s) "
                               "plus a window")
    half = max(int(round(config.spike_s * fs)), 2)
    still = np.ones(len(t), bool)
    for k, x in enumerate([acc] if gyro is None else [acc, gyro]):
        x, sigma = despike(np.asarray(x, float), half, rest)
        mean = uniform_filter1d(x, w, axis=0, mode="nearest")
        z = (uniform_filter1d((x - mean) ** 2, w, axis=0, mode="nearest") / sigma**2).mean(1)
        still &= z <= config.threshold * np.median(z[rest])
        if k == 1:  # the gyro's moving mean stays near the rest's: no constant-rate turn
            dev = np.abs(mean - np.median(x[rest], axis=0))
            tol = np.maximum(config.rate_k * sigma,
                             config.rate_fraction * np.percentile(dev.max(axis=1), 99.9))
            still &= np.all(dev <= tol, axis=1)
    edges = np.diff(np.concatenate(([0], still.astype(np.int8), [0])))
    margin = int(round(config.margin_s * fs))
    dt = sample_intervals(t)
    out = []
    for lo, hi in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True):
        lo, hi = lo + (margin if lo > 0 else 0), hi - (margin if hi < len(t) else 0)
        if hi - lo < 2:
            continue
        iv = StaticInterval(int(lo), int(hi), float(t[lo] - dt[lo]), float(t[hi - 1]))
        if iv.duration_s >= config.min_duration_s:
            out.append(iv)
    half_rest = config.rest_s / 2
    if not out or out[0].t_start_s > t[0] + half_rest or out[0].duration_s < half_rest:
        raise CalibrationError(f"the log does not start at rest: no static interval of "
                               f"{half_rest:g} s or more begins in its first {half_rest:g} s")
    flags = np.zeros(len(t), bool)
    for iv in out:
        flags[iv.start:iv.stop] = True
    return flags, out


def format_intervals(intervals: list[StaticInterval]) -> str:
    """Text summary: how many static intervals, and where."""
    lines = [f"{len(intervals)} static intervals (#0 is the initial rest):",
             f"{'#':>4}{'start s':>10}{'end s':>10}{'duration s':>12}{'samples':>9}"]
    for k, iv in enumerate(intervals):
        lines.append(f"{k:>4}{iv.t_start_s:>10.2f}{iv.t_end_s:>10.2f}{iv.duration_s:>12.2f}"
                     f"{iv.n:>9}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------- model forms


def _lower(mis: ArrayLike) -> Array:
    L = np.zeros((3, 3))
    for (i, j), m in zip(MISALIGNMENT_INDEX, np.asarray(mis, float), strict=True):
        L[i, j] = m
    return L


def model_matrix(scale: ArrayLike, misalignment: ArrayLike, rotation: ArrayLike | None = None
                 ) -> Array:
    """The full 3x3 matrix ``M = D (I + L) C`` of ``c = M u + b_c`` (counts per SI unit)."""
    C = np.eye(3) if rotation is None else np.asarray(rotation, float)
    return np.diag(np.asarray(scale, float)) @ (np.eye(3) + _lower(misalignment)) @ C


def lower_form(M: ArrayLike) -> tuple[Array, Array, Array]:
    """Split a full matrix into ``(D, L, C)``: diagonal scale (3,), misalignment (yx, zx, zy)
    and the rotation C (identity when M is lower triangular)."""
    T, C = lower_times_rotation(np.asarray(M, float))
    D = np.diag(T).copy()
    Ln = T / D[:, None]
    return D, np.array([Ln[i, j] for i, j in MISALIGNMENT_INDEX]), C


def upper_form(M: ArrayLike) -> tuple[Array, Array, Array]:
    """The compensation form ``u' = (I + U) K (c - b_c)``, ``u' = R u``: returns K (3,) (SI per
    count), U's (xy, xz, yz) entries and R (the rotation from b to that form's frame)."""
    Q, Rm = np.linalg.qr(np.linalg.inv(np.asarray(M, float)))  # M^-1 = Q Rm, Rm upper
    S = np.diag(np.sign(np.diag(Rm)))
    Q, Rm = Q @ S, S @ Rm
    if np.linalg.det(Q) < 0:
        raise ValueError("matrix has a negative determinant: not a scale and a rotation")
    K = np.diag(Rm).copy()
    U = Rm / K[None, :]
    return K, np.array([U[0, 1], U[0, 2], U[1, 2]]), Q.T


def from_upper_form(K: ArrayLike, U: ArrayLike, R: ArrayLike | None = None) -> Array:
    """The full matrix M of ``c = M u + b_c`` from the compensation form (see ``upper_form``)."""
    u01, u02, u12 = np.asarray(U, float)
    Up = np.array([[1.0, u01, u02], [0.0, 1.0, u12], [0.0, 0.0, 1.0]])
    Rm = np.eye(3) if R is None else np.asarray(R, float)
    return np.linalg.inv(Rm.T @ Up @ np.diag(np.asarray(K, float)))


@dataclass(frozen=True)
class CountsTriad:
    """One triad in the raw-count model ``c = D (I + L) C u + b_c`` (module docstring).

    scale: D, counts per SI unit, (3,); misalignment: (yx, zx, zy), rad; bias: b_c, counts;
    rotation: C (3, 3), identity for the accelerometer.
    """

    scale: Array
    misalignment: Array
    bias: Array
    rotation: Array = field(default_factory=lambda: np.eye(3))

    @property
    def matrix(self) -> Array:
        return model_matrix(self.scale, self.misalignment, self.rotation)

    @classmethod
    def from_matrix(cls, M: ArrayLike, bias: ArrayLike) -> CountsTriad:
        D, L, C = lower_form(M)
        return cls(D, L, np.asarray(bias, float).copy(), C)

    def apply(self, u: ArrayLike) -> Array:
        """Counts c for inputs u (SI), shape (..., 3)."""
        return np.asarray(u, float) @ self.matrix.T + self.bias

    def compensate(self, c: ArrayLike) -> Array:
        """Inputs u (SI) from counts c, shape (..., 3)."""
        return np.linalg.solve(self.matrix, (np.asarray(c, float) - self.bias).T).T

    def triad(self) -> TriadModel:
        """The toolkit's triad of ``N = D^-1 c``: T = I + L, bias D^-1 b_c (SI)."""
        return TriadModel(np.zeros(3), self.misalignment, self.bias / self.scale)

    def vector(self) -> Array:
        """[D (3), L (3), b_c (3), rotation vector of C (3)]."""
        return np.concatenate([self.scale, self.misalignment, self.bias,
                               Rotation.from_matrix(self.rotation).as_rotvec()])


# ---------------------------------------------------------------------------------- accel


@dataclass
class SensorResult:
    """A calibrated triad: the raw-count (or SI) model, the covariance of ``model.vector()``
    (12x12, SI / counts), the fit statistics, and the residuals (accelerometer: the norm
    residual of each position, mg; gyro: the up-direction miss after each motion, deg)."""

    model: CountsTriad
    covariance: Array
    residuals: Array
    chi2: float
    dof: int
    stats: dict[str, Any] = field(default_factory=dict)

    @property
    def sigma(self) -> Array:
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))


def _noise_check(chi2: float, dof: int) -> tuple[float, dict[str, Any]]:
    """``batch.chi2_check`` of a fit, and the factor its covariance is scaled by: chi2/dof when
    the residuals are too large for the noise model (the within-interval scatter misses
    low-frequency noise, or the model misses an error), else 1."""
    check = chi2_check(SimpleNamespace(chi2=chi2, dof=dof))
    factor = chi2 / dof if check["consistent"] is False and chi2 > dof else 1.0
    check["covariance_scaled_by"] = factor
    return factor, check


#: Samples further than this many robust sigmas from their interval's median are left out of
#: its mean (spikes).
OUTLIER_SIGMAS = 6.0


def interval_means(x: Array, intervals: list[StaticInterval]) -> tuple[Array, Array, Array]:
    """Per interval: mean (m, 3), variance of the mean from the within-interval scatter (m, 3),
    and the sample count used (m,); samples beyond ``OUTLIER_SIGMAS`` robust sigmas (median
    absolute deviation) on any axis are left out."""
    mean, var, n = np.empty((len(intervals), 3)), np.empty((len(intervals), 3)), []
    for k, iv in enumerate(intervals):
        seg = x[iv.start:iv.stop]
        dev = np.abs(seg - np.median(seg, axis=0))
        mad = 1.4826 * np.median(dev, axis=0)
        keep = np.all((dev <= OUTLIER_SIGMAS * mad) | (mad == 0), axis=1)
        mean[k], var[k] = seg[keep].mean(axis=0), seg[keep].var(axis=0, ddof=1) / keep.sum()
        n.append(int(keep.sum()))
    return mean, var, np.array(n)


def sphere_fit(x: Array) -> tuple[Array, float]:
    """Centre (3,) and radius of the sphere through points x (m, 3), algebraic least squares."""
    A = np.column_stack([2.0 * x, np.ones(len(x))])
    sol, *_ = np.linalg.lstsq(A, np.sum(x * x, axis=1), rcond=None)
    c = sol[:3]
    return c, float(np.sqrt(sol[3] + c @ c))


def _accel_counts(p: Array, c0: Array, s0: float) -> Array:
    """Counts model vector [D, L, b_c] of the normalised triad p (x = (c - c0) / s0)."""
    T = TriadModel.from_vector(p).T
    D = s0 * np.diag(T)
    L = [T[i, j] / T[i, i] for i, j in MISALIGNMENT_INDEX]
    return np.concatenate([D, L, c0 + s0 * p[6:9]])


def calibrate_accel(acc: Array, intervals: list[StaticInterval], gravity_mps2: float,
                    counts: bool) -> tuple[SensorResult, TriadFit, tuple[Array, float]]:
    """Accelerometer from the static intervals' means by the norm observation.

    Returns the result, the triad fit in normalised units and the normalisation (c0, s0):
    ``x = (c - c0) / s0`` (c0 = 0, s0 = 1 for SI logs)."""
    mean, var, _ = interval_means(acc, intervals)
    if counts:
        c0, radius = sphere_fit(mean)
        s0 = radius / gravity_mps2
    else:
        c0, s0 = np.zeros(3), 1.0
    x = (mean - c0) / s0
    fit = fit_norm_exact(x, np.full(len(x), gravity_mps2), var / s0**2)
    factor, check = _noise_check(fit.chi2, fit.dof)
    fit.covariance = fit.covariance * factor
    p = fit.model.to_vector()
    J = numeric_jacobian(lambda q: _accel_counts(q, c0, s0), p, 1e-7)
    cov = np.zeros((12, 12))
    cov[:9, :9] = J @ fit.covariance @ J.T
    v = _accel_counts(p, c0, s0)
    model = CountsTriad(v[0:3], v[3:6], v[6:9])
    res = residual(p, x, gravity_mps2)
    stats = {"positions": len(x), "norm_residual_rms_mg": float(np.sqrt(np.mean(res**2)))
             / gravity_mps2 * 1e3, "norm_residual_max_mg": float(np.max(np.abs(res)))
             / gravity_mps2 * 1e3, **check, "gravity_mps2": gravity_mps2}
    return SensorResult(model, cov, res / gravity_mps2 * 1e3, fit.chi2, fit.dof, stats), fit, \
        (c0, s0)


def up_directions(p: Array, x: Array, var_x: Array) -> tuple[Array, Array]:
    """Unit gravity-opposite (up) directions in b from normalised accel means x (m, 3) and the
    triad p; and their covariances (m, 3, 3) from the means' per-axis variances."""
    model = TriadModel.from_vector(p)
    y = model.compensate(x)
    r = np.linalg.norm(y, axis=1)
    u = y / r[:, None]
    Ti = np.linalg.inv(model.T)
    P = np.eye(3)[None] - u[:, :, None] * u[:, None, :]
    J = P @ Ti / r[:, None, None]
    return u, np.einsum("nij,nj,nkj->nik", J, var_x, J)


# ---------------------------------------------------------------------------------- gyro


def _quat_mul(p: Array, q: Array) -> Array:
    """Hamilton product of scalar-last quaternions (scipy's order), shape (..., 4)."""
    px, py, pz, pw = np.moveaxis(p, -1, 0)
    qx, qy, qz, qw = np.moveaxis(q, -1, 0)
    return np.stack([pw * qx + px * qw + py * qz - pz * qy,
                     pw * qy - px * qz + py * qw + pz * qx,
                     pw * qz + px * qy - py * qx + pz * qw,
                     pw * qw - px * qx - py * qy - pz * qz], axis=-1)


def _rotvec_quat(v: Array) -> Array:
    """Scalar-last quaternions of rotation vectors v (..., 3)."""
    a = np.sqrt(np.einsum("...i,...i->...", v, v))
    h = 0.5 * a
    small = a < 1e-4
    k = np.where(small, 0.5 - a * a / 48.0, np.sin(h) / np.where(small, 1.0, a))
    out = np.empty(v.shape[:-1] + (4,))
    out[..., :3] = v * k[..., None]
    out[..., 3] = np.cos(h)
    return out


def _reduce(q: Array) -> Array:
    """Ordered product of quaternions along axis 1 of (m, L, 4), pairwise: (m, 4)."""
    while q.shape[1] > 1:
        if q.shape[1] % 2:
            q = np.concatenate([q, np.broadcast_to([0.0, 0.0, 0.0, 1.0], (len(q), 1, 4))], 1)
        q = _quat_mul(q[:, 0::2], q[:, 1::2])
    return q[:, 0]


#: Samples per block of the two-level product in ``compose_increments``.
BLOCK = 32


def motion_blocks(lengths: ArrayLike) -> tuple[Array, np.ndarray]:
    """Layout of motions of the given sample counts for ``compose_increments``: where each
    motion's samples go in a flat, block-padded array (start offsets, (m,)) and the block
    table (m, max blocks) of block indices, -1 past a motion's end."""
    nb = -(-np.asarray(lengths, int) // BLOCK)
    first = np.concatenate(([0], np.cumsum(nb)[:-1]))
    table = np.full((len(nb), int(nb.max())), -1)
    for k, (f, n) in enumerate(zip(first, nb, strict=True)):
        table[k, :n] = np.arange(f, f + n)
    return first * BLOCK, table


def compose_increments(rotvecs: Array, table: np.ndarray) -> Array:
    """Products ``exp(v_1) exp(v_2) ... exp(v_L)`` of each motion's body-frame increments.

    rotvecs: (n_blocks * BLOCK, 3) in the layout of ``motion_blocks`` (zero padding);
    table: its block table. Pairwise reduction within blocks, then over each motion's blocks
    (log2 vectorised steps each). Returns (m, 3, 3)."""
    q = _reduce(_rotvec_quat(rotvecs).reshape(-1, BLOCK, 4))
    q = np.vstack([q, [0.0, 0.0, 0.0, 1.0]])  # index -1: identity
    return Rotation.from_quat(_reduce(q[table])).as_matrix()


def _align_up(v: Array) -> Array:
    """The smallest rotation that takes the unit vector v to e_z (Rodrigues)."""
    kx, ky, c = v[1], -v[0], v[2]  # k = v x e_z
    if c < -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    K = np.array([[0.0, 0.0, ky], [0.0, 0.0, -kx], [-ky, kx, 0.0]])
    return np.eye(3) + K + K @ K / (1.0 + c)


@dataclass
class _GyroProblem:
    """The data of the gyro fit, in normalised units x = (c - c_ref) / s0."""

    X: Array  # (n, 3) gyro over the motions in the layout of ``motion_blocks``, zero-padded
    F: Array  # (n, 3) calibrated specific force (m/s^2) over the motions, same layout
    DT: Array  # (n,) sample intervals, zero in the padding
    table: np.ndarray  # the block table of ``motion_blocks``
    span_s: Array  # (m,) duration of each motion
    means: Array  # (k, 3) static gyro means
    mean_sigma: Array  # (k, 3)
    arw_var: Array  # (m,) variance of the rotation error from the gyro noise over each motion
    w_ie_n: Array
    earth: Array  # (m, 3, 3) the Earth's rotation over each motion, exp([w_ie x] span)
    acc_x: Array  # (k, 3) normalised accel means
    acc_var: Array  # (k, 3)


def _gyro_problem(t: Array, x: Array, f: Array, intervals: list[StaticInterval], sigma: Array,
                  latitude_rad: float, acc_x: Array, acc_var: Array) -> _GyroProblem:
    """x: normalised gyro (n, 3); f: calibrated specific force (n, 3); sigma: the gyro's
    per-sample rest sigma (3,) in x's unit."""
    dt = sample_intervals(t)
    spans = [(a.stop, b.start) for a, b in zip(intervals[:-1], intervals[1:], strict=True)]
    offsets, table = motion_blocks([hi - lo for lo, hi in spans])
    X = np.zeros(((table.max() + 1) * BLOCK, 3))
    F, DT = np.zeros_like(X), np.zeros(len(X))
    span, dt2 = np.zeros(len(spans)), np.zeros(len(spans))
    for k, (lo, hi) in enumerate(spans):
        sl = slice(offsets[k], offsets[k] + hi - lo)
        X[sl], F[sl], DT[sl] = x[lo:hi], f[lo:hi], dt[lo:hi]
        span[k], dt2[k] = t[hi - 1] - t[lo - 1], np.sum(dt[lo:hi] ** 2)
    means, _, n = interval_means(x, intervals)
    w_ie = earth_rate_n(latitude_rad)
    return _GyroProblem(X, F, DT, table, span, means, sigma[None, :] / np.sqrt(n)[:, None],
                        np.mean(sigma**2) * dt2, w_ie,
                        Rotation.from_rotvec(np.outer(span, w_ie)).as_matrix(), acc_x, acc_var)


#: Gyro fit parameters q: vec(M - I) (9), bias b (3), g-sensitivity vec(G) (9), heading (1).
_Q_SIZE, _HEADING = 22, 21
_Q_MB, _Q_G = np.arange(12), np.arange(12, 21)


def _unpack(q: Array) -> tuple[Array, Array, Array, float]:
    return (np.eye(3) + q[:9].reshape(3, 3), q[9:12], q[12:21].reshape(3, 3),
            float(q[_HEADING]))


def _rotations(prob: _GyroProblem, q: Array) -> Array:
    """Each motion's rotation from the rates compensated with q: w = M^-1 (x - b - G f)."""
    M, b, G, _ = _unpack(q)
    w = (prob.X - b - prob.F @ G.T) @ np.linalg.inv(M).T
    return compose_increments(w * prob.DT[:, None], prob.table)


def _chain(prob: _GyroProblem, R: Array, u: Array, heading: float
           ) -> tuple[Array, Array]:
    """Predicted up directions at poses 1..k-1 (k-1, 3) and every pose's C_b_n (k, 3, 3),
    chained through the motions (C_n_b(t1) = exp(-[w_ie x] dt) C_n_b(t0) R) and re-levelled on
    the measured up direction at each pose."""
    C_n_b = rot_z(heading) @ _align_up(u[0])
    Cs = np.empty((len(u), 3, 3))
    Cs[0] = C_n_b.T
    pred = np.empty((len(R), 3))
    for i, (Ri, E) in enumerate(zip(R, prob.earth, strict=True)):
        pred[i] = Ri.T @ (C_n_b.T @ (E @ _E_Z))
        C_n_b = E.T @ C_n_b @ Ri
        C_n_b = _align_up(C_n_b @ u[i + 1]) @ C_n_b
        Cs[i + 1] = C_n_b.T
    return pred, Cs


def _tangent_whiteners(u_next: Array, cov: Array) -> Array:
    """(m, 2, 3) maps of a residual at the unit vectors u_next to whitened 2-vectors."""
    out = np.empty((len(u_next), 2, 3))
    for i, (v, S) in enumerate(zip(u_next, cov, strict=True)):
        a = np.cross(v, [1.0, 0.0, 0.0] if abs(v[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        E = np.column_stack([a, np.cross(v, a)])
        out[i] = np.linalg.solve(np.linalg.cholesky(E.T @ S @ E), E.T)
    return out


class _GyroFit:
    """The whitened residuals of the gyro fit as a function of q (``_unpack``) and of the
    accelerometer triad p (which gives the up directions)."""

    HEADING_PRIOR_RAD = math.pi

    def __init__(self, prob: _GyroProblem, p_accel: Array) -> None:
        self.prob = prob
        self.p_accel = p_accel
        self.u, self.P = up_directions(p_accel, prob.acc_x, prob.acc_var)
        self.W = np.zeros((len(self.u) - 1, 2, 3))

    def reweight(self, q: Array) -> None:
        """Weights of the direction residuals at q: the accel direction noise at both poses
        and the gyro's angle random walk over the motion."""
        R = _rotations(self.prob, q)
        u, P = self.u, self.P
        cov = P[1:] + np.einsum("nji,njk,nkl->nil", R, P[:-1], R)
        tang = np.eye(3)[None] - u[1:, :, None] * u[1:, None, :]
        self.W = _tangent_whiteners(u[1:], cov + self.prob.arw_var[:, None, None] * tang)

    def residual(self, q: Array, p_accel: Array | None = None, R: Array | None = None
                 ) -> Array:
        """Whitened residuals: the up-direction misses of the motions (2 each), the static
        gyro means (3 each), and a weak prior on the heading. R: the motions' rotations if
        already integrated with q."""
        M, b, G, heading = _unpack(q)
        prob = self.prob
        u = self.u if p_accel is None else up_directions(p_accel, prob.acc_x, prob.acc_var)[0]
        pred, Cs = _chain(prob, _rotations(prob, q) if R is None else R, u, heading)
        r_move = np.einsum("nij,nj->ni", self.W, u[1:] - pred).ravel()
        f = self.static_force(p_accel)
        model = np.einsum("nij,j->ni", Cs, prob.w_ie_n) @ M.T + b + f @ G.T
        r_static = ((prob.means - model) / prob.mean_sigma).ravel()
        return np.concatenate([r_move, r_static, [heading / self.HEADING_PRIOR_RAD]])

    def static_force(self, p_accel: Array | None) -> Array:
        """Calibrated specific force of the static means, m/s^2, (k, 3)."""
        tri = TriadModel.from_vector(self.p_accel if p_accel is None else p_accel)
        return tri.compensate(self.prob.acc_x)

    def best_heading(self, q: Array, rest_bias: bool) -> Array:
        """q with the heading that minimises the cost for q's other parameters (a grid, then a
        bounded refinement; the rotations are integrated once). rest_bias: set b from the rest
        mean for each heading instead (the start, before b is fitted)."""
        M, _, G, _ = _unpack(q)
        R = None if rest_bias else _rotations(self.prob, q)
        f0 = self.static_force(None)[0]

        def with_heading(h: float) -> Array:
            qq = q.copy()
            qq[_HEADING] = h
            if rest_bias:
                C_b_n = (rot_z(h) @ _align_up(self.u[0])).T
                qq[9:12] = self.prob.means[0] - M @ C_b_n @ self.prob.w_ie_n - G @ f0
            return qq

        def cost(h: float) -> float:
            qq = with_heading(h)
            return float(np.sum(self.residual(qq, R=R) ** 2))

        step = 2 * math.pi / 24
        grid = np.arange(-math.pi, math.pi, step)
        h0 = grid[int(np.argmin([cost(h) for h in grid]))]
        h = minimize_scalar(cost, bounds=(h0 - step, h0 + step), method="bounded",
                            options={"xatol": 1e-4}).x
        return with_heading((h + math.pi) % (2 * math.pi) - math.pi)


def _scale_search(prob: _GyroProblem, u: Array) -> float:
    """Common gyro scale factor relative to the normalisation that best carries each pose's up
    direction into the next, ignoring everything else: a log grid, then a bounded refinement."""
    peak = float(np.max(np.linalg.norm(prob.X, axis=1)))

    def cost(log_k: float) -> float:
        q = np.zeros(_Q_SIZE)
        q[:9] = (math.exp(log_k) - 1.0) * np.eye(3).ravel()
        R = _rotations(prob, q)
        return float(np.sum((u[1:] - np.einsum("nji,nj->ni", R, u[:-1])) ** 2))

    grid = np.arange(math.log(peak / 30.0), math.log(peak / 0.05), 0.05)
    k = int(np.argmin([cost(g) for g in grid]))
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    return math.exp(minimize_scalar(cost, bounds=(lo, hi), method="bounded",
                                    options={"xatol": 1e-6}).x)


def calibrate_gyro(t: Array, gyro: Array, intervals: list[StaticInterval], accel_fit: TriadFit,
                   accel_norm: tuple[Array, float], acc: Array, counts: bool,
                   latitude_rad: float, g_sensitivity: bool = True) -> SensorResult:
    """Gyro matrix M (= D (I + L) C_d_b), bias, optionally the g-sensitivity G, and the initial
    heading, from the motions between consecutive static poses and the static gyro means
    (module docstring). The covariance includes the accelerometer fit's."""
    if len(intervals) < 4:
        raise CalibrationError(f"gyro: need at least 4 static poses (3 motions), got "
                               f"{len(intervals)}")
    rest = slice(intervals[0].start, intervals[0].stop)
    c_ref = gyro[rest].mean(axis=0)
    sigma = gyro[rest].std(axis=0, ddof=1)
    c0, s0a = accel_norm
    xa = (acc - c0) / s0a
    ax, av, _ = interval_means(xa, intervals)
    p_a = accel_fit.model.to_vector()
    f = accel_fit.model.compensate(xa)

    def problem(s0: float) -> _GyroProblem:
        return _gyro_problem(t, (gyro - c_ref) / s0, f, intervals, sigma / s0, latitude_rad,
                             ax, av)

    s0 = 1.0
    prob = problem(s0)
    if counts:
        s0 = _scale_search(prob, up_directions(p_a, ax, av)[0])
        prob = problem(s0)
    fit = _GyroFit(prob, p_a)
    free = np.concatenate([_Q_MB, _Q_G]) if g_sensitivity else _Q_MB
    fit.reweight(np.zeros(_Q_SIZE))
    q = fit.best_heading(np.zeros(_Q_SIZE), rest_bias=True)
    nfev = 0
    # The heading enters only through the Earth rate: on a MEMS log it is all but unobservable
    # and a joint fit wanders along it, so the heading and the rest are solved in turn.
    for _ in range(2):
        fit.reweight(q)

        def res_free(x: Array, q=q) -> Array:
            qq = q.copy()
            qq[free] = x
            return fit.residual(qq)

        sol = least_squares(res_free, q[free], method="lm", x_scale="jac", xtol=1e-10,
                            ftol=1e-10)
        nfev += sol.nfev
        q = q.copy()
        q[free] = sol.x
        q = fit.best_heading(q, rest_bias=False)
    est = np.append(free, _HEADING)

    def res_est(x: Array, pa: Array | None = None) -> Array:
        qq = q.copy()
        qq[est] = x
        return fit.residual(qq, pa)

    res = fit.residual(q)
    factor, check = _noise_check(float(res[:-1] @ res[:-1]), len(res) - 1 - len(free))
    J = numeric_jacobian(res_est, q[est], 1e-7)
    cov_q = np.linalg.inv(J.T @ J) * factor
    cov_q += implicit_covariance(res_est, q[est], p_a, accel_fit.covariance, x_step=1e-7)

    def counts_vector(x: Array) -> Array:
        qq = q.copy()
        qq[est] = x
        M, b, G, heading = _unpack(qq)
        tri = CountsTriad.from_matrix(s0 * M, c_ref + s0 * b)
        return np.concatenate([tri.vector(), (s0 * G).ravel(), [heading]])

    v = counts_vector(q[est])
    Jv = numeric_jacobian(counts_vector, q[est], 1e-7)
    cov = Jv @ cov_q @ Jv.T
    model = CountsTriad(v[0:3], v[3:6], v[6:9], Rotation.from_rotvec(v[9:12]).as_matrix())
    pred, _ = _chain(prob, _rotations(prob, q), fit.u, q[_HEADING])
    miss = np.degrees(np.arccos(np.clip(np.einsum("ni,ni->n", pred, fit.u[1:]), -1.0, 1.0)))
    sig = np.sqrt(np.diag(cov))
    stats = {"motions": len(intervals) - 1, "nominal_scale": s0,
             "direction_residual_rms_deg": float(np.sqrt(np.mean(miss**2))),
             "direction_residual_max_deg": float(np.max(miss)),
             **check, "heading_rad": float(v[21]), "heading_sigma_rad": float(sig[21]),
             "latitude_deg": math.degrees(latitude_rad), "nfev": int(nfev),
             "g_sensitivity": g_sensitivity}
    if g_sensitivity:  # in the log's unit (counts or rad/s) per m/s^2
        stats["g_sensitivity_per_mps2"] = v[12:21].reshape(3, 3).tolist()
        stats["g_sensitivity_sigma_per_mps2"] = sig[12:21].reshape(3, 3).tolist()
    return SensorResult(model, cov[:12, :12], miss, stats["chi2"], stats["dof"], stats)


# ---------------------------------------------------------------------------------- document


@dataclass
class LogCalibration:
    """Everything ``calibrate_log`` found: the intervals, both sensors, the calibration."""

    t_s: Array
    flags: np.ndarray
    intervals: list[StaticInterval]
    accel: SensorResult
    gyro: SensorResult | None
    counts: bool
    calibration: Calibration
    seconds: float = 0.0

    def document(self) -> dict[str, Any]:
        """The ``sysid-calibration/1`` document with the raw-count keys (module docstring),
        the full model matrices and, when fitted, the gyro's g-sensitivity."""
        doc = self.calibration.to_document()
        g = self.calibration.gravity_mps2
        unit = "counts" if self.counts else "si"
        if self.counts:
            doc["model"] = MODEL_COUNTS
        for name, res, per in (("accel", self.accel, "mps2"), ("gyro", self.gyro, "radps")):
            if res is None:
                continue
            m, s, d, ds = res.model, res.sigma, doc[name], doc["sigma"][name]
            d[f"matrix_{unit}_per_{per}"] = m.matrix.tolist()
            if self.counts:
                d[f"scale_counts_per_{per}"], ds[f"scale_counts_per_{per}"] = \
                    m.scale.tolist(), s[0:3].tolist()
                d["bias_counts"], ds["bias_counts"] = m.bias.tolist(), s[6:9].tolist()
            if name == "accel" and self.counts:
                d["scale_counts_per_g"] = (m.scale * g).tolist()
                ds["scale_counts_per_g"] = (s[0:3] * g).tolist()
            if name == "gyro":
                d["C_d_b"], ds["C_d_b_rotvec_rad"] = m.rotation.tolist(), s[9:12].tolist()
                G = res.stats.get("g_sensitivity_per_mps2")
                if G is not None:
                    Gs = np.array(res.stats["g_sensitivity_sigma_per_mps2"])
                    ref = m.scale[:, None] if self.counts else 1.0
                    d["g_sensitivity_radps_per_mps2"] = (np.array(G) / ref).tolist()
                    ds["g_sensitivity_radps_per_mps2"] = (Gs / ref).tolist()
                    if self.counts:
                        d["g_sensitivity_counts_per_mps2"] = G
                        ds["g_sensitivity_counts_per_mps2"] = Gs.tolist()
        return doc

    def save(self, path: str | Path) -> None:
        atomic_write_text(path, json.dumps(self.document(), indent=2, allow_nan=False) + "\n")

    def summary(self) -> str:
        """The parameters with one-sigmas, in the log's units, and the fit statistics."""
        unit = "counts" if self.counts else "SI"
        lines = [f"{'parameter':<28}{'x':>14}{'y':>14}{'z':>14}"]

        def row(name: str, v: Array, s: Array, fmt: str = ".6g") -> None:
            lines.append(f"{name:<28}" + "".join(f"{x:>14{fmt}}" for x in v))
            lines.append(f"{'  sigma':<28}" + "".join(f"{x:>14.2g}" for x in s))

        for name, res in (("accel", self.accel), ("gyro", self.gyro)):
            if res is None:
                continue
            m, s = res.model, res.sigma
            su = ("counts/(m/s^2)" if name == "accel" else "counts/(rad/s)") if self.counts \
                else "1 + dK"
            row(f"{name} scale {su}", m.scale, s[0:3])
            row(f"{name} misalign yx zx zy rad", m.misalignment, s[3:6], ".3e")
            row(f"{name} bias {unit}", m.bias, s[6:9], ".7g")
            if name == "gyro":
                row("gyro C_d_b rotvec rad", Rotation.from_matrix(m.rotation).as_rotvec(),
                    s[9:12], ".3e")
                G = res.stats.get("g_sensitivity_per_mps2")
                if G is not None:  # per row: the output axis; (deg/s)/g
                    k = self.calibration.gravity_mps2 / DEG / (m.scale if self.counts
                                                                else np.ones(3))
                    Gs = np.array(res.stats["g_sensitivity_sigma_per_mps2"])
                    for i, a in enumerate("xyz"):
                        row(f"gyro {a} g-sens (deg/s)/g", np.array(G[i]) * k[i], Gs[i] * k[i],
                            ".3e")
        a = self.accel.stats
        lines.append(f"accel: {a['positions']} positions, norm residual RMS "
                     f"{a['norm_residual_rms_mg']:.3f} mg (max {a['norm_residual_max_mg']:.3f} mg),"
                     f" chi2/dof {a['chi2']:.1f}/{a['dof']}{_scaled(a)}, gravity "
                     f"{a['gravity_mps2']:.5f} m/s^2")
        if self.gyro is not None:
            gs = self.gyro.stats
            lines.append(f"gyro: {gs['motions']} motions, gravity-direction residual RMS "
                         f"{gs['direction_residual_rms_deg']:.3f} deg (max "
                         f"{gs['direction_residual_max_deg']:.3f} deg), chi2/dof "
                         f"{gs['chi2']:.1f}/{gs['dof']}{_scaled(gs)}")
        return "\n".join(lines)


def _scaled(stats: dict[str, Any]) -> str:
    f = stats["covariance_scaled_by"]
    return f" (sigmas scaled by sqrt(chi2/dof) = {math.sqrt(f):.2f})" if f > 1 else ""


def _calibration(accel: SensorResult, gyro: SensorResult | None, counts: bool,
                 gravity: float, diagnostics: dict[str, Any]) -> Calibration:
    """The toolkit's Calibration: triads of N = D^-1 c (counts) or the SI triads."""
    def triad(res: SensorResult) -> tuple[TriadModel, Array, Array]:
        m = res.model
        if counts:
            ref = m.scale
            tri = m.triad()
        else:
            ref = np.ones(3)
            tri = TriadModel(m.scale - 1.0, m.scale[[1, 2, 2]] * m.misalignment, m.bias)
        # [D/ref - 1, L or T_ij, bias / ref] is linear in [D, L, b_c] to first order
        Jm = np.zeros((9, 12))
        Jm[0:3, 0:3] = np.diag(1.0 / ref)
        Jm[3:6, 3:6] = np.eye(3) if counts else np.diag(m.scale[[1, 2, 2]])
        if not counts:  # d(D_i L_ij) = D_i dL_ij + L_ij dD_i
            for k, (i, _) in enumerate(MISALIGNMENT_INDEX):
                Jm[3 + k, i] += m.misalignment[k]
        Jm[6:9, 6:9] = np.diag(1.0 / ref)
        return tri, Jm @ res.covariance[:12, :12] @ Jm.T, ref

    acc_tri, acc_cov, _ = triad(accel)
    if gyro is None:
        gyr_tri = TriadModel.__new__(TriadModel)  # unobservable: NaN, as elsewhere
        for name in ("scale_factor_error", "misalignment", "bias"):
            object.__setattr__(gyr_tri, name, np.full(3, np.nan))
        cal = Calibration("calibrate-log", acc_tri, gyr_tri, gravity_mps2=gravity,
                          gyro_matrix=np.full((3, 3), np.nan), diagnostics=diagnostics)
        cal.diagnostics.setdefault("unobservable", {})["gyro"] = "no gyro log given"
    else:
        gyr_tri, gyr_cov, ref = triad(gyro)
        Mg = np.diag(1.0 / ref) @ gyro.model.matrix
        cal = Calibration("calibrate-log", acc_tri, gyr_tri, gravity_mps2=gravity,
                          gyro_matrix=Mg, diagnostics=diagnostics)
        cal.set_triad_sigma("gyro", gyr_cov)

        def offdiag(v: Array) -> Array:
            M = model_matrix(v[0:3], v[3:6], Rotation.from_rotvec(v[9:12]).as_matrix())
            return np.array([M[i, j] / ref[i] for i, j in M_INDEX])

        v = gyro.model.vector()
        Jo = numeric_jacobian(offdiag, v, np.abs(v) * 1e-7 + 1e-9)
        so = np.sqrt(np.diag(Jo @ gyro.covariance[:12, :12] @ Jo.T))
        cal.sigma.update({f"body.{k}": float(x) for k, x in zip(M_KEYS, so, strict=True)})
    cal.set_triad_sigma("accel", acc_cov)
    return cal


def calibrate_log(t_s: ArrayLike, acc: ArrayLike, gyro: ArrayLike | None = None,
                  counts: bool = False, gravity_mps2: float | None = None,
                  latitude_deg: float = 45.0, config: StaticConfig = StaticConfig(),
                  g_sensitivity: bool = True) -> LogCalibration:
    """Calibrate an unlabelled log: static intervals, accelerometer, then gyro.

    t_s (n,), acc and gyro (n, 3) in SI or counts; gravity_mps2 the norm (default: WGS-84
    normal gravity at latitude_deg); g_sensitivity: fit the gyro's G (module docstring).
    """
    t0 = time.perf_counter()
    t = np.asarray(t_s, float)
    a = np.asarray(acc, float)
    g = None if gyro is None else np.asarray(gyro, float)
    for name, x in (("acc", a), ("gyro", g)):
        if x is not None and x.shape != (len(t), 3):
            raise ValueError(f"{name} must have shape ({len(t)}, 3), got {x.shape}")
    if not -90.0 <= latitude_deg <= 90.0:
        raise ConfigError(f"latitude {latitude_deg!r} deg is not in [-90, 90]")
    gravity = normal_gravity_mps2(latitude_deg * DEG) if gravity_mps2 is None \
        else float(gravity_mps2)
    if not 9.0 <= gravity <= 10.5:
        raise ConfigError(f"gravity {gravity!r} m/s^2 is not in [9, 10.5]")
    flags, intervals = detect_static(t, a, g, config)
    accel, afit, norm = calibrate_accel(a, intervals, gravity, counts)
    gyr = None
    if g is not None:
        gyr = calibrate_gyro(t, g, intervals, afit, norm, a, counts, latitude_deg * DEG,
                             g_sensitivity)
    diag: dict[str, Any] = {
        "static_intervals": [[iv.t_start_s, iv.t_end_s] for iv in intervals],
        "accel_fit": accel.stats, "units": "counts" if counts else "SI",
        "gravity_source": "given" if gravity_mps2 is not None
        else f"WGS-84 normal gravity at {latitude_deg:g} deg"}
    if gyr is not None:
        diag["gyro_fit"] = gyr.stats
    cal = _calibration(accel, gyr, counts, gravity, diag)
    seconds = time.perf_counter() - t0
    cal.diagnostics["timing"] = {"calibrate_s": seconds}
    return LogCalibration(t, flags, intervals, accel, gyr, counts, cal, seconds)


# ---------------------------------------------------------------------------------- simulation


@dataclass
class SimulatedLog:
    """An unlabelled log made by the simulator: times t_s (n,), acc and gyro (n, 3) as pulses
    per second (counts-like: accel ``accel_scale`` counts per m/s^2, gyro ``gyro_scale``
    counts per rad/s), and the labels that were dropped (``mode``, for checks only)."""

    t_s: Array
    acc: Array
    gyro: Array
    mode: np.ndarray
    sim: Any

    @property
    def accel_scale(self) -> Array:
        return self.sim.config.scale.accel_pps_per_g / self.sim.g

    @property
    def gyro_scale(self) -> Array:
        return self.sim.config.scale.gyro_pulses_per_rad()

    def truth(self, counts: bool = True) -> tuple[CountsTriad, CountsTriad]:
        """The true accelerometer and gyro in the model of this log's counts (or of the SI
        values ``acc / accel_scale``, ``gyro / gyro_scale``); b = the accelerometer frame."""
        tr = self.sim.truth
        ka = self.accel_scale if counts else np.ones(3)
        kg = self.gyro_scale if counts else np.ones(3)
        return (CountsTriad.from_matrix(np.diag(ka) @ tr.accel.T, ka * tr.accel.bias),
                CountsTriad.from_matrix(np.diag(kg) @ tr.gyro_matrix, kg * tr.gyro.bias))


def simulated_log(rng: np.random.Generator, rest_s: float = 30.0, **sim_overrides: Any
                  ) -> SimulatedLog:
    """An unlabelled log from the paper2018 simulator: an initial rest of ``rest_s``, then the
    paper's plan (statics, moves between them, constant-rate outer-axis runs), labels
    dropped; ``sim_overrides`` go to ``paper2018_simulator`` (e.g. ``quantise=False``)."""
    from sysid.model.plans import Plan, Step, load_plan
    from sysid.stream.simulate import paper2018_simulator

    plan = load_plan("paper2018")
    plan = Plan(plan.name + "+rest", (Step("static", 0.0, 0.0, 0.0, dwell_s=rest_s),
                                      *plan.steps), plan.description)
    sim = paper2018_simulator(rng, plan=plan, **sim_overrides)
    run = sim.run()
    dt = np.diff(run.t_s, prepend=0.0)
    return SimulatedLog(run.t_s, run.acc / dt[:, None], run.gyro / dt[:, None], run.mode, sim)


# ---------------------------------------------------------------------------------- CLI


__all__ = ["MODEL_COUNTS", "CountsTriad", "ImuLog", "LogCalibration", "SensorResult",
           "SimulatedLog", "StaticConfig", "StaticInterval", "calibrate_accel", "calibrate_gyro",
           "calibrate_log", "compose_increments", "despike",
           "detect_static", "format_intervals", "from_upper_form", "interval_means",
           "lower_form", "model_matrix", "motion_blocks", "read_log", "read_logs",
           "sample_intervals", "simulated_log", "sphere_fit", "up_directions", "upper_form",
           "write_log"]
