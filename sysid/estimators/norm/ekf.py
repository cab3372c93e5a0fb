"""The extended Kalman filter of the norm observation, in the streaming protocol of ``base``.

State
    The paper's K-vectors (eqs 7, 11; ``TriadModel.to_k_vector``): the accelerometer's in
    ``x[0:9]`` for outputs normalised by g (x = N_a / g), the gyro's in ``x[9:18]`` for outputs
    normalised by the rate norm of the rate runs (x = N_g / r0, r0 = |w_T + w_e sin L|,
    ``earth.rate_norm``). Every gyro norm run must turn at that one |rate| (a K-vector belongs to
    one r0); the first rate run fixes it, another rate is refused with ``CalibrationError``.
    The parameters are constant; optional random-walk process noise adds ``process_noise``
    (K-space variance, scalar or (18,)) before every segment update.

Measurement
    In K the norm observation of a segment with normalised mean output x is exactly linear,
    ``1 = k_vector_rows(x) @ K`` (eqs 7, 11 are exact, docs/method.md), so H is that row and the
    filter's linearisation is exact. The noise of x (errors in variables) enters through
    ``R = measurement.k_row_variance(K, x, var_x)`` at the current K. The bias of ``|x|^2`` by
    the noise, ``tr(A' Sigma_x)``, is about sigma_x times R's own sigma for a segment mean:
    negligible. Dwells (mode STATIC) update the accelerometer block, rate runs (RATE) the gyro
    block. The filter is then weighted least squares in K with the prior: it reaches the
    Cramer-Rao bound and agrees with ``norm-exact`` (maximum likelihood) to first order.

Where it is applied: once per completed segment
    From the segment's pulse sums (``SegmentAccumulator``), not per sample. Pulses are
    quantised with the fraction carried, so one sample's quantisation error is the difference
    of its two end fractions and consecutive errors are anti-correlated (lag-1 covariance
    -1/12 count^2): per-sample innovations are not white, and a per-sample filter would have
    to carry the fractions as states and model the errors-in-variables bias of every |N|^2.
    A segment sum is exact to one count (variance 1/6 count^2 whatever its length).
    Mid-segment, the estimate still reflects the data: ``estimate()``, ``state_vector()`` and
    ``parameters()`` apply the open segment's running mean (``SegmentAccumulator.peek``) as a
    provisional update on a copy of the committed state; it is never committed. With
    ``trace=True`` ``update()`` also records that provisional K-state after every sample of
    the chunk in ``last_trace`` (shape (n, 18)).

Noise
    ``batch.noise_for(segments, meta, noise)``: ``stated`` (sidecar densities), ``data`` (the
    pooled within-segment scatter of the segments completed so far, the one just completed
    included), ``auto`` (stated if the sidecar has it, else data). With ``data`` a segment is
    weighted by the estimate as it stands when the segment completes; segments that complete
    before any estimate exists (too short for two noise blocks) wait and are applied, in order,
    as soon as one does. Until then there is no provisional update either. These weights are
    provisional: at ``finish()`` (end of stream) the filter is re-run from its prior over the
    segments it keeps, every update weighted by the final noise estimate (all segments), so
    its final estimate is the one norm-exact weights by (they then agree within 0.1 sigma).
    ``diagnostics["noise"]["weights"]`` says which: ``final`` or ``provisional``.

Prior
    ``ImuPrior`` (datasheet figures, configurable) mapped into K by the Jacobian of
    ``to_k_vector`` at the prior mean. The gyro block is initialised when the first rate run
    fixes r0; before that the gyro is the prior.

Gating
    Chi-square test on each segment's normalised innovation squared (NIS, 1 dof), threshold
    the ``gate_probability`` quantile (default 0.9999). It is applied from the
    ``gate_after``-th update of a sensor on (default 9): before 9 positions the state is not
    determined by the data, and an innovation cannot tell an outlier from a prior that misses
    the sensor. Gated segments are skipped, counted in ``diagnostics["gated"]`` and listed in
    ``diagnostics["rejections"]`` (``calibration.Rejection`` records).
    ``diagnostics["accel_fit"]`` / ``["gyro_fit"]``: the weighted residuals of the applied
    segments at the committed K (chi2 with n - 9 dof, tested as batch does).

Which code does what (filterpy and numpy)
    Every committed update (one per completed segment, about 30 per session), the process-noise
    prediction and the provisional update of the open segment go through filterpy's
    ``ExtendedKalmanFilter`` on all 18 states (scalar update, Joseph-form covariance; x kept
    1-D, R passed at every update, ``predict()`` only with Q set: docs/library-notes.md).
    numpy serves only the per-sample preview of ``trace=True``: with ``fast=True`` (default)
    the provisional states after every sample of a chunk are one vectorised update of m
    alternative measurements on the 9-state block (``preview``; agreeing with filterpy's
    per-sample updates to ~1e-13 relative); ``fast=False`` runs one filterpy update per sample
    instead (the reference the benchmark times). The committed states do not depend on
    ``fast``.

Results
    ``estimate()`` (the Calibration, NaN where not yet informed), ``state_vector()`` (K and its
    covariance), ``parameters()`` (the two triad vectors and their covariance, unmasked; the map
    from K is the sigma-point transform of ``_k_to_triad``, not the Jacobian: see there), and
    ``update_segment(seg)`` to feed segment statistics instead of samples.

Body frame
    The filter does not carry the unification angles: ``estimate(body=True)`` runs the batch
    unification (``batch.unify_segments``, variant chosen as ``batch.choose_unification`` does for
    ``norm-exact``) on the completed, ungated segments with the filter's triads and fills the
    body values as ``batch.set_body`` does; ``diagnostics["unification"]["source"]`` says so.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import special  # chdtri: the chi-square quantile without scipy.stats (0.4 s)

from sysid.estimators.base import SegmentStreamMixin
from sysid.estimators.norm.triad import MIN_POSITIONS
from sysid.estimators.shared.body import (
    check_unification,
    choose_unification,
    set_body,
    unify_segments,
)
from sysid.estimators.shared.fitcheck import chi2_check
from sysid.estimators.shared.lsq import propagate
from sysid.estimators.shared.noise import check_noise_source, noise_diagnostics, noise_for
from sysid.estimators.shared.triadfit import TriadFit
from sysid.io.calibration import (
    NOISE_WEIGHTS_FINAL,
    NOISE_WEIGHTS_PROVISIONAL,
    Calibration,
    FitCheck,
    Rejection,
)
from sysid.model.chunk import MOVE, RATE, STATIC, Chunk, SessionMeta
from sysid.model.earth import rate_norm
from sysid.model.errors import CalibrationError, ConfigError
from sysid.model.frames import Array
from sysid.model.observation import k_jacobians, k_row_variance
from sysid.model.sensors import TRIAD_PARAMS, ImuPrior, TriadModel, TriadPrior
from sysid.stream.segments import NoiseEstimate, SegmentArrays, SegmentStats

SENSORS = ("accel", "gyro")
BLOCKS = {"accel": slice(0, 9), "gyro": slice(9, 18)}
GATE_PROBABILITY = 0.9999
#: Relative tolerance on the rate norm of the gyro norm runs (one K-vector, one r0).
R0_RTOL = 1e-9
#: A parameter whose posterior variance exceeds this fraction of the prior's is not yet
#: informed by the data and reported as NaN.
INFORMED_RATIO = 0.25


@dataclass
class _State:
    """Committed (or provisional) filter state: K-vectors x (18,), covariance P (18, 18), and
    the gyro's rate norm r0 (rad/s; None until a rate run fixes it, the gyro block zero)."""

    x: Array
    P: Array
    r0: float | None


