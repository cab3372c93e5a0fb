"""Plausibility of segments and of a final calibration: the checks around a fit.

``check_segments`` (before the fit: dead or stuck channels) and ``check_calibration`` (after
it: parameters beyond plausible bounds) return ``Problem``s, to refuse or to flag, with the
parameters concerned; ``enforce`` raises ``CalibrationError`` for the refusals. They sit above
the estimators, so that the stream layer does not depend on estimator results.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from sysid.io.calibration import SENSOR_PARAMETERS
from sysid.model.chunk import RATE, STATIC, SessionMeta
from sysid.model.errors import CalibrationError
from sysid.model.frames import Array
from sysid.model.turntable import ideal_outer_axis_k, ideal_up_k
from sysid.model.units import DEG_PER_S
from sysid.stream.faults import ACCEL_RANGE_KEY, GYRO_RANGE_KEY, sidecar_key
from sysid.stream.segments import SegmentStats


@dataclass(frozen=True)
class Problem:
    """A reason to refuse (``severity='refuse'``) or to flag (``'flag'``) a calibration, with
    the flat parameter names (``calibration.PARAMETER_NAMES``) it concerns."""

    severity: str
    parameters: tuple[str, ...]
    reason: str

    def __str__(self) -> str:
        return f"{', '.join(self.parameters)}: {self.reason}"


def _axis_parameters(sensor: str, axis: int) -> tuple[str, ...]:
    """The triad parameters of one output axis (its row of T, and its bias)."""
    a = "xyz"[axis]
    rows = {0: (), 1: ("yx",), 2: ("zx", "zy")}[axis]
    return (f"{sensor}.dK{a}", *(f"{sensor}.{k}" for k in rows), f"{sensor}.b{a}")


def check_segments(segments: list[SegmentStats], meta: SessionMeta,
                   min_spread: float = 0.01) -> list[Problem]:
    """Dead or stuck channels, before a fit: an accelerometer axis whose mean output hardly
    changes over the static dwells (spread below ``min_spread`` g), or a gyro axis over the
    rate runs (below ``min_spread`` of the table's rate), although the commanded attitudes
    turn that axis through at least half its full input. (When they do not, the plan is at
    fault, and the estimator's observability check says which parameters it leaves out.)"""
    def angles(segs: list[SegmentStats]) -> tuple[Array, Array, Array]:
        middle, inner, outer = (np.deg2rad([getattr(s, k) for s in segs])
                                for k in ("middle_deg", "inner_deg", "outer_deg"))
        return middle, inner, outer

    out: list[Problem] = []
    static = [s for s in segments if s.mode == STATIC and s.duration_s > 0]
    rate = [s for s in segments if s.mode == RATE and s.duration_s > 0]
    checks = []
    if len(static) >= 2:
        a, b, g = angles(static)
        checks.append(("accel", static, np.array([s.acc_mean_mps2(meta) for s in static]),
                       meta.gravity_mps2 * ideal_up_k(a, b, g), meta.gravity_mps2,
                       1.0 / meta.gravity_mps2, "g", "static dwells"))
    if len(rate) >= 2:
        a, b, _ = angles(rate)
        w = np.deg2rad([abs(s.rate_dps) for s in rate])
        checks.append(("gyro", rate, np.array([s.gyro_mean_radps(meta) for s in rate]),
                       w[:, None] * ideal_outer_axis_k(a, b), float(w.max()),
                       1.0 / DEG_PER_S, "deg/s", "rate runs"))
    for sensor, segs, means, commanded, full, k, unit, what in checks:
        spread = means.max(axis=0) - means.min(axis=0)
        expected = commanded.max(axis=0) - commanded.min(axis=0)
        for i in np.flatnonzero((spread < min_spread * full) & (expected > 0.5 * full)):
            seen = ("reads zero" if np.all(means[:, i] == 0.0) else
                    f"hardly changes (spread {spread[i] * k:.3g} {unit})")
            out.append(Problem("refuse", _axis_parameters(sensor, int(i)),
                               f"{sensor} {'xyz'[i]} {seen} over the {len(segs)} {what}, "
                               f"which turn it through {expected[i] * k:.3g} {unit}: a dead "
                               "or stuck channel"))
    return out


def check_calibration(cal: Any, meta: SessionMeta, max_scale_error: float = 0.2,
                      max_misalignment_rad: float = 0.1, accel_range_g: float | None = None,
                      gyro_range_dps: float | None = None,
                      max_rate_dps: float | None = None) -> list[Problem]:
    """Plausibility of a final calibration (a ``Calibration``).

    Refused: a sensor parameter that is not finite; a scale-factor error beyond
    ``max_scale_error`` (a wrong pulse scale in the sidecar shows here: 10x gives -0.9);
    a misalignment beyond ``max_misalignment_rad``; a bias beyond the sensor's range
    (sidecar ``accel_range_g`` / ``gyro_range_dps``; without one, 1 g, and the largest
    commanded rate ``max_rate_dps``, which the fit could not tell from a bias).
    """
    v = cal.values()
    out: list[Problem] = []
    bad = [p for p in SENSOR_PARAMETERS if not math.isfinite(v[p])]
    if bad:
        out.append(Problem("refuse", tuple(bad), "not finite"))
    a_range = accel_range_g if accel_range_g is not None else (
        sidecar_key(meta, ACCEL_RANGE_KEY) or 1.0)
    g_range = gyro_range_dps if gyro_range_dps is not None else (
        sidecar_key(meta, GYRO_RANGE_KEY) or max_rate_dps)
    def beyond(names: list[str], limit: float, k: float, what: str, why: str) -> None:
        off = [n for n in names if abs(v[n]) > limit]
        if off:
            vals = ", ".join(f"{v[n] * k:+.3g}" for n in off)
            out.append(Problem("refuse", tuple(off), f"{what} {vals}{why}"))

    for sensor, key in (("accel", "accel_scale_pps_per_g"),
                        ("gyro", "gyro_scale_pulses_per_arcsec")):
        beyond([f"{sensor}.dK{a}" for a in "xyz"], max_scale_error, 1.0, "scale-factor error",
               f" beyond +-{max_scale_error:g}: is the sidecar's {key} right?")
        beyond([f"{sensor}.{k}" for k in ("yx", "zx", "zy")], max_misalignment_rad, 1.0,
               "misalignment", f" rad beyond +-{max_misalignment_rad:g} rad")
    checks = [("accel", a_range, 1.0, "g")]
    if g_range is not None:
        checks.append(("gyro", g_range * 3600.0, 1.0 / 3600.0, "deg/s"))  # deg/h in values
    for sensor, limit, k, unit in checks:
        beyond([f"{sensor}.b{a}" for a in "xyz"], limit, k, "bias",
               f" {unit} beyond the sensor's range {limit * k:g} {unit}")
    return out


def enforce(problems: list[Problem], note: str = "") -> list[Problem]:
    """Raise ``CalibrationError`` naming every refusal (and ``note``); return the flags."""
    refuse = [p for p in problems if p.severity == "refuse"]
    if refuse:
        raise CalibrationError("implausible: " + "; ".join(map(str, refuse)) + note)
    return [p for p in problems if p.severity != "refuse"]


__all__ = ["Problem", "check_calibration", "check_segments", "enforce"]
