"""The streaming plumbing the systematic estimators share: chunks in, rests and motions out,
the noise densities, options, and checkpoints (the chunks seen, replayed on restore)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from sysid.estimators.base import SegmentStreamMixin
from sysid.estimators.shared.noise import NOISE_SOURCES, noise_for
from sysid.estimators.shared.partial import nan_calibration
from sysid.estimators.systematic.result import PARAMETERS
from sysid.estimators.systematic.sequence import (
    RestMotionStream,
    Run,
    Sequence,
    Site,
    sequence_summary,
)
from sysid.io.calibration import Calibration
from sysid.model.chunk import Chunk, SessionMeta
from sysid.model.errors import CalibrationError, ConfigError
from sysid.model.frames import Array
from sysid.model.sensors import TriadModel
from sysid.model.strapdown import EXTRAS, Layout
from sysid.model.units import ARCSEC
from sysid.stream.segments import NoiseEstimate, SegmentStats


@dataclass(frozen=True)
class Chi2:
    """A fit's chi-square of whitened residuals and its degrees of freedom (``chi2_check``)."""

    chi2: float
    dof: int


@dataclass(frozen=True)
class SystematicOptions:
    """extras: the extra parameters estimated, by name (``sysid.model.strapdown.EXTRAS``);
    noise: where the white-noise densities come from (``auto``: the sidecar's when it states
    them, else the rests' scatter; ``data``; ``stated``)."""

    extras: tuple[str, ...] = ()
    noise: str = "auto"

    def __post_init__(self) -> None:
        object.__setattr__(self, "extras", Layout(tuple(self.extras)).extras)
        if self.noise not in NOISE_SOURCES:
            raise ConfigError(f"noise source must be one of {', '.join(NOISE_SOURCES)}, got "
                              f"{self.noise!r}")

    @property
    def layout(self) -> Layout:
        return Layout(self.extras)

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "extras": list(self.extras)}


#: Prior one-sigma of the first rest's attitude after the coarse alignment: tilt, tilt,
#: heading (rad), for the same estimators.
ATTITUDE_PRIOR_RAD = (1e-2, 1e-2, 0.1)


def prior_sigma(layout: Layout) -> Array:
    """Broad one-sigma prior of the calibration p (SI) for the estimators that start before
    the data determine everything (the filter, iSAM2): 1% scale and misalignment, 0.5 m/s^2
    and 0.6 deg/s of bias, 1e-4 /(m/s^2) of ka2, 0.2 m of lever arm, 50 ms of time offset. Its
    information is 1e-8 of what a navigation-grade sequence gives."""
    s = np.concatenate([np.full(6, 1e-2), np.full(3, 0.5), np.full(9, 1e-2), np.full(3, 1e-2)])
    extra = {"quadratic": np.full(3, 1e-4), "lever_arms": np.full(6, 0.2),
             "time_offset": np.full(1, 0.05)}
    return np.concatenate([s, *[extra[e] for e in layout.extras]])


#: A parameter whose sigma is above this fraction of its broad prior (``prior_sigma``) is
#: not determined by the data: a noise-level column of the normal matrix is not singular, but
#: its sigma is of the size of the parameter itself (a lever arm of 1 m).
UNSEEN_FRACTION = 0.5


def parse_extras(text: str | None) -> tuple[str, ...]:
    """``quadratic,lever_arms`` -> ('quadratic', 'lever_arms'); '-' for '_' is accepted."""
    if not text:
        return ()
    names = tuple(x.strip().replace("-", "_") for x in text.split(",") if x.strip())
    bad = [n for n in names if n not in EXTRAS]
    if bad:
        raise ConfigError(f"unknown extra(s) {', '.join(map(repr, bad))}; choose from "
                          f"{', '.join(EXTRAS)}")
    return names


def densities(noise: NoiseEstimate, meta: SessionMeta) -> tuple[Array, Array]:
    """(ARW rad/sqrt(s), VRW m/s/sqrt(s)) per axis from a per-sample noise in counts^2."""
    dt = 1.0 / meta.sample_rate_hz
    k_a = meta.scale.accel_pps_per_g / meta.gravity_mps2
    k_g = meta.scale.gyro_pulses_per_arcsec / ARCSEC
    return (np.sqrt(noise.gyro_var) / k_g / np.sqrt(dt),
            np.sqrt(noise.acc_var) / k_a / np.sqrt(dt))


