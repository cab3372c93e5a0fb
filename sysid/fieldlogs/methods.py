"""The methods of ``sysid calibrate-log``: method name -> the function that calibrates a log.

A method is a ``Method``, ``(LogData) -> Calibration``. ``LogData`` is what the log readers
give (``io.logs``, ``io.bags``: the clock repaired, the units converted) and the static
intervals the detector found in it:

- ``t_s`` (n,) s, increasing; gaps (a step over ``io.logs.GAP_FACTOR`` times the median
  interval) may remain, and ``gaps`` flags the sample after each;
- ``acc`` (n, 3): accelerometer *sample values*, not increments: specific force in m/s^2
  along the accelerometer's axes (or raw counts when ``counts``); row k is the reading at
  ``t_s[k]``, taken as the mean over (t_s[k-1], t_s[k]]: its increment is ``acc[k] * dt[k]``
  with ``dt = detect.sample_intervals(t_s)`` (the first interval is the median one);
- ``gyro`` (n, 3) or None: angular-rate sample values in rad/s (or counts), the same way;
- ``counts``: both sensors in raw counts (the methods fit the scale too);
- ``gravity_mps2``: the site's gravity |g| (given, or WGS-84 normal gravity at the latitude);
- ``latitude_deg``: the site's latitude (the Earth rate w_e [0, cos L, sin L] in ENU);
- ``intervals``: the static intervals (``detect.StaticInterval``: samples [start, stop),
  ``t_start_s`` the time before the first sample, ``t_end_s`` the last sample's time), in
  time order, the first one the log's opening rest;
- ``fixes``: {parameter name: value} asked for with ``--fix`` (``params``): a method holds
  them or refuses them by name;
- ``units``: the units as read (accelerometer, gyro), for messages;
- ``extras``: the extra parameters asked for with ``--extras``
  (``sysid.model.strapdown.EXTRAS``): the systematic methods estimate them, the pose method
  refuses them.

It returns a ``Calibration`` (``io.calibration``: the accelerometer triad in b, the gyro
triad and the body-frame gyro matrix M_g, one-sigmas, covariances, fit checks and its own
diagnostics; ``calibrate_log`` adds the detector's, the clock's and the units' to them), or
refuses with a one-line ``SysidError`` (``CalibrationError``). ``METHODS`` names each method's
function as ``"module:function"``, imported on first use (a filter or a graph library loads
only when asked for).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import import_module
from typing import TYPE_CHECKING

from sysid.model.errors import ConfigError

if TYPE_CHECKING:
    import numpy as np

    from sysid.fieldlogs.detect import StaticInterval
    from sysid.io.calibration import Calibration
    from sysid.model.frames import Array

#: The default: static poses (accelerometer norms) and the motions between them (gyro),
#: one joint least squares (``calibrate.pose``).
POSE = "pose"
#: method name -> "module:function", a ``Method``; the systematic family
#: (``fieldlogs.systematic``: the strapdown solution through the motions between the rests)
METHODS: dict[str, str] = {
    POSE: "sysid.fieldlogs.calibrate:pose",
    "systematic-batch": "sysid.fieldlogs.systematic:batch",
    "systematic-ekf": "sysid.fieldlogs.systematic:ekf",
    "systematic-graph": "sysid.fieldlogs.systematic:graph",
    "systematic-graph-incremental": "sysid.fieldlogs.systematic:graph_incremental",
}


@dataclass(frozen=True)
class LogData:
    """What a method calibrates from (module docstring)."""

    t_s: Array
    acc: Array
    gyro: Array | None
    counts: bool
    gravity_mps2: float
    latitude_deg: float
    intervals: list[StaticInterval]
    gaps: np.ndarray
    fixes: dict[str, float] = field(default_factory=dict)
    units: tuple[str, str] = ("m/s^2", "rad/s")
    extras: tuple[str, ...] = ()


Method = Callable[[LogData], "Calibration"]


def method_function(name: str) -> Method:
    """The function of method ``name``; refuses an unknown name."""
    if name not in METHODS:
        raise ConfigError(f"unknown calibrate-log method {name!r}; choose from "
                          f"{', '.join(METHODS)}")
    module, func = METHODS[name].split(":")
    fn: Method = getattr(import_module(module), func)
    return fn


__all__ = ["METHODS", "POSE", "LogData", "Method", "method_function"]
