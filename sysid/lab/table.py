"""A turntable controller's own log (time, outer, middle and inner angle, outer rate) beside the
IMU's: the clock offset between the two, and the table's angles for each segment.

The file is a text table (``sysid.io.logs.read_table``: delimiters, comments, ``.gz``) whose
header names the columns as a session does (``t_s``, ``outer_deg``, ``middle_deg``,
``inner_deg``, ``outer_rate_dps``; also ``t``/``time``, ``outer``/``gamma``, ``middle``/
``alpha``, ``inner``/``beta``, ``rate``), or ``columns`` names them in file order (roles ``t``,
``outer``, ``middle``, ``inner``, ``rate``, ``-`` to skip).

Clock offset (``clock_offset_s``): the table's angular speed (from its gimbal angles through the
ideal chain, ``Turntable.C_n_k``) against the gyro's, cross-correlated on the IMU's sample grid
and refined to a fraction of a sample by a parabola through the peak; the offset is the table's
clock minus the IMU's. Identification (``with_table_angles``): every segment the IMU's
detection found takes the table's angles at its middle (its expected direction in k then comes
from them, so the matching sees the table's gamma whatever the gyro's bias) and is kept only
when the table confirms its kind over its span (at rest, or turning at the plan's rate); its
edges stay the IMU's, which the motion's ramps place to the sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy import signal

from sysid.io.logs import read_table
from sysid.lab.label import (
    Candidate,
    LabelConfig,
    Labelled,
    detect,
    label,
    rest_threshold_radps,
    si_rates,
)
from sysid.model.chunk import STATIC, SessionMeta
from sysid.model.earth import earth_rate_n
from sysid.model.errors import SessionError
from sysid.model.frames import Array, log_so3
from sysid.model.plans import Plan
from sysid.model.turntable import Turntable, ideal_outer_axis_k, ideal_up_k
from sysid.model.units import DEG

ROLES = ("t", "outer", "middle", "inner", "rate")
_NAMES = {
    "t": ("t_s", "t", "time", "time_s", "timestamp", "stamp"),
    "outer": ("outer_deg", "outer", "gamma", "gamma_deg"),
    "middle": ("middle_deg", "middle", "alpha", "alpha_deg"),
    "inner": ("inner_deg", "inner", "beta", "beta_deg"),
    "rate": ("outer_rate_dps", "rate", "rate_dps", "outer_rate"),
}
#: Largest clock offset searched, s.
MAX_OFFSET_S = 600.0


@dataclass
class TableLog:
    """The table's telemetry: times t_s (m,) on its own clock, s; gimbal angles (m,) deg;
    the outer axis's rate (m,) deg/s; the file."""

    t_s: Array
    outer_deg: Array
    middle_deg: Array
    inner_deg: Array
    outer_rate_dps: Array
    source: str

    def shifted(self, offset_s: float) -> TableLog:
        """The same log on the IMU's clock (``offset_s``: table clock minus IMU clock)."""
        return replace(self, t_s=self.t_s - offset_s)

    def speed_radps(self) -> tuple[Array, Array]:
        """Mid times (m-1,) s and the fixture's angular speed between samples (m-1,) rad/s."""
        C = Turntable().C_n_k(self.outer_deg * DEG, self.middle_deg * DEG, self.inner_deg * DEG)
        step = log_so3(np.swapaxes(C[:-1], -1, -2) @ C[1:])
        dt = np.diff(self.t_s)
        return 0.5 * (self.t_s[1:] + self.t_s[:-1]), np.linalg.norm(step, axis=1) / dt