@dataclass
class _Running:
    """Running sums of the open segment after each of m samples: SegmentStats' fields as
    arrays (n, duration_s: (m, 1); acc_sum, gyro_sum: (m, 3) counts), so that SegmentStats'
    and NoiseEstimate's formulas give every running mean and its variance at once."""

    segment: int
    mode: int
    rate_dps: float
    n: NDArray[np.int_]
    duration_s: Array
    acc_sum: Array
    gyro_sum: Array
    quantised: bool

    def select(self, rows: slice, quantised: bool) -> _Running:
        return replace(self, n=self.n[rows], duration_s=self.duration_s[rows],
                       acc_sum=self.acc_sum[rows], gyro_sum=self.gyro_sum[rows],
                       quantised=quantised)


def _as_stats(seg: SegmentStats | _Running) -> SegmentStats:
    """seg for SegmentStats' and NoiseEstimate's formulas: they are elementwise in the fields,
    so a _Running (fields as arrays) gives every running value at once; the stream module types
    them for one SegmentStats, hence the cast."""
    return cast(SegmentStats, seg)


def _hx(x: Array, H: Array) -> Array:
    return H @ x  # shape (1,): x stays 1-D (docs/library-notes.md)


def _h_jacobian(x: Array, H: Array) -> Array:
    return H


