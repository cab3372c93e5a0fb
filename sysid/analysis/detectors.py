"""The stream guard's detectors measured by simulation: false alarms on clean sessions per
noise model, and detection of injected faults.

Each clean session is the paper's (section 4: 16 dwells of 10 s, 14 rate runs of 36 s at
100 Hz) with one noise model of ``NOISE_MODELS`` on top of its white noise; every segment's
detector statistics (``FaultReport.statistics``) and alarms are collected. A false alarm is a
segment of a clean session on which a detector reports a fault (or the guard refuses it); the
thresholds of ``StreamGuard`` are set from the statistics' distributions measured here
(``examples/guard_rates.py`` prints them). Injected faults (``FAULTS``) go into one segment of
a clean session; detected means the guard reports that kind of fault in that segment.

Detection against size (``detection_by_size``: one fault in every segment of a session;
``examples/guard_rates.py --tables spikes transients``, 4 sessions per model). The smallest
spike detected 99% of the time (and every larger one): 10 counts on the paper's sensors
(white, flicker, the random walks, temperature, Student-t: sigma floored at 1 count), 16 on
the 30x sensor and in dwells with 1e-4 s jitter, 512 with Student-t on the 30x sensor (whose
own tail reaches hundreds of counts: the threshold follows it). Not reached in rate runs with
jitter (the table's rate makes the gyro noise up to 6 counts, and one spike in every segment
feeds its tail fit: 84-89% from 256 counts; one spike per session: 19 of 20). The smallest
rate-run settling transient (tau 0.5 s) detected 99% of the time, in per-sample noise sigmas
(white and quantisation): 1 on the paper's sensors, 4 on the 30x sensor and with Student-t
on it, 8 with jitter; the 2-count transient of ``FAULTS`` is 1.9 sigmas of the 30x sensor's
accelerometer, detected in 25% (14 of 56): its threshold stays at the 1e-3 false-alarm rate.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypedDict, Unpack

import numpy as np

from sysid.model.chunk import MOVE, RATE, Chunk, SessionMeta
from sysid.model.earth import normal_gravity_mps2
from sysid.model.units import ARCSEC, DEG, DEG_PER_H
from sysid.stream.faults import ACCEL_RANGE_KEY, DETECTOR_STATISTICS, FaultReport
from sysid.stream.guard import StreamGuard
from sysid.stream.noise import NoiseSpec
from sysid.stream.simulate import paper2018_simulator

_G = normal_gravity_mps2(45 * DEG)
#: The paper's white noise: the sigma of a 10 s dwell mean (g) and of a 36 s run mean (deg/h).
PAPER_WHITE = (1e-5, 0.01)

#: Noise models: (white noise as (accel g, gyro deg/h) position sigmas, further NoiseSpec
#: fields in SI). "noisy" has 30x the paper's white noise, above the 1-count quantisation;
#: each drift is about the white noise of a position's mean over one segment (rate-rw: the
#: level of issue 13 at which the sigmas hold, rate-rw-x10 ten times it); jitter 1% of the
#: sample interval.
NOISE_MODELS: dict[str, tuple[tuple[float, float], dict[str, float]]] = {
    "white": (PAPER_WHITE, {}),
    "noisy": ((3e-4, 0.3), {}),
    "flicker": (PAPER_WHITE, {"accel_bias_instability_mps2": 1e-5 * _G,
                              "gyro_bias_instability_radps": 0.01 * DEG_PER_H}),
    "rate-rw": (PAPER_WHITE, {"accel_bias_rw_mps2_per_sqrt_s": 1.6e-7 * _G,
                              "gyro_bias_rw_radps_per_sqrt_s": 1.6e-4 * DEG_PER_H}),
    "rate-rw-x10": (PAPER_WHITE, {"accel_bias_rw_mps2_per_sqrt_s": 1.6e-6 * _G,
                                  "gyro_bias_rw_radps_per_sqrt_s": 1.6e-3 * DEG_PER_H}),
    "temperature": (PAPER_WHITE, {"temperature_rate_K_per_h": 10.0,
                                  "accel_temp_coeff_mps2_per_K": 2e-6 * _G,
                                  "gyro_temp_coeff_radps_per_K": 0.02 * DEG_PER_H}),
    "jitter": (PAPER_WHITE, {"sample_jitter_s": 1e-4}),
    "student-t3": (PAPER_WHITE, {"student_t_dof": 3.0}),
    #: heavy tails well above the quantisation: the spike threshold follows the tail
    "noisy-student-t3": ((3e-4, 0.3), {"student_t_dof": 3.0}),
}

#: Which fault kinds count as each detector's alarm.
DETECTOR_KINDS = {"gaps": ("gap",), "spikes": ("spike",), "saturation": ("saturated",),
                  "settling": ("unsettled",)}
#: The statistic behind each detector (``FaultReport.statistics``).
DETECTOR_STATISTIC = {"gaps": "gap_steps", "spikes": "spike_z", "saturation": "range_fraction",
                      "settling": "settle_z"}
#: What ``CleanRates`` keeps per segment: each statistic, and the spike test's threshold
#: (which follows the measured tail, ``sysid.stream.guard.spike_threshold``).
RECORDED = (*DETECTOR_STATISTICS, "spike_threshold")
#: Stated ranges for the sessions (so that the saturation test runs): 2 g and 50 deg/s.
RANGES = {ACCEL_RANGE_KEY: 2.0, "gyro_range_dps": 50.0}


def noise_spec(model: str) -> NoiseSpec:
    (accel_g, gyro_dph), others = NOISE_MODELS[model]
    return NoiseSpec.position_sigma(accel_g, 10.0, gyro_dph, 36.0, _G, **others)


def clean_session(model: str, rng: np.random.Generator) -> tuple[SessionMeta, Chunk]:
    """One simulated paper2018 session with the noise model, with the stated ranges."""
    sim = paper2018_simulator(rng, noise=noise_spec(model))
    meta = sim.meta
    meta = SessionMeta(**{**vars(meta), "extra": {**meta.extra, **RANGES}})
    return meta, sim.run()


class GuardOptions(TypedDict, total=False):
    """The ``StreamGuard`` settings a rate study may change (its keyword arguments)."""

    spike_sigma: float
    spike_window: int
    settle_sigma: float
    settle_sigma_rate: float
    max_rejected_fraction: float
    max_norm_error: float
    min_dwell_fraction: float
    counter_bits: int | None
    accel_range_g: float | None
    gyro_range_dps: float | None


def guard_report(meta: SessionMeta, chunk: Chunk, **options: Unpack[GuardOptions]) -> FaultReport:
    guard = StreamGuard(meta, max_records=10**6, **options)
    for _ in guard.filter([chunk]):
        pass
    return guard.report()


@dataclass
class CleanRates:
    """Per mode ("static", "rate"): segments seen, segments with an alarm per detector (and
    refused for any reason), and each statistic's values, one per segment."""

    segments: dict[str, int] = field(default_factory=lambda: {"static": 0, "rate": 0})
    alarms: dict[str, dict[str, int]] = field(default_factory=dict)
    values: dict[str, dict[str, list[float]]] = field(default_factory=dict)

    def add(self, report: FaultReport, modes: dict[int, str]) -> None:
        for seg, mode in modes.items():
            self.segments[mode] += 1
            alarms = self.alarms.setdefault(mode, dict.fromkeys([*DETECTOR_KINDS, "refused"], 0))
            kinds = {f.kind for f in report.faults if f.segment == seg}
            for det, which in DETECTOR_KINDS.items():
                alarms[det] += bool(kinds & set(which))
            alarms["refused"] += seg in report.refused
            values = self.values.setdefault(mode, {s: [] for s in RECORDED})
            for s in RECORDED:
                values[s].append(report.statistics.get(seg, {}).get(s, np.nan))

    def rate(self, detector: str, mode: str | None = None) -> tuple[int, int]:
        """(segments with an alarm, segments) of one mode or both."""
        modes = [mode] if mode else list(self.alarms)
        return (sum(self.alarms[m][detector] for m in modes),
                sum(self.segments[m] for m in modes))


