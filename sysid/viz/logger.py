"""Rerun logs of a calibration run. With ``viz.blueprint`` (the default layout) and
``viz.review`` (reading logs back) the only modules that import rerun (rerun-sdk 0.41; the API
changes between versions, so every call lives here).

A ``RunLogger`` holds one recording; each estimator gets an ``Observer`` fed by the
``runner.run_estimator`` callbacks. Observers buffer numpy rows while the stream runs;
``RunLogger.close()`` sends everything column-wise (``send_columns``), adds the default
blueprint and writes the ``.rrd`` atomically, so logging costs little next to estimating. With
``connect`` (a viewer's gRPC URL) or ``spawn``, the same entities also stream live: at each
completed segment the rows new since the last one go out as one batch per entity (never one
call per sample), and the final entities at ``close()``.

Entity tree (``{name}`` is the observer's name, ``{group}/{param}`` a flat calibration name
such as ``accel/dKx``, ``gyro/bz``, ``body/theta4_x``; values in document units)::

    /estimators/{name}/{group}/{param}              [estimate, -3 sigma, +3 sigma(, truth)]
    /estimators/{name}/error/{group}/{param}        [error, error -3 sigma, error +3 sigma]
                                                    (error = estimate - truth, with a truth)
    /estimators/{name}/error_sigma/{group}/{param}  (estimate - truth) / sigma (with a truth)
    /estimators/{name}/residuals/{accel,gyro}       segment norm residual / its sigma under
                                                    the final calibration (eqs 3, 4)
    /estimators/{name}/innovations/{accel,gyro}     [value(, gate)] as the estimator reports
    /estimators/{name}/events                       gated / down-weighted segments, warnings
    /estimators/{name}/fit                          [chi2 / dof, 1] of a joint fit (the
                                                    systematic family's), per estimate
    /estimators/{name}/final, .../diagnostics       final table and diagnostics (text, static)
    /summary                                        every estimator's final values (markdown)
    /stream/angles_deg                              commanded [outer, middle, inner] angles,
                                                    wrapped to [-180, 180)
    /stream/segments, /stream/rejected_samples      one row per completed segment
    /stream/sequence                                the rests and motions, one row at the
                                                    start of each (a systematic run's log)
    /stream/three_sigma, /stream/zero               guides: [-3, +3] and 0, per segment end
    /rig/outer/middle/inner                         gimbals: Rz(gamma), Rx(alpha), Ry(beta)
    /sphere/icosahedron, /sphere/plan/{up,axis}     Table 1 vertices, the plan's directions (k)
    /sphere/{name}/{specific_force,rate}            measured directions in b, by segment

Timelines: ``t`` (duration, the stream time in s; for estimates the segment end time) and
``segment`` (the plan-step id). An estimate, body frame included, is logged at each segment
end (on long streams at every 5% of the segments seen: see ``RunLogger``'s ``spacing``); the
final row is the ``Calibration`` passed to ``finish``. NaN values (not observable yet) are not
logged.

Estimator diagnostics the logger reads (all optional; what is absent is not logged): the typed
``calibration.Rejection`` records under ``diagnostics["rejections"]`` (the EKF's gated segments,
the robust graph's down-weighted ones) become innovation series and events; the warnings of the
typed ``calibration.FitCheck`` records (a failed noise-model test) become events too.
"""

from __future__ import annotations

import colorsys
import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, overload

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import ArrayLike

from sysid.estimators.shared.noise import noise_for
from sysid.io.atomic import atomic_open
from sysid.io.calibration import (
    FIT_CHECK_KEYS,
    JOINT_FIT_KEY,
    PARAMETER_NAMES,
    Calibration,
    FitCheck,
    format_table,
)
from sysid.model.chunk import MODE_NAMES, RATE, STATIC, Chunk, SessionMeta
from sysid.model.earth import rate_norm
from sysid.model.errors import CalibrationError
from sysid.model.frames import Array
from sysid.model.observation import residual, residual_variance
from sysid.model.plans import Plan, icosahedron_vertices
from sysid.model.turntable import ideal_outer_axis_k, ideal_up_k
from sysid.stream.segments import SegmentArrays, SegmentStats
from sysid.viz.blueprint import (
    ANGLES_PATH,
    BASELINE,
    GUIDES_PATH,
    SEQUENCE_PATH,
    SUMMARY_PATH,
    UNITS,
    ZERO_PATH,
    default_blueprint,
    error_path,
    param_path,
    zscore_path,
)
from sysid.viz.live import current_estimate

#: the growth of the stream (segments) between two logged estimates of a re-solving estimator
RESOLVE_GROWTH = 1.5
RIG_RATE_HZ = 10.0  # gimbal transforms per second of stream (the viewer interpolates nothing)
#: Seconds to wait for a viewer to answer on its port (``connect``; a spawned one: to start).
VIEWER_WAIT_S = 2.0
SPAWN_WAIT_S = 10.0
#: Seconds the live stream may take to deliver what is left at ``close``; waited in slices
#: of ``_FLUSH_SLICE_S`` so that Ctrl-C is seen between them (rerun's flush holds it off).
FLUSH_TIMEOUT_S = 10.0
_FLUSH_SLICE_S = 0.25
SPAWN_PORT = 9876  # rerun's default viewer port
SIGMA_BAND = 3.0
# matplotlib's tab10 less grey; the baseline gets the grey
_PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
            (140, 86, 75), (227, 119, 194), (188, 189, 34))
_BASELINE_COLOUR = (160, 160, 160)
_TRUTH_COLOUR = (250, 250, 250)
_GUIDE_COLOUR = (200, 60, 60)


def _time_indexes(t_s: Array, segment: np.ndarray | None = None) -> list[rr.TimeColumn]:
    idx = [rr.TimeColumn("t", duration=np.asarray(t_s, float))]
    if segment is not None:
        idx.append(rr.TimeColumn("segment", sequence=np.asarray(segment, np.int64)))
    return idx


def _send_scalars(rec: rr.RecordingStream, path: str, t_s: Array, segment: np.ndarray | None,
                  values: Array) -> None:
    """One row per time; ``values`` shape (n,) or (n, k) for k series in one entity."""
    if len(t_s):
        rec.send_columns(path, indexes=_time_indexes(t_s, segment),
                         columns=rr.Scalars.columns(scalars=np.asarray(values, float)))


