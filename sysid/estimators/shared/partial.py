"""Partial calibrations: NaN where the data cannot give a value yet, and the reason in
``diagnostics["unobservable"]`` (``Unobservable`` records), or the refusal when a complete
calibration was asked for."""

from __future__ import annotations

from typing import Any

from sysid.io.calibration import Calibration
from sysid.model.chunk import SessionMeta
from sysid.model.errors import CalibrationError
from sysid.model.sensors import TriadModel


def nan_calibration(method: str, meta: SessionMeta, diag: dict[str, Any],
                    why: dict[str, str]) -> Calibration:
    """A calibration with every value NaN and the reasons (what -> why) in
    ``diagnostics['unobservable']``."""
    cal = Calibration(method, TriadModel.unknown(), TriadModel.unknown(),
                      gravity_mps2=meta.gravity_mps2, diagnostics=diag)
    cal.set_unobservable(why)
    return cal


def finish_partial(cal: Calibration, why: dict[str, str], partial: bool) -> Calibration:
    """Record the reasons ``why`` (what -> why) in ``cal``; with ``partial=False`` any reason is
    a refusal instead (one CalibrationError joining them)."""
    if why and not partial:
        raise CalibrationError("; ".join(f"{k}: {v}" for k, v in why.items()))
    cal.set_unobservable(why)
    return cal