def clean_rates(model: str, sessions: int, seed: int,
                **options: Unpack[GuardOptions]) -> CleanRates:
    """The guard's alarms and statistics over ``sessions`` clean sessions of ``model``."""
    out = CleanRates()
    for rng in np.random.default_rng(seed).spawn(sessions):
        meta, chunk = clean_session(model, rng)
        moving = chunk.mode == MOVE
        modes = {int(s): "rate" if m == RATE else "static"
                 for s, m in zip(chunk.segment[~moving], chunk.mode[~moving], strict=True)}
        out.add(guard_report(meta, chunk, **options), modes)
    return out


# -- injected faults ---------------------------------------------------------------------

Injector = Callable[[Chunk, np.ndarray, np.random.Generator, SessionMeta], Chunk]


def _spike(c: Chunk, rows: np.ndarray, rng: np.random.Generator, meta: SessionMeta) -> Chunk:
    """One sample of one axis off by 30 counts (3e-3 g or 25 arcsec in one sample)."""
    i, j = rng.choice(rows[30:-30]), rng.integers(6)
    (c.acc if j < 3 else c.gyro)[i, j % 3] += 30.0 * rng.choice([-1.0, 1.0])
    return c


def _gap(c: Chunk, rows: np.ndarray, rng: np.random.Generator, meta: SessionMeta) -> Chunk:
    """Five rows lost, their increments carried by the next sample (a counter read late)."""
    i = rng.choice(rows[30:-30])
    keep = np.ones(len(c), bool)
    keep[i:i + 5] = False
    c.acc[i + 5] += c.acc[i:i + 5].sum(axis=0)
    c.gyro[i + 5] += c.gyro[i:i + 5].sum(axis=0)
    return c[keep]