def _segment_colours(ids: np.ndarray, count: int) -> np.ndarray:
    """A hue per segment id, (n, 3) uint8."""
    hues = (np.asarray(ids, float) % max(count, 1)) / max(count, 1)
    return np.array([[int(255 * c) for c in colorsys.hsv_to_rgb(h * 0.85, 0.8, 0.95)]
                     for h in hues], np.uint8).reshape(-1, 3)


def _unit(v: ArrayLike) -> Array:
    u = np.atleast_2d(np.asarray(v, np.float64))
    return u / np.linalg.norm(u, axis=1, keepdims=True)


def _circle(normal_axis: int, radius: float, n: int = 73) -> Array:
    a = np.linspace(0.0, 2 * np.pi, n)
    pts = np.zeros((n, 3))
    i, j = [k for k in range(3) if k != normal_axis]
    pts[:, i], pts[:, j] = radius * np.cos(a), radius * np.sin(a)
    return pts


def _quaternions(axis: int, angle_rad: Array) -> Array:
    """xyzw quaternions of rotations by ``angle_rad`` about a coordinate axis, shape (n, 4)."""
    q = np.zeros((len(angle_rad), 4))
    q[:, axis], q[:, 3] = np.sin(angle_rad / 2), np.cos(angle_rad / 2)
    return q


@overload
def wrap_deg(a: float) -> float: ...
@overload
def wrap_deg(a: Array) -> Array: ...
def wrap_deg(a: float | Array) -> float | Array:
    """Angles in deg wrapped to [-180, 180) (a float for a float)."""
    return (np.asarray(a, float) + 180.0) % 360.0 - 180.0


class _RigTrack:
    """The commanded gimbal angles, sampled at ``rate_hz`` from the chunks, plus the last
    sample of the stream so the track ends where the stream ends."""

    def __init__(self, rate_hz: float) -> None:
        self.rate_hz = rate_hz
        self.owner: Observer | None = None  # the first observer to see a chunk feeds the rig
        self._parts: list[Array] = []
        self._last_bin: int | None = None
        self._tail: Array | None = None
        #: the rests and motions: [at rest (1 or 0), t_start_s, t_end_s, angles at the start,
        #: angles at the end (outer, middle, inner, deg)], the last one still open
        self.phases: list[list[Any]] = []

    def add(self, chunk: Chunk) -> None:
        if not len(chunk):
            return
        rows = np.column_stack([chunk.t_s, chunk.outer_deg, chunk.middle_deg, chunk.inner_deg])
        rest = np.asarray(chunk.mode) == STATIC
        cuts = [0, *(np.flatnonzero(np.diff(rest.astype(np.int8))) + 1).tolist(), len(rest)]
        for a, b in zip(cuts[:-1], cuts[1:], strict=True):
            if self.phases and self.phases[-1][0] == rest[a]:
                self.phases[-1][2], self.phases[-1][4] = rows[b - 1, 0], rows[b - 1, 1:]
            else:
                self.phases.append([bool(rest[a]), rows[a, 0], rows[b - 1, 0], rows[a, 1:],
                                    rows[b - 1, 1:]])
        # the offset keeps times such as 1.3 s (1.2999... in binary) in their own bin
        bins = np.floor(chunk.t_s * self.rate_hz + 1e-6).astype(np.int64)
        prev = bins[0] - 1 if self._last_bin is None else self._last_bin
        self._parts.append(rows[np.diff(bins, prepend=prev) != 0])
        self._last_bin, self._tail = int(bins[-1]), rows[-1]

    def array(self, tail: bool = True) -> Array:
        """Rows [t_s, outer_deg, middle_deg, inner_deg], shape (n, 4); with ``tail`` the last
        sample seen ends them (a live stream sends the sampled rows only until the end)."""
        if self._tail is None:
            return np.zeros((0, 4))
        rows = np.vstack(self._parts)
        return rows if not tail or rows[-1, 0] == self._tail[0] else np.vstack([rows, self._tail])


@dataclass
class _Track:
    """An estimator's buffered estimates: one row per segment end (document units)."""

    t_s: list[float] = field(default_factory=list)
    segment: list[int] = field(default_factory=list)
    values: list[Array] = field(default_factory=list)
    sigmas: list[Array] = field(default_factory=list)
    fit: list[float] = field(default_factory=list)  # chi2 / dof of a joint fit (NaN: none)
    replaced: int = 0  # how often the last row was replaced (a live sink sends it again)

    def put(self, t_s: float, segment: int, cal: Calibration, replace: bool) -> None:
        v, s = cal.values(), cal.sigmas()
        row = (np.array([v[n] for n in PARAMETER_NAMES]), np.array([s[n] for n in PARAMETER_NAMES]))
        check = cal.diagnostics.get(JOINT_FIT_KEY)
        fit = check.chi2 / check.dof if isinstance(check, FitCheck) and check.chi2 is not None \
            and check.dof > 0 and np.isfinite(row[0]).any() else math.nan
        if replace and self.segment and self.segment[-1] == segment:
            self.values[-1], self.sigmas[-1], self.fit[-1] = (*row, fit)
            self.replaced += 1
            return
        self.t_s.append(t_s)
        self.segment.append(segment)
        self.values.append(row[0])
        self.sigmas.append(row[1])
        self.fit.append(fit)


class _Sink:
    """One destination recording (the file's, or the live viewer's) and what it has been sent:
    rows per buffer (``sent``) and the entities whose style went out (``styled``)."""

    def __init__(self, rec: rr.RecordingStream) -> None:
        self.rec = rec
        self.sent: dict[str, int] = {}
        self.styled: set[str] = set()

    def style(self, path: str, *styles: Any) -> None:
        if path not in self.styled:
            self.styled.add(path)
            for s in styles:
                self.rec.log(path, s, static=True)

    def new(self, key: str, total: int) -> slice:
        """The rows of buffer ``key`` (``total`` long now) not sent yet; marks them sent."""
        start = self.sent.get(key, 0)
        self.sent[key] = max(start, total)
        return slice(start, total)


