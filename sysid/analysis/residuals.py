"""How a calibration fits the session it came from: the norm residual of every segment, and the
estimate's convergence over the segments (what ``sysid report`` draws).

Residual (eqs 3, 4): a dwell's ``|T_a^-1 (N_a - b_a)| - g`` (in ug, of 1 g) and a rate run's
``|T_g^-1 (N_g - b_g)| - |w_T + w_e sin L|`` (deg/h), N the segment's mean output, each with
the one-sigma its noise gives (the same noise model the estimators weight with). Convergence:
the method run again on the session, the estimate taken after every completed segment (the
sensors' alone until the rate runs give the body frame too).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from sysid.io.calibration import PARAMETER_NAMES, Calibration
from sysid.model.chunk import RATE, STATIC, Chunk, SessionMeta
from sysid.model.earth import rate_norm
from sysid.model.errors import CalibrationError
from sysid.model.frames import Array
from sysid.model.observation import residual_variance
from sysid.model.units import DEG, DEG_PER_H
from sysid.stream.segments import SegmentStats, segment_stats

MICRO_G = 1e-6


@dataclass
class SegmentResiduals:
    """Per-segment norm residuals: segment ids (n,), modes (n,), the residual (n,) in ug for
    dwells and deg/h for rate runs, its one-sigma (n,) in the same units, and the segment's
    end time (n,) s."""

    segment: np.ndarray
    mode: np.ndarray
    residual: Array
    sigma: Array
    t_end_s: Array


def segment_residuals(cal: Calibration, segs: list[SegmentStats], meta: SessionMeta
                      ) -> SegmentResiduals:
    """The norm residuals of ``segs`` (dwells and rate runs) under ``cal`` (module docstring);
    the noise is the estimators' (``noise_for``, source ``auto``): the sidecar's stated
    densities when it has them, else the segments' own, with the sample-time jitter the
    segments show."""
    from sysid.estimators.shared.noise import noise_for

    noise = noise_for(segs, meta, "auto")
    keep = [s for s in segs if s.mode in (STATIC, RATE)]
    res, sig = np.zeros(len(keep)), np.zeros(len(keep))
    for k, s in enumerate(keep):
        if s.mode == STATIC:
            x, var, triad = s.acc_mean_mps2(meta), noise.acc_mean_var(s, meta), cal.accel
            r0, unit = meta.gravity_mps2, meta.gravity_mps2 * MICRO_G
        else:
            x, var, triad = s.gyro_mean_radps(meta), noise.gyro_mean_var(s, meta), cal.gyro
            r0, unit = float(rate_norm(np.array(s.rate_dps * DEG), meta.latitude_rad)), DEG_PER_H
        p = triad.to_vector()
        res[k] = (np.linalg.norm(triad.compensate(x)) - r0) / unit
        sig[k] = float(np.sqrt(residual_variance(p, x[None], var[None])[0])) / unit
    return SegmentResiduals(np.array([s.segment for s in keep], np.int64),
                            np.array([s.mode for s in keep], np.int8), res, sig,
                            np.array([s.t_end_s for s in keep]))


def session_segments(chunks: Iterable[Chunk], meta: SessionMeta) -> list[SegmentStats]:
    """The segment statistics of a session's rows (every segment, moves excluded)."""
    return segment_stats(chunks, meta.sample_rate_hz)


@dataclass
class Convergence:
    """The estimate after each completed segment: the segments' ids (m,), end times (m,) s,
    and per parameter (``PARAMETER_NAMES``) the values and sigmas (m,) in document units (NaN
    while not observable)."""

    segment: np.ndarray
    t_end_s: Array
    values: dict[str, Array]
    sigmas: dict[str, Array]


def convergence(method: str, meta: SessionMeta, chunks: Iterable[Chunk],
                **options: object) -> Convergence:
    """Run ``method`` on the session's chunks and keep its estimate after every segment
    (module docstring); ``options`` go to ``sysid.estimators.make_estimator``."""
    from sysid.estimators import make_estimator
    from sysid.estimators.runner import run_estimator

    est = make_estimator(method, meta, **options)
    seg_ids: list[int] = []
    ends: list[float] = []
    vals: dict[str, list[float]] = {n: [] for n in PARAMETER_NAMES}
    sigs: dict[str, list[float]] = {n: [] for n in PARAMETER_NAMES}

    def tap(e: Any, seg: SegmentStats) -> None:
        cal = _estimate(e)
        v = cal.values() if cal is not None else {}
        s = cal.sigmas() if cal is not None else {}
        seg_ids.append(int(seg.segment))
        ends.append(float(seg.t_end_s))
        for n in PARAMETER_NAMES:
            vals[n].append(float(v.get(n, np.nan)))
            sigs[n].append(float(s.get(n, np.nan)))

    run_estimator(est, chunks, on_segment=tap, final=False)
    return Convergence(np.array(seg_ids, np.int64), np.array(ends),
                       {n: np.array(x) for n, x in vals.items()},
                       {n: np.array(x) for n, x in sigs.items()})


def _estimate(est: Any) -> Calibration | None:
    """The estimate so far: with the body frame once the rate runs give it, the sensors' alone
    before, None while even those are not observable."""
    for body in (True, False):
        try:
            return est.estimate(body=body)
        except CalibrationError:
            continue
    return None


__all__ = ["Convergence", "SegmentResiduals", "convergence", "segment_residuals",
           "session_segments"]
