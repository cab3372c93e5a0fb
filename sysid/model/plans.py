"""Test plans: TOML files (the repository's ``plans/`` folder, installed as the package data
``sysid.plans``), their geometry and the
information matrix of the norm observation (section 3, Tables 1 and 2).

A step is a static dwell or a rate run of the outer axis over whole revolutions, at commanded
middle/inner angles (alpha, beta) and outer angle gamma (deg). ``role`` says what the step is
for: ``norm`` (Table 1), ``attitude`` (Table 2 statics), ``unify`` (Table 2 rate runs); every
static and rate step enters the norm observation whatever its role.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path

import numpy as np

from sysid.model.errors import PlanError
from sysid.model.frames import Array
from sysid.model.observation import information
from sysid.model.turntable import ideal_outer_axis_k, ideal_up_k
from sysid.model.units import ARCSEC, DEG

MODES = ("static", "rate")
ROLES = ("norm", "attitude", "unify")


@dataclass(frozen=True)
class Step:
    """One plan step. Angles in deg; dwell_s for static steps; rate_dps and revolutions for
    rate runs (duration = 360 revolutions / |rate_dps|)."""

    mode: str
    alpha_deg: float
    beta_deg: float
    gamma_deg: float = 0.0
    role: str = "norm"
    dwell_s: float = 10.0
    rate_dps: float = 0.0
    revolutions: int = 0

    @property
    def duration_s(self) -> float:
        if self.mode == "rate":
            return 360.0 * self.revolutions / abs(self.rate_dps)
        return self.dwell_s


@dataclass(frozen=True)
class Plan:
    name: str
    steps: tuple[Step, ...]
    description: str = ""
    source: str = ""

    def to_dict(self) -> dict:
        return {"name": self.name, "description": self.description,
                "steps": [vars(s).copy() for s in self.steps]}

    @classmethod
    def from_dict(cls, d: dict, source: str = "<dict>") -> Plan:
        return _parse(d, source)

    def scaled(self, dwell_s: float | None = None, revolutions: int | None = None) -> Plan:
        """The same positions with other dwell times or revolution counts."""
        steps = tuple(
            Step(**{**vars(s),
                    **({"dwell_s": dwell_s} if dwell_s is not None and s.mode == "static" else {}),
                    **({"revolutions": revolutions}
                       if revolutions is not None and s.mode == "rate" else {})})
            for s in self.steps)
        return Plan(self.name, steps, self.description, self.source)

    def repeated(self, times: int) -> Plan:
        """The plan run ``times`` times in a row (for long-stream tests and benchmarks)."""
        return Plan(f"{self.name}x{times}", self.steps * times, self.description, self.source)

    @property
    def static_steps(self) -> list[Step]:
        return [s for s in self.steps if s.mode == "static"]

    @property
    def rate_steps(self) -> list[Step]:
        return [s for s in self.steps if s.mode == "rate"]


def _shipped() -> dict[str, Traversable]:
    """The plans shipped as package data (``sysid.plans``), by name."""
    files = resources.files("sysid.plans").iterdir()
    return {f.name.removesuffix(".toml"): f for f in files if f.name.endswith(".toml")}


def available_plans() -> list[str]:
    """Names of the shipped plans, sorted."""
    return sorted(_shipped())


def load_plan(name_or_path: str | Path) -> Plan:
    """Load a plan by name (one shipped in the package, ``sysid plan list``) or by path to a
    TOML file."""
    path: Path | Traversable = Path(name_or_path)
    if not Path(name_or_path).suffix:
        shipped = _shipped()
        if str(name_or_path) not in shipped:
            raise PlanError(f"plan {str(name_or_path)!r} not found (available: "
                            f"{', '.join(sorted(shipped))}; or give a path to a .toml file)")
        path = shipped[str(name_or_path)]
    elif not Path(name_or_path).is_file():
        raise PlanError(f"plan file {str(name_or_path)!r} not found")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise PlanError(f"{path}: not a valid TOML plan: {exc}") from None
    return _parse(data, str(path))


def _parse(data: dict, source: str) -> Plan:
    defaults = data.get("defaults", {})
    raw_steps = data.get("steps")
    if not isinstance(raw_steps, list) or not raw_steps:
        raise PlanError(f"{source}: no steps")
    steps = []
    for i, raw in enumerate(raw_steps, start=1):
        d = {**defaults, **raw}
        mode = d.get("mode")
        if mode not in MODES:
            raise PlanError(f"{source}: step {i}: mode must be one of {MODES}, got {mode!r}")
        role = d.get("role", "norm")
        if role not in ROLES:
            raise PlanError(f"{source}: step {i}: role must be one of {ROLES}, got {role!r}")
        try:
            step = Step(mode=mode, role=role, alpha_deg=float(d["alpha_deg"]),
                        beta_deg=float(d["beta_deg"]), gamma_deg=float(d.get("gamma_deg", 0.0)),
                        dwell_s=float(d.get("dwell_s", 10.0)),
                        rate_dps=float(d.get("rate_dps", 0.0)) if mode == "rate" else 0.0,
                        revolutions=int(d.get("revolutions", 1)) if mode == "rate" else 0)
        except KeyError as exc:
            raise PlanError(f"{source}: step {i}: missing {exc.args[0]}") from None
        except (TypeError, ValueError) as exc:
            raise PlanError(f"{source}: step {i}: {exc}") from None
        if mode == "rate" and (step.rate_dps == 0 or step.revolutions < 1):
            raise PlanError(f"{source}: step {i}: a rate run needs rate_dps != 0 and "
                            "revolutions >= 1")
        if mode == "static" and step.dwell_s <= 0:
            raise PlanError(f"{source}: step {i}: dwell_s must be > 0")
        steps.append(step)
    return Plan(str(data.get("name", Path(source).stem)), tuple(steps),
                str(data.get("description", "")), source)


def icosahedron_vertices() -> Array:
    """The 12 unit vertices (+-m, 0, +-n), (0, +-n, +-m), (+-n, +-m, 0), shape (12, 3)."""
    m = np.sqrt(50 - 10 * np.sqrt(5)) / 10
    n = np.sqrt(50 + 10 * np.sqrt(5)) / 10
    v = []
    for s1 in (1, -1):
        for s2 in (1, -1):
            v += [(s1 * m, 0, s2 * n), (0, s1 * n, s2 * m), (s1 * n, s2 * m, 0)]
    return np.array(v, dtype=float)


@dataclass
class PlanReport:
    """Geometry of a plan on an ideal turntable and the information of the norm observation
    (unit noise per position, nominal sensor). Directions in k, shape (n, 3)."""

    plan: Plan
    up_k: Array
    axis_k: Array
    up_to_vertex_arcsec: Array
    axis_to_vertex_arcsec: Array
    accel_information: Array = field(repr=False)
    gyro_information: Array = field(repr=False)

    @staticmethod
    def _summary(info: Array) -> tuple[float, float, int]:
        if info.size == 0:
            return 0.0, np.inf, 0
        ev = np.linalg.eigvalsh(info)
        rank = int(np.sum(ev > ev.max() * 1e-10)) if ev.max() > 0 else 0
        cond = ev.max() / ev.min() if ev.min() > ev.max() * 1e-12 else np.inf
        return float(np.prod(ev)), float(cond), rank

    def format(self) -> str:
        lines = [f"plan {self.plan.name}: {len(self.plan.steps)} steps "
                 f"({len(self.plan.static_steps)} static, {len(self.plan.rate_steps)} rate), "
                 f"{sum(s.duration_s for s in self.plan.steps):.0f} s of dwells and runs",
                 f"{'#':>3} {'mode':6} {'role':8} {'alpha':>10} {'beta':>10} {'gamma':>8} "
                 f"{'direction in k (up or outer axis)':>34} {'to vertex':>10}"]
        ups, axes = iter(zip(self.up_k, self.up_to_vertex_arcsec, strict=True)), iter(
            zip(self.axis_k, self.axis_to_vertex_arcsec, strict=True))
        for i, s in enumerate(self.plan.steps, start=1):
            d, dist = next(ups) if s.mode == "static" else next(axes)
            lines.append(f"{i:>3} {s.mode:6} {s.role:8} {s.alpha_deg:>10.4f} {s.beta_deg:>10.4f} "
                         f"{s.gamma_deg:>8.2f} {d[0]:>+11.6f}{d[1]:>+11.6f}{d[2]:>+11.6f}  "
                         f"{dist:>8.2f}\"")
        for name, info in (("accelerometer", self.accel_information),
                           ("gyro", self.gyro_information)):
            det, cond, rank = self._summary(info)
            lines.append(f"{name} norm-observation information (9 parameters, unit noise): "
                         f"rank {rank}/9, det {det:.3e}, condition number {cond:.3e}")
        return "\n".join(lines)


def _vertex_distance_arcsec(d: Array) -> Array:
    if len(d) == 0:
        return np.zeros(0)
    cos = np.clip(d @ icosahedron_vertices().T, -1.0, 1.0).max(axis=1)
    return np.arccos(cos) / ARCSEC


def check_plan(plan: Plan) -> PlanReport:
    """Directions of 'up' (static steps) and of the rate axis (rate steps) in k, their distance
    to the nearest icosahedron vertex, and the information matrices of the norm observation."""
    st, rt = plan.static_steps, plan.rate_steps
    up = (ideal_up_k(np.array([s.alpha_deg for s in st]) * DEG,
                     np.array([s.beta_deg for s in st]) * DEG) if st else np.zeros((0, 3)))
    ax = (ideal_outer_axis_k(np.array([s.alpha_deg for s in rt]) * DEG,
                             np.array([s.beta_deg for s in rt]) * DEG) if rt else np.zeros((0, 3)))
    p0 = np.zeros(9)
    info_a = information(p0, up, np.ones_like(up)) if st else np.zeros((9, 9))
    info_g = information(p0, ax, np.ones_like(ax)) if rt else np.zeros((9, 9))
    return PlanReport(plan, up, ax, _vertex_distance_arcsec(up), _vertex_distance_arcsec(ax),
                      info_a, info_g)