def _saturation(c: Chunk, rows: np.ndarray, rng: np.random.Generator,
                meta: SessionMeta) -> Chunk:
    """Twenty samples of one accelerometer axis at the stated range (a shock)."""
    i, j = rng.choice(rows[30:-30]), rng.integers(3)
    limit = meta.scale.accel_pps_per_g[j] * RANGES[ACCEL_RANGE_KEY] / meta.sample_rate_hz
    c.acc[i:i + 20, j] = np.round(limit)
    return c


def _transient(c: Chunk, rows: np.ndarray, rng: np.random.Generator,
               meta: SessionMeta) -> Chunk:
    """A settling transient at the segment's head: exponential, tau 0.5 s, on one axis, of
    amplitude 2 counts per sample (accelerometer, 1.9e-4 g) or 4 (gyro, 0.12 deg/s)."""
    j = rng.integers(6)
    t = np.arange(len(rows)) / meta.sample_rate_hz
    extra = (2.0 if j < 3 else 4.0) * rng.choice([-1.0, 1.0]) * np.exp(-t / 0.5)
    carried = np.diff(np.floor(rng.uniform() + np.cumsum(extra)), prepend=0.0)
    (c.acc if j < 3 else c.gyro)[rows, j % 3] += carried
    return c


#: Fault kind -> (injector, the fault kinds that count as detecting it).
FAULTS: dict[str, tuple[Injector, tuple[str, ...]]] = {
    "spike": (_spike, ("spike",)),
    "gap": (_gap, ("gap",)),
    "saturation": (_saturation, ("saturated",)),
    "transient": (_transient, ("unsettled",)),
}


def detection_rates(model: str, sessions: int, seed: int, **options: Unpack[GuardOptions]
                    ) -> dict[str, dict[str, tuple[int, int]]]:
    """fault -> mode -> (detected, injected): one fault per session per kind, into a random
    dwell and a random rate run."""
    out: dict[str, dict[str, tuple[int, int]]] = {
        f: {"static": (0, 0), "rate": (0, 0)} for f in FAULTS}
    for rng in np.random.default_rng(seed).spawn(sessions):
        meta, clean = clean_session(model, rng)
        for fault, (inject, kinds) in FAULTS.items():
            for mode, code in (("static", 0), ("rate", RATE)):
                segs = np.unique(clean.segment[clean.mode == code])
                seg = int(rng.choice(segs))
                c = Chunk(**{k: np.array(v, copy=True) for k, v in vars(clean).items()})
                rows = np.flatnonzero((c.segment == seg) & (c.mode != MOVE))
                report = guard_report(meta, inject(c, rows, rng, meta), **options)
                hit = any(f.segment == seg and f.kind in kinds for f in report.faults)
                d, n = out[fault][mode]
                out[fault][mode] = (d + hit, n + 1)
    return out


# -- detection against fault size ---------------------------------------------------------

#: (chunk, a segment's rows, rng, size, each axis's per-sample noise in counts (6,)): in place
SizedInjector = Callable[[Chunk, np.ndarray, np.random.Generator, float, np.ndarray], None]


def _sized_spike(c: Chunk, rows: np.ndarray, rng: np.random.Generator, size: float,
                 sigma: np.ndarray) -> None:
    """One sample of one random axis off by ``size`` counts (either sign)."""
    i, j = rng.choice(rows[30:-30]), rng.integers(6)
    (c.acc if j < 3 else c.gyro)[i, j % 3] += size * rng.choice([-1.0, 1.0])