class Observer:
    """Watches one estimator through the ``run_estimator`` callbacks. It buffers rows; the
    owning ``RunLogger`` sends them (live at each segment, to the file at ``close()``)."""

    def __init__(self, logger: RunLogger, name: str, colour: tuple[int, int, int]) -> None:
        self.name, self.colour, self._logger = name, colour, logger
        self._track = _Track()
        self.segments: list[SegmentStats] = []
        self.final: Calibration | None = None
        self._residuals: dict[str, tuple[Array, Array, Array]] = {}
        self._directions: dict[str, tuple[Array, Array]] = {}
        self._innovations: dict[str, list[dict[str, float]]] = {}
        self._events: list[tuple[float, int, str, str]] = []
        self._estimated_at = 0  # segments seen at the last intermediate estimate
        #: what the estimator states (``stated_names``; None until it is seen) and whether it
        #: reads the samples (the systematic family: its log shows the rests and motions)
        self.stated: tuple[str, ...] | None = None
        self.needs_samples = False
        self._resolves = False

    def _see(self, est: Any) -> None:
        self.stated = tuple(getattr(est, "stated_names", PARAMETER_NAMES))
        self.needs_samples = bool(getattr(est, "needs_samples", False))
        self._resolves = bool(getattr(est, "resolves_on_estimate", False))

    @property
    def residual_sensors(self) -> list[str]:
        """The sensors whose segment residuals the final estimate gives."""
        return list(self._residuals)

    @property
    def logged_names(self) -> set[str]:
        """The flat names with a finite estimate in some logged row."""
        if not self._track.values:
            return set()
        seen = np.flatnonzero(np.isfinite(np.array(self._track.values)).any(axis=0))
        return {PARAMETER_NAMES[j] for j in seen}

    @property
    def fit_track(self) -> list[float]:
        """chi2 / dof of the joint fit at each logged estimate (NaN: none)."""
        return self._track.fit

    @property
    def logger(self) -> RunLogger:
        """The logger this observer belongs to."""
        return self._logger

    def on_chunk(self, est: Any, chunk: Chunk) -> None:
        """Called after ``est.update(chunk)``: samples the gimbal angles for the rig view."""
        rig = self._logger.rig
        if rig.owner is None:
            rig.owner = self
        if rig.owner is self:
            rig.add(chunk)

    def due(self, segments_seen: int) -> bool:
        """Whether the estimate after ``segments_seen`` segments is logged: every segment up to
        ``1 / spacing`` segments, then every ``spacing * n``-th, so that re-solving
        estimators (batch) cost O(n) rather than O(n^2) over a long stream. An estimator whose
        every estimate solves the whole stream again at a cost in proportion to it
        (``resolves_on_estimate``: the systematic batch and graph, a second or more per solve
        on a 15-minute session) is logged once the segments have grown by
        ``RESOLVE_GROWTH`` (then every solve costs what all the earlier ones did together)."""
        if self._resolves:
            return segments_seen >= RESOLVE_GROWTH * self._estimated_at
        return segments_seen - self._estimated_at >= max(1, int(segments_seen *
                                                                self._logger.spacing))

    def on_segment(self, est: Any, seg: SegmentStats) -> None:
        """Called for each completed segment: records the estimate so far when ``due``."""
        self._see(est)
        self.record(seg, current_estimate(est) if self.due(len(self.segments) + 1) else None)

    def record(self, seg: SegmentStats, cal: Calibration | None, samples: int = 0) -> None:
        """A completed segment and the estimate after it (None: not logged); a live logger
        sends what is new at once. A ``viz.live`` sink (``samples`` is not needed here), for
        callers that compute the estimate themselves."""
        self.segments.append(seg)
        if cal is not None:
            self._estimated_at = len(self.segments)
            self._track.put(seg.t_end_s, seg.segment, cal, replace=False)
        self._logger.segment_done()

    def finish(self, est: Any, cal: Calibration) -> None:
        """The final estimate: replaces the last segment's row (same time), and gives the
        residuals, the measured directions and the reported rejections."""
        self._see(est)
        self.final = cal
        if not self.segments:
            self.segments = list(est.segments)
        if not self.segments:
            return
        last = self.segments[-1]
        self._track.put(last.t_end_s, last.segment, cal, replace=True)
        meta = self._logger.meta
        try:
            noise = noise_for(self.segments, meta, "auto")
        except CalibrationError as exc:
            noise = None
            self._events.append((last.t_end_s, last.segment, "WARN",
                                 f"no residuals: noise unknown ({exc})"))
        if noise is not None:
            self._set_residuals(SegmentArrays.from_stats(self.segments, meta, noise), cal)
        self._set_directions(cal, meta)
        self._read_diagnostics(cal.diagnostics)

    # -- derived quantities ---------------------------------------------------------------
    def _set_residuals(self, seg: SegmentArrays, cal: Calibration) -> None:
        """Norm residual of each segment mean under the final calibration, over its sigma."""
        t_end = np.array([s.t_end_s for s in self.segments])
        for sensor, mode, triad, x, var in (
                ("accel", STATIC, cal.accel, seg.acc, seg.acc_var),
                ("gyro", RATE, cal.gyro, seg.gyro, seg.gyro_var)):
            m = seg.mode == mode
            p = triad.to_vector()
            if not m.any() or not np.all(np.isfinite(p)):
                continue
            r0 = (np.full(m.sum(), self._logger.meta.gravity_mps2) if sensor == "accel"
                  else rate_norm(seg.rate[m], self._logger.meta.latitude_rad))
            r = residual(p, x[m], r0) / np.sqrt(residual_variance(p, x[m], var[m]))
            self._residuals[sensor] = (t_end[m], seg.segment[m], r)

    def _set_directions(self, cal: Calibration, meta: SessionMeta) -> None:
        """Compensated mean specific force (statics) and rate (rate runs) in b, unit vectors.
        Without a body-frame gyro matrix the rate stays in the gyro frame d."""
        static = [s for s in self.segments if s.mode == STATIC]
        rate = [s for s in self.segments if s.mode == RATE]
        if static and np.all(np.isfinite(cal.accel.to_vector())):
            f = cal.accel.compensate(np.array([s.acc_mean_mps2(meta) for s in static]))
            self._directions["specific_force"] = (np.array([s.segment for s in static]), _unit(f))
        if rate and np.all(np.isfinite(cal.gyro.to_vector())):
            N = np.array([s.gyro_mean_radps(meta) for s in rate])
            M = cal.gyro_matrix
            w = (np.linalg.solve(M, (N - cal.gyro.bias).T).T
                 if M is not None and np.all(np.isfinite(M))
                 else cal.gyro.compensate(N))
            self._directions["rate"] = (np.array([s.segment for s in rate]), _unit(w))

    def _read_diagnostics(self, diag: dict[str, Any]) -> None:
        times = {s.segment: s.t_end_s for s in self.segments}
        for rec in diagnostic_records(diag):
            seg_id = rec["segment"]
            if seg_id not in times:
                continue
            if rec["value"] is not None:
                self._innovations.setdefault(rec["sensor"], []).append(
                    {"t": times[seg_id], **rec})
            if rec["status"] != "accepted":
                detail = ", ".join(f"{label} {rec[k]:.3g}" for k, label in (
                    ("value", rec["quantity"]), ("gate", "gate"), ("weight", "weight"))
                    if rec[k] is not None)
                self._events.append((times[seg_id], seg_id, "WARN", f"segment {seg_id} "
                                     f"{rec['sensor']}: {rec['status']}"
                                     + (f" ({detail})" if detail else "")))
        last = self.segments[-1]
        for key, text in _warnings(diag):
            self._events.append((last.t_end_s, last.segment, "WARN", f"{key}: {text}"))


    # -- sending -----------------------------------------------------------------------------
    def send_track(self, sink: _Sink, truth: dict[str, float] | None) -> None:
        """The estimate rows ``sink`` has not had yet."""
        tr = self._track
        key = f"track/{self.name}"
        if sink.sent.get(key + "/replaced", 0) < tr.replaced:  # the last row sent changed
            sink.sent[key + "/replaced"] = tr.replaced
            sink.sent[key] = min(sink.sent.get(key, 0), len(tr.t_s) - 1)
        new = sink.new(key, len(tr.t_s))
        if new.start < new.stop:
            self._send_track(sink, np.array(tr.t_s[new]), np.array(tr.segment[new], np.int64),
                             np.array(tr.values[new]), np.array(tr.sigmas[new]), truth)
            self._send_fit(sink, np.array(tr.t_s[new]), np.array(tr.segment[new], np.int64),
                           np.array(tr.fit[new]))

    def _send_fit(self, sink: _Sink, t: Array, seg: np.ndarray, fit: Array) -> None:
        """chi2 / dof of the joint fit at each estimate that has one, beside its expected 1."""
        ok = np.isfinite(fit)
        if not ok.any():
            return
        path = f"/estimators/{self.name}/fit"
        _send_scalars(sink.rec, path, t[ok], seg[ok], np.column_stack([fit[ok],
                                                                       np.ones(ok.sum())]))
        names = [f"{self.name} chi2/dof", "expected (1)"]
        sink.style(path, rr.SeriesLines(colors=[self.colour, _TRUTH_COLOUR], names=names,
                                        widths=[2.0, 1.0]),
                   rr.SeriesPoints(colors=[self.colour, _TRUTH_COLOUR], names=names,
                                   marker_sizes=[3.0, 0.5]))

    def send_final(self, sink: _Sink) -> None:
        """What the end of the run gives: residuals, innovations, events, directions, the final
        table and the diagnostics."""
        rec, base = sink.rec, f"/estimators/{self.name}"
        for sensor, (t, seg, r) in self._residuals.items():
            path = f"{base}/residuals/{sensor}"
            _send_scalars(rec, path, t, seg, r)
            sink.style(path, rr.SeriesPoints(colors=[self.colour], names=[self.name],
                                             marker_sizes=[3.0]))
        for sensor, rows in self._innovations.items():
            rows = sorted(rows, key=lambda r: r["t"])
            path = f"{base}/innovations/{sensor}"
            gate = np.array([math.nan if r["gate"] is None else r["gate"] for r in rows])
            cols = [np.array([r["value"] for r in rows])] + ([gate] if np.isfinite(gate).any()
                                                             else [])
            _send_scalars(rec, path, np.array([r["t"] for r in rows]),
                          np.array([r["segment"] for r in rows], np.int64), np.column_stack(cols))
            names = [f"{self.name} {rows[0]['quantity']}", f"{self.name} gate"][:len(cols)]
            sink.style(path, rr.SeriesPoints(colors=[self.colour, _GUIDE_COLOUR][:len(cols)],
                                             names=names, marker_sizes=[3.0] * len(cols)))
        if self._events:
            ev = sorted(self._events)
            rec.send_columns(f"{base}/events", indexes=_time_indexes(
                np.array([e[0] for e in ev]), np.array([e[1] for e in ev], np.int64)),
                columns=rr.TextLog.columns(text=[f"{self.name}: {e[3]}" for e in ev],
                                           level=[e[2] for e in ev]))
        n_seg = max((s.segment for s in self.segments), default=0) + 1
        for what, (ids, d) in self._directions.items():
            rec.log(f"/sphere/{self.name}/{what}",
                    rr.Points3D(d, colors=_segment_colours(ids, n_seg), radii=0.02,
                                labels=[f"{what.replace('_', ' ')} {i}" for i in ids],
                                show_labels=False), static=True)
        if self.final is not None:
            rec.log(f"{base}/final",
                    rr.TextDocument(format_table(self.final, self._logger.truth)), static=True)
            diag = self.final.to_document().get("diagnostics", {})
            rec.log(f"{base}/diagnostics", rr.TextDocument(
                "```json\n" + json.dumps(diag, indent=2) + "\n```",
                media_type=rr.MediaType.MARKDOWN), static=True)

    def _send_track(self, sink: _Sink, t: Array, seg: np.ndarray, V: Array, S: Array,
                    truth: dict[str, float] | None) -> None:
        rec = sink.rec
        lo, hi = V - SIGMA_BAND * S, V + SIGMA_BAND * S
        band = (*self.colour, 200)
        names = [self.name, f"{self.name} -3 sigma", f"{self.name} +3 sigma", "truth"]
        colours = [self.colour, band, band, _TRUTH_COLOUR]
        # styles built once per series count: converting styles costs more than the data
        styles = {k: (rr.SeriesLines(colors=colours[:k], names=names[:k],
                                     widths=[2.0, 1.5, 1.5, 1.5][:k]),
                      rr.SeriesPoints(colors=colours[:k], names=names[:k],
                                      marker_sizes=[2.5, 1.0, 1.0, 1.0][:k])) for k in (3, 4)}
        err_style = styles[3]
        for j, flat in enumerate(PARAMETER_NAMES):
            ok = np.isfinite(V[:, j])
            if not ok.any():
                continue
            tv = truth.get(flat, math.nan) if truth else math.nan
            cols = [V[ok, j], lo[ok, j], hi[ok, j]] + ([np.full(ok.sum(), tv)]
                                                       if math.isfinite(tv) else [])
            path = param_path(self.name, flat)
            _send_scalars(rec, path, t[ok], seg[ok], np.column_stack(cols))
            sink.style(path, *styles[len(cols)])
            if not math.isfinite(tv):
                continue
            epath = error_path(self.name, flat)
            _send_scalars(rec, epath, t[ok], seg[ok], np.column_stack(cols[:3]) - tv)
            sink.style(epath, *err_style)
            good = ok & (S[:, j] > 0)
            if good.any():
                zpath = zscore_path(self.name, flat)
                _send_scalars(rec, zpath, t[good], seg[good], (V[good, j] - tv) / S[good, j])
                sink.style(zpath, rr.SeriesLines(colors=[self.colour], widths=[1.5],
                                                 names=[f"{self.name} {flat}"]),
                           rr.SeriesPoints(colors=[self.colour], marker_sizes=[2.5],
                                           names=[f"{self.name} {flat}"]))

