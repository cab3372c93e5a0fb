"""What the stream guard reports, and the decoding of free-running counters.

``Fault`` is one detected fault (kind, where: input sample index, time, segment, axis; what
was seen), ``FaultReport`` the counts per kind with the first records of each; the kinds are
described in ``sysid.stream.guard``. ``counters_to_increments`` / ``CounterDecoder`` turn
free-running counter readings into pulse increments, modulo the counter's range.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from sysid.model.chunk import SessionMeta
from sysid.model.errors import SessionError
from sysid.model.frames import Array

#: Sidecar keys read by the guard.
COUNTER_BITS_KEY = "pulse_counter_bits"
ACCEL_RANGE_KEY = "accel_range_g"
GYRO_RANGE_KEY = "gyro_range_dps"

FAULT_KINDS = ("gap", "duplicate", "nonfinite", "counter_wrap", "saturated", "spike",
               "unsettled", "refused")
#: The statistic of each detector, recorded per segment in ``FaultReport.statistics``: the
#: largest time step in sample intervals (gaps), the largest spike score in robust sigmas, the
#: largest pulse as a share of the stated range (saturation), the settling score in sigmas.
DETECTOR_STATISTICS = ("gap_steps", "spike_z", "range_fraction", "settle_z")
AXES = ("acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z")


@dataclass
class Fault:
    """One detected fault. sample: index of its first sample in the input stream (0-based);
    t_s: that sample's time (NaN if it had none); segment: its segment id (-1 in a move);
    axis: one of ``AXES`` or None; count: samples concerned; detail: what was seen."""

    kind: str
    sample: int
    t_s: float
    segment: int
    axis: str | None = None
    count: int = 1
    detail: str = ""

    def __str__(self) -> str:
        where = f"sample {self.sample}" + (f"+{self.count - 1}" if self.count > 1 else "")
        t = "t ?" if math.isnan(self.t_s) else f"t {self.t_s:.6g} s"
        seg = "move" if self.segment < 0 else f"segment {self.segment}"
        axis = f", {self.axis}" if self.axis else ""
        return f"{self.kind}: {where} ({t}, {seg}{axis}): {self.detail}"


@dataclass
class FaultReport:
    """What the guard found. events/samples: per kind, the number of faults and of samples
    concerned (exact); faults: the first ``max_records`` faults of each kind; refused: segment
    id -> reason; trimmed: segment id -> samples trimmed from its head; rejected: segment id ->
    samples whose pulses were replaced; statistics: segment id -> each detector's statistic
    on it (``DETECTOR_STATISTICS``), whether or not it alarmed; notes: remarks that are not
    faults."""

    events: dict[str, int] = field(default_factory=lambda: dict.fromkeys(FAULT_KINDS, 0))
    samples: dict[str, int] = field(default_factory=lambda: dict.fromkeys(FAULT_KINDS, 0))
    faults: list[Fault] = field(default_factory=list)
    refused: dict[int, str] = field(default_factory=dict)
    trimmed: dict[int, int] = field(default_factory=dict)
    rejected: dict[int, int] = field(default_factory=dict)
    statistics: dict[int, dict[str, float]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    max_records: int = 100

    def add(self, fault: Fault) -> None:
        self.events[fault.kind] += 1
        self.samples[fault.kind] += fault.count
        if self.events[fault.kind] <= self.max_records:
            self.faults.append(fault)

    def __bool__(self) -> bool:
        """True when anything was found."""
        return any(self.events.values())

    def of_kind(self, kind: str) -> list[Fault]:
        return [f for f in self.faults if f.kind == kind]

    def summary(self) -> str:
        """One line: the counts per kind."""
        parts = [f"{self.events[k]} {k}" + (f" ({self.samples[k]} samples)"
                                             if self.samples[k] != self.events[k] else "")
                 for k in FAULT_KINDS if self.events[k]]
        return "stream guard: " + (", ".join(parts) if parts else "no faults")

    def format(self, max_lines: int = 20) -> str:
        """The summary, then one line per recorded fault (at most ``max_lines``)."""
        lines = [self.summary(), *(f"  {n}" for n in self.notes)]
        lines += [f"  {f}" for f in self.faults[:max_lines]]
        hidden = sum(self.events.values()) - min(len(self.faults), max_lines)
        if hidden > 0:
            lines.append(f"  ... and {hidden} more")
        return "\n".join(lines)

    def note(self) -> str:
        """What was found, for the message of a calibration that then fails: "" when the
        stream was clean, else " (summary; refused segment(s) id: reason; ...)"."""
        if not self:
            return ""
        text = self.summary()
        if self.refused:
            ids = sorted(self.refused)
            text += "; refused segment(s) " + "; ".join(f"{i}: {self.refused[i]}"
                                                        for i in ids[:3])
            text += f"; and {len(ids) - 3} more" if len(ids) > 3 else ""
        return f" ({text})"

    def to_dict(self, max_faults: int | None = None) -> dict[str, Any]:
        """JSON-safe; ``max_faults`` keeps only the first records (the counts stay exact)."""
        d = asdict(self)
        if max_faults is not None:
            d["faults"] = d["faults"][:max_faults]
        for k in ("refused", "trimmed", "rejected", "statistics"):
            d[k] = {str(i): v for i, v in d[k].items()}
        d["statistics"] = {i: {k: None if math.isnan(x) else x for k, x in v.items()}
                           for i, v in d["statistics"].items()}
        for f in d["faults"]:
            f["t_s"] = None if math.isnan(f["t_s"]) else f["t_s"]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FaultReport:
        d = dict(d)
        d["faults"] = [Fault(**{**f, "t_s": math.nan if f["t_s"] is None else f["t_s"]})
                       for f in d["faults"]]
        for k in ("refused", "trimmed", "rejected", "statistics"):
            d[k] = {int(i): v for i, v in d.get(k, {}).items()}
        d["statistics"] = {i: {k: math.nan if x is None else x for k, x in v.items()}
                           for i, v in d["statistics"].items()}
        return cls(**d)


# ---------------------------------------------------------------------------------- counters


def counters_to_increments(counts: ArrayLike, bits: int,
                           previous: ArrayLike | None = None) -> tuple[Array, np.ndarray]:
    """Pulse increments from free-running counters of ``bits`` bits (signed or unsigned).

    counts: counter readings, shape (n, m), integers; previous: the readings just before the
    first row, shape (m,); without it the first row's increments are NaN. An increment is
    the difference modulo 2^bits in [-2^(bits-1), 2^(bits-1)), exact as long as no counter
    moves by half its range between two readings. Returns (increments (n, m) float, wraps
    (n, m) bool: where the modular difference differs from the plain one).
    """
    if not (isinstance(bits, int | np.integer) and 2 <= bits <= 53):
        raise ValueError(f"counter bits must be an integer in [2, 53], got {bits!r}")
    c = np.asarray(counts, float)
    if c.ndim != 2:
        raise ValueError(f"counts must have shape (n, m), got {c.shape}")
    first = (np.full((1, c.shape[1]), np.nan) if previous is None
             else np.asarray(previous, float).reshape(1, -1))
    allc = np.vstack([first, c])
    known = np.isfinite(allc)
    if np.any(known & ((allc != np.round(allc)) | (np.abs(allc) >= 2.0**53))):
        i, j = np.argwhere(known & ((allc != np.round(allc)) | (np.abs(allc) >= 2.0**53)))[0]
        raise SessionError(f"counters: reading {float(allc[i, j])!r} (row {i - 1}, column {j}) is "
                           "not an integer count")
    raw = np.diff(allc, axis=0)
    mod, half = 2.0**bits, 2.0 ** (bits - 1)
    inc = np.mod(raw + half, mod) - half  # exact: every operand is an integer below 2^54
    wraps = np.isfinite(raw) & (inc != raw)
    return inc, wraps


class CounterDecoder:
    """``counters_to_increments`` over a stream: keeps the last reading between chunks."""

    def __init__(self, bits: int, previous: ArrayLike | None = None) -> None:
        counters_to_increments(np.zeros((0, 1)), bits)  # validates bits
        self.bits = int(bits)
        self.previous = None if previous is None else np.asarray(previous, float)

    def decode(self, counts: ArrayLike) -> tuple[Array, np.ndarray]:
        """Increments and wraps of the next rows (see ``counters_to_increments``)."""
        c = np.asarray(counts, float)
        if len(c) == 0:
            return c.copy(), np.zeros(c.shape, bool)
        inc, wraps = counters_to_increments(c, self.bits, self.previous)
        self.previous = c[-1].copy()
        return inc, wraps


# ---------------------------------------------------------------------------------- sidecar


def sidecar_key(meta: SessionMeta, key: str) -> float | None:
    """The guard's optional sidecar ``key`` (counter bits, ranges), validated: None when
    absent."""
    if key not in meta.extra:
        return None
    v = meta.extra[key]
    if key == COUNTER_BITS_KEY:
        if isinstance(v, int) and not isinstance(v, bool) and 2 <= v <= 53:
            return float(v)
        raise SessionError(f"sidecar: key {key!r}: must be an integer in [2, 53], found {v!r}")
    x = as_number(v)
    if x is None or not 0 < x <= 1e9:
        raise SessionError(f"sidecar: key {key!r}: must be a number > 0 (and <= 1e9), "
                           f"found {v!r}")
    return x


def as_number(v: Any) -> float | None:
    """A finite float from a JSON number, or None (booleans, huge integers, NaN, others)."""
    if not isinstance(v, int | float) or isinstance(v, bool):
        return None
    try:
        x = float(v)
    except OverflowError:  # an integer beyond the float range
        return None
    return x if math.isfinite(x) else None


__all__ = ["ACCEL_RANGE_KEY", "AXES", "COUNTER_BITS_KEY", "DETECTOR_STATISTICS", "FAULT_KINDS",
           "GYRO_RANGE_KEY", "CounterDecoder", "Fault", "FaultReport", "as_number",
           "counters_to_increments", "sidecar_key"]