def per_sample_sigma(meta: SessionMeta, noise: NoiseSpec) -> np.ndarray:
    """Each axis's per-sample noise, counts, shape (6,): the white noise and the 1/12 count^2
    of the carried quantisation fraction."""
    dt = 1.0 / meta.sample_rate_hz
    acc = noise.accel_density * np.sqrt(dt) * np.asarray(meta.scale.accel_pps_per_g) / _G
    gyro = noise.gyro_density * np.sqrt(dt) * np.asarray(meta.scale.gyro_pulses_per_arcsec) \
        / ARCSEC
    return np.sqrt(np.concatenate([acc, gyro]) ** 2 + 1.0 / 12.0)


def _sized_transient(c: Chunk, rows: np.ndarray, rng: np.random.Generator, size: float,
                     sigma: np.ndarray) -> None:
    """A settling transient at the segment's head on one random axis: exponential, tau 0.5 s,
    of amplitude ``size`` times that axis's per-sample noise (``per_sample_sigma``)."""
    j = rng.integers(6)
    amp = size * sigma[j]
    t = np.arange(len(rows)) * 0.01  # s, at the sessions' 100 Hz
    extra = amp * rng.choice([-1.0, 1.0]) * np.exp(-t / 0.5)
    carried = np.diff(np.floor(rng.uniform() + np.cumsum(extra)), prepend=0.0)
    (c.acc if j < 3 else c.gyro)[rows, j % 3] += carried


#: Sized fault -> (injector, the fault kinds that count as detecting it, the modes it goes into).
SIZED_FAULTS: dict[str, tuple[SizedInjector, tuple[str, ...], tuple[str, ...]]] = {
    # a spike beyond the stated range is rejected as saturated: detected all the same
    "spike": (_sized_spike, ("spike", "saturated"), ("static", "rate")),
    "transient": (_sized_transient, ("unsettled",), ("rate",)),
}


def detection_by_size(model: str, fault: str, sizes: list[float], sessions: int, seed: int,
                      **options: Unpack[GuardOptions]) -> dict[float, dict[str, tuple[int, int]]]:
    """size -> mode -> (detected, injected) of a sized fault (``SIZED_FAULTS``: a spike in
    counts, a transient in multiples of the per-sample noise): one fault into every segment of
    the fault's modes of each clean session (the segments' detections are independent but
    for the spike test's tail counts, which the spikes join)."""
    inject, kinds, modes = SIZED_FAULTS[fault]
    out = {s: {m: (0, 0) for m in modes} for s in sizes}
    for rng in np.random.default_rng(seed).spawn(sessions):
        meta, clean = clean_session(model, rng)
        sigma = per_sample_sigma(meta, noise_spec(model))
        for size in sizes:
            c = Chunk(**{k: np.array(v, copy=True) for k, v in vars(clean).items()})
            segs = {}
            for seg in np.unique(c.segment[c.mode != MOVE]).tolist():
                rows = np.flatnonzero((c.segment == seg) & (c.mode != MOVE))
                mode = "rate" if c.mode[rows[0]] == RATE else "static"
                if mode in modes:
                    inject(c, rows, rng, size, sigma)
                    segs[seg] = mode
            report = guard_report(meta, c, **options)
            hit = {f.segment for f in report.faults if f.kind in kinds}
            for seg, mode in segs.items():
                d, n = out[size][mode]
                out[size][mode] = (d + (seg in hit), n + 1)
    return out


def smallest_detected(rates: dict[float, dict[str, tuple[int, int]]], mode: str,
                      share: float = 0.99) -> float:
    """The smallest size detected in at least ``share`` of the injections in ``mode`` with
    every larger size detected as often; NaN when none is."""
    best = np.nan
    for size in sorted(rates, reverse=True):
        d, n = rates[size][mode]
        if n == 0 or d < share * n:
            break
        best = size
    return best


__all__ = ["DETECTOR_KINDS", "DETECTOR_STATISTIC", "FAULTS", "NOISE_MODELS", "RECORDED",
           "SIZED_FAULTS", "CleanRates", "clean_rates", "clean_session", "detection_by_size",
           "detection_rates", "guard_report", "noise_spec", "per_sample_sigma",
           "smallest_detected"]
