"""Gravity and Earth rate at a latitude (n = East-North-Up)."""

from __future__ import annotations

import numpy as np

from sysid.model.frames import Array
from sysid.model.units import EARTH_RATE_RADPS

_GE = 9.7803253359  # WGS-84 normal gravity at the equator, m/s^2
_K = 0.00193185265241  # Somigliana constant
_E2 = 0.00669437999013  # first eccentricity squared


def normal_gravity_mps2(latitude_rad: float, height_m: float = 0.0) -> float:
    """WGS-84 normal gravity (Somigliana) with the free-air height correction, m/s^2."""
    s2 = np.sin(latitude_rad) ** 2
    g0 = _GE * (1.0 + _K * s2) / np.sqrt(1.0 - _E2 * s2)
    return float(g0 - 3.086e-6 * height_m)


def earth_rate_n(latitude_rad: float) -> Array:
    """Earth rotation rate in n (ENU), rad/s: ``w_e [0, cos L, sin L]``."""
    return EARTH_RATE_RADPS * np.array([0.0, np.cos(latitude_rad), np.sin(latitude_rad)])


def rate_norm(rate: Array, latitude_rad: float) -> Array:
    """Norm of the mean rate over whole outer revolutions: |w_T + w_e sin L| (rad/s), for the
    commanded outer rate ``rate`` (rad/s, any shape)."""
    return np.abs(rate + earth_rate_n(latitude_rad)[2])
