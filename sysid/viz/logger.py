"""Rerun logs of a calibration run, and ``sysid review``. The one module that imports rerun
(rerun-sdk 0.41; the API changes between versions, so every call lives here).

A ``RunLogger`` holds one recording; each estimator gets an ``Observer`` fed by the
``pipeline.run_estimator`` callbacks. Observers only buffer numpy rows while the stream runs;
``RunLogger.close()`` sends everything column-wise (``send_columns``), adds the default
blueprint and writes the ``.rrd`` atomically, so logging costs little next to estimating.

Entity tree (``{name}`` is the observer's name, ``{group}/{param}`` a flat calibration name
such as ``accel/dKx``, ``gyro/bz``, ``body/theta4_x``; values in document units)::

    /estimators/{name}/{group}/{param}              [estimate, -3 sigma, +3 sigma(, truth)]
    /estimators/{name}/error_sigma/{group}/{param}  (estimate - truth) / sigma (with a truth)
    /estimators/{name}/residuals/{accel,gyro}       segment norm residual / its sigma under
                                                    the final calibration (eqs 3, 4)
    /estimators/{name}/innovations/{accel,gyro}     [value(, gate)] as the estimator reports
    /estimators/{name}/events                       gated / down-weighted segments, warnings
    /estimators/{name}/final, .../diagnostics       final table and diagnostics (text, static)
    /stream/angles_deg                              commanded [outer, middle, inner] angles
    /stream/segments, /stream/rejected_samples      one row per completed segment
    /stream/three_sigma                             the +-3 reference of the residual plots
    /rig/outer/middle/inner                         gimbals: Rz(gamma), Rx(alpha), Ry(beta)
    /sphere/icosahedron, /sphere/plan/{up,axis}     Table 1 vertices, the plan's directions (k)
    /sphere/{name}/{specific_force,rate}            measured directions in b, by segment

Timelines: ``t`` (duration, the stream time in s; for estimates the segment end time) and
``segment`` (the plan-step id). An estimate is logged at each segment end from
``est.estimate(body=False)`` (on long streams at every 5% of the segments seen: see
``RunLogger``'s ``spacing``); the final row is the ``Calibration`` passed to ``finish``.
NaN values (not observable yet) are not logged.

Estimator diagnostics the logger reads (all optional; what is absent is not logged): the typed
``calibration.Rejection`` records under ``diagnostics["rejections"]`` (the EKF's gated segments,
the robust graph's down-weighted ones) become innovation series and events. Any string under
``warning`` becomes an event too.
"""

from __future__ import annotations

import colorsys
import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from itertools import groupby
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from sysid.estimators.batch import noise_for
from sysid.io.atomic import atomic_open
from sysid.io.calibration import PARAMETER_NAMES, PARAMETERS, Calibration, Rejection, format_table
from sysid.model.chunk import MODE_NAMES, RATE, STATIC, Chunk, SessionMeta
from sysid.model.earth import rate_norm
from sysid.model.errors import CalibrationError, InputError
from sysid.model.frames import Array
from sysid.model.observation import residual, residual_variance
from sysid.model.plans import Plan, icosahedron_vertices
from sysid.model.turntable import ideal_outer_axis_k, ideal_up_k
from sysid.stream.segments import SegmentArrays, SegmentStats

RIG_RATE_HZ = 10.0  # gimbal transforms per second of stream (the viewer interpolates nothing)
SIGMA_BAND = 3.0
GROUPS = ("accel", "gyro", "body")
_UNITS = dict(PARAMETERS)
_PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
            (140, 86, 75), (227, 119, 194), (127, 127, 127))
_TRUTH_COLOUR = (230, 230, 230)


def param_path(name: str, flat: str) -> str:
    """Entity of an estimator's parameter series, e.g. ``/estimators/ekf/accel/dKx``."""
    group, param = flat.split(".", 1)
    return f"/estimators/{name}/{group}/{param}"


def _error_path(name: str, flat: str) -> str:
    group, param = flat.split(".", 1)
    return f"/estimators/{name}/error_sigma/{group}/{param}"


def _kind(flat: str) -> str:
    """Parameter kind for grouping views: scale factor, misalignment, bias, or a body part."""
    group, p = flat.split(".", 1)
    if group == "body":
        return "gyro matrix M_g" if p.startswith("m") else p.split("_")[0]
    return "scale factor" if p.startswith("dK") else "bias" if p.startswith("b") else \
        "misalignment"