class SystematicStream(SegmentStreamMixin):
    """Chunks -> runs of rest and motion samples (``on_run``, by subclasses) and the
    completed segments' statistics (for the noise and the plausibility checks)."""

    name = "systematic"
    stated_names = PARAMETERS
    #: the runner feeds the samples (``runner.run_on_segments``), not segment statistics
    needs_samples = True

    def __init__(self, meta: SessionMeta, extras: tuple[str, ...] | list[str] = (),
                 noise: str = "auto") -> None:
        self.options = SystematicOptions(tuple(extras), noise)
        self.layout = self.options.layout
        self._init_stream(meta)
        self._runs = RestMotionStream(meta)
        self.sequence = Sequence()
        self._chunks: list[Chunk] = []  # the stream seen: a checkpoint replays it

    def update(self, chunk: Chunk) -> list[SegmentStats]:
        self._chunks.append(chunk)
        done = super().update(chunk)
        for run in self._runs.update(chunk):
            self._feed(run)
        return done

    def finish(self) -> list[SegmentStats]:
        done = super().finish()
        for run in self._runs.finish():
            self._feed(run)
        return done

    def update_segment(self, seg: SegmentStats) -> None:
        raise ConfigError(f"{self.name} needs the samples, not a segment's statistics")

    def _on_segment(self, seg: SegmentStats) -> None:
        """Segment statistics only feed the noise estimate and the checks."""

    def _feed(self, run: Run) -> None:
        self.sequence.add(run)
        self.on_run(run)

    def on_run(self, run: Run) -> None:
        """A run of ready samples (the filter steps through them as they come)."""

    def site(self) -> Site:
        """Gravity, Earth rate, the noise densities (``options.noise``) and, for whole pulse
        counts (every segment's, ``SegmentStats.quantised``), the counters' rounding."""
        arw, vrw = densities(noise_for(self.segments, self.meta, self.options.noise), self.meta)
        quantised = bool(self.segments) and all(s.quantised for s in self.segments)
        return Site.of(self.meta, arw, vrw, quantised)

    def not_determined(self, exc: CalibrationError) -> Calibration:
        """The estimate while the rests so far do not determine every parameter (or a fit
        refused): NaN, the refusal as the reason; the runner refuses a final estimate with it."""
        return nan_calibration(self.name, self.meta, {"systematic": {"sequence": sequence_summary(
            self.sequence)}}, {"sensors": str(exc)})

    def mark_unseen(self, cal: Calibration, cov: Array) -> Calibration:
        """``cal`` with the parameters the data do not determine (sigma above
        ``UNSEEN_FRACTION`` of ``prior_sigma``) reported unobservable by name and their
        sensor's values NaN; the runner refuses a final estimate with them."""
        prior = prior_sigma(self.layout)
        sigma = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        names = [n for n, s, q in zip(self.layout.names(), sigma, prior, strict=True)
                 if s > UNSEEN_FRACTION * q]
        if not names:
            return cal
        cal.set_unobservable({n: f"the sequence so far does not determine it (sigma {s:.2g} "
                                 f"SI, above {UNSEEN_FRACTION:g} of a plausible {q:.2g})"
                              for n, s, q in zip(self.layout.names(), sigma, prior, strict=True)
                              if n in names})
        if any(n.split(".")[1][:2] in ("dK", "yx", "zx", "zy", "bx", "by", "bz")
               for n in names if n.startswith("accel.")):
            cal.accel = TriadModel.unknown()
        if any(n.startswith("gyro.") for n in names):
            cal.gyro = TriadModel.unknown()
            cal.gyro_matrix = np.full((3, 3), np.nan)
        return cal

    def get_state(self) -> dict[str, Any]:
        from sysid.io.session import meta_to_dict

        return {"method": self.name, "meta": meta_to_dict(self.meta),
                "options": self.options.to_dict(),
                "chunks": [{k: np.asarray(getattr(c, k)).tolist() for k in CHUNK_FIELDS}
                           for c in self._chunks]}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> Any:
        from sysid.io.session import meta_from_dict

        o = state["options"]
        est = cls(meta_from_dict(state["meta"], "<state>"), tuple(o["extras"]), o["noise"])
        for c in state["chunks"]:
            est.update(Chunk(**{k: np.asarray(v) for k, v in c.items()}))
        return est


CHUNK_FIELDS = ("t_s", "segment", "mode", "outer_deg", "middle_deg", "inner_deg",
                "outer_rate_dps", "acc", "gyro")


class SolvedOnDemand(SystematicStream):
    """A systematic estimator that solves at ``estimate()``: once per completed rest (a rate
    run after the last rest completes a segment but adds nothing to the fit), each solve from
    the last one's calibration ``last_p`` (SI; an estimate after every rest starts near the
    answer). Subclasses implement ``_solve``."""

    #: each estimate solves every rest so far again (the rerun log thins them: viz.logger)
    resolves_on_estimate = True

    def __init__(self, meta: SessionMeta, extras: tuple[str, ...] | list[str] = (),
                 noise: str = "auto") -> None:
        super().__init__(meta, extras, noise)
        self.last_p: Array | None = None

    def estimate(self, body: bool = True) -> Calibration:
        return self._solve_once((), self._solve, progress=len(self.sequence.rests))

    def start(self) -> Array:
        """Where the next solve starts: the last solution, else the nominal sensor."""
        return np.array(self.last_p) if self.last_p is not None else np.zeros(self.layout.size)

    def _solve(self) -> Calibration:  # pragma: no cover - overridden
        raise NotImplementedError
