"""Per-segment sufficient statistics: what every estimator needs from a stream, in memory that
does not grow with the stream's length.

For each plan step (segment) it keeps the sums of pulses, the sample count and duration, the
commanded angles, and, for the noise estimate, block sums of ``block_samples`` samples
regressed on ``[1, cos(outer), sin(outer)]`` (rate runs) or ``[1]`` (dwells), so the slow
harmonics of a rate run (horizontal Earth rate, a tilted outer axis) do not pass for noise.

Quantisation with a carried fraction (docs/method.md) makes a sum of increments exact to one count:
its error is the difference of two end fractions, variance 1/6 count^2, whatever the length.
A segment sum therefore has variance ``n s^2 + 1/6`` (n samples, s^2 the white per-sample
variance in counts^2). Block sums share their end fractions, so their quantisation errors are
correlated (lag-1 covariance -1/12); the expected quantisation part of the block RSS,
``tr((I - H) S_q)``, is computed from the regressors and removed before ``s^2`` is read off.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from sysid.model.chunk import MOVE, RATE, Chunk, SessionMeta
from sysid.model.frames import Array
from sysid.model.units import ARCSEC

QUANT_VAR = 1.0 / 6.0  # count^2, variance of a carried-fraction sum's error
JITTER_T = 4.0  # standard errors above 0 at which the jitter estimate is taken
JITTER_MIN_POINTS = 36  # axes over segments (six dwells) before the jitter is estimated
#: below this p the three axes of a triad are taken to differ in white noise
AXES_DIFFER_P = 0.01


@dataclass
class SegmentStats:
    """Sufficient statistics of one segment (plan step). Pulse sums are in counts.

    acc_rss, gyro_rss: residual sums of squares of the block sums after the harmonic fit,
    counts^2, shape (3,); block_dof: blocks minus regressors (0 when too short to tell);
    quant_rss: the part of each RSS that quantisation alone is expected to give, counts^2;
    jitter_sums: the sample-time jitter regression's sums (``jitter_sums``) over the axes at
    a constant rate (all in a dwell, the gyros in a rate run), additive over segments, (6,);
    acc_endpoint_r2, gyro_endpoint_r2: the part of each RSS per unit of jitter variance,
    counts^2/s^2, (3,): tr((I - H)(2I - L - L^T)) R^2, R the axis's mean rate (counts/s).
    """

    segment: int
    mode: int
    n: int = 0
    duration_s: float = 0.0
    t_start_s: float = 0.0
    t_end_s: float = 0.0
    outer_deg: float = 0.0
    middle_deg: float = 0.0
    inner_deg: float = 0.0
    rate_dps: float = 0.0
    acc_sum: Array = field(default_factory=lambda: np.zeros(3))
    gyro_sum: Array = field(default_factory=lambda: np.zeros(3))
    quantised: bool = True
    block_samples: int = 100
    acc_rss: Array = field(default_factory=lambda: np.zeros(3))
    gyro_rss: Array = field(default_factory=lambda: np.zeros(3))
    block_dof: int = 0
    quant_rss: float = 0.0
    rejected_samples: int = 0
    jitter_sums: Array = field(default_factory=lambda: np.zeros(6))
    acc_endpoint_r2: Array = field(default_factory=lambda: np.zeros(3))
    gyro_endpoint_r2: Array = field(default_factory=lambda: np.zeros(3))

    def acc_mean_mps2(self, meta: SessionMeta) -> Array:
        """Mean accelerometer output N_a over the segment, m/s^2, shape (3,)."""
        return self.acc_sum * meta.gravity_mps2 / (meta.scale.accel_pps_per_g * self.duration_s)

    def gyro_mean_radps(self, meta: SessionMeta) -> Array:
        """Mean gyro output N_g over the segment, rad/s, shape (3,)."""
        return self.gyro_sum * ARCSEC / (meta.scale.gyro_pulses_per_arcsec * self.duration_s)

    def to_dict(self) -> dict:
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, np.ndarray | np.generic):
                d[k] = v.tolist()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> SegmentStats:
        d = dict(d)
        for k, size in (("acc_sum", 3), ("gyro_sum", 3), ("acc_rss", 3), ("gyro_rss", 3),
                        ("jitter_sums", 6), ("acc_endpoint_r2", 3), ("gyro_endpoint_r2", 3)):
            d[k] = np.asarray(d.get(k, np.zeros(size)), float)
        return cls(**d)


@dataclass
class NoiseEstimate:
    """White per-sample noise variance in counts^2 of each axis.

    acc_var, gyro_var: shape (3,); *_dof: degrees of freedom behind each (0 when stated);
    source: ``data`` (pooled within-segment scatter) or ``stated`` (densities given by the
    session's sidecar or the user); jitter_var_s2: the variance of each sample boundary's time
    error, s^2 (``estimate_jitter``; 0: none), which adds endpoint noise to every sum.
    """

    acc_var: Array
    gyro_var: Array
    acc_dof: int
    gyro_dof: int
    source: str = "data"
    jitter_var_s2: float = 0.0

    @classmethod
    def from_densities(cls, accel_density: float, gyro_density: float,
                       meta: SessionMeta) -> NoiseEstimate:
        """From white-noise densities (m/s^2 sqrt(s), rad/s sqrt(s)) at the session's rate."""
        dt = 1.0 / meta.sample_rate_hz
        k_a = meta.scale.accel_pps_per_g / meta.gravity_mps2  # counts per (m/s^2 s)
        k_g = meta.scale.gyro_pulses_per_arcsec / ARCSEC  # counts per rad
        return cls((accel_density * np.sqrt(dt) * k_a) ** 2,
                   (gyro_density * np.sqrt(dt) * k_g) ** 2, 0, 0, "stated")

    def sum_variance(self, seg: SegmentStats, sensor: str) -> Array:
        """Variance of a segment's pulse sum, counts^2, shape (3,): n white samples, the
        quantisation's two end fractions, and the jitter of its two end times.

        The jitter moves the sum by R (e_end - e_start), R the segment's mean rate vector
        (counts/s): an error along R, of variance 2 |R|^2 jitter_var_s2, the same on every
        axis here. Along R (what a norm observes) that is exact; the solvers take the axes
        as independent, and a per-axis 2 R_j^2 would give the norm too little (up to 3x)."""
        var = self.acc_var if sensor == "acc" else self.gyro_var
        white = seg.n * var + (QUANT_VAR if seg.quantised else 0.0)
        if not self.jitter_var_s2:
            return white
        total = seg.acc_sum if sensor == "acc" else seg.gyro_sum
        rate2 = np.sum(np.square(total), axis=-1, keepdims=True) / np.square(seg.duration_s)
        return white + 2.0 * self.jitter_var_s2 * rate2

    def acc_mean_var(self, seg: SegmentStats, meta: SessionMeta) -> Array:
        """Variance of the segment-mean accelerometer output, (m/s^2)^2, shape (3,)."""
        k = meta.gravity_mps2 / (meta.scale.accel_pps_per_g * seg.duration_s)
        return self.sum_variance(seg, "acc") * k**2

    def gyro_mean_var(self, seg: SegmentStats, meta: SessionMeta) -> Array:
        """Variance of the segment-mean gyro output, (rad/s)^2, shape (3,)."""
        k = ARCSEC / (meta.scale.gyro_pulses_per_arcsec * seg.duration_s)
        return self.sum_variance(seg, "gyro") * k**2


def _white_per_segment(segs: list[SegmentStats], sensor: str,
                       jitter_var_s2: float) -> tuple[Array, Array, Array]:
    """Each segment's own white-noise estimate: (v (k, 3) counts^2 per sample, its block dof
    (k,), the quantisation's expected part of a block's error variance (k,), counts^2), k
    the segments. ``E[RSS] = dof m s^2 + quant_rss + jitter_var_s2 endpoint_r2``, so v is the
    rest over ``dof m``."""
    m = segs[0].block_samples
    dof = np.array([s.block_dof for s in segs], float)
    white = np.array([getattr(s, f"{sensor}_rss") - s.quant_rss
                      - jitter_var_s2 * getattr(s, f"{sensor}_endpoint_r2") for s in segs])
    return white / (dof * m)[:, None], dof, np.array([s.quant_rss for s in segs]) / dof


def estimate_noise(segments: list[SegmentStats], jitter_var_s2: float = 0.0) -> NoiseEstimate:
    """Pool the block scatter: accelerometer noise from dwells, gyro noise from rate runs.

    Each axis's white variance ``s^2`` is the segments' estimates (``_white_per_segment``)
    pooled by their block dof, floored at 0. Its sampling variance is the larger of the
    model's and of the segments' scatter about the pool: where a block holds little white
    noise next to the counter's two end fractions (100 samples of the paper's gyro in a
    10 deg/s run: 3%), the fractions' pattern sets the scatter, and one axis's estimate
    spreads over 0-3x its truth from session to session. Where a triad's three axes agree
    within that (chi-square, 2 dof, p > ``AXES_DIFFER_P``), their mean is every axis's
    estimate. The degrees of freedom are those of a segment sum's variance ``V = n s^2 +
    1/6`` (n the median segment length): ``2 V^2 / var(V)``, at most the blocks behind the
    estimate, at least 1; the fit checks read them (``chi2_check``).
    """

    def pooled(segs: list[SegmentStats], sensor: str) -> tuple[Array, int]:
        segs = [s for s in segs if s.block_dof > 0]
        if not segs:
            return np.full(3, np.nan), 0
        v, dof, q_block = _white_per_segment(segs, sensor, jitter_var_s2)
        m = segs[0].block_samples
        w = dof / dof.sum()
        s2 = w @ v
        # a chi-square's: a block's error variance is m s^2 + its quantisation part
        block_var = m * np.maximum(s2, 0.0) + q_block[:, None]
        var = w**2 @ (2.0 * block_var**2 / (dof * m**2)[:, None])
        if len(segs) >= 3:
            scatter = len(segs) / (len(segs) - 1) * (w**2 @ (v - s2) ** 2)
            var = np.maximum(var, scatter)
        # equal weights: a variance read off each estimate would favour the low ones
        common, spread = float(np.mean(s2)), float(np.mean(var))
        blocks = dof.sum()
        if spread == 0.0 or math.exp(-0.5 * float(np.sum((s2 - common) ** 2)) / spread) \
                > AXES_DIFFER_P:
            s2, var, blocks = np.full(3, common), np.full(3, spread / 3.0), 3 * blocks
        s2 = np.maximum(s2, 0.0)
        n = float(np.median([s.n for s in segs]))
        sum_var = n * s2 + (QUANT_VAR if segs[0].quantised else 0.0)
        spread_v = n**2 * var  # var(V); 0: an exact variance, as many dof as blocks
        effective = np.divide(2.0 * sum_var**2, spread_v, out=np.full(3, np.inf),
                              where=spread_v > 0.0)
        return s2, max(1, round(min(float(np.min(effective)), blocks)))

    static = [s for s in segments if s.mode != RATE]
    rate = [s for s in segments if s.mode == RATE]
    acc_var, acc_dof = pooled(static, "acc")
    gyro_var, gyro_dof = pooled(rate or static, "gyro")
    return NoiseEstimate(acc_var, gyro_var, acc_dof, gyro_dof, jitter_var_s2=jitter_var_s2)


def jitter_sums(lag1: Array, rate: Array) -> Array:
    """One segment's sums for ``estimate_jitter``, shape (6,): over its axes, the count and the
    sums of R^2, R^4, y, y R^2 and y^2, with y = -lag1 (lag1: each axis's lag-one
    autocovariance of the per-sample pulses, counts^2; rate R: its mean rate, counts/s; both
    shape (k,))."""
    y, r2 = -lag1, rate**2
    return np.array([len(y), r2.sum(), (r2**2).sum(), y.sum(), (y * r2).sum(), (y**2).sum()])


def estimate_jitter(segments: list[SegmentStats]) -> float:
    """The sample-time jitter's variance, s^2, from the pulses' lag-one autocovariance.

    A boundary time error e_k moves the pulses R e_k from one sample to the next (R: the
    axis's rate, counts/s), so the lag-one autocovariance is -R^2 var(e) plus what the
    quantisation gives (-1/12 count^2 for independent end fractions; less regular at low
    noise, and not related to R). The slope of -lag1 on R^2 over every axis of every segment
    (least squares with an intercept) is var(e): dwells give the accelerometer axes the
    spread of gravity's components, rate runs the gyros that of the table's rate. Taken only
    from ``JITTER_MIN_POINTS`` points on and when ``JITTER_T`` standard errors above 0 (a
    clock without jitter reads a few us of quantisation scatter, which would only add noise
    to every sigma); else 0.
    """
    n, sx, sxx, sy, sxy, syy = np.sum([s.jitter_sums for s in segments], axis=0) \
        if segments else np.zeros(6)
    det = n * sxx - sx**2
    if n < JITTER_MIN_POINTS or det <= 0.0:
        return 0.0
    slope = (n * sxy - sx * sy) / det
    rss = syy - (sy - slope * sx) * sy / n - slope * sxy
    se = math.sqrt(max(rss, 0.0) / (n - 2) * n / det)
    return float(slope) if slope > JITTER_T * se else 0.0


@dataclass
class _Block:
    """Running sums of the block being filled: count, cos, sin, acc(3), gyro(3)."""

    sums: Array = field(default_factory=lambda: np.zeros(9))

    @property
    def count(self) -> int:
        return int(round(self.sums[0]))


class SegmentAccumulator:
    """Consumes chunks, emits the statistics of each segment as it completes.

    Samples labelled ``move`` (and segment id -1) never enter a segment. A segment completes
    when a sample of another segment arrives, or at ``finish()``.
    """

    def __init__(self, sample_rate_hz: float, block_samples: int = 100) -> None:
        if block_samples < 2:
            raise ValueError(f"block_samples must be >= 2, got {block_samples}")
        self.sample_rate_hz = float(sample_rate_hz)
        self.block_samples = int(block_samples)
        self.last_t_s: float | None = None
        self.move_samples = 0
        self._open: SegmentStats | None = None
        self._block = np.zeros(9)
        self._gram = np.zeros((3, 3))
        self._cross = np.zeros((3, 6))
        self._sq = np.zeros(6)
        self._lag = np.zeros((3, 3))
        self._prev_w: Array | None = None
        self._nblocks = 0
        self._head = np.zeros((0, 6))  # the open segment's last three samples
        self._diffs = np.zeros((2, 6))  # sums of squared second and third differences
        self._ndiffs = np.zeros(2)

    # -- state ------------------------------------------------------------------------------
    def get_state(self) -> dict:
        return {
            "sample_rate_hz": self.sample_rate_hz, "block_samples": self.block_samples,
            "last_t_s": self.last_t_s, "move_samples": self.move_samples,
            "open": None if self._open is None else self._open.to_dict(),
            "block": self._block.tolist(), "gram": self._gram.tolist(),
            "cross": self._cross.tolist(), "sq": self._sq.tolist(), "nblocks": self._nblocks,
            "lag": self._lag.tolist(), "head": self._head.tolist(),
            "diffs": self._diffs.tolist(), "ndiffs": self._ndiffs.tolist(),
            "prev_w": None if self._prev_w is None else self._prev_w.tolist(),
        }

    @classmethod
    def from_state(cls, state: dict) -> SegmentAccumulator:
        acc = cls(state["sample_rate_hz"], state["block_samples"])
        acc.last_t_s = state["last_t_s"]
        acc.move_samples = state["move_samples"]
        acc._open = None if state["open"] is None else SegmentStats.from_dict(state["open"])
        acc._block = np.asarray(state["block"], float)
        acc._gram = np.asarray(state["gram"], float)
        acc._cross = np.asarray(state["cross"], float)
        acc._sq = np.asarray(state["sq"], float)
        acc._nblocks = int(state["nblocks"])
        acc._lag = np.asarray(state["lag"], float)
        acc._prev_w = None if state["prev_w"] is None else np.asarray(state["prev_w"], float)
        if "head" in state:
            acc._head = np.asarray(state["head"], float).reshape(-1, 6)
            acc._diffs = np.asarray(state["diffs"], float)
            acc._ndiffs = np.asarray(state["ndiffs"], float)
        return acc

    # -- streaming --------------------------------------------------------------------------
    def update(self, chunk: Chunk) -> list[SegmentStats]:
        """Add a chunk; return the segments it completed, in order."""
        n = len(chunk)
        if n == 0:
            return []
        prev = (self.last_t_s if self.last_t_s is not None
                else chunk.t_s[0] - 1.0 / self.sample_rate_hz)
        dt = np.diff(chunk.t_s, prepend=prev)
        self.last_t_s = float(chunk.t_s[-1])
        key = np.where(chunk.mode == MOVE, -1, chunk.segment)
        starts = np.flatnonzero(np.diff(key, prepend=key[0] - 1))
        ends = np.append(starts[1:], n)
        done: list[SegmentStats] = []
        for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
            seg_id = int(key[a])
            if self._open is not None and self._open.segment != seg_id:
                done.append(self._close())
            if seg_id < 0:
                self.move_samples += int(b - a)
                continue
            if self._open is None:
                self._start(chunk, a, seg_id)
            self._add(chunk[a:b], dt[a:b])
        return done

    def finish(self) -> list[SegmentStats]:
        """Close the open segment at the end of the stream."""
        return [self._close()] if self._open is not None else []

    def peek(self) -> SegmentStats | None:
        """Statistics of the segment being filled so far (noise fields not yet final)."""
        return None if self._open is None else SegmentStats.from_dict(self._open.to_dict())

    # -- internals --------------------------------------------------------------------------
    def _start(self, chunk: Chunk, i: int, seg_id: int) -> None:
        self._open = SegmentStats(
            segment=seg_id, mode=int(chunk.mode[i]), t_start_s=float(chunk.t_s[i]),
            outer_deg=float(chunk.outer_deg[i]), middle_deg=float(chunk.middle_deg[i]),
            inner_deg=float(chunk.inner_deg[i]), rate_dps=float(chunk.outer_rate_dps[i]),
            block_samples=self.block_samples,
        )
        self._block = np.zeros(9)
        self._gram = np.zeros((3, 3))
        self._cross = np.zeros((3, 6))
        self._sq = np.zeros(6)
        self._lag = np.zeros((3, 3))
        self._prev_w = None
        self._nblocks = 0
        self._head = np.zeros((0, 6))
        self._diffs = np.zeros((2, 6))
        self._ndiffs = np.zeros(2)

    def _add(self, part: Chunk, dt: Array) -> None:
        seg = self._open
        assert seg is not None, "_add is called only with a segment open"
        seg.n += int(len(part))
        seg.duration_s += float(dt.sum())
        seg.t_end_s = float(part.t_s[-1])
        seg.acc_sum = seg.acc_sum + part.acc.sum(axis=0)
        seg.gyro_sum = seg.gyro_sum + part.gyro.sum(axis=0)
        pulses = np.hstack([part.acc, part.gyro])
        seg.quantised = seg.quantised and bool(np.all(pulses == np.round(pulses)))
        x = np.vstack([self._head, pulses])
        d2 = np.diff(x, 2, axis=0)
        for i, d in enumerate((d2, np.diff(d2, axis=0))):  # those that end in this part
            d = d[-len(pulses):]
            self._diffs[i] += np.einsum("ij,ij->j", d, d)
            self._ndiffs[i] += len(d)
        self._head = x[-3:]
        phi = np.deg2rad(part.outer_deg)
        rows = np.column_stack([np.ones(len(part)), np.cos(phi), np.sin(phi), pulses])
        m = self.block_samples
        filled = self._block_count()
        idx = (filled + np.arange(len(part))) // m  # block index relative to the open block
        cuts = np.flatnonzero(np.diff(idx, prepend=-1))
        sums = np.add.reduceat(rows, cuts, axis=0)
        sums[0] += self._block
        full = len(sums) if int(round(sums[-1, 0])) == m else len(sums) - 1
        self._close_blocks(sums[:full])
        self._block = np.zeros(9) if full == len(sums) else sums[-1]

    def _block_count(self) -> int:
        return int(round(self._block[0]))

    def _close_blocks(self, S: Array) -> None:
        """Add the sums of complete blocks, S (b, 9), to the segment's block statistics, block
        by block in order: each statistic is one reduction along the blocks of its running
        value and the blocks' terms (numpy adds along a leading axis one row after the other,
        as a loop over the blocks would)."""
        if not len(S):
            return
        W, P = S[:, :3], S[:, 3:]  # regressors of a block sum: count, sum cos, sum sin(outer)

        def running(total: Array, terms: Array) -> Array:
            return np.add.reduce(np.concatenate([total[None], terms]), axis=0)

        self._gram = running(self._gram, W[:, :, None] * W[:, None, :])
        self._cross = running(self._cross, W[:, :, None] * P[:, None, :])
        self._sq = running(self._sq, P**2)
        prev = W[:-1] if self._prev_w is None else np.vstack([self._prev_w, W[:-1]])
        if len(prev):
            self._lag = running(self._lag, prev[:, :, None] * W[-len(prev):, None, :])
        self._prev_w = W[-1].copy()
        self._nblocks += len(S)

    def _close(self) -> SegmentStats:
        seg = self._open
        assert seg is not None, "_close is called only with a segment open"
        self._open = None
        k = 3 if seg.mode == RATE else 1
        dof = self._nblocks - k
        if dof > 0:
            G, C = self._gram[:k, :k], self._cross[:k]
            rss = self._sq - np.einsum("ij,ij->j", C, np.linalg.solve(G, C))
            seg.acc_rss, seg.gyro_rss = np.maximum(rss[:3], 0.0), np.maximum(rss[3:], 0.0)
            seg.block_dof = dof
            rate = np.concatenate([seg.acc_sum, seg.gyro_sum]) / seg.duration_s
            if self._ndiffs[1] > 0:
                # gamma0 and gamma1 of a noise that is MA(1) at most (white, end fractions,
                # jitter): E d2^2 = 6 g0 - 8 g1, E d3^2 = 20 g0 - 30 g1; a slow signal hardly
                # enters the differences, but a rate run's accelerometers (gravity rotating)
                # do not see one rate, so they are left out
                m2, m3 = self._diffs / self._ndiffs[:, None]
                axes = slice(3, 6) if seg.mode == RATE else slice(0, 6)
                seg.jitter_sums = jitter_sums((m2 - 0.3 * m3)[axes], rate[axes])
            # tr((I - H) S) for block errors a_end - a_start of unit variance each:
            # S = 2I - L - L^T, tr(S) - tr(G^-1 W^T S W)
            P = self._lag[:k, :k]
            trace = float(2 * self._nblocks - (2 * k - np.trace(np.linalg.solve(G, P + P.T))))
            seg.acc_endpoint_r2, seg.gyro_endpoint_r2 = trace * rate[:3] ** 2, trace * rate[3:] ** 2
            if seg.quantised:  # end fractions of variance 1/12
                seg.quant_rss = float(self._nblocks * QUANT_VAR
                                      - (2 * k - np.trace(np.linalg.solve(G, P + P.T))) / 12)
        return seg


def segment_stats(chunks, sample_rate_hz: float, block_samples: int = 100) -> list[SegmentStats]:
    """All segment statistics of a stream of chunks (convenience for batch use)."""
    acc = SegmentAccumulator(sample_rate_hz, block_samples)
    out: list[SegmentStats] = []
    for c in chunks:
        out.extend(acc.update(c))
    out.extend(acc.finish())
    return out


@dataclass
class SegmentArrays:
    """Segment statistics as arrays, in SI, for the solvers (n segments).

    acc, gyro: mean outputs N_a (m/s^2) and N_g (rad/s), shape (n, 3); acc_var, gyro_var:
    variance of each mean, shape (n, 3); mode: (n,) codes; alpha, beta, gamma: commanded angles
    at the segment start, rad; rate: commanded outer rate, rad/s; duration_s: (n,).
    """

    segment: np.ndarray
    mode: np.ndarray
    acc: Array
    gyro: Array
    acc_var: Array
    gyro_var: Array
    alpha: Array
    beta: Array
    gamma: Array
    rate: Array
    duration_s: Array

    @classmethod
    def from_stats(cls, segs: list[SegmentStats], meta: SessionMeta,
                   noise: NoiseEstimate) -> SegmentArrays:
        def arr(f):  # (n, 3) or (n, 1); no segment yet: (0, 3), read as either
            return (np.array([f(s) for s in segs], float).reshape(len(segs), -1) if segs
                    else np.empty((0, 3)))

        return cls(
            segment=np.array([s.segment for s in segs], np.int64),
            mode=np.array([s.mode for s in segs], np.int8),
            acc=arr(lambda s: s.acc_mean_mps2(meta)), gyro=arr(lambda s: s.gyro_mean_radps(meta)),
            acc_var=arr(lambda s: noise.acc_mean_var(s, meta)),
            gyro_var=arr(lambda s: noise.gyro_mean_var(s, meta)),
            alpha=np.deg2rad(arr(lambda s: s.middle_deg)[:, 0]),
            beta=np.deg2rad(arr(lambda s: s.inner_deg)[:, 0]),
            gamma=np.deg2rad(arr(lambda s: s.outer_deg)[:, 0]),
            rate=np.deg2rad(arr(lambda s: s.rate_dps)[:, 0]),
            duration_s=arr(lambda s: s.duration_s)[:, 0],
        )

    def select(self, mask: np.ndarray) -> SegmentArrays:
        return SegmentArrays(**{k: v[mask] for k, v in vars(self).items()})

    def __len__(self) -> int:
        return len(self.segment)
