"""The turntable + SIMU simulator: a plan and a truth in, a session out, as a stream of chunks.

Every sample is the integral of the sensor model over its interval: exact for dwells and for
the constant-rate outer axis (closed-form integral of the rotating Earth rate and gravity), and
to second order in the sample interval during moves, whose samples are labelled ``move``.
The sensor noise is a ``NoiseSpec`` (sysid.stream.noise): white noise as a density (SI units
times sqrt(s); ``NoiseSpec.position_sigma`` converts the paper's reading, the sigma of one
position's mean), bias instability, rate random walk, temperature drift, sample-time jitter and
heavy tails. Pulses are quantised to
integers with the fraction carried, as real counters do.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from sysid.model.chunk import (
    ACCEL_NOISE_KEY,
    GYRO_NOISE_KEY,
    MOVE,
    RATE,
    STATIC,
    TURNTABLE_ANGLE_SIGMA_KEY,
    Chunk,
    SessionMeta,
    concat_chunks,
    rechunk,
)
from sysid.model.earth import earth_rate_n, normal_gravity_mps2
from sysid.model.errors import ConfigError
from sysid.model.frames import Array, exp_so3, log_so3, lower_times_rotation, rot_z
from sysid.model.plans import Plan, Step, load_plan
from sysid.model.sensors import ImuModel, PulseScale, TriadModel
from sysid.model.turntable import Turntable, TurntableErrors
from sysid.model.units import ARCMIN, DEG, DEG_PER_H
from sysid.stream.noise import NoiseSource, NoiseSpec

if TYPE_CHECKING:
    from sysid.io.calibration import Calibration

__all__ = ["NoiseSpec", "SimConfig", "Simulator", "paper2018_config", "paper2018_simulator",
           "paper2018_truth"]


@dataclass(frozen=True)
class SimConfig:
    """Simulation settings. Angles in rad unless named otherwise; lever arm in k, m."""

    sample_rate_hz: float = 100.0
    latitude_deg: float = 45.0
    gravity_mps2: float | None = None  # None: WGS-84 normal gravity at the latitude
    noise: NoiseSpec = NoiseSpec()
    quantise: bool = True
    scale: PulseScale = field(default_factory=PulseScale)
    lever_arm_k_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    slew_rate_dps: float = 30.0
    slew_accel_dps2: float = 30.0
    settle_s: float = 0.5

    def __post_init__(self) -> None:
        checks = (("sample_rate_hz", self.sample_rate_hz, 0.0, 1e5, "Hz", False),
                  ("latitude_deg", self.latitude_deg, -90.0, 90.0, "deg", True),
                  ("slew_rate_dps", self.slew_rate_dps, 0.0, math.inf, "deg/s", False),
                  ("slew_accel_dps2", self.slew_accel_dps2, 0.0, math.inf, "deg/s^2", False))
        for name, v, lo, hi, unit, closed in checks:  # closed: lo itself allowed
            if not (math.isfinite(v) and (lo <= v <= hi if closed else lo < v <= hi)):
                span = f"[{lo:g}, {hi:g}]" if closed else f"({lo:g}, {hi:g}]"
                raise ConfigError(f"simulator: {name} must be in {span} {unit}, got {v:g}")
        if not (math.isfinite(self.settle_s) and self.settle_s >= 0.0):
            raise ConfigError(f"simulator: settle_s must be >= 0 s, got {self.settle_s:g}")
        if self.gravity_mps2 is not None and not (0.0 < self.gravity_mps2 < 100.0):
            raise ConfigError(f"simulator: gravity_mps2 must be in (0, 100) m/s^2, got "
                              f"{self.gravity_mps2:g}")

    @property
    def gravity(self) -> float:
        if self.gravity_mps2 is not None:
            return float(self.gravity_mps2)
        return normal_gravity_mps2(self.latitude_deg * DEG)


def _trapezoid(distance: float, vmax: float, amax: float, t: Array) -> tuple[Array, float]:
    """Rest-to-rest profile over ``distance``: position at times t and the total duration."""
    d = abs(distance)
    if d == 0.0:
        return np.zeros_like(t), 0.0
    if d <= vmax**2 / amax:
        ta = np.sqrt(d / amax)
        T, v = 2 * ta, amax * ta
    else:
        ta, v = vmax / amax, vmax
        T = d / vmax + ta
    t = np.clip(t, 0.0, T)
    cruise = 0.5 * amax * ta**2 + v * (t - ta)
    s = np.where(t < ta, 0.5 * amax * t**2,
                 np.where(t > T - ta, d - 0.5 * amax * (T - t) ** 2, cruise))
    return np.sign(distance) * s, T


class Simulator:
    """Simulates a session of ``plan`` for the SIMU ``truth`` on ``turntable``.

    ``chunks()`` streams it; ``run()`` returns it whole; ``meta`` is its sidecar. Randomness
    comes only from ``rng``: the same seed gives the same session.
    """

    def __init__(self, plan: Plan, truth: ImuModel, turntable: Turntable, config: SimConfig,
                 rng: np.random.Generator) -> None:
        self.plan, self.turntable, self.config = plan, turntable, config
        self.truth = truth
        self.rng = rng
        self.g = config.gravity
        self.lat = config.latitude_deg * DEG
        self.w_ie_n = earth_rate_n(self.lat)
        self.lever_k = np.asarray(config.lever_arm_k_m, float)
        self.dt = 1.0 / config.sample_rate_hz

    @property
    def truth(self) -> ImuModel:
        """The SIMU model simulated (settable: the output matrices follow)."""
        return self._truth

    @truth.setter
    def truth(self, truth: ImuModel) -> None:
        self._truth = truth
        # output = input_k @ A + b with A = (T_a C_b_k)^T, (T_g C_d_k)^T: made once, not per piece
        self._A_acc = (truth.accel.T @ truth.C_b_k).T
        self._A_gyro = (truth.gyro.T @ truth.C_d_k).T

    @property
    def meta(self) -> SessionMeta:
        c = self.config
        return SessionMeta(
            latitude_deg=c.latitude_deg, gravity_mps2=self.g, sample_rate_hz=c.sample_rate_hz,
            scale=c.scale, plan=self.plan.to_dict(),
            description=f"simulated session of plan {self.plan.name}",
            extra={
                ACCEL_NOISE_KEY: c.noise.accel_density, GYRO_NOISE_KEY: c.noise.gyro_density,
                # uniform in [-e, e]: sigma e / sqrt(3)
                TURNTABLE_ANGLE_SIGMA_KEY: self.turntable.errors.angle_error_rad / np.sqrt(3),
                "simulator": {
                "noise": asdict(c.noise), "quantise": c.quantise,
                "lever_arm_k_m": list(c.lever_arm_k_m),
                "turntable_errors_rad": vars(self.turntable.errors).copy()}})

    def truth_calibration(self, **diagnostics: object) -> Calibration:
        """The simulated truth as a calibration document (what ``NAME.truth.json`` holds), the
        outer-axis tilt from the turntable's errors."""
        from sysid.io.calibration import Calibration

        e = self.turntable.errors
        return Calibration.from_truth(self.truth, self.g, (e.tilt_x0, e.tilt_y0), **diagnostics)

    def run(self) -> Chunk:
        return concat_chunks(self.chunks())

    def chunks(self, chunk_size: int = 10_000) -> Iterator[Chunk]:
        """The session as chunks of ``chunk_size`` samples (the last may be shorter)."""
        return rechunk(self._pieces(), chunk_size)

    # -- schedule ---------------------------------------------------------------------------
    def _pieces(self) -> Iterator[Chunk]:
        c = self.config
        self._t = 0.0  # nominal time of the last sample boundary, s
        self._noise = NoiseSource(c.noise, self.dt, self.rng)
        self._carry = {"acc": self.rng.uniform(size=3), "gyro": self.rng.uniform(size=3)}
        angles = np.zeros(3)  # commanded gamma, alpha, beta, rad
        errors = np.zeros(2)
        rate = 0.0
        for index, step in enumerate(self.plan.steps):
            if step.mode == "turn":
                raise ConfigError("simulator: turn steps are not simulated yet")
            new_err = np.array(self.turntable.errors.draw_position_errors(self.rng))
            target = np.array([step.gamma_deg, step.alpha_deg, step.beta_deg]) * DEG
            w = step.rate_dps * DEG if step.mode == "rate" else 0.0
            spin = w * abs(w) / (2 * c.slew_accel_dps2 * DEG)  # outer angle used to spin up
            if rate != 0.0:  # spin down from the previous rate run
                yield from self._spin(angles, errors, rate, 0.0)
                angles[0] += rate * abs(rate) / (2 * c.slew_accel_dps2 * DEG)
                rate = 0.0
            start = target - np.array([spin, 0.0, 0.0])
            start[0] = angles[0] + (start[0] - angles[0] + np.pi) % (2 * np.pi) - np.pi
            yield from self._slew(angles, start, errors, new_err)
            angles, errors = start, new_err
            if w != 0.0:
                yield from self._spin(angles, errors, 0.0, w)
                angles = angles + np.array([spin, 0.0, 0.0])
                rate = w
            yield self._step(index, step, angles, errors, w)
            if w != 0.0:
                angles = angles + np.array([w * step.duration_s, 0.0, 0.0])
        if rate != 0.0:
            yield from self._spin(angles, errors, rate, 0.0)

    def _times(self, duration: float) -> Array:
        """True sample boundaries over ``duration`` from the last one, s, shape (n+1,); their
        nominal times (the stamps) are kept for ``_chunk``."""
        n = max(int(round(duration / self.dt)), 0)
        self._nominal = self._t + self.dt * np.arange(n + 1, dtype=np.float64)
        return self._noise.boundaries(self._nominal)

    def _sensor(self, int_f_k: Array, int_w_k: Array, tb: Array) -> tuple[Array, Array]:
        """Pulse increments from the integrals of f_k (m/s^2 s) and w_k (rad), shape (n, 3),
        over the sample intervals with boundaries tb (s, shape (n+1,))."""
        tr, c = self.truth, self.config
        dt = np.diff(tb)
        acc = int_f_k @ self._A_acc + np.outer(dt, tr.accel.bias)
        gyr = int_w_k @ self._A_gyro + np.outer(dt, tr.gyro.bias)
        acc = acc + self._noise.acc.increments(tb, self.dt)
        gyr = gyr + self._noise.gyro.increments(tb, self.dt)
        acc = acc * c.scale.accel_pulses_per_mps2_s(self.g)
        gyr = gyr * c.scale.gyro_pulses_per_rad()
        return self._quantise("acc", acc), self._quantise("gyro", gyr)

    def _quantise(self, name: str, v: Array) -> Array:
        if not self.config.quantise or len(v) == 0:
            return v
        cum = self._carry[name] + np.cumsum(v, axis=0)
        q = np.floor(cum)
        self._carry[name] = cum[-1] - q[-1]
        return np.diff(q, axis=0, prepend=np.zeros((1, 3)))

    def _chunk(self, tb: Array, segment: int, mode: int, cmd: Array, rate_dps: Array,
               acc: Array, gyr: Array) -> Chunk:
        n = len(tb) - 1
        stamps = self._nominal[1:]
        self._t = float(self._nominal[-1])
        return Chunk(
            t_s=stamps.copy(), segment=np.full(n, segment, np.int64),
            mode=np.full(n, mode, np.int8),
            outer_deg=cmd[:, 0] / DEG, middle_deg=cmd[:, 1] / DEG, inner_deg=cmd[:, 2] / DEG,
            outer_rate_dps=np.broadcast_to(rate_dps, (n,)).astype(float), acc=acc, gyro=gyr)

    def _step(self, index: int, step: Step, angles: Array, err: Array, w: float) -> Chunk:
        tb = self._times(step.duration_s)
        dt = np.diff(tb)
        tt = self.turntable
        C_o_k = tt.C_o_k(angles[1], angles[2], err[0], err[1])
        C_n_o = tt.C_n_o
        g_o = C_n_o.T @ np.array([0.0, 0.0, self.g])
        we_o = C_n_o.T @ self.w_ie_n
        # integrals over each sample of Rz(gamma(t))^T v, v = g_o, we_o: shape (n, 3)
        if w == 0.0:
            Rz_T = rot_z(angles[0]).T
            rot_g, rot_w = np.outer(dt, Rz_T @ g_o), np.outer(dt, Rz_T @ we_o)
        else:  # closed form: the cos and sin integrals of gamma(t) = gamma0 + w t
            gam = angles[0] + w * (tb - tb[0])
            sc, ss = np.diff(np.sin(gam)) / w, -np.diff(np.cos(gam)) / w

            def rotated(v: Array) -> Array:
                return np.column_stack([sc * v[0] + ss * v[1], sc * v[1] - ss * v[0], dt * v[2]])

            rot_g, rot_w = rotated(g_o), rotated(we_o)
        int_f, int_w = rot_g @ C_o_k, rot_w @ C_o_k  # rows: C_o_k^T applied
        if w != 0.0:
            u_k = C_o_k.T[:, 2]
            int_w = int_w + np.outer(dt, w * u_k)
            centripetal = np.cross(w * u_k, np.cross(w * u_k, self.lever_k))
            int_f = int_f + np.outer(dt, centripetal)
        acc, gyr = self._sensor(int_f, int_w, tb)
        n = len(dt)
        cmd = np.tile(angles, (n, 1))
        if w != 0.0:
            cmd[:, 0] = angles[0] + w * (tb[1:] - tb[0])
        mode = RATE if w != 0.0 else STATIC
        return self._chunk(tb, index, mode, cmd, np.full(n, w / DEG), acc, gyr)

    def _slew(self, a0: Array, a1: Array, e0: Array, e1: Array) -> Iterator[Chunk]:
        c = self.config
        d = a1 - a0
        T = max([_trapezoid(x, c.slew_rate_dps * DEG, c.slew_accel_dps2 * DEG, np.zeros(1))[1]
                 for x in d] + [0.0]) + c.settle_s
        tb = self._times(T)
        s = tb - tb[0]
        prof = np.column_stack([_trapezoid(x, c.slew_rate_dps * DEG, c.slew_accel_dps2 * DEG, s)[0]
                                for x in d])
        cmd = a0 + prof
        frac = np.clip(s / max(T, 1e-12), 0.0, 1.0)[:, None]
        err = e0 + (e1 - e0) * frac
        yield self._move(tb, cmd, err, np.gradient(cmd[:, 0], s) if len(s) > 1 else np.zeros(1))

    def _spin(self, angles: Array, err: Array, w0: float, w1: float) -> Iterator[Chunk]:
        a = self.config.slew_accel_dps2 * DEG
        T = abs(w1 - w0) / a
        tb = self._times(T)
        s = np.clip(tb - tb[0], 0.0, T)
        acc = np.sign(w1 - w0) * a
        cmd = np.tile(angles, (len(tb), 1))
        cmd[:, 0] = angles[0] + w0 * s + 0.5 * acc * s**2
        yield self._move(tb, cmd, np.tile(err, (len(tb), 1)), w0 + acc * s)

    def _move(self, tb: Array, cmd: Array, err: Array, outer_rate: Array) -> Chunk:
        """Samples of a move through boundary angles ``cmd`` (gamma, alpha, beta), (n+1, 3)."""
        dt = np.diff(tb)
        C = self.turntable.C_n_k(cmd[:, 0], cmd[:, 1], cmd[:, 2], err[:, 0], err[:, 1])
        C_k_n0 = np.swapaxes(C[:-1], -1, -2)
        rotvec = log_so3(C_k_n0 @ C[1:])  # k-frame increment of the turntable
        C_k_n_mid = np.swapaxes(exp_so3(rotvec / 2), -1, -2) @ C_k_n0
        int_w = rotvec + (C_k_n_mid @ self.w_ie_n) * dt[:, None]
        w_k = rotvec / dt[:, None]
        wdot = np.gradient(w_k, axis=0) / dt[:, None] if len(dt) > 1 else np.zeros_like(w_k)
        lever = np.cross(wdot, self.lever_k) + np.cross(w_k, np.cross(w_k, self.lever_k))
        up = self.g * C_k_n_mid[:, :, 2]  # C_k_n (0, 0, g)
        int_f = (up + lever) * dt[:, None]
        acc, gyr = self._sensor(int_f, int_w, tb)
        return self._chunk(tb, -1, MOVE, cmd[1:], np.asarray(outer_rate)[1:] / DEG
                           if np.ndim(outer_rate) else np.full(len(dt), outer_rate / DEG), acc, gyr)


