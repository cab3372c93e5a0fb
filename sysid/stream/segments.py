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

from dataclasses import asdict, dataclass, field

import numpy as np

from sysid.model.chunk import MOVE, RATE, Chunk, SessionMeta
from sysid.model.frames import Array
from sysid.model.units import ARCSEC

QUANT_VAR = 1.0 / 6.0  # count^2, variance of a carried-fraction sum's error


@dataclass
class SegmentStats:
    """Sufficient statistics of one segment (plan step). Pulse sums are in counts.

    acc_rss, gyro_rss: residual sums of squares of the block sums after the harmonic fit,
    counts^2, shape (3,); block_dof: blocks minus regressors (0 when too short to tell);
    quant_rss: the part of each RSS that quantisation alone is expected to give, counts^2.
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
        for k in ("acc_sum", "gyro_sum", "acc_rss", "gyro_rss"):
            d[k] = np.asarray(d[k], float)
        return cls(**d)


@dataclass
class NoiseEstimate:
    """White per-sample noise variance in counts^2 of each axis.

    acc_var, gyro_var: shape (3,); *_dof: degrees of freedom behind each (0 when stated);
    source: ``data`` (pooled within-segment scatter) or ``stated`` (densities given by the
    session's sidecar or the user).
    """

    acc_var: Array
    gyro_var: Array
    acc_dof: int
    gyro_dof: int
    source: str = "data"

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
        """Variance of a segment's pulse sum, counts^2, shape (3,)."""
        var = self.acc_var if sensor == "acc" else self.gyro_var
        return seg.n * var + (QUANT_VAR if seg.quantised else 0.0)

    def acc_mean_var(self, seg: SegmentStats, meta: SessionMeta) -> Array:
        """Variance of the segment-mean accelerometer output, (m/s^2)^2, shape (3,)."""
        k = meta.gravity_mps2 / (meta.scale.accel_pps_per_g * seg.duration_s)
        return self.sum_variance(seg, "acc") * k**2

    def gyro_mean_var(self, seg: SegmentStats, meta: SessionMeta) -> Array:
        """Variance of the segment-mean gyro output, (rad/s)^2, shape (3,)."""
        k = ARCSEC / (meta.scale.gyro_pulses_per_arcsec * seg.duration_s)
        return self.sum_variance(seg, "gyro") * k**2


def estimate_noise(segments: list[SegmentStats]) -> NoiseEstimate:
    """Pool the block scatter: accelerometer noise from dwells, gyro noise from rate runs.

    ``E[RSS] = dof m s^2 + quant_rss``, so ``s^2 = (RSS - quant_rss) / (dof m)`` (floored at 0).
    """

    def pooled(segs: list[SegmentStats], attr: str) -> tuple[Array, int]:
        segs = [s for s in segs if s.block_dof > 0]
        if not segs:
            return np.full(3, np.nan), 0
        dof = sum(s.block_dof for s in segs)
        white = sum(getattr(s, attr) - s.quant_rss for s in segs)
        m = segs[0].block_samples
        return np.maximum(white / dof / m, 0.0), dof

    static = [s for s in segments if s.mode != RATE]
    rate = [s for s in segments if s.mode == RATE]
    acc_var, acc_dof = pooled(static, "acc_rss")
    gyro_var, gyro_dof = pooled(rate or static, "gyro_rss")
    return NoiseEstimate(acc_var, gyro_var, acc_dof, gyro_dof)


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

    # -- state ------------------------------------------------------------------------------
    def get_state(self) -> dict:
        return {
            "sample_rate_hz": self.sample_rate_hz, "block_samples": self.block_samples,
            "last_t_s": self.last_t_s, "move_samples": self.move_samples,
            "open": None if self._open is None else self._open.to_dict(),
            "block": self._block.tolist(), "gram": self._gram.tolist(),
            "cross": self._cross.tolist(), "sq": self._sq.tolist(), "nblocks": self._nblocks,
            "lag": self._lag.tolist(),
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
        phi = np.deg2rad(part.outer_deg)
        rows = np.column_stack([np.ones(len(part)), np.cos(phi), np.sin(phi), pulses])
        m = self.block_samples
        filled = self._block_count()
        idx = (filled + np.arange(len(part))) // m  # block index relative to the open block
        cuts = np.flatnonzero(np.diff(idx, prepend=-1))
        sums = np.add.reduceat(rows, cuts, axis=0)
        sums[0] += self._block
        for s in sums[:-1]:
            self._close_block(s)
        last = sums[-1]
        if int(round(last[0])) == m:
            self._close_block(last)
            last = np.zeros(9)
        self._block = last

    def _block_count(self) -> int:
        return int(round(self._block[0]))

    def _close_block(self, s: Array) -> None:
        w = s[:3]  # regressors of a block sum: count, sum cos(outer), sum sin(outer)
        self._gram += np.outer(w, w)
        self._cross += np.outer(w, s[3:])
        self._sq += s[3:] ** 2
        if self._prev_w is not None:
            self._lag += np.outer(self._prev_w, w)
        self._prev_w = w
        self._nblocks += 1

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
            if seg.quantised:  # tr(S_q) - tr(G^-1 W^T S_q W), S_q = (2I - L - L^T) / 12
                P = self._lag[:k, :k]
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
        def arr(f):
            return np.array([f(s) for s in segs], float).reshape(len(segs), -1)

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
