"""The step table a turntable controller runs for a plan, so that a run matches its plan.

Each row is one plan step: before it the table spins the outer axis down from a rate run, slews
every axis at once (rest to rest, trapezoidal at ``slew_dps`` and ``accel_dps2``; the outer
axis the shorter way round) to the step's start, settles ``settle_s`` and, for a rate run,
spins up at ``accel_dps2``; the start attitude of a rate run lies the spin-up's angle before
its ``gamma_deg``, so the run proper starts there. A turn turns its axis by its angle at its
rate (trapezoidal at ``accel_dps2``) from where the step before left the table (slewing to
its start first when that is elsewhere), then rests; a plan that ``starts_at_rest`` makes
no move into its first step. ``slew_s`` is all of that motion; the step
itself (the dwell, or the whole revolutions at constant rate) starts at ``start_s`` and lasts
``duration_s``. This is the motion ``sysid simulate`` makes (``SimConfig``'s slew settings).
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import astuple, dataclass, fields

from sysid.model.errors import ConfigError
from sysid.model.plans import Plan


@dataclass(frozen=True)
class ScheduleRow:
    """One step of the schedule: times in s, angles in deg (outer gamma in [0, 360), middle
    alpha, inner beta: the targets at the step's start, a turn's rest), rate in deg/s (a rate
    run's, or a turn's); slew_s: the motion before the step (a turn's included); turn: its
    axis and angle ("y +90"), empty for other steps."""

    step: int
    mode: str
    role: str
    start_s: float
    duration_s: float
    end_s: float
    outer_deg: float
    middle_deg: float
    inner_deg: float
    rate_dps: float
    revolutions: int
    slew_s: float
    turn: str = ""


def rest_to_rest_s(distance_deg: float, rate_dps: float, accel_dps2: float) -> float:
    """Duration of a trapezoidal rest-to-rest move over ``distance_deg`` at most ``rate_dps``
    and ``accel_dps2`` (a triangle when the distance is too short to reach the rate)."""
    d = abs(distance_deg)
    if d == 0.0:
        return 0.0
    if d <= rate_dps**2 / accel_dps2:
        return 2.0 * math.sqrt(d / accel_dps2)
    return d / rate_dps + rate_dps / accel_dps2


def schedule(plan: Plan, slew_dps: float = 30.0, accel_dps2: float = 30.0,
             settle_s: float = 0.5) -> list[ScheduleRow]:
    """The schedule of ``plan`` from the table at rest at zero (module docstring)."""
    for name, v in (("slew_dps", slew_dps), ("accel_dps2", accel_dps2)):
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"schedule: {name} must be > 0, got {v:g}")
    if not (math.isfinite(settle_s) and settle_s >= 0):
        raise ConfigError(f"schedule: settle_s must be >= 0, got {settle_s:g}")
    rows: list[ScheduleRow] = []
    t = 0.0
    at = [0.0, 0.0, 0.0]  # outer, middle, inner, deg
    rate = 0.0
    for k, s in enumerate(plan.steps, start=1):
        motion = abs(rate) / accel_dps2  # the previous run's spin-down
        at[0] += rate * abs(rate) / (2 * accel_dps2)
        w = s.rate_dps if s.mode == "rate" else 0.0
        spin = w * abs(w) / (2 * accel_dps2)
        if s.mode == "turn":
            g0, a0, b0 = s.turn_start_deg()
            start = [g0, a0, b0]
        else:
            start = [s.gamma_deg - spin, s.alpha_deg, s.beta_deg]
        start[0] = at[0] + (start[0] - at[0] + 180.0) % 360.0 - 180.0
        far = max(abs(b - a) for a, b in zip(at, start, strict=True))
        if not (k == 1 and plan.starts_at_rest) and (s.mode != "turn" or far > 1e-6):
            motion += max(rest_to_rest_s(b - a, slew_dps, accel_dps2)
                          for a, b in zip(at, start, strict=True)) + settle_s
        turn = ""
        if s.mode == "turn":
            motion += rest_to_rest_s(s.angle_deg, s.rate_dps, accel_dps2)
            turn = f"{s.axis} {s.angle_deg:+g}"
            start = [start[0] + (s.gamma_deg - start[0] + 180.0) % 360.0 - 180.0,
                     s.alpha_deg, s.beta_deg]
        motion += abs(w) / accel_dps2
        t += motion
        held = s.dwell_s if s.mode == "turn" else s.duration_s
        rows.append(ScheduleRow(k, s.mode, s.role, t, held, t + held,
                                (start[0] + spin) % 360.0, s.alpha_deg, s.beta_deg,
                                s.rate_dps if s.mode == "turn" else w, s.revolutions, motion,
                                turn))
        t += held
        at = [start[0] + spin + w * s.duration_s, s.alpha_deg, s.beta_deg]
        rate = w
    return rows


def schedule_csv(rows: list[ScheduleRow]) -> str:
    """The schedule as CSV text with a header line."""
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow([f.name for f in fields(ScheduleRow)])
    for r in rows:
        w.writerow([f"{v:.10g}" if isinstance(v, float) else v for v in astuple(r)])
    return out.getvalue()


def format_schedule(rows: list[ScheduleRow]) -> str:
    """The schedule as a table for a terminal, with its total time."""
    lines = [f"{'step':>4} {'mode':6} {'role':8} {'start s':>9} {'dur s':>7} {'outer':>9} "
             f"{'middle':>9} {'inner':>9} {'rate':>6} {'revs':>4} {'slew s':>7}  turn"]
    for r in rows:
        lines.append(f"{r.step:>4} {r.mode:6} {r.role:8} {r.start_s:>9.2f} {r.duration_s:>7.2f} "
                     f"{r.outer_deg:>9.4f} {r.middle_deg:>9.4f} {r.inner_deg:>9.4f} "
                     f"{r.rate_dps:>6g} {r.revolutions:>4} {r.slew_s:>7.2f}  {r.turn}")
    if rows:
        lines.append(f"{len(rows)} steps, {rows[-1].end_s:.1f} s until the last ends")
    return "\n".join(lines)