def _kind_rows(group: str) -> list[tuple[str, list[str]]]:
    """(kind, names) rows of a group in display order, at most three names a row."""
    names = [n for n in PARAMETER_NAMES if n.startswith(group + ".")]
    rows = []
    for kind, it in groupby(names, _kind):
        members = list(it)
        rows += [(kind, members[i:i + 3]) for i in range(0, len(members), 3)]
    return rows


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


def _unit(v: Array) -> Array:
    v = np.atleast_2d(np.asarray(v, float))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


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


class _RigTrack:
    """The commanded gimbal angles, sampled at ``rate_hz`` from the chunks, plus the last
    sample of the stream so the track ends where the stream ends."""

    def __init__(self, rate_hz: float) -> None:
        self.rate_hz = rate_hz
        self.owner: Observer | None = None  # the first observer to see a chunk feeds the rig
        self._parts: list[Array] = []
        self._last_bin: int | None = None
        self._tail: Array | None = None

    def add(self, chunk: Chunk) -> None:
        if not len(chunk):
            return
        rows = np.column_stack([chunk.t_s, chunk.outer_deg, chunk.middle_deg, chunk.inner_deg])
        # the offset keeps times such as 1.3 s (1.2999... in binary) in their own bin
        bins = np.floor(chunk.t_s * self.rate_hz + 1e-6).astype(np.int64)
        prev = bins[0] - 1 if self._last_bin is None else self._last_bin
        self._parts.append(rows[np.diff(bins, prepend=prev) != 0])
        self._last_bin, self._tail = int(bins[-1]), rows[-1]

    def array(self) -> Array:
        """Rows [t_s, outer_deg, middle_deg, inner_deg], shape (n, 4)."""
        if self._tail is None:
            return np.zeros((0, 4))
        rows = np.vstack(self._parts)
        return rows if rows[-1, 0] == self._tail[0] else np.vstack([rows, self._tail])


@dataclass
class _Track:
    """An estimator's buffered estimates: one row per segment end (document units)."""

    t_s: list[float]
    segment: list[int]
    values: list[Array]
    sigmas: list[Array]

    def put(self, t_s: float, segment: int, cal: Calibration, replace: bool) -> None:
        v, s = cal.values(), cal.sigmas()
        row = (np.array([v[n] for n in PARAMETER_NAMES]), np.array([s[n] for n in PARAMETER_NAMES]))
        if replace and self.segment and self.segment[-1] == segment:
            self.values[-1], self.sigmas[-1] = row
            return
        self.t_s.append(t_s)
        self.segment.append(segment)
        self.values.append(row[0])
        self.sigmas.append(row[1])


