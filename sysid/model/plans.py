"""Test plans: TOML files (the repository's ``plans/`` folder, installed as the package data
``sysid.plans``), their geometry and the
information matrix of the norm observation (section 3, Tables 1 and 2).

A step is a static dwell, a rate run of the outer axis over whole revolutions, or a turn, at
commanded middle/inner angles (alpha, beta) and outer angle gamma (deg). A turn (the rotation
sequences of systematic calibration, e.g. PSINS's 19 positions) turns one axis by ``angle_deg``
(signed) at ``rate_dps`` (> 0) and then rests ``dwell_s``. Its ``axis`` is a fixture (IMU, k)
axis, ``x``, ``y``, ``z`` or ``-x``, ``-y``, ``-z``: an ideal rotation of the fixture about its own
axis, ``C_n_k(t) = C_n_k(start) R_axis(theta(t))`` (PSINS ``attrottt``); or a gimbal, ``outer``,
``middle``, ``inner``, whose angle changes by ``angle_deg``. A turn starts from the previous
step's attitude (the zero attitude for a first step), and the plan computes where it ends:
a turn step's alpha/beta/gamma are its rest's commanded angles (for an axis turn decomposed from
the attitude by ``ideal_gimbal_angles``), never given by hand (a TOML turn step may state them;
they are then checked against the turn's end).

``role`` says what the step is for: ``norm`` (Table 1), ``attitude`` (Table 2 statics),
``unify`` (Table 2 rate runs); every static step, turn rest and rate step enters the norm
observation whatever its role. ``starts_at_rest``: the session begins at rest at the first
step's attitude (no move into it), as PSINS's sequences do.
"""

from __future__ import annotations

import textwrap
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path

import numpy as np

from sysid.model.errors import PlanError
from sysid.model.frames import Array, exp_so3, log_so3
from sysid.model.observation import information
from sysid.model.turntable import (
    Turntable,
    ideal_gimbal_angles,
    ideal_outer_axis_k,
    ideal_up_k,
)
from sysid.model.units import ARCSEC, DEG

MODES = ("static", "rate", "turn")
ROLES = ("norm", "attitude", "unify")
#: Turn axes: the fixture's own axes (optionally signed) and the gimbals.
IMU_AXES = ("x", "y", "z", "-x", "-y", "-z")
GIMBALS = ("outer", "middle", "inner")
#: How close (deg) a turn step's stated angles must be to where the turn ends.
TURN_ANGLE_TOL_DEG = 1e-6


@dataclass(frozen=True)
class Step:
    """One plan step. Angles in deg; dwell_s for static steps and turn rests; rate_dps and
    revolutions for rate runs (duration = 360 revolutions / |rate_dps|); axis, angle_deg
    (signed) and rate_dps (> 0) for turns, whose alpha/beta/gamma are the rest's angles."""

    mode: str
    alpha_deg: float
    beta_deg: float
    gamma_deg: float = 0.0
    role: str = "norm"
    dwell_s: float = 10.0
    rate_dps: float = 0.0
    revolutions: int = 0
    axis: str = ""
    angle_deg: float = 0.0

    @property
    def duration_s(self) -> float:
        """Rate runs: the run; static steps: the dwell; turns: the turn at constant rate plus
        the rest (the simulator's rate profile adds rate / acceleration to the turn)."""
        if self.mode == "rate":
            return 360.0 * self.revolutions / abs(self.rate_dps)
        if self.mode == "turn":
            return abs(self.angle_deg) / self.rate_dps + self.dwell_s
        return self.dwell_s

    @property
    def turn_axis_k(self) -> Array:
        """The unit fixture axis (in k) of an IMU-axis turn, sign included, shape (3,)."""
        if self.axis not in IMU_AXES:
            raise ValueError(f"a turn about {self.axis!r} has no fixed fixture axis")
        u = np.zeros(3)
        u["xyz".index(self.axis[-1])] = -1.0 if self.axis.startswith("-") else 1.0
        return u

    @property
    def C_n_k(self) -> Array:
        """The attitude the step holds on an ideal turntable (a rate run's at its start),
        ``Rz(gamma) Rx(alpha) Ry(beta)``, shape (3, 3)."""
        return Turntable().C_n_k(self.gamma_deg * DEG, self.alpha_deg * DEG, self.beta_deg * DEG)

    def turn_start_deg(self) -> tuple[float, float, float]:
        """Where a turn starts: the commanded (gamma, alpha, beta), deg, from which it reaches
        its rest by turning its axis by angle_deg."""
        if self.axis in GIMBALS:
            back = np.array([self.gamma_deg, self.alpha_deg, self.beta_deg])
            back[GIMBALS.index(self.axis)] -= self.angle_deg
            return float(back[0]), float(back[1]), float(back[2])
        C0 = self.C_n_k @ exp_so3(-self.angle_deg * DEG * self.turn_axis_k)
        return tuple(float(a) / DEG for a in ideal_gimbal_angles(C0))  # type: ignore[return-value]

    def to_dict(self) -> dict:
        """The step's fields (a turn's computed angles among them, which parsing checks)."""
        return vars(self).copy()