def read_table_log(path: str | Path, columns: str | None = None) -> TableLog:
    """Read a table log (module docstring); ``SessionError`` naming the file otherwise."""
    tab = read_table(path)
    if columns is not None:
        roles = [c.strip().lower() for c in columns.split(",")]
        if len(roles) != tab.data.shape[1]:
            raise SessionError(f"{tab.path}: --table-columns names {len(roles)} columns, the "
                               f"file has {tab.data.shape[1]}")
        unknown = sorted(set(roles) - set(ROLES) - {"-"})
        if unknown:
            raise SessionError(f"--table-columns: unknown name(s) {', '.join(unknown)}: use "
                               f"{','.join(ROLES)} or - (skip)")
        index = {r: k for k, r in enumerate(roles) if r != "-"}
    elif tab.names is None:
        raise SessionError(f"{tab.path}: no header line to name the columns: give "
                           "--table-columns (for example t,outer,middle,inner,rate)")
    else:
        index = {}
        for k, name in enumerate(tab.names):
            role = next((r for r, alias in _NAMES.items() if name in alias), None)
            if role is not None and role not in index:
                index[role] = k
    missing = [r for r in ROLES if r not in index]
    if missing:
        raise SessionError(f"{tab.path}: no column for {', '.join(missing)} (header: "
                           f"{', '.join(tab.names or []) or 'none'}): give --table-columns")
    d = tab.data
    t = d[:, index["t"]]
    bad = np.flatnonzero(np.diff(t) <= 0)
    if len(bad):
        i = int(bad[0]) + 1
        raise SessionError(f"{tab.path}:{tab.lines[i]}: time {t[i]!r} does not follow "
                           f"{t[i - 1]!r}")
    return TableLog(t.copy(), d[:, index["outer"]].copy(), d[:, index["middle"]].copy(),
                    d[:, index["inner"]].copy(), d[:, index["rate"]].copy(), str(tab.path))


def clock_offset_s(t_imu: Array, gyro_radps: Array, table: TableLog,
                   max_offset_s: float = MAX_OFFSET_S) -> float:
    """The table's clock minus the IMU's, s (module docstring). t_imu (n,) s, gyro_radps
    (n, 3) the gyro's rate. Searched within ``max_offset_s`` of 0 when the two logs' time
    spans overlap, else of the offset between their first stamps (clocks of other origins)."""
    dt = float(np.median(np.diff(t_imu)))
    t_tab, speed_tab = table.speed_radps()
    overlap = t_tab[0] < t_imu[-1] and t_imu[0] < t_tab[-1]
    coarse = 0.0 if overlap else float(t_tab[0] - t_imu[0])
    t_tab = t_tab - coarse
    imu = np.linalg.norm(gyro_radps, axis=1)
    # both on one grid on the IMU's clock: at lag L samples the table's speed at grid time
    # t + L dt lines up with the IMU's at t, so the best lag is the offset
    t0 = min(float(t_imu[0]), float(t_tab[0]))
    n = int(math.ceil((max(float(t_imu[-1]), float(t_tab[-1])) - t0) / dt)) + 1
    grid = t0 + dt * np.arange(n)
    # a sample is the mean over the interval that ends at its stamp: centred half a sample
    # before it
    a = np.interp(grid, t_imu - 0.5 * dt, imu, left=0.0, right=0.0)
    b = np.interp(grid, t_tab, speed_tab, left=0.0, right=0.0)
    corr = signal.correlate(b - b.mean(), a - a.mean(), mode="full", method="fft")
    lags = np.arange(-(n - 1), n)
    keep = np.abs(lags) * dt <= max_offset_s
    corr, lags = corr[keep], lags[keep]
    k = int(np.argmax(corr))
    if corr[k] <= 0:
        raise SessionError(f"{table.source}: its motions do not line up with the IMU's at any "
                           f"clock offset within {max_offset_s:g} s")
    frac = 0.0
    if 0 < k < len(corr) - 1:
        y0, y1, y2 = corr[k - 1], corr[k], corr[k + 1]
        den = y0 - 2 * y1 + y2
        frac = 0.5 * (y0 - y2) / den if den != 0 else 0.0
    return coarse + float((lags[k] + frac) * dt)