# -- the paper's scenario (section 4) ---------------------------------------------------------

def paper2018_truth() -> ImuModel:
    """Table 3's real values with dtheta4 = (12', 2', -5'). The gyro frame is chosen so that the
    body-frame matrix M_g has Table 3's diagonal 1 + dK and off-diagonals m12 ... m32."""
    accel = TriadModel(np.array([0.002, 0.008, 0.006]), np.array([1e-4, 1e-4, 1e-4]),
                       np.array([0.0008, -0.001, -0.0032]) * normal_gravity_mps2(45 * DEG))
    theta4 = np.array([12.0, 2.0, -5.0]) * ARCMIN
    M = np.array([[1.002, 0.0001, 0.0001], [0.0002, 0.9985, 0.0001], [-0.0006, 0.0005, 0.9985]])
    T_g, C_d_b = lower_times_rotation(M)
    bias_g = np.array([-0.34, 0.17, -0.02]) * DEG_PER_H
    gyro = TriadModel.from_T(np.tril(T_g), bias_g)
    C_b_k = ImuModel(theta4=theta4).C_b_k
    lambda4 = -log_so3(C_d_b @ C_b_k)
    return ImuModel(accel=accel, gyro=gyro, theta4=theta4, lambda4=lambda4)


def paper2018_config(**overrides) -> SimConfig:
    """Section 4: latitude 45 N, K_a = 10800/10400/10600 P/(g s), K_g = 1.1866 P/arcsec,
    noise 1e-5 g and 0.01 deg/h as the sigma of a position's mean (10 s dwell, 36 s run)."""
    g = normal_gravity_mps2(45 * DEG)
    noise = NoiseSpec.position_sigma(1e-5, 10.0, 0.01, 36.0, g)
    return SimConfig(**{"latitude_deg": 45.0, "noise": noise, **overrides})


def paper2018_simulator(rng: np.random.Generator, angle_error_rad: float = ARCMIN,
                        plan: Plan | str = "paper2018", truth: ImuModel | None = None,
                        **config_overrides) -> Simulator:
    """The paper's section-4 scenario, ready to stream."""
    plan = load_plan(plan) if isinstance(plan, str) else plan
    return Simulator(plan, truth or paper2018_truth(),
                     Turntable(TurntableErrors.paper2018(angle_error_rad)),
                     paper2018_config(**config_overrides), rng)