@dataclass(frozen=True)
class Plan:
    name: str
    steps: tuple[Step, ...]
    description: str = ""
    source: str = ""
    starts_at_rest: bool = False

    def to_dict(self) -> dict:
        d = {"name": self.name, "description": self.description,
             "steps": [s.to_dict() for s in self.steps]}
        return {**d, "starts_at_rest": True} if self.starts_at_rest else d

    @classmethod
    def from_dict(cls, d: dict, source: str = "<dict>") -> Plan:
        return _parse(d, source)

    def scaled(self, dwell_s: float | None = None, revolutions: int | None = None) -> Plan:
        """The same positions with other dwell times (static steps and turn rests) or
        revolution counts."""
        steps = tuple(
            Step(**{**vars(s),
                    **({"dwell_s": dwell_s} if dwell_s is not None and s.mode != "rate" else {}),
                    **({"revolutions": revolutions}
                       if revolutions is not None and s.mode == "rate" else {})})
            for s in self.steps)
        return Plan(self.name, steps, self.description, self.source, self.starts_at_rest)

    def repeated(self, times: int) -> Plan:
        """The plan run ``times`` times in a row (for long-stream tests and benchmarks); a
        turn that no longer follows its own start is moved there first by the simulator."""
        return Plan(f"{self.name}x{times}", self.steps * times, self.description, self.source,
                    self.starts_at_rest)

    @property
    def static_steps(self) -> list[Step]:
        """The steps that hold an attitude at rest: static steps and turns (their rests)."""
        return [s for s in self.steps if s.mode in ("static", "turn")]

    @property
    def rate_steps(self) -> list[Step]:
        return [s for s in self.steps if s.mode == "rate"]

    @property
    def turn_steps(self) -> list[Step]:
        return [s for s in self.steps if s.mode == "turn"]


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
    steps: list[Step] = []
    for i, raw in enumerate(raw_steps, start=1):
        d = {**defaults, **raw}
        mode = d.get("mode")
        if mode not in MODES:
            raise PlanError(f"{source}: step {i}: mode must be one of {MODES}, got {mode!r}")
        role = d.get("role", "norm")
        if role not in ROLES:
            raise PlanError(f"{source}: step {i}: role must be one of {ROLES}, got {role!r}")
        try:
            if mode == "turn":
                step = _turn_step(d, raw, role, steps[-1] if steps else None)
            else:
                step = Step(mode=mode, role=role, alpha_deg=float(d["alpha_deg"]),
                            beta_deg=float(d["beta_deg"]),
                            gamma_deg=float(d.get("gamma_deg", 0.0)),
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
        if mode != "rate" and not step.dwell_s > 0:
            raise PlanError(f"{source}: step {i}: dwell_s must be > 0")
        steps.append(step)
    return Plan(str(data.get("name", Path(source).stem)), tuple(steps),
                str(data.get("description", "")), source, bool(data.get("starts_at_rest", False)))


def _turn_step(d: dict, raw: dict, role: str, previous: Step | None) -> Step:
    """A turn step from its fields ``d`` (defaults applied), its rest's angles computed from
    the previous step's attitude (zero for a first step) and checked against any the step
    itself states (``raw``). Raises ValueError (the parser adds the step number)."""
    axis = d["axis"]
    if axis not in IMU_AXES + GIMBALS:
        raise ValueError(f"a turn's axis must be one of {IMU_AXES + GIMBALS}, got {axis!r}")
    angle, rate = float(d["angle_deg"]), float(d["rate_dps"])
    if not (np.isfinite(angle) and angle != 0.0):
        raise ValueError(f"a turn needs a finite angle_deg != 0, got {angle:g}")
    if not (np.isfinite(rate) and rate > 0.0):
        raise ValueError(f"a turn needs rate_dps > 0 (the sign of angle_deg turns it the "
                         f"other way), got {rate:g}")
    start = (previous.gamma_deg, previous.alpha_deg, previous.beta_deg) if previous else \
        (0.0, 0.0, 0.0)
    if axis in GIMBALS:
        end = list(start)
        end[GIMBALS.index(axis)] += angle
        gamma, alpha, beta = end
    else:
        probe = Step("turn", 0.0, 0.0, axis=axis)
        C = previous.C_n_k if previous else np.eye(3)
        C = C @ exp_so3(angle * DEG * probe.turn_axis_k)
        gamma, alpha, beta = (float(a) / DEG for a in ideal_gimbal_angles(C))
    step = Step(mode="turn", role=role, alpha_deg=alpha, beta_deg=beta, gamma_deg=gamma,
                dwell_s=float(d.get("dwell_s", 10.0)), rate_dps=rate, axis=axis,
                angle_deg=angle)
    stated = {k: float(raw[k]) for k in ("gamma_deg", "alpha_deg", "beta_deg") if k in raw}
    if stated:
        given = Step("static", stated.get("alpha_deg", alpha), stated.get("beta_deg", beta),
                     stated.get("gamma_deg", gamma))
        off = np.linalg.norm(log_so3(given.C_n_k.T @ step.C_n_k)) / DEG
        if off > TURN_ANGLE_TOL_DEG:
            raise ValueError(f"the turn ends at alpha {alpha:.6f}, beta {beta:.6f}, gamma "
                             f"{gamma:.6f} deg, {off:.3g} deg from the angles stated")
    return step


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
        p = self.plan
        n_static = sum(s.mode == "static" for s in p.steps)
        turns = f", {len(p.turn_steps)} turns" if p.turn_steps else ""
        lines = [f"plan {p.name}: {len(p.steps)} steps "
                 f"({n_static} static, {len(p.rate_steps)} rate{turns}), "
                 f"{sum(s.duration_s for s in p.steps):.0f} s of dwells and runs"
                 + (", turns at constant rate" if turns else ""),
                 *textwrap.wrap("commanded gimbal angles in deg (alpha middle, beta inner, "
                                "gamma outer); the direction of up (dwells) or of the outer "
                                "axis (rate runs) in the fixture frame k and its angle to the "
                                "nearest icosahedron vertex, in deg; role: what the step is "
                                "for (norm: the paper's Table 1; attitude and unify: its Table "
                                "2 dwells and rate runs; every step enters the norm "
                                "observation)", 96),
                 f"{'#':>3} {'mode':6} {'role':8} {'alpha deg':>10} {'beta deg':>10} "
                 f"{'gamma deg':>9} {'direction in k':>33} {'vertex deg':>11}"]
        ups, axes = iter(zip(self.up_k, self.up_to_vertex_arcsec, strict=True)), iter(
            zip(self.axis_k, self.axis_to_vertex_arcsec, strict=True))
        for i, s in enumerate(self.plan.steps, start=1):
            d, dist = next(axes) if s.mode == "rate" else next(ups)
            turn = (f"  turn {s.axis} {s.angle_deg:+g} deg at {s.rate_dps:g} deg/s, rest "
                    f"{s.dwell_s:g} s" if s.mode == "turn" else "")
            lines.append(f"{i:>3} {s.mode:6} {s.role:8} {s.alpha_deg:>10.4f} {s.beta_deg:>10.4f} "
                         f"{s.gamma_deg:>9.2f} {d[0]:>+11.6f}{d[1]:>+11.6f}{d[2]:>+11.6f}"
                         f"{dist * ARCSEC / DEG:>12.4f}{turn}")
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
    """Directions of 'up' (static steps, turn rests) and of the rate axis (rate steps) in k,
    their distance to the nearest icosahedron vertex, and the information matrices of the norm
    observation."""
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
