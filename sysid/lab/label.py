"""Label an IMU recording of a turntable plan: find its dwells, rate runs and moves, match them in
order to the plan's steps and build the session every estimator reads.

Detection (``detect``): the gyro output, averaged over ``smooth_s``, is at rest when its norm is
under ``rest_dps`` (the Earth rate is 0.004 deg/s), and on a rate run when its norm is within
``rate_tolerance`` of one of the plan's rates. The edges go to the raw samples (``_edges``), then
to where the motion's constant-acceleration ramp reaches zero (a line through its last
samples), and to the sample boundary nearest that time: a dwell starts ``settle_s`` after the
slew before it stopped (the table's settle; the guard trims what is left), a turn's rest when
its turn stopped, a rest from the first sample at once; a rate plateau gives whole revolutions
of ``360 / |rate|`` s centred between the spin-up's end and the spin-down's start, or is
reported cut short. A sum of pulses is exact to one count whichever sample it ends on, so
one sample more or less moves a dwell's mean by up to a count: the edges are placed to the
sample, not trimmed generously.

Matching (``match``): a dwell is scored against a static step by the angle between its
specific force and the step's ``up`` in k (``ideal_up_k``), over ``angle_tol_deg``, plus the
distance of its mean gyro output from the step's Earth rate in k over half the Earth rate
(capped at 1: a gyro biased beyond it leaves the order to decide), less the least such
distance over the steps it fits (the term tells those apart, and a gyro bias moves them all);
a rate run against a rate step by the angle between its mean rate and the step's signed outer
axis in k. In-order alignment (dynamic programming over the steps) allows a step missing (cost
``MISS_COST``), a detected segment matching no step (``EXTRA_COST``: labelled move) and a step
run again (``REPEAT_COST``: kept as a second segment of the same step). A segment whose best
alternative assignment costs within ``ambiguity_margin`` of the best is ambiguous: refused,
with the candidates and what to do.

The session's sidecar carries the plan as run (the matched steps in time order, each with its
``plan_step`` number), the rig's keys, and ``label``, the per-step report.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from sysid.fieldlogs.detect import moving_mean, sample_intervals
from sysid.io.logs import ImuLog
from sysid.model.chunk import MODE_NAMES, MOVE, RATE, STATIC, Chunk, SessionMeta
from sysid.model.earth import earth_rate_n
from sysid.model.errors import SessionError
from sysid.model.frames import Array
from sysid.model.plans import Plan, Step
from sysid.model.turntable import Turntable, ideal_outer_axis_k, ideal_up_k
from sysid.model.units import DEG, EARTH_RATE_RADPS

#: Alignment costs, in units of a match at the attitude tolerance.
MISS_COST = 1.0
EXTRA_COST = 1.0
REPEAT_COST = 0.5
#: Key of the labelling report in the session's sidecar.
LABEL_KEY = "label"


@dataclass(frozen=True)
class LabelConfig:
    """Settings of the labelling (times in s).

    rest_dps: gyro-norm threshold of rest, deg/s (None: 0.2, or 5 % of the plan's slowest rate
    if that is lower); rate_tolerance: relative band about a plan rate; smooth_s: averaging
    window of the detector; settle_s: trimmed from the head of every dwell; min_dwell_s: the
    shortest rest kept as a dwell (None: a quarter of the plan's shortest dwell);
    angle_tol_deg: largest attitude error of a match; ambiguity_margin: cost gap under which
    two assignments are ambiguous; skip: plan steps (1-based) known not to have run.
    """

    rest_dps: float | None = None
    rate_tolerance: float = 0.02
    smooth_s: float = 0.1
    settle_s: float = 0.5
    min_dwell_s: float | None = None
    angle_tol_deg: float = 10.0
    ambiguity_margin: float = 0.25
    skip: tuple[int, ...] = ()


@dataclass
class Candidate:
    """A dwell or rate run found in the stream: rows [start, stop) (after the trims), its time
    span (s, the time before its first row to its last row's), ``direction`` the unit specific
    force (dwell) or the unit mean rate (rate run) in the sensor frame, shape (3,); ``rate``
    the mean gyro output, rad/s, (3,); revolutions of a rate run; ``cut``: a rate plateau too
    short for a whole revolution (reported, never matched); ``settle_rows``: the rows trimmed
    from a dwell's head as the table's settle (a turn's rest keeps them: the plan's rest
    begins when its turn stops); ``table_angles``: the outer angle
    at its start, the middle and inner angles (deg) and the outer rate (deg/s) a table log
    gives (``sysid.lab.table``), then its ``direction`` and ``rate`` are what they imply in k
    (up or the signed outer axis; the Earth rate)."""

    mode: int
    start: int
    stop: int
    t_start_s: float
    t_end_s: float
    direction: Array
    rate: Array
    rate_class: int = -1
    revolutions: int = 0
    cut: bool = False
    table_angles: tuple[float, float, float, float] | None = None
    settle_rows: int = 0

    @property
    def duration_s(self) -> float:
        return self.t_end_s - self.t_start_s


@dataclass
class Entry:
    """One line of the labelling report: a plan step (1-based ``step``, or None for an
    unplanned segment) and what became of it: ``matched``, ``repeat``, ``missing``,
    ``skipped`` (declared not run), ``unplanned`` (a segment matching no step, labelled move)
    or ``cut short``; the time span, duration and rows when found, the attitude error (deg)
    and the match cost."""

    step: int | None
    mode: str
    status: str
    t_start_s: float | None = None
    t_end_s: float | None = None
    rows: int = 0
    planned_s: float | None = None
    error_deg: float | None = None
    score: float | None = None
    note: str = ""


@dataclass
class LabelReport:
    """What the labelling found: the report lines in time order, the time origin removed from
    the stamps (s), the clock offset of a table log (s, None without one) and the source."""

    plan: str
    entries: list[Entry]
    time_origin_s: float
    samples: int
    clock_offset_s: float | None = None
    source: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for e in self.entries:
            out[e.status] = out.get(e.status, 0) + 1
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"plan": self.plan, "time_origin_s": self.time_origin_s,
                "samples": self.samples, "clock_offset_s": self.clock_offset_s,
                "source": list(self.source), "notes": list(self.notes),
                "entries": [asdict(e) for e in self.entries]}

    def format(self) -> str:
        """The per-step table (times from the first sample)."""
        c = self.counts()
        head = (f"plan {self.plan}: " + ", ".join(f"{v} {k}" for k, v in c.items())
                + f"; {self.samples} samples")
        if self.clock_offset_s is not None:
            head += (f"; table clock offset {self.clock_offset_s:+.4f} s (table minus IMU"
                     + (f"; {self.clock_offset_s + self.time_origin_s:+.4f} s on the "
                        "session's clock)" if abs(self.time_origin_s) > 1.0 else ")"))
        lines = [head, f"{'step':>5} {'mode':6} {'status':10} {'start s':>9} {'end s':>9} "
                       f"{'dur s':>8} {'plan s':>7} {'err deg':>8} {'score':>6}  note"]

        def num(v: float | None, fmt: str) -> str:
            return "-" if v is None else format(v, fmt)

        for e in self.entries:
            dur = None if e.t_start_s is None or e.t_end_s is None else e.t_end_s - e.t_start_s
            lines.append(f"{'-' if e.step is None else e.step:>5} {e.mode:6} {e.status:10} "
                         f"{num(e.t_start_s, '.2f'):>9} {num(e.t_end_s, '.2f'):>9} "
                         f"{num(dur, '.2f'):>8} {num(e.planned_s, '.4g'):>7} "
                         f"{num(e.error_deg, '.2f'):>8} {num(e.score, '.2f'):>6}  {e.note}")
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


@dataclass
class Labelled:
    """The labelled session: its sidecar, all its rows, the report."""

    meta: SessionMeta
    chunk: Chunk
    report: LabelReport


# ------------------------------------------------------------------------------ inputs


def log_pulses(log: ImuLog, rig: SessionMeta, increments: bool = False
               ) -> tuple[Array, Array, Array]:
    """Times (n,) s and pulse increments per sample (n, 3), (n, 3) of a log, as a session
    holds them. The log's values are rates (the mean over the sample interval, the log's
    nominal one, ``nominal_interval_s``: stamps that wander or skip scale no sample) or, with
    ``increments``, the change over it (m/s and rad in SI); raw counts are pulses (rates:
    pulses per second) and SI values are scaled by the rig's pulse scale factors."""
    if log.gyro is None:
        raise SessionError(f"{', '.join(log.source)}: no gyro columns: a turntable run needs "
                           "both sensors")
    dt = np.ones(len(log)) if increments else np.full(len(log), nominal_interval_s(log.t_s))
    acc, gyro = log.acc * dt[:, None], log.gyro * dt[:, None]
    if not log.counts:
        acc = acc * rig.scale.accel_pulses_per_mps2_s(rig.gravity_mps2)
        gyro = gyro * rig.scale.gyro_pulses_per_rad()
    return log.t_s, acc, gyro


def nominal_interval_s(t_s: Array) -> float:
    """The sample interval of a fixed-rate log, s: the mean step of its stamps, gaps (steps
    half a median step away from it) left out. The mean, not the median: stamps printed to a
    coarse resolution (a Unix time in float64 has 0.24 us steps) step by one of a few values,
    and only their mean is the interval."""
    d = np.diff(np.asarray(t_s, float))
    m = float(np.median(d))
    return float(np.mean(d[np.abs(d - m) < 0.5 * m]))


def session_log(meta: SessionMeta, chunk: Chunk, source: str) -> ImuLog:
    """A session's rows as a log of SI rates (the inverse of ``log_pulses``), for what reads
    logs (``sysid noise``); the labels are dropped."""
    f, w = si_rates(chunk.t_s, chunk.acc, chunk.gyro, meta)
    return ImuLog(chunk.t_s, f, w, source=[source])


def si_rates(t_s: Array, acc: Array, gyro: Array, rig: SessionMeta) -> tuple[Array, Array]:
    """Specific force (m/s^2) and rate (rad/s), (n, 3), from pulse increments (n, 3) at times
    t_s (n,) s."""
    dt = sample_intervals(t_s)[:, None]
    return (acc / (dt * rig.scale.accel_pulses_per_mps2_s(rig.gravity_mps2)),
            gyro / (dt * rig.scale.gyro_pulses_per_rad()))


# ------------------------------------------------------------------------------ detection


def rest_threshold_radps(config: LabelConfig, plan: Plan) -> float:
    """The gyro-norm threshold of rest, rad/s (``LabelConfig.rest_dps``)."""
    if config.rest_dps is not None:
        return config.rest_dps * DEG
    rates = [abs(s.rate_dps) for s in plan.rate_steps]
    return min([0.2] + [0.05 * r for r in rates]) * DEG


def plan_rates_radps(plan: Plan) -> Array:
    """The plan's distinct rate-run speeds |rate|, rad/s, sorted."""
    return np.unique(np.round([abs(s.rate_dps) for s in plan.rate_steps], 9)) * DEG


def detect(t_s: Array, acc: Array, gyro: Array, rig: SessionMeta, plan: Plan,
           config: LabelConfig = LabelConfig()) -> list[Candidate]:
    """The dwells and rate runs of a stream of pulse increments (module docstring), in time
    order."""
    n = len(t_s)
    if n < 2:
        raise SessionError(f"{n} samples: nothing to label")
    rate_hz = 1.0 / float(np.median(np.diff(t_s)))
    f, w = si_rates(t_s, acc, gyro, rig)
    width = max(1, int(round(config.smooth_s * rate_hz)))
    half = width // 2
    speed = np.linalg.norm(moving_mean(w, width), axis=1)
    rates = plan_rates_radps(plan)
    code = np.full(n, -1)
    code[speed < rest_threshold_radps(config, plan)] = 0
    for k, r in enumerate(rates):
        code[np.abs(speed - r) < config.rate_tolerance * r] = k + 1
    starts, stops, codes = _runs(code, width)
    dwells = [s.dwell_s for s in plan.static_steps]
    min_dwell = config.min_dwell_s if config.min_dwell_s is not None else (
        0.25 * min(dwells) if dwells else 1.0)
    speed_raw = np.linalg.norm(w, axis=1)
    dt0 = float(np.median(np.diff(t_s)))
    # one pulse over one sample, rad/s: the floor of a quantised output's scatter
    quantum = 1.0 / (dt0 * rig.scale.gyro_pulses_per_rad())
    out: list[Candidate] = []
    for a, b, c in zip(starts, stops, codes, strict=True):
        if c < 0:
            continue
        lo, hi = _edges(w, a, b, half + 1, quantum, c > 0)
        if c == 0:
            lo, hi, stopped = _dwell_rows(t_s, speed_raw, lo, hi, config.settle_s)
            if hi <= lo or (hi - lo) / rate_hz < min_dwell:
                continue
            mode, revs, cut, settled = STATIC, 0, False, lo - stopped
        else:
            per_rev = 2 * math.pi / rates[c - 1] * rate_hz
            if (hi - lo) < 0.5 * per_rev:
                continue  # a slew passing through the rate
            lo, hi, revs = _rate_rows(t_s, speed_raw, lo, hi, per_rev)
            mode, cut, settled = RATE, revs < 1, 0
        mean_f, mean_w = f[lo:hi].mean(axis=0), w[lo:hi].mean(axis=0)
        vec = mean_f if mode == STATIC else mean_w
        t_before = float(t_s[lo - 1]) if lo > 0 else float(t_s[0]) - dt0
        out.append(Candidate(mode, lo, hi, t_before, float(t_s[hi - 1]),
                             vec / np.linalg.norm(vec), mean_w, c - 1, revs, cut,
                             settle_rows=settled))
    return out


#: Samples of a motion's ramp next to a rest (a slew's) or a plateau (a spin's), fitted to
#: find when the motion stopped or started: the last ones, where a slew of several axes has
#: one left moving and noise in proportion to the rate (sample-time jitter) is least.
SLEW_SAMPLES = 5
SPIN_SAMPLES = 10


def _dwell_rows(t_s: Array, speed: Array, lo: int, hi: int, settle_s: float
                ) -> tuple[int, int, int]:
    """The rows [first, last) of a dwell whose raw rest is rows [lo, hi): from the sample
    boundary nearest ``settle_s`` after the motion before it stopped, to the boundary nearest
    the time the motion after it started; and the first row wholly after the stop (a turn's
    rest, which has no settle). Those times are where a line through the ramp's speeds (rad/s,
    (n,), at the samples' mid-times) reaches zero: a table's slews and spins end and start at
    a constant acceleration. Without a ramp to fit, the rest's own edges; a rest from the
    stream's first sample is not trimmed (no motion came before)."""
    mid = t_s - 0.5 * np.diff(t_s, prepend=2 * t_s[0] - t_s[1])
    start = _ramp_zero(mid, speed, lo - 1 - SLEW_SAMPLES, lo - 1, -1)
    stop = _ramp_zero(mid, speed, hi + 1, hi + 1 + SLEW_SAMPLES, +1)
    bounds = np.concatenate(([2 * t_s[0] - t_s[1]], t_s))  # bounds[j]: where row j begins
    if start is None and lo == 0:
        first = stopped = 0
    else:
        t_stop = start if start is not None else float(bounds[lo])
        first = int(np.argmin(np.abs(bounds - t_stop - settle_s)))
        stopped = int(np.searchsorted(bounds, t_stop - 1e-9 * (t_s[1] - t_s[0])))
    last = hi if stop is None else int(np.argmin(np.abs(bounds - stop)))
    return max(first, lo), min(last, hi), max(stopped, lo)


def _rate_rows(t_s: Array, speed: Array, lo: int, hi: int, per_rev: float
               ) -> tuple[int, int, int]:
    """The rows of the whole revolutions of a rate plateau [lo, hi) and their count (0: cut
    short): centred between the times the spin-up reached the plateau's speed and the
    spin-down left it (lines through the ramps, as ``_dwell_rows``), to the nearest sample
    boundary; per_rev: samples per revolution."""
    mid = t_s - 0.5 * np.diff(t_s, prepend=2 * t_s[0] - t_s[1])
    bounds = np.concatenate(([2 * t_s[0] - t_s[1]], t_s))
    level = float(np.median(speed[lo:hi]))
    up = _ramp_zero(mid, speed - level, lo - 1 - SPIN_SAMPLES, lo - 1, +1)
    down = _ramp_zero(mid, speed - level, hi + 1, hi + 1 + SPIN_SAMPLES, -1)
    t_up = float(bounds[lo]) if up is None else up
    t_down = float(bounds[hi]) if down is None else down
    dt = float(np.median(np.diff(t_s)))
    revs = int(math.floor((t_down - t_up) / dt / per_rev + 0.01))
    if revs < 1:
        return lo, hi, 0
    length = int(round(revs * per_rev))
    first = int(np.argmin(np.abs(bounds - (0.5 * (t_up + t_down) - 0.5 * length * dt))))
    return first, first + length, revs


def _ramp_zero(mid: Array, y: Array, a: int, b: int, sign: int) -> float | None:
    """Where a line through the ramp in [a, b) (speeds, or their excess over a level) reaches
    zero, s; None when it does not rise (sign +1) or fall (-1) or [a, b) leaves the stream.
    The ramp runs from the window's sample farthest from zero to its edge at zero (``b`` for
    a falling speed before a rest or a rising one before a plateau, else ``a``)."""
    if a < 0 or b > len(y) or b - a < 3:
        return None
    v = y[a:b]
    far = int(np.argmax(np.abs(v)))
    lo, hi = (a + far, b) if abs(v[-1]) < abs(v[0]) else (a, a + far + 1)
    if hi - lo < 3:
        return None
    x, v = mid[lo:hi], y[lo:hi]
    slope, icpt = np.polyfit(x - x[0], v, 1)
    if sign * slope <= 0:
        return None
    return float(x[0] - icpt / slope)


#: Robust sigmas (or output quanta) from a segment's median beyond which a sample is not part
#: of it.
EDGE_SIGMA = 5.0


def _edges(w: Array, a: int, b: int, reach: int, quantum: Array, norm: bool) -> tuple[int, int]:
    """The run [a, b) of the averaged signal moved to the raw samples' edges: extended by up
    to ``reach`` samples, then shrunk, while the raw rate w (n, 3) rad/s (its norm for a rate
    run) stays within ``EDGE_SIGMA`` robust sigmas of the run's median, each sigma at least
    one output quantum (rad/s, (3,))."""
    x = np.linalg.norm(w, axis=1, keepdims=True) if norm else w
    q = np.full(x.shape[1], float(np.max(quantum))) if norm else np.asarray(quantum, float)
    core = x[a:b]
    med = np.median(core, axis=0)
    sigma = np.maximum(1.4826 * np.median(np.abs(core - med), axis=0), q)
    lo, hi = max(a - reach, 0), min(b + reach, len(x))
    still = np.all(np.abs(x[lo:hi] - med) < EDGE_SIGMA * sigma, axis=1)
    i, k = a - lo, b - lo
    while i > 0 and still[i - 1] and i > a - lo - reach:
        i -= 1
    while i < k and not still[i]:
        i += 1
    while k < len(still) and still[k]:
        k += 1
    while k > i and not still[k - 1]:
        k -= 1
    return lo + i, lo + k


def _runs(code: np.ndarray, gap: int) -> tuple[list[int], list[int], list[int]]:
    """Runs of equal codes [start, stop), with runs shorter than ``gap`` between two runs of one
    code (a noise excursion out of the band) absorbed into them."""
    edges = np.flatnonzero(np.diff(code)) + 1
    starts = np.concatenate(([0], edges))
    stops = np.concatenate((edges, [len(code)]))
    codes = code[starts]
    s: list[int] = []
    e: list[int] = []
    c: list[int] = []
    for a, b, k in zip(starts.tolist(), stops.tolist(), codes.tolist(), strict=True):
        if c and k == c[-1]:
            e[-1] = b
        elif len(c) >= 2 and c[-2] == k and e[-1] - s[-1] < gap:
            s.pop()
            e.pop()
            c.pop()
            e[-1] = b
        else:
            s.append(a)
            e.append(b)
            c.append(k)
    return s, e, c


# ------------------------------------------------------------------------------ matching


@dataclass(frozen=True)
class _Expected:
    """What a plan step should look like: the unit direction (up, or the signed outer axis)
    in k and, for a dwell, the Earth rate in k (rad/s)."""

    mode: int
    direction: Array
    earth: Array
    rate_class: int


def _expected(step: Step, rates: Array, latitude_rad: float) -> _Expected:
    a, b, g = step.alpha_deg * DEG, step.beta_deg * DEG, step.gamma_deg * DEG
    if step.mode in ("static", "turn"):  # a turn's rest
        C_n_k = Turntable().C_n_k(g, a, b)
        return _Expected(STATIC, ideal_up_k(a, b), C_n_k.T @ earth_rate_n(latitude_rad), -1)
    k = int(np.argmin(np.abs(rates - abs(step.rate_dps) * DEG)))
    return _Expected(RATE, math.copysign(1.0, step.rate_dps) * ideal_outer_axis_k(a, b),
                     np.zeros(3), k)


def _angle_deg(u: Array, v: Array) -> float:
    return float(np.degrees(np.arccos(np.clip(u @ v / np.linalg.norm(v), -1.0, 1.0))))


def _costs(cands: list[Candidate], plan: Plan, rig: SessionMeta, config: LabelConfig
           ) -> tuple[Array, Array]:
    """Match costs (m, n) (inf: incompatible) and attitude errors, deg, of each candidate
    against each step."""
    rates = plan_rates_radps(plan)
    exp = [_expected(s, rates, rig.latitude_rad) for s in plan.steps]
    cost = np.full((len(cands), len(exp)), np.inf)
    err = np.full_like(cost, np.nan)
    earth = np.full_like(cost, np.nan)
    skip = set(config.skip)
    for i, c in enumerate(cands):
        for j, e in enumerate(exp):
            if e.mode != c.mode or (c.mode == RATE and e.rate_class != c.rate_class):
                continue
            err[i, j] = ang = _angle_deg(c.direction, e.direction)
            if ang > config.angle_tol_deg or j + 1 in skip:
                continue
            cost[i, j] = ang / config.angle_tol_deg
            if c.mode == STATIC:
                earth[i, j] = min(float(np.linalg.norm(c.rate - e.earth))
                                  / (0.5 * EARTH_RATE_RADPS), 1.0)
    # the Earth-rate term only tells the steps a dwell fits apart: relative to the best of
    # them, so a gyro bias (which moves every distance alike) costs no match anything
    fits = np.isfinite(cost) & np.isfinite(earth)
    best = np.min(np.where(fits, earth, np.inf), axis=1, keepdims=True)
    cost = np.where(fits, cost + earth - np.where(np.isfinite(best), best, 0.0), cost)
    return cost, err


def match(cands: list[Candidate], plan: Plan, rig: SessionMeta,
          config: LabelConfig = LabelConfig()) -> tuple[list[int | None], Array, Array]:
    """Assign each candidate a plan step (0-based) or None (unplanned), in order; returns the
    assignment and the cost and error matrices. Raises ``SessionError`` on an ambiguous
    candidate (module docstring)."""
    cost, err = _costs(cands, plan, rig, config)
    m, n = cost.shape
    skip = np.array([j + 1 in set(config.skip) for j in range(n)])
    # miss[j] = cost of steps 0..j-1 missing; a state j' (last matched step, -1 none) is index
    # j' + 1 of the tables
    miss = np.concatenate(([0.0], np.cumsum(np.where(skip, 0.0, MISS_COST))))

    def gap(j_from: int, j_to: int) -> float:  # steps strictly between, missing
        return float(miss[j_to] - miss[j_from + 1])

    INF = math.inf
    F = np.full((m + 1, n + 1), INF)
    F[0, 0] = 0.0
    for i in range(m):
        for s in range(n + 1):
            if F[i, s] == INF:
                continue
            j = s - 1
            F[i + 1, s] = min(F[i + 1, s], F[i, s] + EXTRA_COST)
            if j >= 0 and cost[i, j] < INF:
                F[i + 1, s] = min(F[i + 1, s], F[i, s] + REPEAT_COST + cost[i, j])
            for j2 in range(j + 1, n):
                if cost[i, j2] < INF:
                    v = F[i, s] + gap(j, j2) + cost[i, j2]
                    F[i + 1, j2 + 1] = min(F[i + 1, j2 + 1], v)
    B = np.full((m + 1, n + 1), INF)
    B[m] = [float(miss[n] - miss[s]) for s in range(n + 1)]
    for i in range(m - 1, -1, -1):
        for s in range(n + 1):
            j = s - 1
            best = EXTRA_COST + B[i + 1, s]
            if j >= 0 and cost[i, j] < INF:
                best = min(best, REPEAT_COST + cost[i, j] + B[i + 1, s])
            for j2 in range(j + 1, n):
                if cost[i, j2] < INF:
                    best = min(best, gap(j, j2) + cost[i, j2] + B[i + 1, j2 + 1])
            B[i, s] = best
    # the best total over each option of each candidate (None: unplanned)
    assignment: list[int | None] = []
    s = 0
    for i in range(m):
        options: dict[int | None, float] = {None: min(F[i, t] + EXTRA_COST + B[i + 1, t]
                                                      for t in range(n + 1))}
        for j2 in range(n):
            if cost[i, j2] == INF:
                continue
            v = F[i, j2 + 1] + REPEAT_COST + cost[i, j2] + B[i + 1, j2 + 1]
            for t in range(j2 + 1):
                v = min(v, F[i, t] + gap(t - 1, j2) + cost[i, j2] + B[i + 1, j2 + 1])
            options[j2] = v
        ranked = sorted(options.items(), key=lambda kv: kv[1])
        if len(ranked) > 1 and ranked[1][1] - ranked[0][1] < config.ambiguity_margin:
            raise SessionError(_ambiguous(cands[i], i, ranked[:4], err))
        # follow the optimal path from the state s
        j = s - 1
        choice: int | None = None
        best = EXTRA_COST + B[i + 1, s]
        nxt = s
        if j >= 0 and cost[i, j] < INF and REPEAT_COST + cost[i, j] + B[i + 1, s] < best:
            best, choice = REPEAT_COST + cost[i, j] + B[i + 1, s], j
        for j2 in range(j + 1, n):
            if cost[i, j2] < INF:
                v = gap(j, j2) + cost[i, j2] + B[i + 1, j2 + 1]
                if v < best:
                    best, choice, nxt = v, j2, j2 + 1
        assignment.append(choice)
        s = nxt
    return assignment, cost, err


def _ambiguous(c: Candidate, i: int, ranked: list[tuple[int | None, float]], err: Array) -> str:
    def name(j: int | None) -> str:
        return "no step (unplanned)" if j is None else \
            f"step {j + 1} (attitude error {err[i, j]:.2f} deg)"

    listed = "; ".join(f"{name(j)}: total cost {v:.2f}" for j, v in ranked)
    return (f"ambiguous match: the {MODE_NAMES[c.mode]} at {c.t_start_s:.2f}-{c.t_end_s:.2f} s "
            f"fits {listed}. Say which plan steps did not run with --skip STEP (repeatable), "
            "or give the table's log (--table-log), whose angles tell steps apart")


# ------------------------------------------------------------------------------ labelling


def label(t_s: Array, acc: Array, gyro: Array, rig: SessionMeta, plan: Plan,
          config: LabelConfig = LabelConfig(), source: list[str] | None = None,
          candidates: list[Candidate] | None = None,
          clock_offset_s: float | None = None, notes: list[str] | None = None) -> Labelled:
    """Label a stream of pulse increments (t_s (n,) s, acc and gyro (n, 3) pulses per sample)
    recorded while ``plan`` ran, with the rig's sidecar ``rig`` (its plan is ignored):
    detect, match, and build the session. ``candidates`` replaces the detection (a table log's
    segments, ``sysid.lab.table``)."""
    t_s = np.asarray(t_s, float)
    if np.any(np.diff(t_s) <= 0):
        i = int(np.argmax(np.diff(t_s) <= 0)) + 1
        raise SessionError(f"sample {i}: time {t_s[i]!r} does not follow {t_s[i - 1]!r}")
    cands = detect(t_s, acc, gyro, rig, plan, config) if candidates is None else candidates
    usable = [c for c in cands if not c.cut]
    assignment, cost, err = match(usable, plan, rig, config)
    n = len(t_s)
    dt0 = float(np.median(np.diff(t_s)))
    origin = float(t_s[0]) - dt0
    segment = np.full(n, -1, np.int64)
    mode = np.full(n, MOVE, np.int8)
    angles = np.full((n, 3), np.nan)  # outer, middle, inner, deg
    rate = np.zeros(n)
    steps: list[dict[str, Any]] = []
    done: dict[int, int] = {}
    entries: list[Entry] = []
    for i, (c, j) in enumerate(zip(usable, assignment, strict=True)):
        span = (c.t_start_s - origin, c.t_end_s - origin, c.stop - c.start)
        if j is None:
            entries.append(Entry(None, MODE_NAMES[c.mode], "unplanned", *span,
                                 note="matches no step: labelled move"))
            continue
        step = plan.steps[j]
        if step.mode == "turn" and c.settle_rows:
            c = replace(c, start=c.start - c.settle_rows, settle_rows=0,
                        t_start_s=float(t_s[c.start - c.settle_rows - 1]))
            span = (c.t_start_s - origin, c.t_end_s - origin, c.stop - c.start)
        seg = len(steps)
        steps.append(_as_run(step, j, steps, c))
        rows = slice(c.start, c.stop)
        segment[rows], mode[rows] = seg, c.mode
        outer, middle, inner, w = c.table_angles or (step.gamma_deg, step.alpha_deg,
                                                     step.beta_deg, step.rate_dps)
        angles[rows] = (outer, middle, inner)
        if c.mode == RATE:
            rate[rows] = w
            angles[rows, 0] = outer + w * (t_s[rows] - c.t_start_s)
        planned = step.dwell_s if step.mode == "turn" else step.duration_s
        note = ""
        if c.mode == RATE and c.revolutions != step.revolutions:
            note = f"{c.revolutions} revolution(s), the plan's {step.revolutions}"
        elif c.mode == STATIC and abs(c.duration_s - planned) > 0.05 * planned:
            note = f"dwell {c.duration_s / planned:.0%} of the plan's"
        entries.append(Entry(j + 1, step.mode, "repeat" if j in done else "matched", *span,
                             planned_s=planned, error_deg=float(err[i, j]),
                             score=float(cost[i, j]), note=note))
        done[j] = done.get(j, 0) + 1
    for c in cands:
        if c.cut:
            entries.append(Entry(None, MODE_NAMES[c.mode], "cut short",
                                 c.t_start_s - origin, c.t_end_s - origin, c.stop - c.start,
                                 note=f"a rate plateau of {c.duration_s:.2f} s, under one "
                                      "revolution: not used"))
    entries.sort(key=lambda e: e.t_start_s if e.t_start_s is not None else math.inf)
    _insert_missing(entries, plan, done, set(config.skip))
    if not steps:
        raise SessionError("no dwell or rate run of the stream matches the plan "
                           f"{plan.name} (is it the plan that ran, and the rig's sidecar "
                           "its latitude and scale factors?)")
    _hold(angles)
    chunk = Chunk(t_s=t_s - origin, segment=segment, mode=mode, outer_deg=angles[:, 0],
                  middle_deg=angles[:, 1], inner_deg=angles[:, 2], outer_rate_dps=rate,
                  acc=np.asarray(acc, float), gyro=np.asarray(gyro, float))
    report = LabelReport(plan.name, entries, origin, n, clock_offset_s, list(source or []),
                         list(notes or []))
    as_run: dict[str, Any] = {"name": f"{plan.name} (as run)",
                              "description": plan.description, "steps": steps}
    if plan.starts_at_rest and steps[0]["plan_step"] == 1:
        as_run["starts_at_rest"] = True
    meta = replace(rig, plan=as_run,
                   description=rig.description or f"labelled from "
                   f"{', '.join(source or ['a stream'])} with plan {plan.name}",
                   extra={**rig.extra, LABEL_KEY: report.to_dict()})
    return Labelled(meta, chunk, report)


def _as_run(step: Step, j: int, before: list[dict[str, Any]], c: Candidate) -> dict[str, Any]:
    """The as-run plan's step for plan step j (0-based) matched to ``c``, after the as-run
    steps ``before``: the plan's, with its ``plan_step`` number and a rate run's revolutions
    as run. A turn whose plan predecessor did not run just before it (a step missing or
    repeated) did not start where the plan says: its rest is written as a static step
    (``"turned": false``)."""
    d = {**step.to_dict(), "plan_step": j + 1}
    if c.mode == RATE:
        d["revolutions"] = c.revolutions
    if step.mode == "turn" and not (before[-1]["plan_step"] == j if before else j == 0):
        d.update(mode="static", axis="", angle_deg=0.0, rate_dps=0.0, turned=False)
    return d


def _insert_missing(entries: list[Entry], plan: Plan, done: dict[int, int],
                    skip: set[int]) -> None:
    """Put a ``missing`` (or ``skipped``) line for every step not found, after the line of the
    step before it."""
    for j in range(len(plan.steps) - 1, -1, -1):
        if j in done:
            continue
        step = plan.steps[j]
        at = 0
        for k, e in enumerate(entries):
            if e.step is not None and e.step - 1 < j and e.status in ("matched", "repeat"):
                at = k + 1
        entries.insert(at, Entry(j + 1, step.mode, "skipped" if j + 1 in skip else "missing",
                                 planned_s=step.dwell_s if step.mode == "turn"
                                 else step.duration_s))


def _hold(angles: Array) -> None:
    """Fill the rows of moves (NaN) with the commanded angles of the segment before (the first
    segment's before it), in place."""
    have = ~np.isnan(angles[:, 0])
    idx = np.where(have, np.arange(len(angles)), 0)
    np.maximum.accumulate(idx, out=idx)
    first = int(np.argmax(have))
    idx[:first] = first
    angles[:] = angles[idx]


def label_log(log: ImuLog, rig: SessionMeta, plan: Plan, config: LabelConfig = LabelConfig(),
              increments: bool = False, table: Any = None) -> Labelled:
    """``label`` of an ``ImuLog`` (any reader of ``sysid.io.logs`` or ``sysid.io.bags``);
    with a ``sysid.lab.table.TableLog``, ``label_with_table``."""
    t, acc, gyro = log_pulses(log, rig, increments)
    notes = [f"clock: {log.clock.note}"] if log.clock is not None and log.clock.note else []
    if table is not None:
        from sysid.lab.table import label_with_table

        return label_with_table(t, acc, gyro, rig, plan, table, config, log.source, notes)
    return label(t, acc, gyro, rig, plan, config, log.source, notes=notes)


__all__ = ["EXTRA_COST", "LABEL_KEY", "MISS_COST", "REPEAT_COST", "Candidate", "Entry",
           "LabelConfig", "LabelReport", "Labelled", "detect", "label", "label_log",
           "log_pulses", "match", "nominal_interval_s", "plan_rates_radps",
           "rest_threshold_radps", "session_log", "si_rates"]