class Observer:
    """Watches one estimator through the ``run_estimator`` callbacks. It only buffers rows;
    the owning ``RunLogger`` sends them at ``close()``."""

    def __init__(self, logger: RunLogger, name: str, colour: tuple[int, int, int]) -> None:
        self.name, self.colour, self._logger = name, colour, logger
        self._track = _Track([], [], [], [])
        self.segments: list[SegmentStats] = []
        self.final: Calibration | None = None
        self._residuals: dict[str, tuple[Array, Array, Array]] = {}
        self._directions: dict[str, tuple[Array, Array]] = {}
        self._innovations: dict[str, list[dict[str, float]]] = {}
        self._events: list[tuple[float, int, str, str]] = []
        self._estimated_at = 0  # segments seen at the last intermediate estimate

    def on_chunk(self, est: Any, chunk: Chunk) -> None:
        """Called after ``est.update(chunk)``: samples the gimbal angles for the rig view."""
        rig = self._logger.rig
        if rig.owner is None:
            rig.owner = self
        if rig.owner is self:
            rig.add(chunk)

    def on_segment(self, est: Any, seg: SegmentStats) -> None:
        """Called for each completed segment: records the estimate so far (without the
        body-frame unification, which is done once at the end). Past ``1 / spacing`` segments
        only every ``spacing * n``-th segment is estimated, so that re-solving estimators
        (batch) cost O(n) rather than O(n^2) over a long stream."""
        self.segments.append(seg)
        n = len(self.segments)
        if n - self._estimated_at < max(1, int(n * self._logger.spacing)):
            return
        self._estimated_at = n
        try:
            cal = est.estimate(body=False)
        except CalibrationError:  # an estimator refusing to answer yet: nothing to plot
            return
        self._track.put(seg.t_end_s, seg.segment, cal, replace=False)

    def finish(self, est: Any, cal: Calibration) -> None:
        """The final estimate: replaces the last segment's row (same time), and gives the
        residuals, the measured directions and the reported rejections."""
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
            w = (np.linalg.solve(M, (N - cal.gyro.bias).T).T if np.all(np.isfinite(M))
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
    def send(self, rec: rr.RecordingStream, truth: dict[str, float] | None) -> None:
        tr = self._track
        if tr.t_s:
            self._send_track(rec, np.array(tr.t_s), np.array(tr.segment, np.int64),
                             np.array(tr.values), np.array(tr.sigmas), truth)
        base = f"/estimators/{self.name}"
        for sensor, (t, seg, r) in self._residuals.items():
            path = f"{base}/residuals/{sensor}"
            _send_scalars(rec, path, t, seg, r)
            rec.log(path, rr.SeriesPoints(colors=[self.colour], names=[self.name],
                                          marker_sizes=[3.0]), static=True)
        for sensor, rows in self._innovations.items():
            rows = sorted(rows, key=lambda r: r["t"])
            path = f"{base}/innovations/{sensor}"
            gate = np.array([math.nan if r["gate"] is None else r["gate"] for r in rows])
            cols = [np.array([r["value"] for r in rows])] + ([gate] if np.isfinite(gate).any()
                                                             else [])
            _send_scalars(rec, path, np.array([r["t"] for r in rows]),
                          np.array([r["segment"] for r in rows], np.int64), np.column_stack(cols))
            names = [f"{self.name} {rows[0]['quantity']}", f"{self.name} gate"][:len(cols)]
            rec.log(path, rr.SeriesPoints(colors=[self.colour, (200, 60, 60)][:len(cols)],
                                          names=names, marker_sizes=[3.0] * len(cols)),
                    static=True)
        if self._events:
            ev = sorted(self._events)
            rec.send_columns(f"{base}/events", indexes=_time_indexes(
                np.array([e[0] for e in ev]), np.array([e[1] for e in ev], np.int64)),
                columns=rr.TextLog.columns(text=[e[3] for e in ev], level=[e[2] for e in ev]))
        n_seg = max((s.segment for s in self.segments), default=0) + 1
        for what, (ids, d) in self._directions.items():
            rec.log(f"/sphere/{self.name}/{what}",
                    rr.Points3D(d, colors=_segment_colours(ids, n_seg), radii=0.02,
                                labels=[str(i) for i in ids], show_labels=False), static=True)
        if self.final is not None:
            rec.log(f"{base}/final",
                    rr.TextDocument(format_table(self.final, self._logger.truth)), static=True)
            diag = self.final.to_document().get("diagnostics", {})
            rec.log(f"{base}/diagnostics", rr.TextDocument(
                "```json\n" + json.dumps(diag, indent=2) + "\n```",
                media_type=rr.MediaType.MARKDOWN), static=True)

    def _send_track(self, rec: rr.RecordingStream, t: Array, seg: np.ndarray, V: Array,
                    S: Array, truth: dict[str, float] | None) -> None:
        lo, hi = V - SIGMA_BAND * S, V + SIGMA_BAND * S
        band = (*self.colour, 110)
        names = [self.name, f"{self.name} -3 sigma", f"{self.name} +3 sigma", "truth"]
        colours = [self.colour, band, band, _TRUTH_COLOUR]
        # one style per series count, built once: converting styles costs more than the data
        styles = {k: (rr.SeriesLines(colors=colours[:k], names=names[:k],
                                     widths=[2.0, 1.0, 1.0, 1.0][:k]),
                      rr.SeriesPoints(colors=colours[:k], names=names[:k],
                                      marker_sizes=[2.5, 1.0, 1.0, 1.0][:k])) for k in (3, 4)}
        for j, flat in enumerate(PARAMETER_NAMES):
            ok = np.isfinite(V[:, j])
            if not ok.any():
                continue
            tv = truth.get(flat, math.nan) if truth else math.nan
            cols = [V[ok, j], lo[ok, j], hi[ok, j]] + ([np.full(ok.sum(), tv)]
                                                       if math.isfinite(tv) else [])
            path = param_path(self.name, flat)
            _send_scalars(rec, path, t[ok], seg[ok], np.column_stack(cols))
            for style in styles[len(cols)]:
                rec.log(path, style, static=True)
            if math.isfinite(tv):
                good = ok & (S[:, j] > 0)
                if good.any():
                    epath = _error_path(self.name, flat)
                    _send_scalars(rec, epath, t[good], seg[good], (V[good, j] - tv) / S[good, j])
                    rec.log(epath, rr.SeriesLines(colors=[self.colour], names=[
                        f"{self.name} {flat}"]), static=True)


def diagnostic_records(diag: dict[str, Any]) -> list[dict[str, Any]]:
    """The per-segment rejections an estimator reports, its typed ``calibration.Rejection``
    records under ``diagnostics["rejections"]``, as ``{"segment", "sensor", "status",
    "quantity", "value", "gate", "weight"}``."""
    keys = ("segment", "sensor", "status", "quantity", "value", "gate", "weight")
    rows = diag.get("rejections", []) if isinstance(diag, dict) else []
    return [{k: getattr(r, k) for k in keys} for r in (Rejection(**d) for d in rows)]


def _warnings(diag: Any, prefix: str = "", depth: int = 0) -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    if not isinstance(diag, dict) or depth > 2:
        return out
    for key, val in diag.items():
        if key == "warning" and isinstance(val, str):
            out.append((prefix.rstrip(".") or "warning", val))
        elif isinstance(val, dict):
            out += _warnings(val, f"{prefix}{key}.", depth + 1)
    return out


def _write_rrd(path: Path, app_id: str, name: str, blueprint: rrb.Blueprint,
               send: Callable[[rr.RecordingStream], None]) -> None:
    """A recording made by ``send(rec)``, with its default blueprint, written atomically."""
    rec = rr.RecordingStream(app_id)
    stream = rec.binary_stream()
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


class RunLogger:
    """One rerun recording of a calibration run: estimators side by side, the rig, the plan.

    path: the ``.rrd`` to write at ``close()``; meta: the session's sidecar; truth: the true
    calibration when known (simulations); plan: the session's plan (default: ``meta.plan``
    when it holds a plan table); spacing: relative spacing of the intermediate estimates
    (0.05: every segment up to 20 segments, then every 5% of the segments seen; 0: every
    segment).
    """

    def __init__(self, path: str | os.PathLike[str], meta: SessionMeta,
                 truth: Calibration | None = None, app_id: str = "sysid",
                 plan: Plan | None = None, spacing: float = 0.05) -> None:
        if not 0.0 <= spacing < 1.0:
            raise ValueError(f"spacing must be in [0, 1), got {spacing}")
        self.path, self.meta, self.truth, self.app_id = Path(path), meta, truth, app_id
        self.spacing = spacing
        if plan is None and isinstance(meta.plan, dict) and meta.plan.get("steps"):
            plan = Plan.from_dict(meta.plan, "<session sidecar>")
        self.plan = plan
        self.rig = _RigTrack(RIG_RATE_HZ)
        self.observers: dict[str, Observer] = {}
        self._closed = False

    def observer(self, name: str) -> Observer:
        """A new observer for the estimator ``name`` (unique; it names entity paths)."""
        if not name or "/" in name or name != name.strip():
            raise ValueError(f"observer name must be non-empty, without '/' or surrounding "
                             f"blanks, got {name!r}")
        if name in self.observers:
            raise ValueError(f"observer {name!r} already exists")
        obs = Observer(self, name, _PALETTE[len(self.observers) % len(_PALETTE)])
        self.observers[name] = obs
        return obs

    def close(self) -> None:
        """Send the buffered rows and the default blueprint, then write the ``.rrd``
        atomically (the file appears complete, or not at all). A second call does nothing."""
        if self._closed:
            return
        _write_rrd(self.path, self.app_id, self.meta.description or self.path.stem,
                   self.blueprint(), self._send)
        self._closed = True

    def _send(self, rec: rr.RecordingStream) -> None:
        self._send_stream(rec)
        self._send_rig(rec)
        self._send_sphere(rec)
        truth = self.truth.values() if self.truth is not None else None
        for obs in self.observers.values():
            obs.send(rec, truth)

    # -- shared entities -------------------------------------------------------------------
    def _segments(self) -> list[SegmentStats]:
        owner = self.rig.owner
        if owner is not None and owner.segments:
            return owner.segments
        return next((o.segments for o in self.observers.values() if o.segments), [])

    def _send_stream(self, rec: rr.RecordingStream) -> None:
        segs = self._segments()
        if not segs:
            return
        t = np.array([s.t_end_s for s in segs])
        ids = np.array([s.segment for s in segs], np.int64)
        text = [f"segment {s.segment}: {MODE_NAMES[s.mode]}, outer {s.outer_deg:.4g}, middle "
                f"{s.middle_deg:.4g}, inner {s.inner_deg:.4g} deg"
                + (f", {s.rate_dps:.4g} deg/s" if s.mode == RATE else "")
                + f", {s.n} samples in {s.duration_s:.4g} s"
                + (f", {s.rejected_samples} rejected" if s.rejected_samples else "")
                for s in segs]
        rec.send_columns("/stream/segments", indexes=_time_indexes(t, ids),
                         columns=rr.TextLog.columns(text=text, level=["INFO"] * len(text)))
        _send_scalars(rec, "/stream/rejected_samples", t, ids,
                      np.array([s.rejected_samples for s in segs], float))
        _send_scalars(rec, "/stream/three_sigma", t[[0, -1]], ids[[0, -1]],
                      np.array([[-SIGMA_BAND, SIGMA_BAND]] * 2))
        rec.log("/stream/three_sigma", rr.SeriesLines(colors=[(200, 60, 60)] * 2,
                                                      names=["-3", "+3"], widths=[1.0, 1.0]),
                static=True)

    def _send_rig(self, rec: rr.RecordingStream) -> None:
        """Gimbals as nested transforms (docs/method.md chain, ideal turntable): /rig/outer turns
        by Rz(gamma), /rig/outer/middle by Rx(alpha), /rig/outer/middle/inner by Ry(beta);
        the inner frame is k."""
        rec.log("/rig/n", rr.Arrows3D(vectors=np.eye(3) * 1.3, colors=[(200, 80, 80),
                (80, 200, 80), (80, 80, 200)], labels=["E", "N", "U"]), static=True)
        for path, axis, radius, colour in (("/rig/outer", 2, 1.0, (90, 140, 220)),
                                           ("/rig/outer/middle", 0, 0.85, (220, 170, 60)),
                                           ("/rig/outer/middle/inner", 1, 0.7, (90, 200, 120))):
            rec.log(f"{path}/ring", rr.LineStrips3D([_circle(axis, radius)], colors=[colour],
                                                   radii=0.01), static=True)
        k = "/rig/outer/middle/inner"
        rec.log(f"{k}/imu", rr.Boxes3D(half_sizes=[0.25, 0.2, 0.15], colors=[(180, 180, 180)]),
                static=True)
        rec.log(f"{k}/axes", rr.Arrows3D(vectors=np.eye(3) * 0.5, labels=["x_k", "y_k", "z_k"],
                colors=[(255, 90, 90), (90, 255, 90), (90, 90, 255)]), static=True)
        rows = self.rig.array()
        if not len(rows):
            return
        t, ang = rows[:, 0], np.deg2rad(rows[:, 1:])
        for path, axis, col in (("/rig/outer", 2, 0), ("/rig/outer/middle", 0, 1), (k, 1, 2)):
            rec.send_columns(path, indexes=_time_indexes(t),
                             columns=rr.Transform3D.columns(quaternion=_quaternions(axis,
                                                                                    ang[:, col])))
        _send_scalars(rec, "/stream/angles_deg", t, None, rows[:, 1:])
        rec.log("/stream/angles_deg", rr.SeriesLines(names=["outer gamma", "middle alpha",
                                                            "inner beta"]), static=True)

    def _send_sphere(self, rec: rr.RecordingStream) -> None:
        """The unit sphere of directions: three great circles, the Table 1 icosahedron
        vertices and the plan's commanded up and outer-axis directions (ideal, in k)."""
        rec.log("/sphere/grid", rr.LineStrips3D([_circle(a, 1.0) for a in range(3)],
                                                colors=[(90, 90, 90)], radii=0.003), static=True)
        rec.log("/sphere/icosahedron", rr.Points3D(icosahedron_vertices(), radii=0.035,
                                                   colors=[(240, 240, 240)]), static=True)
        if self.plan is None:
            return
        st, rt = self.plan.static_steps, self.plan.rate_steps
        if st:
            up = ideal_up_k(*np.deg2rad([[s.alpha_deg for s in st], [s.beta_deg for s in st],
                                         [s.gamma_deg for s in st]]))
            rec.log("/sphere/plan/up", rr.Points3D(up, radii=0.05, colors=[(255, 255, 255, 60)]),
                    static=True)
        if rt:
            ax = ideal_outer_axis_k(*np.deg2rad([[s.alpha_deg for s in rt],
                                                 [s.beta_deg for s in rt]]))
            ax = ax * np.sign([s.rate_dps for s in rt])[:, None]
            rec.log("/sphere/plan/axis", rr.Points3D(ax, radii=0.05,
                                                     colors=[(255, 200, 120, 60)]), static=True)

    # -- blueprint ---------------------------------------------------------------------------
    def blueprint(self) -> rrb.Blueprint:
        """Tabs of time series (one view per parameter, rows by kind, one tab per sensor;
        errors over sigma by kind; residuals and events; final tables) beside the rig and the
        sphere of directions."""
        names = list(self.observers)

        def group_tab(group: str) -> rrb.Vertical:
            rows = [rrb.Horizontal(*[rrb.TimeSeriesView(
                name=flat, origin="/", contents=[param_path(n, flat) for n in names])
                for flat in flats], name=kind) for kind, flats in _kind_rows(group)]
            return rrb.Vertical(*rows, name=group)

        tabs: list[Any] = [group_tab(g) for g in GROUPS]
        if self.truth is not None:
            views = []
            for g in GROUPS:
                for kind, flats in groupby((f for _, fl in _kind_rows(g) for f in fl), _kind):
                    views.append(rrb.TimeSeriesView(
                        name=f"{g} {kind}: error / sigma", origin="/",
                        contents=[_error_path(n, f) for f in flats for n in names]))
            tabs.append(rrb.Grid(*views, name="error / sigma", grid_columns=3))
        tabs.append(rrb.Vertical(
            *[rrb.TimeSeriesView(name=f"{s} residual / sigma", origin="/", contents=[
                "/stream/three_sigma", *[f"/estimators/{n}/residuals/{s}" for n in names],
                *[f"/estimators/{n}/innovations/{s}" for n in names]]) for s in ("accel", "gyro")],
            rrb.TextLogView(name="events", origin="/", contents=[
                "/stream/segments", *[f"/estimators/{n}/events" for n in names]]),
            name="residuals"))
        tabs.append(rrb.Horizontal(*[rrb.TextDocumentView(name=n, origin=f"/estimators/{n}/final")
                                     for n in names] or [rrb.TextDocumentView(name="final")],
                                   name="final"))
        side = rrb.Vertical(
            rrb.Spatial3DView(name="turntable", origin="/rig"),
            rrb.Spatial3DView(name="directions (b)", origin="/sphere"),
            rrb.TimeSeriesView(name="commanded angles (deg)", origin="/stream/angles_deg"),
            row_shares=[2, 2, 1])
        return rrb.Blueprint(rrb.Horizontal(rrb.Tabs(*tabs), side, column_shares=[3, 2]),
                             rrb.TimePanel(timeline="t"), collapse_panels=False)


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


# -- reading a log back --------------------------------------------------------------------
def _list_rows(col: pa.Array) -> list[Array]:
    """Rows of a list<float64> column as numpy arrays."""
    flat = col.flatten().to_numpy(zero_copy_only=False)
    offsets = col.offsets.to_numpy()
    return [flat[offsets[i]:offsets[i + 1]] for i in range(len(col))]


def _open_rrd(path: str | os.PathLike[str]) -> tuple[list[Any], bool]:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file" if not p.exists() else f"{p}: not a file")
    try:
        reader = RrdReader(p)
        return list(reader.stream().to_chunks()), len(reader.blueprints()) > 0
    except (RuntimeError, ValueError) as exc:
        msg = " ".join(str(exc).split())
        raise InputError(f"{p}: not a readable rerun log ({msg})") from None


def summarize_rrd(path: str | os.PathLike[str]) -> dict[str, Any]:
    """What a log holds: entity paths (with row counts), the range of each timeline (``t`` in
    s), and each estimator's final logged estimate per flat parameter (value, sigma, truth).

    Raises InputError for a missing file and for one rerun cannot read."""
    chunks, has_blueprint = _open_rrd(path)
    rows: dict[str, int] = {}
    ranges: dict[str, list[float]] = {}
    last: dict[str, tuple[float, Array]] = {}
    flat_of = {}
    for ch in chunks:
        ep = ch.entity_path
        if ep.startswith("/__"):
            continue
        rows[ep] = rows.get(ep, 0) + ch.num_rows
        if ch.is_static or ch.num_rows == 0:
            continue
        rb = ch.to_record_batch()
        for tl in ch.timeline_names:
            col = rb.column(tl)
            vals = (col.cast(pa.int64()).to_numpy() / 1e9 if pa.types.is_duration(col.type)
                    else col.cast(pa.int64()).to_numpy().astype(float))
            lo, hi = ranges.get(tl, [math.inf, -math.inf])
            ranges[tl] = [min(lo, float(vals.min())), max(hi, float(vals.max()))]
        parts = ep.strip("/").split("/")
        if len(parts) == 4 and parts[0] == "estimators" and f"{parts[2]}.{parts[3]}" in _UNITS \
                and "Scalars:scalars" in rb.schema.names and "t" in rb.schema.names:
            flat_of[ep] = (parts[1], f"{parts[2]}.{parts[3]}")
            t = rb.column("t").cast(pa.int64()).to_numpy()
            i = int(np.argmax(t))
            if ep not in last or t[i] >= last[ep][0]:
                last[ep] = (float(t[i]), _list_rows(rb.column("Scalars:scalars"))[i])
    estimators: dict[str, dict[str, dict[str, float]]] = {}
    for ep, (name, flat) in flat_of.items():
        v = last[ep][1]
        entry = {"value": float(v[0]), "sigma": float((v[2] - v[1]) / (2 * SIGMA_BAND)),
                 "t_s": last[ep][0] / 1e9}
        if len(v) > 3:
            entry["truth"] = float(v[3])
        estimators.setdefault(name, {})[flat] = entry
    order = {n: i for i, n in enumerate(PARAMETER_NAMES)}
    estimators = {n: dict(sorted(p.items(), key=lambda kv: order[kv[0]]))
                  for n, p in estimators.items()}
    return {"path": str(path), "entities": dict(sorted(rows.items())),
            "timelines": {k: tuple(v) for k, v in sorted(ranges.items())},
            "estimators": estimators, "blueprint": has_blueprint}


def format_summary(summary: dict[str, Any]) -> str:
    """The summary as text: entity tree, time ranges, final estimates per estimator."""
    lines = [f"rerun log {summary['path']}"
             + ("" if summary["blueprint"] else " (no blueprint)"),
             f"entities ({len(summary['entities'])}):"]
    lines += [f"  {ep}  ({n} rows)" for ep, n in summary["entities"].items()]
    lines.append("timelines:")
    for tl, (lo, hi) in summary["timelines"].items():
        lines.append(f"  {tl}: {lo:.6g} .. {hi:.6g} s" if tl == "t"
                     else f"  {tl}: {int(lo)} .. {int(hi)}")
    for name, params in summary["estimators"].items():
        t_end = max(p["t_s"] for p in params.values())
        lines.append(f"final estimates: {name} (t = {t_end:.6g} s)")
        lines.append(f"  {'parameter':<18}{'unit':>6}{'value':>16}{'sigma':>12}{'truth':>16}")
        for flat, p in params.items():
            lines.append(f"  {flat:<18}{_UNITS[flat]:>6}{_num(p['value'], 16)}"
                         f"{_num(p['sigma'], 12)}{_num(p.get('truth', math.nan), 16)}")
    if not summary["estimators"]:
        lines.append("no estimator series in this log")
    return "\n".join(lines)


def _num(x: float, width: int) -> str:
    return f"{x:>{width}.6g}" if math.isfinite(x) else f"{'-':>{width}}"
