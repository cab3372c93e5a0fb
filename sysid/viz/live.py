"""Watching a run as it streams, without rerun: the estimate after each completed segment as
one JSON line (``--estimates``), and a one-line progress display for a terminal.

A ``SegmentTap`` is the ``on_segment`` callback of ``runner.run_estimator``: it asks the
estimator once per completed segment for its answer so far and hands it to every sink (the
estimates file, the progress line, a rerun ``Observer.record``).

Estimate line (one JSON object per completed segment, flushed at once)::

    {"t_s": 130.5, "segment": 12, "mode": "static", "samples": 13050,
     "status": "partial", "observable": ["accel.dKx", ...], "unobservable": ["gyro.dKx", ...],
     "why": ["gyro.dKx: the rests so far do not determine it ..."],
     "estimates": {"accel.dKx": {"value": 0.00199, "sigma": 1.2e-05}, ...,
                   "gyro.dKx": {"value": null, "sigma": null}, ...}}

``t_s``: the segment's end in stream time, s; values in document units (``io.calibration``);
a parameter is observable once its estimate is finite. The parameters are those the method
states (its estimator's ``stated_names``: a systematic run has no table angles). ``status``:
``complete`` (every one observable), ``partial``, or ``not yet determined`` (none: the data so
far do not determine the fit, or the estimator refused to answer yet); ``why``: the reasons
the estimator gives for what it leaves NaN.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from typing import IO, Any

import numpy as np

from sysid.io.calibration import PARAMETER_NAMES, SENSOR_PARAMETERS, Calibration
from sysid.model.chunk import MODE_NAMES, SessionMeta
from sysid.model.errors import CalibrationError, SysidError
from sysid.model.plans import Plan
from sysid.stream.segments import SegmentStats

#: A sink of the tap: (the completed segment, the estimate after it or None, samples seen).
Sink = Callable[[SegmentStats, Calibration | None, int], None]


def current_estimate(est: Any) -> Calibration | None:
    """The estimator's answer so far, body frame included (NaN where not observable yet), or
    None while it refuses to answer (``CalibrationError``)."""
    try:
        return est.estimate(body=True)
    except CalibrationError:
        return None


#: ``status`` of an estimate line whose estimate has no finite parameter
NOT_DETERMINED = "not yet determined"


def estimate_record(seg: SegmentStats, cal: Calibration | None, samples: int,
                    names: Sequence[str] = PARAMETER_NAMES) -> dict[str, Any]:
    """The JSON-ready estimate line of a completed segment over the flat parameter ``names``
    the method states (see the module notes)."""
    values = cal.values() if cal is not None else {}
    sigmas = cal.sigmas() if cal is not None else {}
    est: dict[str, dict[str, float | None]] = {}
    for n in names:
        v, s = values.get(n, math.nan), sigmas.get(n, math.nan)
        ok = math.isfinite(v)
        est[n] = {"value": v if ok else None, "sigma": s if ok and math.isfinite(s) else None}
    observable = [n for n in names if est[n]["value"] is not None]
    status = ("complete" if len(observable) == len(names) else
              "partial" if observable else NOT_DETERMINED)
    # t_s to the microsecond: sums of sample intervals print as 155.22000000000003
    return {"t_s": round(float(seg.t_end_s), 6), "segment": int(seg.segment),
            "mode": MODE_NAMES[seg.mode], "samples": int(samples), "status": status,
            "observable": observable,
            "unobservable": [n for n in names if est[n]["value"] is None],
            "why": [str(u) for u in cal.unobservable] if cal is not None else
            ["the estimator refused to answer yet"],
            "estimates": est}


class EstimatesWriter:
    """Writes one estimate line per completed segment to ``f`` and flushes it at once;
    ``names``: the flat parameters the method states."""

    def __init__(self, f: IO[str], names: Sequence[str] = PARAMETER_NAMES) -> None:
        self.f, self.names = f, tuple(names)

    def __call__(self, seg: SegmentStats, cal: Calibration | None, samples: int) -> None:
        self.f.write(json.dumps(estimate_record(seg, cal, samples, self.names)) + "\n")
        self.f.flush()


def plan_bounds(meta: SessionMeta) -> dict[str, float] | None:
    """One-sigma Cramer-Rao bounds (document units) of the 18 sensor parameters that the
    session's plan reaches at its stated noise densities, at the paper's nominal sensor errors
    (the bound barely depends on errors this small); None when the sidecar lacks the plan table
    or the noise densities, or the plan lacks static steps or rate runs (a rotation sequence)."""
    from sysid.analysis.bounds import simulator_bounds
    from sysid.model.turntable import Turntable
    from sysid.stream.simulate import NoiseSpec, SimConfig, Simulator, paper2018_truth

    noise = meta.stated_noise
    if noise is None or not (isinstance(meta.plan, dict) and meta.plan.get("steps")):
        return None
    try:
        plan = Plan.from_dict(meta.plan, "<session sidecar>")
    except SysidError:
        return None
    if not (plan.rate_steps and plan.static_steps):  # the norm bound needs both (no turns)
        return None
    config = SimConfig(sample_rate_hz=meta.sample_rate_hz, latitude_deg=meta.latitude_deg,
                       noise=NoiseSpec(*noise), scale=meta.scale)
    sim = Simulator(plan, paper2018_truth(), Turntable(), config, np.random.default_rng(0))
    return simulator_bounds(sim)


class Progress:
    """A one-line progress display (rewritten in place with ``\\r``) on a terminal: plan step k
    of N, the segment kind, samples per second, the parameters still unobservable, and the
    worst sensor-parameter sigma against the plan's bound (``plan_bounds``); ``names``: the
    flat parameters the method states."""

    def __init__(self, f: IO[str], steps: int | None, bounds: dict[str, float] | None,
                 clock: Callable[[], float] = time.perf_counter,
                 names: Sequence[str] = PARAMETER_NAMES) -> None:
        self.f, self.steps, self.bounds, self.clock = f, steps, bounds, clock
        self.names = tuple(names)
        self._t0 = clock()
        self._done = 0
        self._width = 0

    def line(self, seg: SegmentStats, cal: Calibration | None, samples: int) -> str:
        """The progress text after ``seg``."""
        self._done += 1
        elapsed = max(self.clock() - self._t0, 1e-9)
        step = f"step {self._done}/{self.steps}" if self.steps else f"segment {self._done}"
        rec = estimate_record(seg, cal, samples, self.names)
        missing = rec["unobservable"]
        groups = sorted({n.split(".")[0] for n in missing},
                        key=("accel", "gyro", "body").index)
        unobs = "all observable" if not missing else NOT_DETERMINED \
            if rec["status"] == NOT_DETERMINED else "unobservable: " + ", ".join(
                f"{g} ({sum(n.startswith(g + '.') for n in missing)})" for g in groups)
        text = (f"{step} {rec['mode']:<6} | {samples / elapsed:,.0f} samples/s | {unobs}")
        worst = self._worst(rec)
        if worst is not None:
            text += f" | worst sigma {worst[0]} {worst[1]:.3g}x bound"
        return text

    def _worst(self, rec: dict[str, Any]) -> tuple[str, float] | None:
        if not self.bounds:
            return None
        ratios = {n: rec["estimates"][n]["sigma"] / self.bounds[n] for n in SENSOR_PARAMETERS
                  if rec["estimates"][n]["sigma"] is not None and self.bounds.get(n, 0) > 0}
        if not ratios:
            return None
        worst = max(ratios, key=ratios.__getitem__)
        return worst, ratios[worst]

    def __call__(self, seg: SegmentStats, cal: Calibration | None, samples: int) -> None:
        text = self.line(seg, cal, samples)
        self.f.write("\r" + text.ljust(self._width))
        self._width = len(text)
        self.f.flush()

    def close(self) -> None:
        """Ends the progress line."""
        if self._width:
            self.f.write("\n")
            self.f.flush()


class SegmentTap:
    """The ``on_segment`` callback: the estimate after each completed segment, computed once,
    to every sink."""

    def __init__(self, sinks: Sequence[Sink]) -> None:
        self.sinks = list(sinks)

    def __call__(self, est: Any, seg: SegmentStats) -> None:
        cal = current_estimate(est)
        for sink in self.sinks:
            sink(seg, cal, est.samples_seen)
