"""Calibrate an unlabelled log: static intervals, accelerometer, then gyro (``calibrate_log``),
or an ``ImuLog`` from any reader (``calibrate_imu_log``)."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from sysid.fieldlogs.accel import SensorResult, calibrate_accel
from sysid.fieldlogs.detect import StaticConfig, detect_static
from sysid.fieldlogs.document import LogCalibration, make_calibration
from sysid.fieldlogs.gyro import calibrate_pose
from sysid.fieldlogs.motions import Motion
from sysid.fieldlogs.params import fixed_indices
from sysid.io.logs import GAP_FACTOR, ImuLog
from sysid.model.earth import normal_gravity_mps2
from sysid.model.errors import ConfigError
from sysid.model.units import DEG


def calibrate_log(t_s: ArrayLike, acc: ArrayLike, gyro: ArrayLike | None = None,
                  counts: bool = False, gravity_mps2: float | None = None,
                  latitude_deg: float = 45.0, config: StaticConfig | None = None,
                  fixes: dict[str, float] | None = None, units: tuple[str, str] | None = None,
                  clock: dict[str, Any] | None = None) -> LogCalibration:
    """Calibrate an unlabelled log.

    t_s (n,) s; acc and gyro (n, 3) in SI (m/s^2, rad/s) or counts; gravity_mps2 the norm
    (default: WGS-84 normal gravity at latitude_deg, which also sets the Earth rate of the gyro
    model); fixes: {parameter name: value} (``params``; ``gyro.g_sensitivity`` at 0 drops the
    g-sensitivity); units: the units as read (for messages and the document); clock: what
    the reader did.
    """
    t0 = time.perf_counter()
    t = np.asarray(t_s, float)
    a = np.asarray(acc, float)
    g = None if gyro is None else np.asarray(gyro, float)
    for name, x in (("acc", a), ("gyro", g)):
        if x is not None and x.shape != (len(t), 3):
            raise ValueError(f"{name} must have shape ({len(t)}, 3), got {x.shape}")
    if not -90.0 <= latitude_deg <= 90.0:
        raise ConfigError(f"latitude {latitude_deg!r} deg is not in [-90, 90]")
    gravity = normal_gravity_mps2(latitude_deg * DEG) if gravity_mps2 is None \
        else float(gravity_mps2)
    if not 9.0 <= gravity <= 10.5:
        raise ConfigError(f"gravity {gravity!r} m/s^2 is not in [9, 10.5]")
    fixes = fixes or {}
    units = units or (("counts", "counts") if counts else ("m/s^2", "rad/s"))
    det = detect_static(t, a, g, config or StaticConfig())
    intervals = det.intervals
    accel, afit = calibrate_accel(a, intervals, gravity, counts, fixed_indices(fixes, "accel"),
                                  units[0])
    gyr: SensorResult | None = None
    motions: list[Motion] = []
    if g is not None:
        dt = np.diff(t)
        gaps = np.concatenate(([False], dt > GAP_FACTOR * float(np.median(dt))))
        accel, gyr, motions = calibrate_pose(t, g, intervals, afit, a, counts, math.radians(
            latitude_deg), fixed_indices(fixes, "gyro"), gaps, units[1])
    start = float(t[0])
    diag: dict[str, Any] = {
        "t0_s": start,
        "static_intervals": [[iv.t_start_s - start, iv.t_end_s - start] for iv in intervals],
        "detector": det.settings, "clock": clock or {"action": "as given"},
        "fixed": dict(fixes), "accel_fit": accel.check, "accel_stats": accel.stats,
        "units": {"accel": units[0], "gyro": units[1], "fit": "counts" if counts else "SI"},
        "gravity_source": "given" if gravity_mps2 is not None
        else f"WGS-84 normal gravity at {latitude_deg:g} deg",
        "earth_rate_latitude_deg": latitude_deg}
    if gyr is not None:
        for m in gyr.stats["per_motion"]:
            m["t_start_s"] -= start
            m["t_end_s"] -= start
        diag["gyro_fit"], diag["gyro_stats"] = gyr.check, gyr.stats
    cal = make_calibration(accel, gyr, counts, gravity, diag)
    seconds = time.perf_counter() - t0
    cal.diagnostics["timing"] = {"calibrate_s": seconds}
    return LogCalibration(t, det.flags, intervals, accel, gyr, counts, cal, seconds, motions)


def calibrate_imu_log(log: ImuLog, **kwargs: Any) -> LogCalibration:
    """``calibrate_log`` of a reader's ``ImuLog`` (its units and clock report go along)."""
    return calibrate_log(log.t_s, log.acc, log.gyro, counts=log.counts,
                         units=log.units_read,
                         clock=None if log.clock is None else log.clock.to_dict(), **kwargs)


__all__ = ["calibrate_imu_log", "calibrate_log"]
