"""The stream of samples every estimator consumes: chunks of session rows, and the session's
metadata (the sidecar). Data flows one way: source -> chunks -> segment statistics ->
estimator -> calibration.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sysid.model.errors import SessionError
from sysid.model.frames import Array
from sysid.model.sensors import PulseScale

STATIC, RATE, MOVE = 0, 1, 2
MODE_NAMES = ("static", "rate", "move")
MODE_CODES = {name: code for code, name in enumerate(MODE_NAMES)}

#: Session CSV columns, in file order.
COLUMNS = ("t_s", "segment", "mode", "outer_deg", "middle_deg", "inner_deg", "outer_rate_dps",
           "acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z")

SESSION_FORMAT = "sysid-session/1"
#: Optional sidecar keys stating the white-noise densities (SI units times sqrt(s)).
ACCEL_NOISE_KEY = "accel_noise_density_mps2_sqrt_s"
GYRO_NOISE_KEY = "gyro_noise_density_radps_sqrt_s"
#: Optional sidecar key: one-sigma scatter of the turntable's angular positions, rad.
TURNTABLE_ANGLE_SIGMA_KEY = "turntable_angle_sigma_rad"


@dataclass
class Chunk:
    """Consecutive samples of a session.

    t_s: sample end times, s, shape (n,), strictly increasing.
    segment: plan-step id per sample, -1 during moves, shape (n,) int64.
    mode: STATIC / RATE / MOVE codes, shape (n,) int8.
    outer_deg, middle_deg, inner_deg: commanded gimbal angles at the sample, deg, shape (n,).
    outer_rate_dps: commanded outer-axis rate, deg/s, shape (n,).
    acc, gyro: pulse increments counted over the sample interval, shape (n, 3).
    """

    t_s: Array
    segment: np.ndarray
    mode: np.ndarray
    outer_deg: Array
    middle_deg: Array
    inner_deg: Array
    outer_rate_dps: Array
    acc: Array
    gyro: Array

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    def __getitem__(self, index: slice | np.ndarray) -> Chunk:
        return Chunk(**{name: getattr(self, name)[index] for name in _FIELDS})

    @classmethod
    def from_columns(cls, columns: dict[str, np.ndarray]) -> Chunk:
        """Build from arrays keyed by the session's CSV column names (see ``COLUMNS``)."""
        missing = [c for c in COLUMNS if c not in columns]
        if missing:
            raise SessionError(f"stream: missing column(s) {', '.join(missing)}")
        mode = np.asarray(columns["mode"])
        if mode.dtype.kind in "US":
            codes = np.array([MODE_CODES.get(str(m), -1) for m in mode], dtype=np.int8)
            if np.any(codes < 0):
                bad = mode[codes < 0][0]
                raise SessionError(f"stream: column mode: unknown mode {bad!r}")
            mode = codes
        return cls(
            t_s=np.asarray(columns["t_s"], float),
            segment=np.asarray(columns["segment"], np.int64),
            mode=np.asarray(mode, np.int8),
            outer_deg=np.asarray(columns["outer_deg"], float),
            middle_deg=np.asarray(columns["middle_deg"], float),
            inner_deg=np.asarray(columns["inner_deg"], float),
            outer_rate_dps=np.asarray(columns["outer_rate_dps"], float),
            acc=np.column_stack([np.asarray(columns[f"acc_{a}"], float) for a in "xyz"]),
            gyro=np.column_stack([np.asarray(columns[f"gyro_{a}"], float) for a in "xyz"]),
        )

    def to_columns(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {
            "t_s": self.t_s, "segment": self.segment, "mode": self.mode,
            "outer_deg": self.outer_deg, "middle_deg": self.middle_deg,
            "inner_deg": self.inner_deg, "outer_rate_dps": self.outer_rate_dps,
        }
        for i, a in enumerate("xyz"):
            out[f"acc_{a}"] = self.acc[:, i]
        for i, a in enumerate("xyz"):
            out[f"gyro_{a}"] = self.gyro[:, i]
        return out


_FIELDS = tuple(Chunk.__dataclass_fields__)


def concat_chunks(chunks: Iterable[Chunk]) -> Chunk:
    chunks = list(chunks)
    if not chunks:
        raise SessionError("stream: no samples")
    return Chunk(**{name: np.concatenate([getattr(c, name) for c in chunks]) for name in _FIELDS})


def rechunk(chunks: Iterable[Chunk], size: int) -> Iterator[Chunk]:
    """Re-cut a stream into chunks of ``size`` samples (the last may be shorter)."""
    if size < 1:
        raise ValueError(f"chunk size must be >= 1, got {size}")
    buf: list[Chunk] = []
    n = 0
    for c in chunks:
        buf.append(c)
        n += len(c)
        while n >= size:
            whole = concat_chunks(buf)
            yield whole[:size]
            rest = whole[size:]
            buf, n = ([rest] if len(rest) else []), len(rest)
    if n:
        yield concat_chunks(buf)


@dataclass
class SessionMeta:
    """The sidecar ``NAME.json`` (format ``sysid-session/1``).

    latitude_deg, gravity_mps2 (local |g|, the accelerometer norm), sample_rate_hz, the pulse
    scale factors, optional plan (name or table) and description; ``extra`` keeps every other
    key so that nothing read is lost on writing.
    """

    latitude_deg: float
    gravity_mps2: float
    sample_rate_hz: float
    scale: PulseScale
    plan: Any = None
    description: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def latitude_rad(self) -> float:
        return float(np.deg2rad(self.latitude_deg))

    @property
    def stated_noise(self) -> tuple[float, float] | None:
        """(accel, gyro) white-noise densities if the sidecar states both, else None."""
        a, g = self.extra.get(ACCEL_NOISE_KEY), self.extra.get(GYRO_NOISE_KEY)
        if isinstance(a, int | float) and isinstance(g, int | float) and a > 0 and g > 0:
            return float(a), float(g)
        return None
