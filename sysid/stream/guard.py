"""The stream guard between the source and the estimator: detects, reports and handles the
faults of a stream (report types and counter decoding in ``sysid.stream.faults``; the
plausibility of segments and results in ``sysid.estimators.shared.plausibility``).

Data flows one way: source -> chunks -> ``StreamGuard`` -> segment statistics -> estimator.
The guard passes ``move`` samples on at once and holds one segment at a time (memory: the
longest segment, never the stream), because its per-segment decisions need the whole segment.
Each fault is detected, reported (``FaultReport``: counts, and where: input sample index,
time, segment, axis) and handled:

- ``gap``: a time step above 1.5 sample intervals. The sample after a gap is kept: its pulses
  are increments over the longer interval (a counter read late), and the segment statistics
  use the real interval. A sample whose pulses do not fit its interval (increments lost with
  the rows) is then an outlier of the spike test below. A segment with more time in gaps
  than in samples is refused.
- ``duplicate``: a time at or before the last accepted one (a re-sent chunk, a clock stepping
  back): the sample is dropped.
- ``nonfinite``: a NaN or infinite time (dropped) or pulse (rejected, as below).
- ``counter_wrap``: where the log carries free-running counters instead of increments
  (sidecar key ``pulse_counter_bits``), counters become increments modulo 2^bits
  (``counters_to_increments``); each wrap is reported, none is an error.
- ``saturated``: a pulse at or beyond the stated range (sidecar ``accel_range_g``,
  ``gyro_range_dps``), or an outlier repeated at the segment's extreme value (a flat top).
- ``spike``: a per-sample pulse, normalised to one sample interval, further than the
  spike threshold (in robust sigmas) from the running median of ``spike_window`` samples
  (the statistic ``spike_z``; sigma: 1.4826 MAD of the residuals from that running median,
  floored at 1 count, the quantisation step). The threshold follows the noise's measured
  tail (``spike_threshold``, recorded per segment as ``spike_threshold``): per triad, the
  residuals beyond 1, 2, 4, ..., 1024 sigmas are counted over the segments seen so far (this
  one included); a tail no heavier than a normal one keeps ``spike_sigma``, a heavier one
  (Student-t noise well above the quantisation step) gets a power-law fit and the threshold
  at which a segment of its length alarms with probability 1e-3.
- ``unsettled``: a transient at the start of a segment: the cumulative deviation of the head
  from the rest of the segment (a mean for dwells, mean and first harmonic of the outer angle
  for rate runs) beyond ``settle_sigma`` (dwells) or ``settle_sigma_rate`` (rate runs) of its
  noise (the statistic ``settle_z``; with the noise taken from the data, mapped through its
  Student-t degrees of freedom so that the threshold holds whatever the segment's length:
  docs/guard.md). A dwell's unsettled head is trimmed; a rate run cannot
  lose its head without losing whole revolutions, so it is refused. A rate run's transient
  (tau 0.5 s) is caught 99% of the time from 4 per-sample noise sigmas on the 30x sensor (1 on
  the paper's; ``sysid.analysis.detectors``).

False alarms: every detector's statistic is recorded per segment (``FaultReport.statistics``)
and its threshold set from the statistic's distribution on clean simulated sessions, under
every noise model of ``sysid.analysis.detectors`` (white, 30x white, flicker, rate random
walk, temperature drift, sample-time jitter, Student-t, Student-t on the 30x sensor), dwells
and rate runs apart: under 1e-3 false alarms per segment (``examples/guard_rates.py``
measures them and the detection of injected faults). A refusal or alarm names the
statistic, its value and the threshold.
- ``refused``: a segment cut short (a rate run that is not a whole number of revolutions by
  its commanded outer angle, or not the plan's count; a dwell under ``min_dwell_fraction`` of
  the plan's, when the sidecar has the plan), a mode that contradicts the plan, a segment id
  seen again after others, commanded angles or rate not finite or not constant, too many
  rejected samples, an unsettled head over half a dwell, or a mean input norm far from the
  expected one (accelerometer in a dwell: 1 g; gyro in a rate run: the table's rate).

Rejected pulses (saturated, spike, non-finite) leave the segment statistics: each is replaced
by the mean rate of the segment's accepted samples over its own interval (rounded with the
fraction carried when the data are integer counts), so the segment mean is that of the
accepted samples while the time base stays whole. Trimmed heads and refused segments are
relabelled ``move``, which no estimator uses.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np

from sysid.model.chunk import MODE_NAMES, MOVE, RATE, STATIC, Chunk, SessionMeta, concat_chunks
from sysid.model.earth import rate_norm
from sysid.model.errors import SessionError
from sysid.model.frames import Array
from sysid.model.units import DEG
from sysid.stream.faults import (
    ACCEL_RANGE_KEY,
    AXES,
    COUNTER_BITS_KEY,
    GYRO_RANGE_KEY,
    CounterDecoder,
    Fault,
    FaultReport,
    as_number,
    sidecar_key,
)
from sysid.stream.segments import NoiseEstimate

GAP_FACTOR = 1.5  # a time step above this many sample intervals is a gap
# Thresholds set from the statistics measured on clean simulated sessions (every noise model
# of sysid.analysis.detectors, 3,000 segments each; examples/guard_rates.py): the largest
# 1e-4 quantile over the models of a Gumbel fit to each statistic, rounded up, so that a
# clean segment raises a false alarm with a probability well under 1e-3.
SPIKE_SIGMA = 8.0  # robust sigmas, the floor; 1e-4 quantiles 1.0-7.0 (jitter), measured max 6
# (student-t3). On noisy-student-t3 the tail fit raises it to 8-1,220 in dwells and 154-1,370 in
# rate runs (clean max 0.66 of it, 1,200 segments; at 8 it alarmed on 68% of the dwells)
# The spike threshold follows the measured tail (``spike_threshold``): per triad, the counts
# of |residual| beyond each of TAIL_LEVELS robust sigmas, pooled over the segments so far.
SPIKE_FALSE_ALARM = 1e-3  # per segment, both triads: the budget of the tail-fitted threshold
TAIL_LEVELS = 2.0 ** np.arange(11)  # robust sigmas: 1, 2, 4, ..., 1024
TAIL_MIN_COUNT = 2  # residuals an octave needs to enter the tail fit
HEAVY_FACTOR = 10.0  # a tail is heavy where it holds this many times a normal one's count
TAIL_ALPHA_MIN = 2.0  # the heaviest (power-law) tail taken for noise: finite variance
TAIL_ALPHA_LIGHT = 8.0  # a tail falling faster than 2^8 per octave is light (normal-like)
SETTLE_SIGMA = 6.5  # dwells; 1e-4 quantiles 5.2-6.5 (jitter), measured max 4.9
SETTLE_SIGMA_RATE = 8.0  # rate runs; 1e-4 quantiles 5.7-8.0 (jitter), measured max 5.2
QUANT_VAR = 1.0 / 6.0  # counts^2: error variance of a sum of carried-fraction counts
_MAD_SIGMA = 1.4826  # sigma of a normal distribution per median absolute deviation
_SHORT_MEDIAN = 64  # samples: a median of at most this many selects, of more sorts
_SPAN = 25  # samples per span sum in the white-noise estimate of the settling test
_MIN_SPANS_ESTIMATED = 10  # spans in the second half to test without a stated noise


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, length) of each run of True in a 1-D mask."""
    m = np.concatenate(([False], mask, [False]))
    edges = np.flatnonzero(m[1:] != m[:-1])
    return [(int(a), int(b - a)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _median(a: Array, axis: int = 0) -> Array:
    """``np.median(a, axis)`` of finite data, the same values at a fraction of the cost, along
    a contiguous copy of the axis: a short one (a running median's blocks) by one order
    statistic per partition (np.median selects the middle one or two and the last element,
    its NaN check, which takes the selection's slow path), a long one sorted (a segment's
    quantised counts take few values, on which the selection degrades and numpy's vectorised
    sort does not)."""
    part = np.moveaxis(a, axis, -1).copy()  # C-contiguous
    n = part.shape[-1]
    k = n // 2
    if n > _SHORT_MEDIAN:
        part.sort(axis=-1)
        return part[..., k] if n % 2 else (part[..., k - 1] + part[..., k]) / 2.0
    part.partition(k, axis=-1)
    if n % 2:
        return part[..., k]
    return (part[..., :k].max(axis=-1) + part[..., k]) / 2.0


def _plan_steps(plan: Any) -> list[dict[str, Any]] | None:
    """The plan's steps as dicts, when the sidecar carries the plan (a table, or a name in
    plans/); None when it does not, or the plan cannot be read."""
    if isinstance(plan, str):
        from sysid.model.errors import PlanError
        from sysid.model.plans import load_plan

        try:
            return [vars(s) for s in load_plan(plan).steps]
        except (PlanError, OSError, ValueError):
            return None
    if isinstance(plan, dict) and isinstance(plan.get("steps"), list):
        steps = plan["steps"]
        return steps if all(isinstance(s, dict) for s in steps) else None
    return None


class StreamGuard:
    """Detects, reports and handles the faults of a stream (module docstring).

    meta: the session's sidecar (sample rate, scales, plan, ranges, counter bits);
    spike_sigma, spike_window: the spike test; settle_sigma, settle_sigma_rate: the settling
    test's thresholds on dwells and on rate runs (defaults: the measured ones, module
    docstring);
    max_rejected_fraction: above this share of rejected samples a segment is refused;
    max_norm_error: a segment whose mean input norm (accelerometer in a dwell, gyro in a rate
    run) is off the expected one (1 g; the table's rate plus the vertical Earth rate) by more
    than this fraction is refused (a wrong pulse scale, a dead triad);
    min_dwell_fraction: a dwell shorter than this share of the plan's is refused;
    counter_bits, accel_range_g, gyro_range_dps: override the sidecar's keys.

    ``filter(chunks)`` yields the guarded stream; ``report()`` says what was found so far.
    ``get_state()`` / ``from_state()`` checkpoint it (JSON-safe) with the segment it holds.
    """

    def __init__(self, meta: SessionMeta, *, spike_sigma: float = SPIKE_SIGMA,
                 spike_window: int = 21, settle_sigma: float = SETTLE_SIGMA,
                 settle_sigma_rate: float = SETTLE_SIGMA_RATE, max_rejected_fraction: float = 0.1,
                 max_norm_error: float = 0.5,
                 min_dwell_fraction: float = 0.5, counter_bits: int | None = None,
                 accel_range_g: float | None = None, gyro_range_dps: float | None = None,
                 max_records: int = 100) -> None:
        if spike_window < 3 or spike_window % 2 == 0:
            raise ValueError(f"spike_window must be odd and >= 3, got {spike_window}")
        self.meta = meta
        self.dt = 1.0 / meta.sample_rate_hz
        self.options = {"spike_sigma": float(spike_sigma), "spike_window": int(spike_window),
                        "settle_sigma": float(settle_sigma),
                        "settle_sigma_rate": float(settle_sigma_rate),
                        "max_rejected_fraction": float(max_rejected_fraction),
                        "max_norm_error": float(max_norm_error),
                        "min_dwell_fraction": float(min_dwell_fraction),
                        "max_records": int(max_records)}
        bits = counter_bits if counter_bits is not None else sidecar_key(meta, COUNTER_BITS_KEY)
        self.decoder = None if bits is None else CounterDecoder(int(bits))
        a_range = sidecar_key(meta, ACCEL_RANGE_KEY) if accel_range_g is None else accel_range_g
        g_range = sidecar_key(meta, GYRO_RANGE_KEY) if gyro_range_dps is None else gyro_range_dps
        self.ranges = (a_range, g_range)
        # saturation limits in pulses per nominal sample interval, per axis (inf: none stated)
        lim = np.full(6, np.inf)
        if a_range is not None:
            lim[:3] = np.asarray(meta.scale.accel_pps_per_g) * a_range * self.dt
        if g_range is not None:
            lim[3:] = np.asarray(meta.scale.gyro_pulses_per_arcsec) * g_range * 3600 * self.dt
        self._limit = lim
        stated = meta.stated_noise
        self._white_var = (np.zeros(6) if stated is None else np.concatenate(
            [(v := NoiseEstimate.from_densities(*stated, meta)).acc_var, v.gyro_var]))
        self._steps = _plan_steps(meta.plan)
        # the spike test's pooled tail counts per triad (spike_threshold)
        self._tail_seen = np.zeros(2)
        self._tail_beyond = np.zeros((2, len(TAIL_LEVELS)))
        self._tail_normal = np.zeros((2, len(TAIL_LEVELS)))
        self._report = FaultReport(max_records=int(max_records))
        self._seen = 0  # input samples so far
        self._last_t: float | None = None  # time of the last accepted sample
        self._closed: set[int] = set()
        self._buf: list[tuple[Chunk, np.ndarray]] = []
        self._buf_id: int | None = None
        self._buf_prev_t: float | None = None
        self._prev_t: float | None = None  # time of the last sample passed on or held

    # -- public ---------------------------------------------------------------------------
    def filter(self, chunks: Iterable[Chunk]) -> Iterator[Chunk]:
        """The guarded stream: the same samples less the dropped ones, with rejected pulses
        replaced and refused or trimmed samples relabelled ``move``."""
        for chunk in chunks:
            yield from self.push(chunk)
        yield from self.close()

    def push(self, chunk: Chunk) -> list[Chunk]:
        """Guard one chunk; returns what can be passed on now (segments wait to be whole)."""
        index = self._seen + np.arange(len(chunk))
        self._seen += len(chunk)
        chunk, index = self._check_times(chunk, index)
        if len(chunk) and self.decoder is not None:
            chunk = self._decode(chunk, index)
        return self._route(chunk, index)

    def close(self) -> list[Chunk]:
        """End of stream: the held segment, guarded."""
        return self._close_segment()

    def report(self) -> FaultReport:
        return self._report

    def rejected_samples(self, segment: int) -> int:
        """Samples of ``segment`` whose pulses were replaced (trimmed ones not included)."""
        return self._report.rejected.get(segment, 0)

    def get_state(self) -> dict[str, Any]:
        buf = concat_chunks([c for c, _ in self._buf]) if self._buf else None
        return {
            "options": self.options, "counter_bits": None if self.decoder is None
            else self.decoder.bits, "ranges": list(self.ranges),
            "counter_previous": None if self.decoder is None or self.decoder.previous is None
            else self.decoder.previous.tolist(),
            "report": self._report.to_dict(), "seen": self._seen, "last_t": self._last_t,
            "closed": sorted(self._closed), "buffer_id": self._buf_id,
            "buffer_prev_t": self._buf_prev_t, "prev_t": self._prev_t,
            "buffer": None if buf is None else {k: np.asarray(v).tolist()
                                                for k, v in buf.to_columns().items()},
            "tail_seen": self._tail_seen.tolist(), "tail_beyond": self._tail_beyond.tolist(),
            "tail_normal": self._tail_normal.tolist(),
            "buffer_index": np.concatenate([i for _, i in self._buf]).tolist()
            if self._buf else [],
        }

    @classmethod
    def from_state(cls, meta: SessionMeta, state: dict[str, Any]) -> StreamGuard:
        o = state["options"]
        g = cls(meta, spike_sigma=o["spike_sigma"], spike_window=o["spike_window"],
                settle_sigma=o["settle_sigma"],
                settle_sigma_rate=o.get("settle_sigma_rate", SETTLE_SIGMA_RATE),
                max_rejected_fraction=o["max_rejected_fraction"],
                max_norm_error=o["max_norm_error"],
                min_dwell_fraction=o["min_dwell_fraction"], counter_bits=state["counter_bits"],
                accel_range_g=state["ranges"][0], gyro_range_dps=state["ranges"][1],
                max_records=o["max_records"])
        if g.decoder is not None and state["counter_previous"] is not None:
            g.decoder.previous = np.asarray(state["counter_previous"], float)
        g._report = FaultReport.from_dict(state["report"])
        g._seen, g._last_t = int(state["seen"]), state["last_t"]
        g._closed = set(state["closed"])
        g._buf_id, g._buf_prev_t = state["buffer_id"], state["buffer_prev_t"]
        g._prev_t = state["prev_t"]
        if "tail_seen" in state:
            g._tail_seen = np.asarray(state["tail_seen"], float)
            g._tail_beyond = np.asarray(state["tail_beyond"], float)
            g._tail_normal = np.asarray(state["tail_normal"], float)
        if state["buffer"] is not None:
            cols = {k: np.asarray(v) for k, v in state["buffer"].items()}
            g._buf = [(Chunk.from_columns(cols), np.asarray(state["buffer_index"], np.int64))]
        return g

    # -- time base ------------------------------------------------------------------------
    def _check_times(self, chunk: Chunk, index: np.ndarray) -> tuple[Chunk, np.ndarray]:
        """Drop samples with non-finite times or times not after the last accepted one;
        report the gaps of the rest."""
        t = np.asarray(chunk.t_s, float)
        if len(t) == 0:
            return chunk, index
        unknown = (chunk.mode < 0) | (chunk.mode >= len(MODE_NAMES))
        if unknown.any():
            i = int(np.argmax(unknown))
            raise SessionError(f"stream: sample {int(index[i])}: unknown mode code "
                               f"{int(chunk.mode[i])} (expected 0 static, 1 rate, 2 move)")
        last = -math.inf if self._last_t is None else self._last_t
        finite = np.isfinite(t)
        # a sample is kept if its time exceeds every earlier time (running max of the input)
        before = np.maximum.accumulate(np.concatenate(([last], np.where(finite, t, -np.inf))))
        keep = finite & (t > before[:-1])
        if not keep.all():
            seg = np.where(chunk.mode == MOVE, -1, chunk.segment)
            for a, n in _runs(~finite):
                self._report.add(Fault("nonfinite", int(index[a]), math.nan, int(seg[a]),
                                       None, n, "time is not finite: sample dropped"))
            for a, n in _runs(finite & ~keep):
                self._report.add(Fault(
                    "duplicate", int(index[a]), float(t[a]), int(seg[a]), None, n,
                    f"time not after {before[a]:.6g} s (repeated or decreasing): "
                    f"{n} sample(s) dropped"))
            chunk, index, t = chunk[keep], index[keep], t[keep]
            if len(t) == 0:
                return chunk, index
        if self._last_t is not None:
            steps = np.diff(t, prepend=self._last_t)
        else:
            steps = np.concatenate(([self.dt], np.diff(t)))
        for i in np.flatnonzero(steps > GAP_FACTOR * self.dt).tolist():
            missing = int(round(steps[i] / self.dt)) - 1
            seg_id = -1 if chunk.mode[i] == MOVE else int(chunk.segment[i])
            self._report.add(Fault("gap", int(index[i]), float(t[i]), seg_id, None, missing,
                                   f"{steps[i]:.6g} s since the previous sample: about "
                                   f"{missing} sample(s) missing"))
        self._last_t = float(t[-1])
        return chunk, index

    def _decode(self, chunk: Chunk, index: np.ndarray) -> Chunk:
        decoder = self.decoder
        assert decoder is not None, "_decode is called only with a counter decoder"
        first = decoder.previous is None
        inc, wraps = decoder.decode(np.hstack([chunk.acc, chunk.gyro]))
        seg = np.where(chunk.mode == MOVE, -1, chunk.segment)
        for i, j in np.argwhere(wraps):
            self._report.add(Fault("counter_wrap", int(index[i]), float(chunk.t_s[i]),
                                   int(seg[i]), AXES[j], 1,
                                   f"{decoder.bits}-bit counter wrapped"))
        out = Chunk(**{**vars(chunk), "acc": inc[:, :3], "gyro": inc[:, 3:]})
        if first:  # the first reading is only the reference of the increments
            self._report.notes.append(f"counters: sample {int(index[0])} is the reference "
                                      "reading (no increment) and was dropped")
            out = out[1:]
        return out

    # -- routing --------------------------------------------------------------------------
    def _route(self, chunk: Chunk, index: np.ndarray) -> list[Chunk]:
        """Moves pass at once; segment samples are held until their segment is complete."""
        out: list[Chunk] = []
        if len(chunk) == 0:
            return out
        if self.decoder is not None and len(index) != len(chunk):
            index = index[1:]  # the counter reference sample was dropped
        key = np.where(chunk.mode == MOVE, -1, chunk.segment)
        starts = np.flatnonzero(np.diff(key, prepend=key[0] - 1))
        ends = np.append(starts[1:], len(chunk))
        for a, b in zip(starts, ends, strict=True):
            k = int(key[a])
            if self._buf and self._buf_id != k:
                out.extend(self._close_segment())
            part = chunk[a:b]
            if k < 0:
                out.append(part)
                self._prev_t = float(part.t_s[-1])
                continue
            if not self._buf:
                self._buf_id = k
                self._buf_prev_t = self._prev_t
            self._buf.append((part, index[a:b]))
            self._prev_t = float(part.t_s[-1])
        return out

    # -- one segment ----------------------------------------------------------------------
    def _close_segment(self) -> list[Chunk]:
        if not self._buf:
            return []
        c = concat_chunks([p for p, _ in self._buf])
        index = np.concatenate([i for _, i in self._buf])
        assert self._buf_id is not None, "a filled buffer has its segment id"
        seg_id, prev_t = int(self._buf_id), self._buf_prev_t
        self._buf, self._buf_id = [], None
        self._prev_t = float(c.t_s[-1])
        reason, c = self._guard_segment(seg_id, c, index, prev_t)
        if reason is not None:
            self._report.refused[seg_id] = reason
            self._report.add(Fault("refused", int(index[0]), float(c.t_s[0]), seg_id, None,
                                   len(c), reason))
            c = _as_move(c)
        self._closed.add(seg_id)
        return [c]

    def _guard_segment(self, seg_id: int, c: Chunk, index: np.ndarray,
                       prev_t: float | None) -> tuple[str | None, Chunk]:
        """(reason to refuse or None, the segment with rejected pulses replaced and an
        unsettled head relabelled move)."""
        n = len(c)
        mode = int(c.mode[0])
        name = MODE_NAMES[mode]
        if seg_id in self._closed:
            return f"segment id {seg_id} seen again after other samples", c
        step = (self._steps[seg_id] if self._steps is not None and 0 <= seg_id < len(self._steps)
                else None)
        if step is not None and step.get("mode") in MODE_NAMES and step["mode"] != name:
            return f"labelled {name}, but step {seg_id} of the plan is {step['mode']}", c
        odd = _commanded_problem(c, mode)
        if odd:
            return odd, c
        dt = np.diff(c.t_s, prepend=c.t_s[0] - self.dt if prev_t is None else prev_t)
        w = dt / self.dt  # sample lengths in nominal intervals
        self._report.statistics[seg_id] = {"gap_steps": float(w.max())}
        span = float(dt.sum())
        if span > 2 * n * self.dt:
            return (f"{span - n * self.dt:.6g} s of its {span:.6g} s are gaps "
                    f"({n} samples)"), c
        pulses = np.hstack([c.acc, c.gyro])
        bad = self._reject(seg_id, c, index, pulses, w)
        if bad.any():
            rows = bad.any(axis=1)
            frac = rows.sum() / n
            if frac > self.options["max_rejected_fraction"]:
                kinds = sorted({f.kind for f in self._report.faults if f.segment == seg_id})
                return (f"{rows.sum()} of {n} samples rejected ({', '.join(kinds) or 'faults'}"
                        f"; above {self.options['max_rejected_fraction']:.0%})"), c
            pulses = _impute(pulses, bad, w)
            c = Chunk(**{**vars(c), "acc": pulses[:, :3], "gyro": pulses[:, 3:]})
            self._report.rejected[seg_id] = int(rows.sum())
        head, settled, z_last = self._unsettled_head(seg_id, c, pulses, w)
        if head or not settled:
            t_head = float(dt[:head].sum())
            thr = self._settle_threshold(mode)
            z0 = self._report.statistics[seg_id]["settle_z"]
            score = f"settle_z {z0:.3g} > threshold {thr:.3g}"
            if mode == RATE:
                self._report.add(Fault("unsettled", int(index[0]), float(c.t_s[0]), seg_id,
                                       None, max(head, 1), f"{score}: transient over the "
                                       f"first {t_head:.3g} s"))
                return (f"rate run not settled: {score}, transient over its first "
                        f"{t_head:.3g} s (the head cannot be trimmed without breaking whole "
                        "revolutions)"), c
            if head > n // 2 or not settled:
                return (f"dwell not settled: {score}, transient over more than half of it"
                        if settled else f"dwell not settled: {score}, still drifting after "
                        f"{t_head:.3g} s trimmed (settle_z {z_last:.3g})"), c
            self._report.add(Fault("unsettled", int(index[0]), float(c.t_s[0]), seg_id, None,
                                   head, f"{score}: transient over the first {t_head:.3g} s: "
                                   "trimmed"))
            self._report.trimmed[seg_id] = head
            c = concat_chunks([_as_move(c[:head]), c[head:]])
            dt, w = dt[head:], w[head:]
        kept = c[head:]  # the segment's samples are not moves but for a trimmed head
        return self._check_norm(mode, kept, float(dt.sum())) or \
            self._check_length(step, mode, kept, dt), c

    def _check_norm(self, mode: int, c: Chunk, duration: float) -> str | None:
        """A mean input norm far from the expected one: the reason, or None."""
        meta = self.meta
        if mode == STATIC:
            got = float(np.linalg.norm(c.acc.sum(axis=0) / np.asarray(
                meta.scale.accel_pps_per_g) / duration))  # g
            want, unit, sensor, key = 1.0, "g", "accelerometer", "accel_scale_pps_per_g"
        else:
            got = float(np.linalg.norm(c.gyro.sum(axis=0) / np.asarray(
                meta.scale.gyro_pulses_per_arcsec) / duration)) / 3600.0  # deg/s
            rate = float(np.median(c.outer_rate_dps)) * DEG
            want = float(rate_norm(np.array([rate]), meta.latitude_rad)[0]) / DEG
            unit, sensor, key = "deg/s", "gyro", "gyro_scale_pulses_per_arcsec"
        if abs(got / want - 1.0) <= self.options["max_norm_error"]:
            return None
        return (f"{sensor} reads a mean norm of {got:.4g} {unit}, expected {want:.4g} {unit}: "
                f"a dead triad, or a wrong {key} in the sidecar?")

    def _reject(self, seg_id: int, c: Chunk, index: np.ndarray, pulses: Array,
                w: Array) -> np.ndarray:
        """(n, 6) mask of rejected pulses (non-finite, saturated, spikes), reported. Records
        the statistics ``spike_z`` (the largest |pulse - running median| in robust sigmas
        over the finite, unsaturated pulses) and ``range_fraction`` (the largest |pulse| as a
        share of the stated range, NaN without one). The work runs on one contiguous row per
        axis, (6, n): numpy reduces an (n, 6) array along its samples, and broadcasts a
        per-axis value over it, one short row at a time."""
        rows = np.ascontiguousarray(pulses.T)
        finite = np.isfinite(rows)
        p = rows / w  # per nominal interval
        nonfinite = ~finite
        if nonfinite.any():
            with warnings.catch_warnings():  # an axis with no finite pulse: median 0
                warnings.simplefilter("ignore", RuntimeWarning)
                med = np.nanmedian(np.where(finite, p, np.nan), axis=1)
            p = np.where(finite, p, np.where(np.isfinite(med), med, 0.0)[:, None])
        z, dev, raw = _spike_rows(p, int(self.options["spike_window"]))
        sigma = np.maximum(raw, 1.0)
        stated = finite & (np.abs(p) >= (self._limit - 1.0)[:, None])
        usable = finite & ~stated
        thr = np.repeat([self._tail_threshold(t, z[k], usable[k], raw[k], sigma[k])
                         for t, k in ((0, slice(0, 3)), (1, slice(3, 6)))], 3)
        stats = self._report.statistics.setdefault(seg_id, {})
        ratio = z / thr[:, None]  # >= 0: the largest over the usable ones, 0 if none
        worst = int(np.argmax((ratio if usable.all() else np.where(usable, ratio, 0.0))
                              .max(axis=1)))
        stats["spike_z"] = float(np.max(z[worst], where=usable[worst], initial=0.0))
        stats["spike_threshold"] = float(thr[worst])
        stats["range_fraction"] = (float(np.max(np.abs(p) / self._limit[:, None], where=finite,
                                                initial=0.0))
                                   if np.isfinite(self._limit).any() else math.nan)
        cand = (z > thr[:, None]) & usable
        # a flat top (clipped at one value) longer than half the window moves the running
        # median with it: its candidates are the outliers from the segment's median
        g_dev = p - _median(p, axis=1)[:, None]
        g_sigma = np.maximum(_MAD_SIGMA * _median(np.abs(g_dev), axis=1), 1.0)
        top = cand | ((np.abs(g_dev) > (thr * g_sigma)[:, None]) & usable)
        flat = np.zeros_like(cand)
        for j in _rows_with(top):
            row, tj = rows[j], top[j]
            for v in (row[tj].max(), row[tj].min()):
                hit = tj & (row == v)
                if hit.sum() >= 2 and v in (np.nanmax(row), np.nanmin(row)):
                    flat[j] |= hit
        spike = cand & ~flat

        def peak(j: int, a: int, m: int) -> str:
            k = a + int(np.argmax(z[j, a:a + m]))
            return (f"spike_z {z[j, k]:.3g} > threshold {thr[j]:.3g} ({dev[j, k]:+.6g} "
                    f"counts from the running median, robust sigma {sigma[j]:.3g})")

        details = (
            ("nonfinite", nonfinite, lambda j, a, m: "pulse not finite"),
            ("saturated", stated, lambda j, a, m: "at or beyond the stated range "
                                                  f"({self._limit[j]:.6g} counts/sample)"),
            ("saturated", flat, lambda j, a, m: f"clipped at {rows[j, a]:.6g} counts "
                                                "(repeated extreme value)"),
            ("spike", spike, peak))
        for kind, mask, what in details:
            for j in _rows_with(mask):
                for a, m in _runs(mask[j]):
                    self._report.add(Fault(kind, int(index[a]), float(c.t_s[a]), seg_id,
                                           AXES[j], m, what(j, a, m)))
        return (nonfinite | stated | flat | spike).T

    def _tail_threshold(self, triad: int, z: Array, usable: np.ndarray, raw: Array,
                        sigma: Array) -> float:
        """The spike threshold of one triad (0 accelerometer, 1 gyro) for this segment, robust
        sigmas: its residuals ``z`` (3, n) (where ``usable``) join the pooled tail counts, and
        so does what a normal noise of the unfloored robust sigmas ``raw`` (3,) would put
        beyond each level of ``sigma`` (3,); ``spike_threshold`` reads the threshold."""
        per_axis = np.count_nonzero(usable, axis=1)
        total = int(per_axis.sum())
        self._tail_seen[triad] += total
        # bin i holds TAIL_LEVELS[i - 1] < z <= TAIL_LEVELS[i]; beyond level i: bins above i
        # (bin 0 is not needed: most residuals are in it)
        tail = z > TAIL_LEVELS[0]
        bins = np.bincount(np.searchsorted(TAIL_LEVELS, z[tail if total == z.size
                                                          else tail & usable]),
                           minlength=len(TAIL_LEVELS) + 1)
        self._tail_beyond[triad] += np.cumsum(bins[::-1])[::-1][1:]
        with np.errstate(divide="ignore"):  # a sigma of 0 (quantised): no normal tail
            scale = np.outer(sigma / (raw * math.sqrt(2.0)), TAIL_LEVELS)
        self._tail_normal[triad] += per_axis @ _erfc(scale)
        return spike_threshold(int(self._tail_seen[triad]), self._tail_beyond[triad],
                               self._tail_normal[triad], max(total, 1),
                               self.options["spike_sigma"])

    def _unsettled_head(self, seg_id: int, c: Chunk, pulses: Array,
                        w: Array) -> tuple[int, bool, float]:
        """(samples to trim from the head, settled after the trim, the last test's statistic)
        by ``settle_z``; records the untrimmed segment's statistic ``settle_z``. Above
        ``settle_sigma`` the head is trimmed where |D_h| peaks and the test repeated on the
        rest, so that a long transient goes in full; still unsettled after three trims (or a
        rate run after one), the segment has not settled."""
        n = len(pulses)
        if int(c.mode[0]) == RATE:
            phi = np.deg2rad(c.outer_deg) - 0.5 * np.deg2rad(c.outer_rate_dps) * w * self.dt
            X = np.column_stack([np.ones(n), np.cos(phi), np.sin(phi)]) * w[:, None]
        else:
            X = w[:, None]
        start, tries, z_max = 0, 1 if int(c.mode[0]) == RATE else 4, math.nan
        stats = self._report.statistics.setdefault(seg_id, {})
        stats["settle_z"] = math.nan
        # without a stated noise floor the white noise is estimated from the second half's
        # span sums, and a short half leaves it too few degrees of freedom to hold the rate
        shortest = (8 if self._white_var.any() else 2 * _MIN_SPANS_ESTIMATED) * _SPAN
        for _ in range(tries):
            if n - start < shortest:
                return start, True, z_max
            z = settle_z(X[start:], pulses[start:], w[start:], self._white_var)
            z_max = float(z.max())
            if start == 0:
                stats["settle_z"] = z_max
            if z_max <= self._settle_threshold(int(c.mode[0])):
                return start, True, z_max
            start += int(np.argmax(z)) + 1
        return start, False, z_max

    def _settle_threshold(self, mode: int) -> float:
        return self.options["settle_sigma_rate" if mode == RATE else "settle_sigma"]

    def _check_length(self, step: dict[str, Any] | None, mode: int, c: Chunk,
                      dt: Array) -> str | None:
        """A segment cut short (by its outer angle, or by the plan's ``step``): the reason,
        or None."""
        duration = float(dt.sum())
        if mode == RATE:
            rate = float(np.median(c.outer_rate_dps))
            outer = np.unwrap(np.deg2rad(c.outer_deg)) / DEG
            travel = abs(outer[-1] - outer[0]) + abs(rate) * self.dt
            revs = travel / 360.0
            whole = round(revs)
            if whole < 1 or abs(travel - 360.0 * whole) > 0.5 * abs(rate) * self.dt:
                return (f"rate run cut short: its commanded outer angle covers {revs:.4g} "
                        "revolutions, not a whole number")
            planned = as_number(step.get("revolutions")) if step is not None else None
            if planned is not None and whole != planned:
                return f"rate run of {whole} revolution(s), the plan's step has {planned:g}"
        elif mode == STATIC and step is not None:
            planned = as_number(step.get("dwell_s"))
            if planned is not None and duration < self.options["min_dwell_fraction"] * planned:
                return f"dwell cut short: {duration:.4g} s of the plan's {planned:.4g} s"
        return None


def spike_threshold(seen: int, beyond: Array, normal: Array, samples: int,
                    floor: float) -> float:
    """The spike test's threshold for one triad, robust sigmas.

    seen: residuals z = |pulse - running median| / sigma pooled so far (this segment's
    included); beyond: how many of them exceed each of ``TAIL_LEVELS``, shape (11,); normal:
    how many a normal noise of each axis's unfloored robust sigma would put there, (11,);
    samples: this segment's residuals (its samples times three axes); floor: the threshold
    for a tail no heavier than normal (``spike_sigma``).

    The noise's tail is the run of octaves (L, 2L] from 2 or 4 sigmas up, each holding
    ``TAIL_MIN_COUNT`` residuals or more and 2^``TAIL_ALPHA_MIN`` times fewer than the octave
    below (a spike lands in one octave; a plateau of spikes leaves those below it empty). The
    tail is heavy when on some octave of the run the count is ``HEAVY_FACTOR`` times the
    normal one (a quantised axis, of sigma 0, has none) and the run has two octaves or more,
    or goes on past its one octave (a residual in the next: a light tail stops there, and a
    lone spike is further out), or falls into it by less than 2^``TAIL_ALPHA_LIGHT``. Its
    survival function is then a power law from the run's top octave (L, 2L]: P(z > x) =
    P(z > L) (x / L)^-alpha, alpha = log2 of the counts in the top two octaves, each moved two
    Poisson sigmas toward the heavier tail, and at least ``TAIL_ALPHA_MIN`` (which it is when
    the run has under three octaves: next to the body, and to quantisation, the slope is too
    steep), P(z > L) = the top octave's count / (1 - 2^-alpha). The threshold x has P(z > x)
    = SPIKE_FALSE_ALARM / (2 samples), half the segment's false-alarm budget per triad;
    never below ``floor``.
    """
    # counts between each level and the next: a spike lands in one band, a plateau of
    # spikes (as many beyond 2L as beyond L) leaves the bands below it empty
    within = beyond - np.append(beyond[1:], 0.0)
    normal_within = normal - np.append(normal[1:], 0.0)
    decays = (within[1:] >= TAIL_MIN_COUNT) & (within[:-1] >= 2.0**TAIL_ALPHA_MIN * within[1:])
    if not decays[:2].any():  # a tail starts at the body (2 or 4 sigmas); far out, a few
        return floor  # spikes of spread sizes can look like one
    first = 1 if decays[0] else 2
    top = first + int(np.argmin(np.append(decays[first - 1:], False))) - 1
    run = slice(first, top + 1)
    past = within[top + 1] if top + 1 < len(within) else 0.0
    steep = within[top - 1] >= 2.0**TAIL_ALPHA_LIGHT * within[top]
    if (top == first and past < 1.0 and steep) or not np.any(
            within[run] >= HEAVY_FACTOR * normal_within[run]):
        return floor
    upper = within[top] + 2.0 * math.sqrt(within[top])
    alpha = TAIL_ALPHA_MIN  # the run's first level borders the body: its slope is too steep
    if top - 1 > first:
        lower = within[top - 1] - 2.0 * math.sqrt(within[top - 1])
        alpha = max(alpha, math.log2(lower / upper))
    beyond_top = upper / (1.0 - 2.0**-alpha)  # the band's share of a power law's tail
    p = SPIKE_FALSE_ALARM / (2.0 * samples)
    return max(floor, float(TAIL_LEVELS[top]) * (beyond_top / seen / p) ** (1.0 / alpha))


def spike_z(p: Array, window: int) -> tuple[Array, Array, Array]:
    """The spike statistic: (z, dev, raw) with dev = p - its running median over ``window``
    samples, raw = 1.4826 MAD of dev (each column's unfloored robust sigma, the running
    median's residuals: a rate run's rotating gravity does not widen it) and z = |dev| /
    max(raw, 1 count). p: pulses per nominal interval, (..., n, k), any leading axes being
    segments (vectorised); z and dev have p's shape, raw (..., k)."""
    lead, (n, k) = p.shape[:-2], p.shape[-2:]
    z, dev, raw = _spike_rows(np.ascontiguousarray(np.moveaxis(p, -2, -1)).reshape(-1, n),
                              window)

    def back(a: Array) -> Array:
        return np.moveaxis(a.reshape(*lead, k, n), -1, -2)

    return back(z), back(dev), raw.reshape(*lead, k)


def _spike_rows(p: Array, window: int) -> tuple[Array, Array, Array]:
    """``spike_z`` of each row of p, (m, n) C-contiguous: z and dev (m, n), raw (m,)."""
    dev = p - _median_rows(p, window)
    raw = _MAD_SIGMA * _median(np.abs(dev), axis=1)
    z = np.abs(dev) / np.maximum(raw, 1.0)[:, None]
    return z, dev, raw


def _running_median(p: Array, window: int) -> Array:
    """Running median of each column of p (n, k) over ``window`` (odd) samples, mirrored at
    the ends so that an outlier in the first or last sample is not its own median.

    Where the signal is smooth the medians of consecutive blocks of ``window`` samples,
    interpolated linearly between the blocks' centres (extrapolated beyond the first and
    last), are that median to well within the noise, at a twentieth of the cost (scipy's rank
    filter was half the guard's time): a spike moves its block's median by one rank. Where
    the block medians bend by more than 4 robust sigmas of their second difference (a step,
    a clipped shock, the ends of a short segment), the rank filter gives the exact running
    median, so edges stay sharp."""
    return _median_rows(np.ascontiguousarray(p.T), window).T


def _median_rows(p: Array, window: int) -> Array:
    """``_running_median`` of each row of p, (k, n) C-contiguous (one contiguous row per
    column: numpy runs the (n, k) layout's per-column work one short row at a time)."""
    k, n = p.shape
    m = n // window
    if m < 4:
        return _rank_median(p, window, 0, n)
    lead = (n - m * window) // 2  # the blocks centred in the segment
    med = _median(p[:, lead:lead + m * window].reshape(k, m, window), axis=2)  # (k, m)
    centres = lead + window * np.arange(m) + (window - 1) / 2
    t = np.arange(n)
    before = np.clip(np.searchsorted(centres, t), 1, m - 1) - 1  # the block centre before
    level = med[:, before] + (t - centres[before]) / window * np.diff(med, axis=1)[:, before]
    # a block median's sigma is about 1.25 s / sqrt(window), s the per-sample sigma (from
    # first differences, robust); its second difference's is sqrt(6) times that
    s = _MAD_SIGMA * _median(np.abs(np.diff(p, axis=1)), axis=1) / math.sqrt(2.0)
    bend = np.abs(med[:, 2:] - 2.0 * med[:, 1:-1] + med[:, :-2]) > np.maximum(
        4.0 * math.sqrt(6.0) * 1.2533 * s / math.sqrt(window), 1.0)[:, None]
    rough = np.zeros(m, bool)
    for j in np.flatnonzero(bend.any(axis=0)).tolist():  # block j + 1 bends: j .. j + 2 exact
        rough[j:j + 3] = True
    for a, b in _runs(rough):
        lo = 0 if a == 0 else lead + a * window
        hi = n if a + b == m else lead + (a + b) * window
        level[:, lo:hi] = _rank_median(p, window, lo, hi)
    return level


def _rank_median(p: Array, window: int, lo: int, hi: int) -> Array:
    """The exact running median (mirrored at the segment's ends) of columns lo:hi of each row
    of p (k, n): the columns beyond lo:hi that its windows reach are filtered with them."""
    h = window // 2
    a, b = max(lo - h, 0), min(hi + h, p.shape[1])
    from scipy.ndimage import median_filter  # here: scipy costs 0.3 s to import

    out = median_filter(np.ascontiguousarray(p[:, a:b]), size=(1, window), mode="mirror")
    return out[:, lo - a:hi - a]


def settle_z(X: Array, pulses: Array, w: Array, white_var: Array) -> Array:
    """The settling statistic of a segment's head, shape (..., m // 2).

    X: regressors of the pulses over each sample, (m, k) (a dwell: ``w``; a rate run: ``w``
    times 1, cos, sin of the outer angle); pulses: (..., m, 6), any leading axes being segments
    of the same X and w (vectorised); w: sample lengths in nominal intervals, (m,); white_var:
    a floor for the white per-sample variance, counts^2, (6,).

    D_h, the cumulative sum over the first h samples of the residuals from the fit of the
    whole segment, is a bridge from 0 to 0 when the segment is settled. Its variance is
    propagated through the fit from two parts of the noise, both estimated from the second
    half's residuals: the white noise (from differences of span sums) and the endpoint noise,
    which telescopes in a sum (the carried quantisation fraction, 1/12 count^2, and the
    sample-time jitter: the negative lag-one autocovariance of the pulses, floored at 1/12).
    Returns max over axes of |D_h| / sigma(D_h), sigma floored at its value for h = m / 8.
    """
    m = pulses.shape[-2]
    Gi = np.linalg.pinv(X.T @ X)  # pinv: a rate run whose outer angle never moves
    r = pulses - X @ (Gi @ (X.T @ pulses))
    half = m // 2
    tail = r[..., half:, :]
    # x_k = a_k - a_(k-1) + white: cov(x_k, x_(k+1)) = -var(a)
    endpoint = np.maximum(-np.mean(tail[..., 1:, :] * tail[..., :-1, :], axis=-2), 1.0 / 12.0)
    k = (m - half) // _SPAN
    sums = r[..., m - k * _SPAN:, :].reshape(*r.shape[:-2], k, _SPAN, r.shape[-1]).sum(axis=-2)
    # differences of adjacent span sums ignore a slow drift; their endpoint part is
    # a2 - 2 a1 + a0 (variance 6 var(a)), their white part 2 _SPAN s^2
    d2 = np.mean(np.diff(sums, axis=-2) ** 2, axis=-2)
    # Without a stated floor the endpoint part is not subtracted: under a count of white
    # noise the carried fraction moves by nearly the same step every sample and its lag-one
    # covariance overstates the endpoint part (up to twice 1/12), which would take the white
    # part to 0; the span sums' share of it (6/12 count^2) then widens sigma a little.
    estimated = (d2 - np.where(white_var > 0, 6.0 * endpoint, 0.0)) / (2 * _SPAN)
    white = np.maximum(estimated, white_var)
    # degrees of freedom of the white estimate: the mean of k - 1 squared differences of
    # adjacent span sums (neighbours correlated -1/2) has 2 (k - 1) / 3; with a stated floor
    # the estimate cannot fall below the noise, and sigma is taken as known
    nu_white = np.where(white_var > 0, np.inf, 2.0 * (k - 1) / 3.0)
    S = np.cumsum(X[:half], axis=0)  # regressor sums of the first h samples
    SG = S @ Gi
    leak = np.cumsum(w[:half]) - np.einsum("hk,hk->h", SG, S)
    u, v = SG @ X[0], SG @ X[-1]
    ends = ((1.0 - u) ** 2 + 1.0 + v**2)[:, None] * endpoint[..., None, :]
    wide = np.maximum(leak, 0.0)[:, None] * white[..., None, :]
    var = ends + wide
    # Floored at its value a quarter into the head: a short blip with a small |D_h| moves
    # the mean little, and the floor spares the test the many small scales (false alarms).
    q = half // 4
    floor = var[..., q:q + 1, :] > var
    var = np.where(floor, var[..., q:q + 1, :], var)
    t = np.abs(np.cumsum(r[..., :half, :], axis=-2)) / np.sqrt(var)
    if np.all(white_var > 0):  # a stated noise floor: sigma known, no Student-t
        return _max_over_axes(t)
    wide = np.where(floor, wide[..., q:q + 1, :], wide)
    # |D_h| / sigma is Student-t where sigma is estimated: its Satterthwaite degrees of
    # freedom (the endpoint part, from every sample of the half, taken as known); mapped to
    # the normal deviate of the same tail probability, so one threshold holds whatever the
    # segment's length
    with np.errstate(divide="ignore", invalid="ignore"):
        nu = var**2 / (wide**2 / nu_white[..., None, :])
    known = ~(nu < 1e6)  # NaN (no white part) and infinite: a known sigma
    if known.all():  # no scipy to import
        return _max_over_axes(t)
    from scipy import special

    return _max_over_axes(np.where(known, t, -special.ndtri(special.stdtr(
        np.where(known, 1.0, nu), -t))))


def _max_over_axes(a: Array) -> Array:
    """``a.max(axis=-1)`` over the six axes, as the largest of six contiguous planes: numpy
    reduces a short last axis one row at a time, 5x slower."""
    return np.ascontiguousarray(np.moveaxis(a, -1, 0)).max(axis=0)


def _rows_with(mask: np.ndarray) -> list[int]:
    """The rows of a 2-D mask with a True (the whole mask tested first: it is nearly always
    empty)."""
    return np.flatnonzero(mask.any(axis=1)).tolist() if mask.any() else []


def _erfc(x: Array) -> Array:
    """The complementary error function, elementwise: math's, as scipy.special costs 0.3 s
    to import."""
    return np.asarray(np.frompyfunc(math.erfc, 1, 1)(x), float)


def _commanded_problem(c: Chunk, mode: int, tol_deg: float = 0.01) -> str | None:
    """What is wrong with a segment's commanded angles and rate, or None: every value must be
    finite, and constant over the segment but for the outer angle of a rate run."""
    fixed = ["middle_deg", "inner_deg", "outer_rate_dps"] + (["outer_deg"] if mode != RATE
                                                             else [])
    for name in ("outer_deg", *fixed):
        v = getattr(c, name)
        if not np.all(np.isfinite(v)):
            return f"commanded {name} not finite"
        if name in fixed and np.ptp(v) > tol_deg:
            return f"commanded {name} changes within the segment (by {np.ptp(v):.6g})"
    return None


def _as_move(c: Chunk) -> Chunk:
    """The same samples, labelled ``move`` (no estimator uses them)."""
    return Chunk(**{**vars(c), "mode": np.full(len(c), MOVE, np.int8),
                    "segment": np.full(len(c), -1, np.int64)})


def _impute(pulses: Array, bad: np.ndarray, w: Array) -> Array:
    """Replace the rejected pulses by the accepted samples' mean rate over each sample's
    interval; integer data stay integers, with the rounding fraction carried."""
    out = pulses.copy()
    ok = ~bad
    integer = bool(np.all(pulses[ok] == np.round(pulses[ok])))
    for j in np.flatnonzero(bad.any(axis=0)):
        good = ok[:, j]
        rate = pulses[good, j].sum() / w[good].sum() if good.any() else 0.0
        vals = rate * w[bad[:, j]]
        if integer:
            cum = np.round(np.cumsum(vals))
            vals = np.diff(cum, prepend=0.0)
        out[bad[:, j], j] = vals
    return out


__all__ = ["GAP_FACTOR", "SETTLE_SIGMA", "SETTLE_SIGMA_RATE", "SPIKE_FALSE_ALARM", "SPIKE_SIGMA",
           "StreamGuard", "settle_z", "spike_threshold", "spike_z"]