def label_with_table(t_s: Array, acc: Array, gyro: Array, rig: SessionMeta, plan: Plan,
                     table: TableLog, config: LabelConfig | None = None,
                     source: list[str] | None = None, notes: list[str] | None = None
                     ) -> Labelled:
    """``sysid.lab.label.label`` with the table's log: the clock offset estimated and
    reported, the segments identified by the table's angles (module docstring)."""
    config = config or LabelConfig()
    w = si_rates(t_s, acc, gyro, rig)[1]
    offset = clock_offset_s(t_s, w, table)
    cands = detect(t_s, acc, gyro, rig, plan, config)
    kept, dropped = with_table_angles(cands, table.shifted(offset), rig,
                                      rest_threshold_radps(config, plan),
                                      config.rate_tolerance)
    return label(t_s, acc, gyro, rig, plan, config, [*(source or []), table.source],
                 candidates=kept, clock_offset_s=offset, notes=[*(notes or []), *dropped])


def with_table_angles(cands: list[Candidate], table: TableLog, rig: SessionMeta,
                      rest_radps: float, rate_tolerance: float
                      ) -> tuple[list[Candidate], list[str]]:
    """The IMU's segments identified by the table log on the IMU's clock (module docstring):
    the kept candidates, with the table's angles, and a note for every one dropped. A dwell
    needs the table's speed under ``rest_radps``, a rate run its rate within
    ``rate_tolerance`` (relative) of the run's median."""
    t_mid, speed = table.speed_radps()
    out: list[Candidate] = []
    notes: list[str] = []
    for c in cands:
        inside = (t_mid > c.t_start_s) & (t_mid < c.t_end_s)
        if not inside.any():
            notes.append(f"{c.t_start_s:.2f}-{c.t_end_s:.2f} s: no table log there, kept "
                         "as the IMU shows it")
            out.append(c)
            continue
        k = int(np.searchsorted(table.t_s, 0.5 * (c.t_start_s + c.t_end_s)))
        k = min(max(k, 0), len(table.t_s) - 1)
        gamma, alpha, beta = (table.outer_deg[k], table.middle_deg[k], table.inner_deg[k])
        rate = table.outer_rate_dps[_rows_within(table.t_s, c.t_start_s, c.t_end_s)]
        if c.mode == STATIC:
            ok = bool(np.all(speed[inside] < rest_radps))
            C_n_k = Turntable().C_n_k(gamma * DEG, alpha * DEG, beta * DEG)
            direction, earth = ideal_up_k(alpha * DEG, beta * DEG), C_n_k.T @ earth_rate_n(
                rig.latitude_rad)
            angles = (float(gamma), float(alpha), float(beta), 0.0)
        else:
            w = float(np.median(rate))
            ok = bool(np.all(np.abs(rate - w) < rate_tolerance * abs(w))) and w != 0
            direction = math.copysign(1.0, w) * ideal_outer_axis_k(alpha * DEG, beta * DEG)
            earth = c.rate
            start = int(np.searchsorted(table.t_s, c.t_start_s))
            angles = (float(np.interp(c.t_start_s, table.t_s, table.outer_deg)),
                      float(table.middle_deg[start]), float(table.inner_deg[start]), w)
        if not ok:
            notes.append(f"{c.t_start_s:.2f}-{c.t_end_s:.2f} s: the IMU's "
                         f"{'dwell' if c.mode == STATIC else 'rate run'} is not one in the "
                         "table log: left out")
            continue
        out.append(replace(c, direction=np.asarray(direction, float),
                           rate=np.asarray(earth, float), table_angles=angles))
    return out, notes


def _rows_within(t: Array, a: float, b: float) -> np.ndarray:
    """Indices of the table rows with times in (a, b) (at least the nearest one)."""
    rows = np.flatnonzero((t > a) & (t < b))
    return rows if len(rows) else np.array([int(np.argmin(np.abs(t - 0.5 * (a + b))))])


__all__ = ["MAX_OFFSET_S", "ROLES", "TableLog", "clock_offset_s", "label_with_table",
           "read_table_log", "with_table_angles"]