def diagnostic_records(diag: dict[str, Any]) -> list[dict[str, Any]]:
    """The per-segment rejections an estimator reports, its typed ``calibration.Rejection``
    records under ``diagnostics["rejections"]``, as ``{"segment", "sensor", "status",
    "quantity", "value", "gate", "weight"}``."""
    keys = ("segment", "sensor", "status", "quantity", "value", "gate", "weight")
    rows = diag.get("rejections", []) if isinstance(diag, dict) else []
    return [{k: getattr(r, k) for k in keys} for r in rows]


def _warnings(diag: dict[str, Any]) -> list[tuple[str, str]]:
    """(where, warning) of the failed noise-model tests: the typed ``calibration.FitCheck``
    records under ``diagnostics["accel_fit"]``, ``["gyro_fit"]``, ``["fit"]`` (a joint fit) and
    ``["unification"]["fit"]``."""
    checks = {key: diag.get(key) for key in (*FIT_CHECK_KEYS, JOINT_FIT_KEY)}
    unification = diag.get("unification")
    if isinstance(unification, dict):
        checks["unification.fit"] = unification.get("fit")
    return [(key, c.warning) for key, c in checks.items() if isinstance(c, FitCheck) and c.warning]




def viewer_problem(url: str, wait_s: float) -> str | None:
    """Why nothing answers at the rerun gRPC ``url`` (``rerun+http://HOST:PORT/proxy``) within
    ``wait_s`` seconds, or None when something listens there. rerun's own connection would
    retry in the background and its flush wait for it without end."""
    import socket
    from urllib.parse import urlsplit

    try:
        parts = urlsplit(url)
        host, port = parts.hostname or "127.0.0.1", parts.port or SPAWN_PORT
    except ValueError as exc:
        return f"not a viewer URL: {exc}"
    try:
        socket.create_connection((host, port), timeout=wait_s).close()
    except OSError as exc:
        return exc.strerror or str(exc) or type(exc).__name__
    return None


