"""Calibrate an unlabelled log: the static intervals, then a method of ``methods.METHODS``
(``calibrate_log``), or an ``ImuLog`` from any reader (``calibrate_imu_log``); the pose method
(``fit_pose``, ``pose``)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from sysid.fieldlogs.accel import SensorResult, calibrate_accel
from sysid.fieldlogs.detect import StaticConfig, detect_static
from sysid.fieldlogs.document import LogCalibration, make_calibration
from sysid.fieldlogs.gyro import calibrate_pose
from sysid.fieldlogs.methods import POSE, LogData, method_function
from sysid.fieldlogs.motions import Motion
from sysid.fieldlogs.params import fixed_indices
from sysid.io.calibration import Calibration
from sysid.io.logs import GAP_FACTOR, ImuLog
from sysid.model.earth import normal_gravity_mps2
from sysid.model.errors import ConfigError
from sysid.model.units import DEG


@dataclass
class PoseFit:
    """The pose method's results: both sensors' fits (gyro None without a gyro log), the
    motions and the calibration."""

    accel: SensorResult
    gyro: SensorResult | None
    motions: list[Motion]
    calibration: Calibration


def fit_pose(data: LogData) -> PoseFit:
    """The pose method: the accelerometer from the norms of the static poses
    (``accel.calibrate_accel``: the unit check, the start and what the norms must determine
    on their own), then both sensors together from the norms and the motions between the poses
    (``gyro.calibrate_pose``). It estimates no extra parameter: ``data.extras`` is refused."""
    if data.extras:
        raise ConfigError(f"the pose method estimates no extras ({', '.join(data.extras)}): "
                          "--extras is for the systematic methods")
    accel, afit = calibrate_accel(data.acc, data.intervals, data.gravity_mps2, data.counts,
                                  fixed_indices(data.fixes, "accel"), data.units[0])
    gyr: SensorResult | None = None
    motions: list[Motion] = []
    if data.gyro is not None:
        accel, gyr, motions = calibrate_pose(
            data.t_s, data.gyro, data.intervals, afit, data.acc, data.counts,
            math.radians(data.latitude_deg), fixed_indices(data.fixes, "gyro"), data.gaps,
            data.units[1])
    start = float(data.t_s[0])
    diag: dict[str, Any] = {"accel_fit": accel.check, "accel_stats": accel.stats,
                            "convergence": accel.convergence
                            + ([] if gyr is None else gyr.convergence)}
    if gyr is not None:
        for m in gyr.stats["per_motion"]:
            m["t_start_s"] -= start
            m["t_end_s"] -= start
        diag["gyro_fit"], diag["gyro_stats"] = gyr.check, gyr.stats
    cal = make_calibration(accel, gyr, data.counts, data.gravity_mps2, diag)
    return PoseFit(accel, gyr, motions, cal)


def pose(data: LogData) -> Calibration:
    """The pose method as a ``methods.Method``."""
    return fit_pose(data).calibration


def calibrate_log(t_s: ArrayLike, acc: ArrayLike, gyro: ArrayLike | None = None,
                  counts: bool = False, gravity_mps2: float | None = None,
                  latitude_deg: float = 45.0, config: StaticConfig | None = None,
                  fixes: dict[str, float] | None = None, units: tuple[str, str] | None = None,
                  clock: dict[str, Any] | None = None, method: str = POSE,
                  extras: tuple[str, ...] = ()) -> LogCalibration:
    """Calibrate an unlabelled log.

    t_s (n,) s; acc and gyro (n, 3) sample values in SI (m/s^2, rad/s) or counts
    (``methods.LogData``); gravity_mps2 the norm (default: WGS-84 normal gravity at
    latitude_deg, which also sets the Earth rate of the gyro model); fixes: {parameter name:
    value} (``params``; ``gyro.g_sensitivity`` at 0 drops the g-sensitivity); units: the units
    as read (for messages and the document); clock: what the reader did; method: a name in
    ``methods.METHODS``; extras: the extra parameters it estimates too (the systematic
    methods: ``sysid.model.strapdown.EXTRAS``).
    """
    t0 = time.perf_counter()
    fn = method_function(method)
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
    units = units or (("counts", "counts") if counts else ("m/s^2", "rad/s"))
    det = detect_static(t, a, g, config or StaticConfig())
    dt = np.diff(t)
    gaps = np.concatenate(([False], dt > GAP_FACTOR * float(np.median(dt))))
    data = LogData(t, a, g, counts, gravity, latitude_deg, det.intervals, gaps, fixes or {},
                   units, tuple(extras))
    # the pose method's own results also carry the raw-count forms and the motions
    if method == POSE:
        fit = fit_pose(data)
        accel, gyr, motions, cal = fit.accel, fit.gyro, fit.motions, fit.calibration
    else:
        accel, gyr, motions, cal = None, None, [], fn(data)
    start = float(t[0])
    cal.diagnostics.update({
        "t0_s": start,
        "static_intervals": [[iv.t_start_s - start, iv.t_end_s - start]
                             for iv in det.intervals],
        "detector": det.settings, "clock": clock or {"action": "as given"},
        "fixed": dict(data.fixes),
        "units": {"accel": units[0], "gyro": units[1], "fit": "counts" if counts else "SI"},
        "gravity_source": "given" if gravity_mps2 is not None
        else f"WGS-84 normal gravity at {latitude_deg:g} deg",
        "earth_rate_latitude_deg": latitude_deg})
    seconds = time.perf_counter() - t0
    cal.diagnostics["timing"] = {"calibrate_s": seconds}
    return LogCalibration(t, det.flags, det.intervals, accel, gyr, counts, cal, seconds,
                          motions)


def calibrate_imu_log(log: ImuLog, **kwargs: Any) -> LogCalibration:
    """``calibrate_log`` of a reader's ``ImuLog`` (its units and clock report go along)."""
    return calibrate_log(log.t_s, log.acc, log.gyro, counts=log.counts,
                         units=log.units_read,
                         clock=None if log.clock is None else log.clock.to_dict(), **kwargs)


__all__ = ["PoseFit", "calibrate_imu_log", "calibrate_log", "fit_pose", "pose"]