class _Filter:
    """Every committed (and provisional single) update: filterpy's ExtendedKalmanFilter on all
    18 states (x kept 1-D, R passed at every update, ``predict()`` only with Q set:
    docs/library-notes.md). About one update per segment, so its cost does not matter."""

    def __init__(self) -> None:
        from filterpy.kalman import ExtendedKalmanFilter

        self._kf = ExtendedKalmanFilter(dim_x=18, dim_z=1)
        self._kf.R = np.full((1, 1), np.nan)  # every update passes its own R
        self._kf.Q = np.full((18, 18), np.nan)  # predict() runs only with Q set

    def predict(self, x: Array, P: Array, q: Array) -> tuple[Array, Array]:
        kf = self._kf
        kf.x, kf.P, kf.Q = x.copy(), P.copy(), np.diag(q)
        kf.predict()
        return kf.x, kf.P

    def update(self, x: Array, P: Array, blk: slice, h: Array, R: float
               ) -> tuple[Array, Array, float]:
        """Scalar update ``1 = h @ x[blk]`` with variance R (filterpy's Joseph form); returns
        the new x, P and the NIS."""
        kf = self._kf
        kf.x, kf.P = x.copy(), P.copy()
        H = np.zeros((1, 18))
        H[0, blk] = h
        kf.update(np.ones(1), _h_jacobian, _hx, R=np.array([[R]]), args=(H,), hx_args=(H,))
        return kf.x, kf.P, float(kf.y[0] ** 2 / kf.S[0, 0])

    def preview_each(self, x: Array, P: Array, blk: slice, H: Array, R: Array,
                     gate: float) -> Array:
        """``preview`` by one filterpy update per row (the reference, ``fast=False``)."""
        out = np.empty((len(H), 18))
        for i in range(len(H)):
            xi, _, nis = self.update(x, P, blk, H[i], float(R[i]))
            out[i] = xi if nis <= gate else x
        return out


def preview(x: Array, P: Array, blk: slice, H: Array, R: Array, gate: float) -> Array:
    """x after each of m alternative updates (rows of H (m, 9), R (m,)) of the same (x, P),
    shape (m, 18), vectorised in numpy on the 9-state block (the per-sample provisional states,
    ``fast=True``; agrees with filterpy's per-row updates to ~1e-13 relative); rows whose NIS
    exceeds ``gate`` keep x. The states are never committed."""
    PH = H @ P[blk, blk].T
    S = np.einsum("ij,ij->i", PH, H) + R
    y = 1.0 - H @ x[blk]
    out = np.repeat(x[None, :], len(H), axis=0)
    step = PH * (1.0 / S)[:, None] * y[:, None]
    out[:, blk] += np.where((y * y / S <= gate)[:, None], step, 0.0)
    return out


def _sensor(mode: int) -> str:
    return "accel" if mode == STATIC else "gyro"


def _k_to_triad(K: Array, P: Array, scale: float) -> tuple[Array, Array]:
    """Triad vector (SI) and its covariance from a K-vector (9,) with covariance P (9, 9), for
    outputs normalised by ``scale``, by the symmetric sigma-point (unscented, kappa = 0)
    transform: points ``K +- 3 L_j`` (P = L L^T), covariance about f(K).

    Not the Jacobian: while a sensor is partly informed, P has prior-sized (1e-2) and
    data-sized (1e-7 for the gyro) directions, and the curvature of ``from_k_vector`` moves
    errors along the first into the second; the linearised covariance then misses them (mean
    NEES in the hundreds mid-session). The sigma points carry the curvature; once P is tight
    the two agree."""
    def f(k: Array) -> Array:
        return TriadModel.from_k_vector(k, scale).to_vector()

    n = len(K)
    w, V = np.linalg.eigh(0.5 * (P + P.T))
    L = V * np.sqrt(n * np.clip(w, 0.0, None))
    p = f(K)
    D = np.array([f(K + s * L[:, j]) - p for j in range(n) for s in (1.0, -1.0)])
    return p, D.T @ D / (2 * n)