def _spawn_viewer(rec: rr.RecordingStream, warnings: list[str]) -> str | None:
    """Start a rerun viewer (or find one on ``SPAWN_PORT``) and return its URL; None, with a
    warning, where there is no display or it does not come up within ``SPAWN_WAIT_S``."""
    import sys
    import time

    url = f"rerun+http://127.0.0.1:{SPAWN_PORT}/proxy"
    if viewer_problem(url, 0.2) is None:
        return url  # one is running already: rerun's spawn would use it too
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                 or os.environ.get("WAYLAND_DISPLAY")):
        warnings.append("cannot start a rerun viewer: no display (DISPLAY and WAYLAND_DISPLAY "
                        "are not set): the run goes on without the live view")
        return None
    try:
        rec.spawn(port=SPAWN_PORT, connect=False)
    except (OSError, RuntimeError) as exc:
        warnings.append(f"cannot start a rerun viewer ({exc}): the run goes on without the "
                        "live view")
        return None
    deadline = time.monotonic() + SPAWN_WAIT_S
    while (problem := viewer_problem(url, 0.5)) is not None:
        if time.monotonic() > deadline:
            warnings.append(f"the rerun viewer did not come up on port {SPAWN_PORT} within "
                            f"{SPAWN_WAIT_S:g} s ({problem}): the run goes on without the live "
                            "view")
            return None
        time.sleep(0.2)
    return url


def _flush(rec: rr.RecordingStream, timeout_s: float) -> bool:
    """Flush ``rec`` within ``timeout_s``, waited in short slices (a KeyboardInterrupt gets
    through between them); False if it did not finish in time."""
    import time

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            rec.flush(timeout_sec=_FLUSH_SLICE_S)
            return True
        except RuntimeError:  # rerun's timeout, or a connection that failed
            if time.monotonic() > deadline:
                return False


def _write_rrd(path: Path, app_id: str, name: str, blueprint: rrb.Blueprint,
               send: Callable[[rr.RecordingStream], None]) -> None:
    """A recording made by ``send(rec)``, with its default blueprint, written atomically."""
    rec = rr.RecordingStream(app_id)
    stream = rr.binary_stream(rec)  # the method is this function (typed without self)
    try:
        rec.send_recording_name(name)
        rec.send_blueprint(blueprint, make_active=True, make_default=True)
        send(rec)
        rec.flush()
    finally:
        rec.disconnect()
    data = stream.read(flush=False) or b""
    with atomic_open(path, "wb") as f:
        f.write(data)


def _cell(x: float, fmt: str) -> str:
    return format(x, fmt) if math.isfinite(x) else "–"


def summary_markdown(finals: dict[str, Calibration], truth: Calibration | None,
                     parameters: Sequence[str] = PARAMETER_NAMES) -> str:
    """The ``parameters`` (rows; default every one) of every estimator (columns) as markdown
    tables: with a truth, error / sigma marked within (✓) or outside (✗) +-3 sigma; then the
    final value ± sigma."""
    names = list(finals)
    vals = {n: c.values() for n, c in finals.items()}
    sig = {n: c.sigmas() for n, c in finals.items()}
    tv = truth.values() if truth is not None else None
    out = []
    head = "| parameter | unit |" + ("" if tv is None else " truth |")
    rule = "|:--|:--|" + ("" if tv is None else "--:|")
    if tv is not None:
        out += ["### error / σ of the final estimates (✓ within ±3σ, ✗ outside)", "",
                head + "".join(f" {n} |" for n in names), rule + "--:|" * len(names)]
        for p in parameters:
            cells = []
            for n in names:
                z = (vals[n][p] - tv[p]) / sig[n][p] if sig[n][p] > 0 else math.nan
                cells.append("–" if not math.isfinite(z) else
                             f"{z:+.2f} {'✓' if abs(z) <= SIGMA_BAND else '✗'}")
            out.append(f"| {p} | {UNITS[p]} | {_cell(tv[p], '.6g')} |"
                       + "".join(f" {c} |" for c in cells))
        out.append("")
    out += ["### final value ± σ", "", "| parameter | unit |" + "".join(f" {n} |" for n in names),
            "|:--|:--|" + "--:|" * len(names)]
    for p in parameters:
        out.append(f"| {p} | {UNITS[p]} |" + "".join(
            f" {_cell(vals[n][p], '.6g')} ± {_cell(sig[n][p], '.2g')} |" for n in names))
    return "\n".join(out) + "\n"