@dataclass(frozen=True)
class EkfOptions:
    """The EKF's options (``EkfEstimator``'s arguments but ``trace``, a run-time switch),
    validated; in its checkpoints and, with ``to_dict``, in ``diagnostics["options"]``.
    process_noise: K-space variance per segment, one per state (18)."""

    noise: str = "auto"
    unification: str = "auto"
    prior: ImuPrior = field(default_factory=ImuPrior)
    process_noise: tuple[float, ...] = (0.0,) * 18
    gate_probability: float = GATE_PROBABILITY
    gate_after: int = MIN_POSITIONS
    fast: bool = True
    block_samples: int = 100

    def __post_init__(self) -> None:
        check_noise_source(self.noise)
        check_unification(self.unification)
        if not 0.0 < self.gate_probability <= 1.0:
            raise ConfigError(f"gate_probability must be in (0, 1], got {self.gate_probability}")
        if self.gate_after < 0:
            raise ConfigError(f"gate_after must be >= 0, got {self.gate_after}")
        q = np.asarray(self.process_noise, float)
        if q.shape != (18,) or not np.all(np.isfinite(q)) or np.any(q < 0):
            raise ConfigError("process_noise must be finite and >= 0 (one value or 18)")

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable (``dataclasses.asdict``, the prior by its own serialiser)."""
        return {**asdict(self), "process_noise": list(self.process_noise),
                "prior": self.prior.to_dict()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EkfOptions:
        return cls(**{**d, "prior": ImuPrior.from_dict(d["prior"]),
                      "process_noise": tuple(d["process_noise"])})


class EkfEstimator(SegmentStreamMixin):
    """The EKF of the norm observation on the paper's K-vectors (module docstring).

    meta: the session's sidecar. noise: ``auto`` / ``data`` / ``stated``. unification: as the
    batch methods (``auto`` picks angle-free or table2-exact). prior: datasheet priors
    (default ``ImuPrior()``). process_noise: K-space variance added per segment, scalar or
    (18,). gate_probability: chi-square quantile of the NIS gate (1 disables it); gate_after:
    updates of a sensor before its gate applies. fast: numpy path (True) or the filterpy
    reference path. trace: record the provisional K-state after every sample (``last_trace``).
    """

    name = "ekf"

    def __init__(self, meta: SessionMeta, noise: str = "auto", unification: str = "auto",
                 prior: ImuPrior | None = None, process_noise: float | ArrayLike = 0.0,
                 gate_probability: float = GATE_PROBABILITY, gate_after: int = MIN_POSITIONS,
                 fast: bool = True, trace: bool = False, block_samples: int = 100) -> None:
        q = np.broadcast_to(np.asarray(process_noise, float), (18,))
        self.options = opts = EkfOptions(noise, unification, prior or ImuPrior(),
                                         tuple(map(float, q)), float(gate_probability),
                                         int(gate_after), bool(fast), int(block_samples))
        if noise == "stated":
            noise_for([], meta, "stated")  # refuses now if the sidecar states no densities
        self._init_stream(meta, block_samples)
        self.noise, self.unification, self.prior = opts.noise, opts.unification, opts.prior
        self.process_noise = np.array(opts.process_noise)
        self.gate_probability, self.gate_after = opts.gate_probability, opts.gate_after
        self.gate_nis = float(special.chdtri(1, 1.0 - gate_probability)) if gate_probability < 1 \
            else math.inf
        self.fast, self.trace = opts.fast, bool(trace)
        self._filter = _Filter()
        self._reset()
        self.last_trace: Array | None = None
        self._mapped: dict[str, tuple[bytes, Array, Array]] = {}

    def _reset(self) -> None:
        """The filter before any segment: the prior (accelerometer block; gyro waits for r0)."""
        x, P = np.zeros(18), np.zeros((18, 18))
        x[BLOCKS["accel"]], P[BLOCKS["accel"], BLOCKS["accel"]] = \
            self._prior_k("accel", self.meta.gravity_mps2)
        self._state = _State(x, P, None)
        self._used = {s: 0 for s in SENSORS}
        self._gated: list[dict[str, Any]] = []
        self._pending = 0  # trailing segments waiting for a noise estimate
        self._final_weights = False

    # -- streaming ----------------------------------------------------------------------------
    def finish(self) -> list[SegmentStats]:
        """End of stream: close the open segment, then re-weight every update with the final
        noise estimate when the noise comes from the data (module docstring, Noise)."""
        done = super().finish()
        self.reweight()
        return done

    def reweight(self) -> None:
        """Re-run the filter from its prior over the kept segments, each update weighted by the
        noise estimated from all of them (nothing to do with stated densities). Gating is
        decided again under those weights."""
        noise = self._noise()
        if noise is None or noise.source == "stated":
            return
        self._reset()
        for i in range(len(self._segments)):
            self._commit(i, noise)
        self._final_weights = True

    def update(self, chunk: Chunk) -> list[SegmentStats]:
        """Consume a chunk; return the segments it completed (each applied as it completed).
        With ``trace=True`` ``last_trace`` holds the provisional K-state after every sample."""
        if not self.trace:
            self.last_trace = None
            return super().update(chunk)
        n = len(chunk)
        trace = np.empty((n, 18))
        done: list[SegmentStats] = []
        key = np.where(chunk.mode == MOVE, -1, chunk.segment)
        whole = (np.all(chunk.acc == np.round(chunk.acc), axis=1)
                 & np.all(chunk.gyro == np.round(chunk.gyro), axis=1))
        starts = np.flatnonzero(np.diff(key, prepend=key[0] - 1)) if n else np.zeros(0, int)
        for a, b in zip(starts, np.append(starts[1:], n), strict=True):
            before, prev_t = self._acc.peek(), self._acc.last_t_s
            done += super().update(chunk[a:b])
            if key[a] < 0:  # a move: the committed state
                trace[a:b] = self._public(self._state)[0]
                continue
            base = before if before is not None and before.segment == key[a] else None
            trace[a:b] = self._trace_run(chunk[a:b], base, prev_t, whole[a:b])
        self.last_trace = trace
        return done

    def update_segment(self, seg: SegmentStats) -> None:
        """Feed one completed segment's statistics directly (from ``segments.segment_stats``
        or a stored summary) instead of its samples: the same update ``update()`` applies when
        a segment completes. Not while a segment of the sample stream is open."""
        if self._acc.peek() is not None:
            raise ValueError("update_segment: a segment of the sample stream is open; call "
                             "finish() first")
        self._segments.append(seg)
        self.samples_seen += seg.n
        self._on_segment(seg)

    def _on_segment(self, seg: SegmentStats) -> None:
        self._final_weights = False
        self._pending += 1
        noise = self._noise()
        if noise is None:
            return
        first = len(self._segments) - self._pending
        for i in range(first, len(self._segments)):
            self._commit(i, noise)
        self._pending = 0

    def _commit(self, index: int, noise: NoiseEstimate) -> None:
        seg = self._segments[index]
        sensor = _sensor(seg.mode)
        st, blk, H, R = self._observe(self._state, seg, noise)
        x, P, nis = self._filter.update(st.x, st.P, blk, H[0], float(R[0]))
        if nis > self._gate(sensor):
            self._gated.append({"index": index, "segment": seg.segment, "sensor": sensor,
                                "samples": seg.n, "nis": nis})
            return
        self._state = _State(x, P, st.r0)
        self._used[sensor] += 1

    # -- the measurement ------------------------------------------------------------------
    def _noise(self) -> NoiseEstimate | None:
        try:
            return noise_for(self._segments, self.meta, self.noise)
        except CalibrationError:
            return None  # 'data' before any segment has two noise blocks: wait

    def _gate(self, sensor: str) -> float:
        return self.gate_nis if self._used[sensor] >= self.gate_after else math.inf

    def _prior_k(self, sensor: str, scale: float) -> tuple[Array, Array]:
        """The sensor's prior mapped into K: mean and first-order covariance, (9,), (9, 9)."""
        tp: TriadPrior = getattr(self.prior, sensor)

        def f(p: Array) -> Array:
            return TriadModel.from_vector(p).to_k_vector(scale)

        p0 = tp.mean.to_vector()
        return f(p0), propagate(f, p0, tp.covariance)

    def _with_gyro(self, st: _State, rate_dps: float, segment: int) -> _State:
        """st with the gyro block initialised for the rate norm of a run at rate_dps."""
        r0 = float(rate_norm(np.deg2rad(rate_dps), self.meta.latitude_rad))
        if st.r0 is None:
            x, P = st.x.copy(), st.P.copy()
            x[BLOCKS["gyro"]], P[BLOCKS["gyro"], BLOCKS["gyro"]] = self._prior_k("gyro", r0)
            return _State(x, P, r0)
        if not math.isclose(r0, st.r0, rel_tol=R0_RTOL):
            raise CalibrationError(
                f"ekf: rate run (segment {segment}) at {rate_dps:g} deg/s has rate norm "
                f"{r0:.9g} rad/s, the first rate run {st.r0:.9g} rad/s; the EKF's gyro state is "
                "the K-vector of one rate norm, so every gyro norm run must turn at the same "
                "rate (use a batch method for mixed rates)")
        return st

    def _observe(self, st: _State, seg: SegmentStats | _Running, noise: NoiseEstimate
                 ) -> tuple[_State, slice, Array, Array]:
        """The norm observations of seg's (running) means: the state ready for them (gyro
        block initialised, process noise added), the block, rows H (m, 9) and R (m,)."""
        sensor = _sensor(seg.mode)
        stats = _as_stats(seg)
        scale: float
        if sensor == "gyro":
            st = self._with_gyro(st, seg.rate_dps, seg.segment)
            assert st.r0 is not None  # _with_gyro sets the rate norm
            scale = st.r0
            N, var = SegmentStats.gyro_mean_radps(stats, self.meta), noise.gyro_mean_var(
                stats, self.meta)
        else:
            scale = self.meta.gravity_mps2
            N, var = SegmentStats.acc_mean_mps2(stats, self.meta), noise.acc_mean_var(
                stats, self.meta)
        if np.any(self.process_noise):
            q = self.process_noise.copy()
            if st.r0 is None:
                q[BLOCKS["gyro"]] = 0.0
            st = _State(*self._filter.predict(st.x, st.P, q), st.r0)
        blk = BLOCKS[sensor]
        x = np.atleast_2d(N / scale)
        _, H, _ = k_jacobians(st.x[blk], x)
        R = k_row_variance(st.x[blk], x, np.atleast_2d(var / scale**2))
        return st, blk, H, R

    def _trace_run(self, part: Chunk, base: SegmentStats | None, prev_t: float | None,
                   whole: Array) -> Array:
        """Provisional K-states after each sample of a run of one segment, shape (m, 18)."""
        m = len(part)
        noise = self._noise()
        if noise is None:
            return np.repeat(self._public(self._state)[0][None, :], m, axis=0)
        if base is None:
            base = SegmentStats(segment=int(part.segment[0]), mode=int(part.mode[0]),
                                rate_dps=float(part.outer_rate_dps[0]))
        if prev_t is None:  # the accumulator's convention for the stream's first sample
            prev_t = float(part.t_s[0]) - 1.0 / self.meta.sample_rate_hz
        run = _Running(base.segment, base.mode, base.rate_dps,
                       n=(base.n + np.arange(1, m + 1))[:, None],
                       duration_s=(base.duration_s + np.cumsum(np.diff(part.t_s,
                                                                       prepend=prev_t)))[:, None],
                       acc_sum=base.acc_sum + np.cumsum(part.acc, axis=0),
                       gyro_sum=base.gyro_sum + np.cumsum(part.gyro, axis=0), quantised=True)
        quantised = base.quantised & np.logical_and.accumulate(whole)
        cut = m if quantised.all() else int(np.argmin(quantised))
        out = np.empty((m, 18))
        for rows, q in ((slice(0, cut), True), (slice(cut, m), False)):
            if rows.stop <= rows.start:
                continue
            st, blk, H, R = self._observe(self._state, run.select(rows, q), noise)
            each = preview if self.fast else self._filter.preview_each
            out[rows] = each(st.x, st.P, blk, H, R, self._gate(_sensor(run.mode)))
            if st.r0 is None:
                out[rows, BLOCKS["gyro"]] = np.nan
        return out

    def _current(self, noise: NoiseEstimate | None) -> tuple[_State, dict[str, Any] | None]:
        """The committed state with the open segment applied provisionally (on a copy)."""
        seg = self._acc.peek()
        if seg is None or seg.n == 0:
            return self._state, None
        info: dict[str, Any] = {"segment": seg.segment, "sensor": _sensor(seg.mode),
                                "samples": seg.n}
        if noise is None:
            return self._state, {**info, "applied": False,
                                 "reason": "waiting for a noise estimate"}
        st, blk, H, R = self._observe(self._state, seg, noise)
        x, P, nis = self._filter.update(st.x, st.P, blk, H[0], float(R[0]))
        info["nis"] = nis
        if nis > self._gate(info["sensor"]):
            return self._state, {**info, "applied": False, "reason": "gated"}
        return _State(x, P, st.r0), {**info, "applied": True}

    def _weights(self, noise: NoiseEstimate | None) -> str | None:
        """Which noise weighted the committed updates (the document says so)."""
        if noise is None:
            return None
        if noise.source == "stated" or self._final_weights:
            return NOISE_WEIGHTS_FINAL
        return NOISE_WEIGHTS_PROVISIONAL

    @property
    def _path_name(self) -> str:
        preview_by = "numpy, vectorised" if self.fast else "filterpy, one update per sample"
        return (f"filterpy ExtendedKalmanFilter (committed per-segment updates); per-sample "
                f"preview: {preview_by}")

    @staticmethod
    def _public(st: _State) -> tuple[Array, Array]:
        x, P = st.x.copy(), st.P.copy()
        if st.r0 is None:
            x[BLOCKS["gyro"]] = np.nan
            P[BLOCKS["gyro"], :] = np.nan
            P[:, BLOCKS["gyro"]] = np.nan
        return x, P

    def _physical(self, st: _State, sensor: str) -> tuple[Array, Array]:
        """The sensor's triad vector and covariance; the last mapping of each block is kept
        (a segment update leaves the other sensor's block as it was)."""
        blk = BLOCKS[sensor]
        if sensor == "accel":
            scale = self.meta.gravity_mps2
        elif st.r0 is None:  # no rate run yet: the gyro block is not initialised
            tp = self.prior.gyro
            return tp.mean.to_vector(), tp.covariance
        else:
            scale = st.r0
        key = st.x[blk].tobytes() + st.P[blk, blk].tobytes()
        if self._mapped.get(sensor, (None,))[0] != key:
            self._mapped[sensor] = (key, *_k_to_triad(st.x[blk], st.P[blk, blk], scale))
        return self._mapped[sensor][1], self._mapped[sensor][2]

    # -- results ------------------------------------------------------------------------------
    def state_vector(self) -> tuple[Array, Array]:
        """The current K-state (18,) and its covariance (18, 18), the open segment applied
        provisionally; the gyro block is NaN until a rate run fixes r0."""
        return self._public(self._current(self._noise())[0])

    def parameters(self) -> tuple[Array, Array]:
        """The current triads as one vector (18,): accelerometer then gyro, each in
        ``models.TRIAD_PARAMS`` order with bias in m/s^2 and rad/s, and its covariance
        (18, 18), block diagonal; nothing masked (before a rate run the gyro is the prior)."""
        st = self._current(self._noise())[0]
        (pa, ca), (pg, cg) = (self._physical(st, s) for s in SENSORS)
        cov = np.zeros((18, 18))
        cov[:9, :9], cov[9:, 9:] = ca, cg
        return np.concatenate([pa, pg]), cov

    def estimate(self, body: bool = True) -> Calibration:
        """The current calibration (``method = "ekf"``) with its sigmas. A sensor with fewer
        than 9 updates, or a parameter whose variance is still above a quarter of its prior's,
        is NaN with the reason in ``diagnostics["unobservable"]``."""
        noise = self._noise()
        st, prov = self._current(noise)
        used = dict(self._used)
        if prov and prov["applied"]:
            used[prov["sensor"]] += 1
        unobservable: dict[str, str] = {}
        if noise is None:
            unobservable["noise"] = ("segments too short to estimate the noise from the data "
                                     f"({self._pending} segment(s) waiting)")
        triads: dict[str, tuple[Array, Array]] = {}
        for sensor in SENSORS:
            triads[sensor] = self._sensor_estimate(st, sensor, used[sensor], unobservable)
        diag = self._diagnostics(noise, prov, used)
        seg = None if noise is None else self._applied(noise)
        if seg is not None:
            for sensor in SENSORS:
                diag[f"{sensor}_fit"] = self._fit_check(sensor, seg)
        cal = Calibration("ekf", TriadModel.unknown(triads["accel"][0]),
                          TriadModel.unknown(triads["gyro"][0]),
                          gravity_mps2=self.meta.gravity_mps2, diagnostics=diag)
        for sensor in SENSORS:
            cal.set_triad_sigma(sensor, triads[sensor][1])
        if body:
            self._body(cal, triads, seg, unobservable)
        cal.set_unobservable(unobservable)
        return cal

    def _sensor_estimate(self, st: _State, sensor: str, used: int,
                         unobservable: dict[str, str]) -> tuple[Array, Array]:
        nan = (np.full(9, np.nan), np.full((9, 9), np.nan))
        what = "dwells" if sensor == "accel" else "rate runs"
        if sensor == "gyro" and st.r0 is None:
            unobservable["gyro"] = ("no rate run yet (the gyro norm observation needs the "
                                    "outer axis turning)")
            return nan
        if used < MIN_POSITIONS:
            unobservable[sensor] = (f"{used} {what} applied so far; the norm observation needs "
                                    f"at least {MIN_POSITIONS}")
            return nan
        try:
            p, cov = self._physical(st, sensor)
        except (np.linalg.LinAlgError, ValueError):
            unobservable[sensor] = "the K-state does not describe an ellipsoid yet"
            return nan
        ratio = np.diag(cov) / getattr(self.prior, sensor).sigma_vector ** 2
        bad = ~(ratio <= INFORMED_RATIO)
        for i in np.flatnonzero(bad):
            unobservable[f"{sensor}.{TRIAD_PARAMS[i]}"] = (
                f"posterior variance {ratio[i]:.2g} of the prior's: not yet informed by the "
                f"{what}")
        p, cov = p.copy(), cov.copy()
        p[bad] = np.nan
        cov[bad, :] = np.nan
        cov[:, bad] = np.nan
        return p, cov

    def _applied(self, noise: NoiseEstimate) -> SegmentArrays | None:
        """The completed segments the filter has applied (not gated, not waiting), as arrays;
        None before any."""
        gated = {g["index"] for g in self._gated}
        segs = [s for i, s in enumerate(self._segments[:len(self._segments) - self._pending])
                if i not in gated]
        return SegmentArrays.from_stats(segs, self.meta, noise) if segs else None

    def _fit_check(self, sensor: str, seg: SegmentArrays) -> FitCheck:
        """Chi-square of the applied segments' weighted residuals at the committed K."""
        st, blk = self._state, BLOCKS[sensor]
        mask = seg.mode == (STATIC if sensor == "accel" else RATE)
        scale = self.meta.gravity_mps2 if sensor == "accel" else st.r0
        if scale is None or not mask.any():
            return FitCheck(None, 0)
        N, var = (seg.acc, seg.acc_var) if sensor == "accel" else (seg.gyro, seg.gyro_var)
        x = N[mask] / scale
        r = k_jacobians(st.x[blk], x)[0]
        chi2 = float(np.sum(r * r / k_row_variance(st.x[blk], x, var[mask] / scale**2)))
        return chi2_check(TriadFit(TriadModel(), st.P[blk, blk], r, chi2,
                                   int(mask.sum()) - MIN_POSITIONS))

    def _body(self, cal: Calibration, triads: dict[str, tuple[Array, Array]],
              seg: SegmentArrays | None, unobservable: dict[str, str]) -> None:
        if seg is None or not all(np.all(np.isfinite(p)) for p, _ in triads.values()):
            unobservable["body"] = "the frame unification needs both triads"
            return
        fa, fg = (TriadFit(TriadModel.from_vector(p), c, np.zeros(0), 0.0, 0)
                  for p, c in (triads["accel"], triads["gyro"]))
        try:
            variant = choose_unification(seg, "norm-exact", self.unification)
            u = unify_segments(seg, self.meta, variant, fa, fg)
        except CalibrationError as exc:
            unobservable["body"] = str(exc)
            return
        set_body(cal, u, fg)
        cal.diagnostics["unification"]["source"] = "batch unification on the EKF triads"

    def _diagnostics(self, noise: NoiseEstimate | None, prov: dict[str, Any] | None,
                     used: dict[str, int]) -> dict[str, Any]:
        modes = [s.mode for s in self._segments]
        diag: dict[str, Any] = {
            "segments": {"static": modes.count(STATIC), "rate": modes.count(RATE)},
            "noise": noise_diagnostics(noise, self.meta, self._weights(noise)),
            "filter": {"path": self._path_name, "state": "K-vectors of eqs 7 and 11 (accel "
                       "outputs / g, gyro outputs / r0)", "gyro_r0_radps": self._state.r0,
                       "updates": used, "pending_segments": self._pending,
                       "process_noise": self.process_noise.tolist()},
            "provisional": prov,
            "options": self.options.to_dict(),
            "gated": {"count": len(self._gated),
                      "samples": int(sum(g["samples"] for g in self._gated)),
                      "probability": self.gate_probability, "threshold_nis": self.gate_nis,
                      "after_updates": self.gate_after},
            "rejections": [Rejection(int(g["segment"]), g["sensor"], "gated", "nis",
                                     float(g["nis"]), self.gate_nis, samples=int(g["samples"]))
                           for g in self._gated],
        }
        return diag

    # -- checkpoint ---------------------------------------------------------------------------
    def get_state(self) -> dict[str, Any]:
        """Everything needed to resume, JSON-serialisable (``estimators.restore_estimator``)."""
        from sysid.io.session import meta_to_dict

        return {
            "estimator": "ekf", "method": "ekf", "meta": meta_to_dict(self.meta),
            "options": self.options.to_dict(), "trace": self.trace,
            "filter": {"x": self._state.x.tolist(), "P": self._state.P.tolist(),
                       "gyro_r0": self._state.r0, "used": dict(self._used),
                       "gated": [dict(g) for g in self._gated], "pending": self._pending,
                       "final_weights": self._final_weights},
            **self._stream_state(),
        }

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> EkfEstimator:
        from sysid.io.session import meta_from_dict

        opts = dict(state["options"])
        trace = opts.pop("trace", state.get("trace", False))  # older checkpoints: in options
        o = EkfOptions.from_dict(opts)
        est = cls(meta_from_dict(state["meta"], "<state>"), o.noise, o.unification, o.prior,
                  o.process_noise, o.gate_probability, o.gate_after, o.fast, trace,
                  o.block_samples)
        est._restore_stream(state)
        f = state["filter"]
        est._state = _State(np.asarray(f["x"], float), np.asarray(f["P"], float), f["gyro_r0"])
        est._used = {s: int(f["used"][s]) for s in SENSORS}
        est._gated = [dict(g) for g in f["gated"]]
        est._pending = int(f["pending"])
        est._final_weights = bool(f.get("final_weights", False))
        return est