class RunLogger:
    """One rerun recording of a calibration run: estimators side by side, the rig, the plan.

    path: the ``.rrd`` to write at ``close()`` (None: none); meta: the session's sidecar;
    truth: the true calibration when known (simulations); plan: the session's plan (default:
    ``meta.plan`` when it holds a plan table); spacing: relative spacing of the intermediate
    estimates (0.05: every segment up to 20 segments, then every 5% of the segments seen; 0:
    every segment). connect: a viewer's gRPC URL (``rerun+http://127.0.0.1:9876/proxy``) to
    stream to while the data flow; spawn: start a viewer and stream to it.
    """

    def __init__(self, path: str | os.PathLike[str] | None, meta: SessionMeta,
                 truth: Calibration | None = None, app_id: str = "sysid",
                 plan: Plan | None = None, spacing: float = 0.05, connect: str | None = None,
                 spawn: bool = False) -> None:
        if not 0.0 <= spacing < 1.0:
            raise ValueError(f"spacing must be in [0, 1), got {spacing}")
        self.path = Path(path) if path is not None else None
        self.meta, self.truth, self.app_id = meta, truth, app_id
        self.spacing = spacing
        if plan is None and isinstance(meta.plan, dict) and meta.plan.get("steps"):
            plan = Plan.from_dict(meta.plan, "<session sidecar>")
        self.plan = plan
        self.rig = _RigTrack(RIG_RATE_HZ)
        self.observers: dict[str, Observer] = {}
        self._closed = False
        self._live: _Sink | None = None
        #: what went wrong with the live view (one line each; the run goes on without it)
        self.warnings: list[str] = []
        self._live_url = ""
        if connect is not None or spawn:
            rec = rr.RecordingStream(app_id)
            url = connect if connect is not None else _spawn_viewer(rec, self.warnings)
            if url is not None and connect is not None:
                problem = viewer_problem(url, VIEWER_WAIT_S)
                if problem:
                    self.warnings.append(f"no rerun viewer at {url} ({problem}): the run goes "
                                         "on without the live view")
                    url = None
            if url is not None:
                rec.connect_grpc(url)
                rec.send_recording_name(self._name())
                self._live = _Sink(rec)
                self._live_url = url
                self._send_static(self._live)

    def _name(self) -> str:
        return self.meta.description or (self.path.stem if self.path else "live session")

    def observer(self, name: str) -> Observer:
        """A new observer for the estimator ``name`` (unique; it names entity paths)."""
        if not name or "/" in name or name != name.strip():
            raise ValueError(f"observer name must be non-empty, without '/' or surrounding "
                             f"blanks, got {name!r}")
        if name in self.observers:
            raise ValueError(f"observer {name!r} already exists")
        colour = _BASELINE_COLOUR if name == BASELINE else \
            _PALETTE[sum(n != BASELINE for n in self.observers) % len(_PALETTE)]
        obs = Observer(self, name, colour)
        self.observers[name] = obs
        if self._live is not None:
            self._live.rec.send_blueprint(self.blueprint(), make_active=True, make_default=True)
        return obs

    def segment_done(self) -> None:
        """An observer recorded a segment: a live logger sends the rows new since the last one
        (one batch per entity)."""
        if self._live is not None:
            self._send_new(self._live, final=False)

    def close(self) -> None:
        """Send the rest live, then write the buffered rows and the default blueprint to the
        ``.rrd`` atomically (the file appears complete, or not at all). A second call does
        nothing."""
        if self._closed:
            return
        if self._live is not None:
            live, self._live = self._live, None
            try:
                self._send_new(live, final=True)
                self._send_finals(live)
                live.rec.send_blueprint(self.blueprint(), make_active=True, make_default=True)
                if not _flush(live.rec, FLUSH_TIMEOUT_S):
                    self.warnings.append(f"the rerun viewer at {self._live_url} did not take "
                                         f"the rest of the live view within {FLUSH_TIMEOUT_S:g} "
                                         "s: it may be incomplete (the .rrd is whole)")
            finally:
                live.rec.disconnect()
        if self.path is not None:
            _write_rrd(self.path, self.app_id, self._name(), self.blueprint(), self._send)
        self._closed = True

    def blueprint(self) -> rrb.Blueprint:
        """The default layout (``viz.blueprint``) for the observers so far, scaled to their
        final estimates once they have them."""
        finals = {n: o.final for n, o in self.observers.items() if o.final is not None}
        obs = self.observers.values()
        done = [o for o in obs if o.final is not None]
        return default_blueprint(
            list(self.observers), self.truth.values() if self.truth is not None else None, finals,
            stated={n: o.stated for n, o in self.observers.items() if o.stated is not None},
            residuals=None if len(done) < len(obs) else
            sorted({sensor for o in done for sensor in o.residual_sensors}),
            fits=[n for n, o in self.observers.items() if any(np.isfinite(o.fit_track))],
            sequence=any(o.needs_samples for o in obs),
            logged={n: o.logged_names for n, o in self.observers.items()
                    if o.final is not None or o.logged_names})

    def _send(self, rec: rr.RecordingStream) -> None:
        sink = _Sink(rec)
        self._send_static(sink)
        self._send_new(sink, final=True)
        self._send_finals(sink)

    def _send_new(self, sink: _Sink, final: bool) -> None:
        self._send_stream(sink)
        self._send_rig(sink, final)
        self._send_sequence(sink, final)
        truth = self.truth.values() if self.truth is not None else None
        for obs in self.observers.values():
            obs.send_track(sink, truth)

    def _send_finals(self, sink: _Sink) -> None:
        for obs in self.observers.values():
            obs.send_final(sink)
        finals = {n: o.final for n, o in self.observers.items() if o.final is not None}
        if finals:
            stated = {p for o in self.observers.values() for p in (o.stated or PARAMETER_NAMES)}
            names = [p for p in PARAMETER_NAMES if p in stated]
            sink.rec.log(SUMMARY_PATH, rr.TextDocument(summary_markdown(finals, self.truth, names),
                                                       media_type=rr.MediaType.MARKDOWN),
                         static=True)

    # -- shared entities -------------------------------------------------------------------
    def _segments(self) -> list[SegmentStats]:
        owner = self.rig.owner
        if owner is not None and owner.segments:
            return owner.segments
        return next((o.segments for o in self.observers.values() if o.segments), [])

    def _send_stream(self, sink: _Sink) -> None:
        all_segs = self._segments()
        segs = all_segs[sink.new("segments", len(all_segs))]
        if not segs:
            return
        rec = sink.rec
        t = np.array([s.t_end_s for s in segs])
        ids = np.array([s.segment for s in segs], np.int64)
        text = [f"segment {s.segment}: {MODE_NAMES[s.mode]}, outer {wrap_deg(s.outer_deg):.4g}, "
                f"middle {wrap_deg(s.middle_deg):.4g}, inner {wrap_deg(s.inner_deg):.4g} deg"
                + (f", {s.rate_dps:.4g} deg/s" if s.mode == RATE else "")
                + f", {s.n} samples in {s.duration_s:.4g} s"
                + (f", {s.rejected_samples} rejected" if s.rejected_samples else "")
                for s in segs]
        rec.send_columns("/stream/segments", indexes=_time_indexes(t, ids),
                         columns=rr.TextLog.columns(text=text, level=["INFO"] * len(text)))
        _send_scalars(rec, "/stream/rejected_samples", t, ids,
                      np.array([s.rejected_samples for s in segs], float))
        _send_scalars(rec, GUIDES_PATH, t, ids, np.tile([-SIGMA_BAND, SIGMA_BAND], (len(t), 1)))
        _send_scalars(rec, ZERO_PATH, t, ids, np.zeros(len(t)))

    def _send_sequence(self, sink: _Sink, final: bool) -> None:
        """The rests and motions (a systematic run's log): one text row at the start of each,
        the open one at the end only; a motion's turns (wrapped to +-180 deg) are from the rest
        before it to the rest after it."""
        if not any(o.needs_samples for o in self.observers.values()):
            return
        ph = self.rig.phases
        new = sink.new("sequence", len(ph) if final else max(len(ph) - 1, 0))
        if new.start >= new.stop:
            return
        text, t = [], []
        for i in range(new.start, new.stop):
            at_rest, t0, t1, a0, a1 = ph[i]
            n = 1 + sum(1 for p in ph[:i] if p[0] == at_rest)
            dur = (ph[i + 1][1] if i + 1 < len(ph) else t1 + 1.0 / self.meta.sample_rate_hz) - t0
            if at_rest:
                text.append(f"rest {n}: {dur:.4g} s at outer {wrap_deg(a0[0]):.4g}, "
                            f"middle {wrap_deg(a0[1]):.4g}, inner {wrap_deg(a0[2]):.4g} deg")
            else:
                d = wrap_deg((ph[i + 1][3] if i + 1 < len(ph) else a1) -
                             (ph[i - 1][4] if i else a0))
                text.append(f"motion {n}: {dur:.4g} s, outer {d[0]:+.4g}, middle "
                            f"{d[1]:+.4g}, inner {d[2]:+.4g} deg")
            t.append(t0)
        sink.rec.send_columns(SEQUENCE_PATH, indexes=_time_indexes(np.array(t)),
                              columns=rr.TextLog.columns(text=text, level=["INFO"] * len(text)))

    def _send_static(self, sink: _Sink) -> None:
        """Styles, the rig's geometry and the sphere of directions (static entities)."""
        rec = sink.rec
        sink.style(GUIDES_PATH, rr.SeriesLines(colors=[_GUIDE_COLOUR] * 2, names=["-3", "+3"],
                                               widths=[1.5, 1.5]))
        sink.style(ZERO_PATH, rr.SeriesLines(colors=[_TRUTH_COLOUR], names=["truth (0)"],
                                             widths=[1.5]))
        sink.style(ANGLES_PATH, rr.SeriesLines(names=["outer gamma", "middle alpha",
                                                      "inner beta"], widths=[1.5] * 3))
        self._send_rig_geometry(rec)
        self._send_sphere(rec)

    def _send_rig_geometry(self, rec: rr.RecordingStream) -> None:
        """Gimbals as nested transforms (docs/method.md chain, ideal turntable): /rig/outer turns
        by Rz(gamma), /rig/outer/middle by Rx(alpha), /rig/outer/middle/inner by Ry(beta);
        the inner frame is k. Rings and axes are labelled."""
        rec.log("/rig/n", rr.Arrows3D(vectors=np.eye(3) * 1.3, colors=[(200, 80, 80),
                (80, 200, 80), (80, 80, 200)], labels=["E (n)", "N (n)", "U (n)"],
                show_labels=True), static=True)
        for path, axis, radius, colour, label in (
                ("/rig/outer", 2, 1.0, (90, 140, 220), "outer ring, gamma about z"),
                ("/rig/outer/middle", 0, 0.85, (220, 170, 60), "middle ring, alpha about x"),
                ("/rig/outer/middle/inner", 1, 0.7, (90, 200, 120), "inner ring, beta about y")):
            ring = _circle(axis, radius)
            rec.log(f"{path}/ring", rr.LineStrips3D([ring], colors=[colour], radii=0.01),
                    static=True)
            # the label on the ring itself (a strip's label sits at its centre, where the
            # three rings' labels would overlap)
            rec.log(f"{path}/label", rr.Points3D(ring[[9 + 9 * axis]], colors=[colour],
                                                 radii=0.03, labels=[label], show_labels=True),
                    static=True)
        k = "/rig/outer/middle/inner"
        rec.log(f"{k}/imu", rr.Boxes3D(half_sizes=[0.25, 0.2, 0.15], colors=[(180, 180, 180)],
                                       labels=["IMU"], show_labels=True), static=True)
        rec.log(f"{k}/axes", rr.Arrows3D(vectors=np.eye(3) * 0.5, labels=["x_k", "y_k", "z_k"],
                colors=[(255, 90, 90), (90, 255, 90), (90, 90, 255)], show_labels=True),
                static=True)

    def _send_rig(self, sink: _Sink, final: bool) -> None:
        all_rows = self.rig.array(tail=final)
        rows = all_rows[sink.new("rig", len(all_rows))]
        if not len(rows):
            return
        t, ang = rows[:, 0], np.deg2rad(rows[:, 1:])
        for path, axis, col in (("/rig/outer", 2, 0), ("/rig/outer/middle", 0, 1),
                                ("/rig/outer/middle/inner", 1, 2)):
            sink.rec.send_columns(path, indexes=_time_indexes(t), columns=rr.Transform3D.columns(
                quaternion=_quaternions(axis, ang[:, col])))
        _send_scalars(sink.rec, ANGLES_PATH, t, None, wrap_deg(rows[:, 1:]))

    def _send_sphere(self, rec: rr.RecordingStream) -> None:
        """The unit sphere of directions: three great circles, the Table 1 icosahedron
        vertices and the plan's commanded up and outer-axis directions (ideal, in k)."""
        rec.log("/sphere/grid", rr.LineStrips3D([_circle(a, 1.0) for a in range(3)],
                                                colors=[(90, 90, 90)], radii=0.003), static=True)
        rec.log("/sphere/axes", rr.Arrows3D(vectors=np.eye(3) * 1.15, labels=["x_b", "y_b", "z_b"],
                colors=[(255, 90, 90), (90, 255, 90), (90, 90, 255)], show_labels=True),
                static=True)
        rec.log("/sphere/icosahedron", rr.Points3D(icosahedron_vertices(), radii=0.035,
                                                   colors=[(240, 240, 240)]), static=True)
        if self.plan is None:
            return
        st, rt = self.plan.static_steps, self.plan.rate_steps
        if st:
            up = ideal_up_k(*np.deg2rad([[s.alpha_deg for s in st], [s.beta_deg for s in st],
                                         [s.gamma_deg for s in st]]))
            rec.log("/sphere/plan/up", rr.Points3D(up, radii=0.05, colors=[(255, 255, 255, 60)],
                                                   labels=[f"up {i}" for i in range(len(up))]),
                    static=True)
        if rt:
            ax = ideal_outer_axis_k(*np.deg2rad([[s.alpha_deg for s in rt],
                                                 [s.beta_deg for s in rt]]))
            ax = ax * np.sign([s.rate_dps for s in rt])[:, None]
            rec.log("/sphere/plan/axis", rr.Points3D(ax, radii=0.05,
                                                     colors=[(255, 200, 120, 60)],
                                                     labels=[f"axis {i}" for i in range(len(ax))]),
                    static=True)


def log_static_intervals(path: str | os.PathLike[str], t_s: Array, flags: np.ndarray,
                         intervals: list[tuple[float, float]], app_id: str = "sysid") -> None:
    """A rerun log of the static-interval detection on an unlabelled IMU log (``sysid
    calibrate-log --rrd``): ``/log/static``, the per-sample flag (1 static, 0 moving) against
    ``t`` as a step function (its transitions only, so the log stays small whatever the
    length), and ``/log/intervals``, one event per interval with its start, end and length.

    t_s: sample times, s, shape (n,); flags: (n,) bool; intervals: (t_start_s, t_end_s)."""
    t = np.asarray(t_s, float)
    f = np.asarray(flags, bool).astype(float)
    if t.shape != f.shape or not len(t):
        raise ValueError(f"t_s and flags must be non-empty and of one length, got shapes "
                         f"{t.shape} and {f.shape}")
    change = np.flatnonzero(np.diff(f)) + 1
    keep = np.unique(np.concatenate([[0], change - 1, change, [len(t) - 1]]))

    def send(rec: rr.RecordingStream) -> None:
        _send_scalars(rec, "/log/static", t[keep], None, f[keep])
        rec.log("/log/static", rr.SeriesLines(names=["static"], colors=[(44, 160, 44)]),
                static=True)
        if intervals:
            start = np.array([a for a, _ in intervals], float)
            text = [f"static interval {k}: {a:.6g} .. {b:.6g} s ({b - a:.4g} s)"
                    for k, (a, b) in enumerate(intervals)]
            rec.send_columns("/log/intervals", indexes=_time_indexes(start),
                             columns=rr.TextLog.columns(text=text, level=["INFO"] * len(text)))

    bp = rrb.Blueprint(rrb.Vertical(rrb.TimeSeriesView(name="static flag", origin="/log/static"),
                                    rrb.TextLogView(name="static intervals",
                                                    origin="/log/intervals"),
                                    row_shares=[3, 1]),
                       rrb.TimePanel(timeline="t"))
    _write_rrd(Path(path), app_id, f"static intervals of {Path(path).stem}", bp, send)
