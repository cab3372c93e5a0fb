"""The turntable + SIMU simulator: a plan and a truth in, a session out, as a stream of chunks.

Every sample is the integral of the sensor model over its interval: exact for dwells and for
the constant-rate outer axis (closed-form integral of the rotating Earth rate and gravity),
exact in the angle and fourth order otherwise for turn steps (single-axis rotations; see
``Simulator``), and to second order in the sample interval during the other moves; turns and
moves are labelled ``move``. The truth's ``AccelExtras`` (quadratic scale factor, the
accelerometers' lever arms, their time offset, first order) act in every piece; in moves and
rate runs the lever arms see the turntable's rate without the Earth's (1e-3 of the effect).
The sensor noise is a ``NoiseSpec`` (sysid.stream.noise): white noise as a density (SI units
times sqrt(s); ``NoiseSpec.position_sigma`` converts the paper's reading, the sigma of one
position's mean), bias instability, rate random walk, temperature drift, sample-time jitter and
heavy tails. Pulses are quantised to
integers with the fraction carried, as real counters do.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Generator, Iterator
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
from sysid.model.frames import Array, exp_so3, log_so3, lower_times_rotation, rot_axis, rot_z
from sysid.model.plans import GIMBALS, Plan, Step, load_plan
from sysid.model.sensors import AccelExtras, ImuModel, PulseScale, TriadModel
from sysid.model.turntable import Turntable, TurntableErrors, ideal_gimbal_angles
from sysid.model.units import ARCMIN, ARCSEC, DEG, DEG_PER_H, HOUR, MICRO_G_FRACTION
from sysid.stream.noise import NoiseSource, NoiseSpec

if TYPE_CHECKING:
    from sysid.io.calibration import Calibration

__all__ = ["NoiseSpec", "SimConfig", "Simulator", "paper2018_config", "paper2018_simulator",
           "paper2018_truth", "psins19_config", "psins19_extras", "psins19_simulator",
           "psins19_truth"]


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


@dataclass(frozen=True)
class _Trapezoid:
    """Rest-to-rest profile over ``distance`` (signed) at peak rate ``vmax`` and acceleration
    ``amax`` (both > 0): accelerate for ta, cruise, decelerate; T the whole duration."""

    distance: float
    vmax: float
    amax: float

    @property
    def _shape(self) -> tuple[float, float, float]:
        """(ta, peak rate, T); a triangle when the distance is too short to reach vmax."""
        d, vmax, amax = abs(self.distance), self.vmax, self.amax
        if d == 0.0:
            return 0.0, 0.0, 0.0
        if d <= vmax**2 / amax:
            ta = np.sqrt(d / amax)
            return ta, amax * ta, 2 * ta
        return vmax / amax, vmax, d / vmax + vmax / amax

    @property
    def duration(self) -> float:
        return float(self._shape[2])

    @property
    def breaks(self) -> Array:
        """Times where the acceleration jumps: 0, ta, T - ta, T, shape (4,)."""
        ta, _, T = self._shape
        return np.array([0.0, ta, T - ta, T])

    def position(self, t: Array) -> Array:
        ta, v, T = self._shape
        if T == 0.0:
            return np.zeros_like(t)
        d, amax = abs(self.distance), self.amax
        t = np.clip(t, 0.0, T)
        cruise = 0.5 * amax * ta**2 + v * (t - ta)
        s = np.where(t < ta, 0.5 * amax * t**2,
                     np.where(t > T - ta, d - 0.5 * amax * (T - t) ** 2, cruise))
        return np.sign(self.distance) * s

    def rate(self, t: Array) -> Array:
        ta, v, T = self._shape
        t = np.clip(t, 0.0, T)
        r = np.where(t < ta, self.amax * t, np.where(t > T - ta, self.amax * (T - t), v))
        return np.sign(self.distance) * r


def _rotate_back(u: Array, theta: Array, v: Array) -> Array:
    """``R_u(theta)^T v`` (Rodrigues) for the unit axis u (3,), angles theta (m,) and one
    vector v (3,): shape (m, 3)."""
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    return c * v - s * np.cross(u, v) + (1.0 - c) * (u @ v) * u


class Simulator:
    """Simulates a session of ``plan`` for the SIMU ``truth`` on ``turntable``.

    ``chunks()`` streams it; ``run()`` returns it whole; ``meta`` is its sidecar. Randomness
    comes only from ``rng``, and every pass (each call of ``chunks()``) starts from its state
    at construction, so every pass replays the same session: a pass draws from ``rng`` itself
    while that is still in this state (it leaves ``rng`` advanced past the session, for a
    caller that goes on drawing from it), else from a copy of the state.

    Turn steps: an IMU-axis turn is an ideal rotation of the fixture about its own axis from
    the true attitude it starts at (the turntable's errors enter through that attitude only);
    a gimbal turn turns that gimbal through the chain, to a new angular-position error of it.
    Both are single-axis rotations ``C_n_k(t) = C_n_k(0) R_u(theta(t))``, u fixed in k,
    integrated exactly: the gyro increment is the exact angle turned plus the Earth rate's
    integral, and every other integral (gravity in k, Earth rate, the centripetal terms) is
    Simpson's rule on pieces split where the acceleration jumps (fourth order: against
    quadrature, 3e-13 m/s per sample in the ramps at 30 deg/s^2, 100 Hz, rounding at cruise;
    the gyro's 5e-16 rad). The rate profile is a trapezoid at ``slew_accel_dps2``.
    """

    def __init__(self, plan: Plan, truth: ImuModel, turntable: Turntable, config: SimConfig,
                 rng: np.random.Generator) -> None:
        self.plan, self.turntable, self.config = plan, turntable, config
        self.truth = truth
        self.rng = rng
        self._rng_start = copy.deepcopy(rng)
        self.g = config.gravity
        self.lat = config.latitude_deg * DEG
        self.w_ie_n = earth_rate_n(self.lat)
        self.lever_k = np.asarray(config.lever_arm_k_m, float)
        self._lever_k = bool(self.lever_k.any())  # else its terms are zero: not computed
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
        ex = truth.accel_extras
        self._ka2 = ex.quadratic_per_mps2 if np.any(ex.quadratic_per_mps2) else None
        self._levers = bool(np.any(ex.lever_arms_b_m))
        self._tau = ex.time_offset_s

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
        """The session as chunks of ``chunk_size`` samples (the last may be shorter); each
        call replays the same session."""
        return rechunk(self._pieces(), chunk_size)

    # -- schedule ---------------------------------------------------------------------------
    def _pieces(self) -> Iterator[Chunk]:
        c = self.config
        rng = self.rng if self.rng.bit_generator.state == self._rng_start.bit_generator.state \
            else copy.deepcopy(self._rng_start)
        self._rng = rng
        self._t = 0.0  # nominal time of the last sample boundary, s
        self._noise = NoiseSource(c.noise, self.dt, rng)
        self._carry = {"acc": rng.uniform(size=3), "gyro": rng.uniform(size=3)}
        angles = np.zeros(3)  # commanded gamma, alpha, beta, rad
        errors = np.zeros(2)
        rate = 0.0
        # the true attitude is chain(angles, errors) @ offset: an IMU-axis turn leaves the chain
        offset: Array | None = None
        for index, step in enumerate(self.plan.steps):
            if step.mode != "turn":
                new_err = np.array(self.turntable.errors.draw_position_errors(rng))
            if rate != 0.0:  # spin down from the previous rate run
                yield from self._spin(angles, errors, rate, 0.0)
                angles[0] += rate * abs(rate) / (2 * c.slew_accel_dps2 * DEG)
                rate = 0.0
            if step.mode == "turn":
                angles, errors, offset = yield from self._turn_step(index, step, angles, errors,
                                                                    offset)
                continue
            target = np.array([step.gamma_deg, step.alpha_deg, step.beta_deg]) * DEG
            w = step.rate_dps * DEG if step.mode == "rate" else 0.0
            spin = w * abs(w) / (2 * c.slew_accel_dps2 * DEG)  # outer angle used to spin up
            start = target - np.array([spin, 0.0, 0.0])
            start[0] = angles[0] + (start[0] - angles[0] + np.pi) % (2 * np.pi) - np.pi
            if not (index == 0 and self.plan.starts_at_rest):
                yield from self._slew(angles, start, errors, new_err, offset)
            angles, errors, offset = start, new_err, None
            if w != 0.0:
                yield from self._spin(angles, errors, 0.0, w)
                angles = angles + np.array([spin, 0.0, 0.0])
                rate = w
            yield self._step(index, step, angles, errors, w)
            if w != 0.0:
                angles = angles + np.array([w * step.duration_s, 0.0, 0.0])
        if rate != 0.0:
            yield from self._spin(angles, errors, rate, 0.0)

    def _times(self, duration: float, whole: bool = False) -> Array:
        """True sample boundaries over ``duration`` from the last one, s, shape (n+1,): n the
        nearest whole number of samples, or with ``whole`` enough to cover the duration
        whatever the jitter (clipped at 3 sigma); their nominal times (the stamps) are kept for
        ``_chunk``."""
        cover = duration + 3.0 * self.config.noise.sample_jitter_s
        n = max(int(math.ceil(cover / self.dt - 1e-9) if whole
                    else round(duration / self.dt)), 0)
        self._nominal = self._t + self.dt * np.arange(n + 1, dtype=np.float64)
        return self._noise.boundaries(self._nominal)

    def _sensor(self, int_f_k: Array, int_w_k: Array, tb: Array,
                lever_u: Array | None = None) -> tuple[Array, Array]:
        """Pulse increments from the integrals of f_k (m/s^2 s) and w_k (rad), shape (n, 3),
        over the sample intervals with boundaries tb (s, shape (n+1,)); ``lever_u``: what the
        accelerometers' lever arms add to the integral of u = T_a f, (n, 3). The quadratic
        scale factor acts on the sample's mean u (the spread of u within a sample adds
        ka2 var(u), below 1e-10 m/s^2 at 10 deg/s and 100 Hz)."""
        tr, c = self.truth, self.config
        dt = np.diff(tb)
        acc = int_f_k @ self._A_acc
        if lever_u is not None:
            acc = acc + lever_u
        if self._ka2 is not None:
            acc = acc + self._ka2 * acc**2 / dt[:, None]
        acc = acc + np.outer(dt, tr.accel.bias)
        gyr = int_w_k @ self._A_gyro + np.outer(dt, tr.gyro.bias)
        acc = acc + self._noise.acc.increments(tb, self.dt)
        gyr = gyr + self._noise.gyro.increments(tb, self.dt)
        acc = acc * c.scale.accel_pulses_per_mps2_s(self.g)
        gyr = gyr * c.scale.gyro_pulses_per_rad()
        return self._quantise("acc", acc), self._quantise("gyro", gyr)

    def _lever_u(self, d_omega_k: Array, S_k: Array) -> Array:
        """The accelerometers' lever-arm term of u (``AccelExtras.lever_arm_outputs``) from the
        k-frame ``Delta w`` (n, 3) and integral of w w^T (n, 3, 3) over each sample."""
        C = self.truth.C_b_k
        return self.truth.accel_extras.lever_arm_outputs(self.truth.accel.T, d_omega_k @ C.T,
                                                         C @ S_k @ C.T)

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

    def _step(self, index: int, step: Step, angles: Array, err: Array, w: float,
              offset: Array | None = None) -> Chunk:
        tb = self._times(step.dwell_s if step.mode == "turn" else step.duration_s)
        dt = np.diff(tb)
        tt = self.turntable
        C_o_k = tt.C_o_k(angles[1], angles[2], err[0], err[1])
        if offset is not None:
            C_o_k = C_o_k @ offset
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
        lever_u = None
        if w != 0.0:
            u_k = C_o_k.T[:, 2]
            int_w = int_w + np.outer(dt, w * u_k)
            if self._lever_k:
                centripetal = np.cross(w * u_k, np.cross(w * u_k, self.lever_k))
                int_f = int_f + np.outer(dt, centripetal)
            if self._levers:
                lever_u = self._lever_u(np.zeros((len(dt), 3)),
                                        dt[:, None, None] * np.outer(w * u_k, w * u_k))
            if self._tau:  # -tau times the change of gravity in k over each sample
                g_k = np.column_stack([np.cos(gam) * g_o[0] + np.sin(gam) * g_o[1],
                                       np.cos(gam) * g_o[1] - np.sin(gam) * g_o[0],
                                       np.full(len(gam), g_o[2])]) @ C_o_k
                int_f = int_f - self._tau * np.diff(g_k, axis=0)
        acc, gyr = self._sensor(int_f, int_w, tb, lever_u)
        n = len(dt)
        cmd = np.tile(angles, (n, 1))
        if w != 0.0:
            cmd[:, 0] = angles[0] + w * (tb[1:] - tb[0])
        mode = RATE if w != 0.0 else STATIC
        return self._chunk(tb, index, mode, cmd, np.full(n, w / DEG), acc, gyr)

    def _slew(self, a0: Array, a1: Array, e0: Array, e1: Array,
              offset: Array | None = None) -> Iterator[Chunk]:
        """A move from angles a0 to a1 (errors e0 to e1), each axis on its trapezoid, then the
        settling time; an IMU-axis turn's ``offset`` from the chain fades out on the way."""
        c = self.config
        profiles = [_Trapezoid(x, c.slew_rate_dps * DEG, c.slew_accel_dps2 * DEG)
                    for x in a1 - a0]
        T = max([p.duration for p in profiles] + [0.0]) + c.settle_s
        tb = self._times(T)
        s = tb - tb[0]
        cmd = a0 + np.column_stack([p.position(s) for p in profiles])
        frac = np.clip(s / max(T, 1e-12), 0.0, 1.0)[:, None]
        err = e0 + (e1 - e0) * frac
        fade = None if offset is None else exp_so3((1.0 - frac) * log_so3(offset))
        yield self._move(tb, cmd, err, np.gradient(cmd[:, 0], s) if len(s) > 1 else np.zeros(1),
                         fade)

    def _spin(self, angles: Array, err: Array, w0: float, w1: float) -> Iterator[Chunk]:
        a = self.config.slew_accel_dps2 * DEG
        T = abs(w1 - w0) / a
        tb = self._times(T)
        s = np.clip(tb - tb[0], 0.0, T)
        acc = np.sign(w1 - w0) * a
        cmd = np.tile(angles, (len(tb), 1))
        cmd[:, 0] = angles[0] + w0 * s + 0.5 * acc * s**2
        yield self._move(tb, cmd, np.tile(err, (len(tb), 1)), w0 + acc * s)

    def _move(self, tb: Array, cmd: Array, err: Array, outer_rate: Array,
              offset: Array | None = None) -> Chunk:
        """Samples of a move through boundary angles ``cmd`` (gamma, alpha, beta), (n+1, 3), to
        second order in the sample interval (the attitude at mid-sample); ``offset``: the true
        attitude's offset from the chain at each boundary, (n+1, 3, 3)."""
        dt = np.diff(tb)
        C = self.turntable.C_n_k(cmd[:, 0], cmd[:, 1], cmd[:, 2], err[:, 0], err[:, 1])
        if offset is not None:
            C = C @ offset
        C_k_n0 = np.swapaxes(C[:-1], -1, -2)
        rotvec = log_so3(C_k_n0 @ C[1:])  # k-frame increment of the turntable
        C_k_n_mid = np.swapaxes(exp_so3(rotvec / 2), -1, -2) @ C_k_n0
        int_w = rotvec + (C_k_n_mid @ self.w_ie_n) * dt[:, None]
        up = self.g * C_k_n_mid[:, :, 2]  # C_k_n (0, 0, g)
        lever_u = None
        if self._lever_k or self._levers:  # the lever arms see the turntable's rate
            w_k = rotvec / dt[:, None]
            wdot = np.gradient(w_k, axis=0) / dt[:, None] if len(dt) > 1 else np.zeros_like(w_k)
            if self._lever_k:
                up = up + (np.cross(wdot, self.lever_k)
                           + np.cross(w_k, np.cross(w_k, self.lever_k)))
            if self._levers:
                lever_u = self._lever_u(wdot * dt[:, None], dt[:, None, None] * w_k[:, :, None]
                                        * w_k[:, None, :])
        int_f = up * dt[:, None]
        if self._tau:
            int_f = int_f - self._tau * self.g * np.diff(C[:, 2, :], axis=0)
        acc, gyr = self._sensor(int_f, int_w, tb, lever_u)
        return self._chunk(tb, -1, MOVE, cmd[1:], np.asarray(outer_rate)[1:] / DEG
                           if np.ndim(outer_rate) else np.full(len(dt), outer_rate / DEG), acc, gyr)

    # -- turns ------------------------------------------------------------------------------
    def _true_attitude(self, angles: Array, err: Array, offset: Array | None) -> Array:
        C = self.turntable.C_n_k(angles[0], angles[1], angles[2], err[0], err[1])
        return C if offset is None else C @ offset

    def _turn_step(self, index: int, step: Step, angles: Array, errors: Array,
                   offset: Array | None) -> Generator[Chunk, None, tuple[Array, Array,
                                                                         Array | None]]:
        """A turn step: a move to the turn's start if the table is elsewhere, the turn (move
        samples), and the rest (a static segment with the step's index and angles). Returns
        the new (angles, errors, offset)."""
        c = self.config
        start = np.array(step.turn_start_deg()) * DEG
        ideal = Turntable()
        off_start = log_so3(ideal.C_n_k(*angles).T @ ideal.C_n_k(*start))
        if np.linalg.norm(off_start) > 1e-9:  # not at the start: go there first
            new_err = np.array(self.turntable.errors.draw_position_errors(self._rng))
            start[0] = angles[0] + (start[0] - angles[0] + np.pi) % (2 * np.pi) - np.pi
            yield from self._slew(angles, start, errors, new_err, offset)
            angles, errors, offset = start, new_err, None
        C0 = self._true_attitude(angles, errors, offset)
        end = np.array([step.gamma_deg, step.alpha_deg, step.beta_deg]) * DEG
        angle = step.angle_deg * DEG
        if step.axis in GIMBALS:
            g = GIMBALS.index(step.axis)
            new_err = errors.copy()
            if g > 0:  # the middle or inner gimbal stops at a new angular-position error
                new_err[g - 1] = self.turntable.errors.draw_position_errors(self._rng)[g - 1]
            true_angle = angle + (new_err - errors)[g - 1] if g > 0 else angle
            # the turned gimbal's axis in k: whatever lies below it in the chain, transposed
            e = self.turntable.errors
            below = [self.turntable.C_o_k(angles[1], angles[2], errors[0], errors[1]),
                     rot_z(e.perp_mi) @ rot_axis(1, angles[2] + e.zero_in + errors[1]),
                     np.eye(3)][g]
            if offset is not None:
                below = below @ offset
            u = below.T[:, (2, 0, 1)[g]]
            profile = _Trapezoid(true_angle, step.rate_dps * DEG, c.slew_accel_dps2 * DEG)

            def gimbal_commanded(s: Array) -> tuple[Array, Array]:
                cmd = np.tile(angles, (len(s), 1))
                cmd[:, g] += profile.position(s) * angle / true_angle
                return cmd, (profile.rate(s) if g == 0 else np.zeros(len(s)))

            yield self._turn(C0, u, profile, gimbal_commanded)
            yield self._step(index, step, end, new_err, 0.0, offset)
            return end, new_err, offset
        u = step.turn_axis_k
        profile = _Trapezoid(angle, step.rate_dps * DEG, c.slew_accel_dps2 * DEG)
        C_cmd0 = ideal.C_n_k(*angles)

        def commanded(s: Array) -> tuple[Array, Array]:
            gamma, alpha, beta = ideal_gimbal_angles(C_cmd0 @ exp_so3(np.outer(
                profile.position(s), u)))
            gamma = np.unwrap(gamma)
            rate = np.gradient(gamma, s) if len(s) > 1 else np.zeros(len(s))
            return np.column_stack([gamma, alpha, beta]), rate

        yield self._turn(C0, u, profile, commanded)
        new_offset = self._true_attitude(end, errors, None).T @ C0 @ exp_so3(angle * u)
        yield self._step(index, step, end, errors, 0.0, new_offset)
        return end, errors, new_offset

    def _turn(self, C0: Array, u: Array, profile: _Trapezoid,
              commanded: Callable[[Array], tuple[Array, Array]]) -> Chunk:
        """The samples of a single-axis turn ``C_n_k(t) = C0 R_u(theta(t))``, theta on
        ``profile`` from the last sample boundary, until it has stopped (move samples).
        ``commanded(s)``: the commanded angles (m, 3) and outer rate (m,) at times s from the
        start, rad and rad/s."""
        tb = self._times(profile.duration, whole=True)
        s = tb - tb[0]
        breaks = profile.breaks
        nodes = np.union1d(s, breaks[(breaks > 0.0) & (breaks < s[-1])])
        first = np.searchsorted(nodes, s[:-1])  # the piece each sample starts with
        h = np.diff(nodes)
        mids = nodes[:-1] + 0.5 * h
        t_all = np.concatenate([nodes, mids])
        theta, rate = profile.position(t_all), profile.rate(t_all)
        we = _rotate_back(u, theta, C0.T @ self.w_ie_n)  # Earth rate in k
        g_k = _rotate_back(u, theta, self.g * C0[2])  # C_k_n (0, 0, g)
        omega = rate[:, None] * u + we  # inertial rate in k
        m = len(nodes)

        def integral(F: Array) -> Array:  # Simpson on every piece, summed per sample
            pieces = (h / 6.0).reshape((-1,) + (1,) * (F.ndim - 1)) * (
                F[: m - 1] + 4.0 * F[m:] + F[1:m])
            return np.add.reduceat(pieces, first, axis=0)

        at = np.searchsorted(nodes, s)  # the sample boundaries among the nodes
        int_w = np.diff(theta[at])[:, None] * u + integral(we)
        S = integral(omega[:, :, None] * omega[:, None, :])  # integral of w w^T
        d_omega = np.diff(omega[at], axis=0)  # integral of dw/dt
        tr = np.trace(S, axis1=1, axis2=2)[:, None]
        int_f = integral(g_k) + np.cross(d_omega, self.lever_k) + S @ self.lever_k \
            - tr * self.lever_k
        if self._tau:
            int_f = int_f - self._tau * np.diff(g_k[at], axis=0)
        acc, gyr = self._sensor(int_f, int_w, tb,
                                self._lever_u(d_omega, S) if self._levers else None)
        cmd, outer_rate = commanded(s[1:])
        return self._chunk(tb, -1, MOVE, cmd, outer_rate / DEG, acc, gyr)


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


# -- PSINS's 19-position scenario (demos/test_system_calibration_19pos.m) -----------------------

#: PSINS's imuclbt.m default errors, as compensations (PSINS: w = Kg N_g - eb, f = Ka N_a - db):
#: Kg and Ka dimensionless, eb deg/h, db ug; misalignments in arcsec.
PSINS_KG = np.eye(3) - np.diag([10e-6, 20e-6, 30e-6]) \
    + np.array([[0.0, 10.0, 20.0], [30.0, 0.0, 40.0], [50.0, 60.0, 0.0]]) * ARCSEC
PSINS_KA = np.eye(3) - np.diag([10e-6, 20e-6, 30e-6]) \
    + np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [20.0, 30.0, 0.0]]) * ARCSEC
PSINS_EB_DPH = np.array([0.1, 0.2, 0.3])
PSINS_DB_UG = np.array([100.0, 200.0, 300.0])
#: and its extras: Ka2 ug/g^2, the x and y accelerometers' lever arms rx, ry (m), tGA (s)
PSINS_KA2_UG_PER_G2 = np.array([10.0, 20.0, 30.0])
PSINS_LEVER_ARMS_M = np.array([[0.01, 0.02, 0.03], [0.04, 0.05, 0.06], [0.0, 0.0, 0.0]])
PSINS_TGA_S = 0.005


def psins19_truth(gravity_mps2: float, accel_extras: AccelExtras | None = None) -> ImuModel:
    """The sensor that PSINS's imuclbt.m default calibration compensates exactly (its Kg, Ka
    are compensation matrices: the sensor's are their inverses). In sysid's model: b = k
    (theta4 = 0); ``T_a = Ka^-1`` (lower triangular like Ka), ``b_a = Ka^-1 db``; the body-frame
    gyro matrix ``M_g = Kg^-1`` (full), split as ``T_g C_d_b`` (lambda4 from C_d_b), ``b_g =
    Kg^-1 eb``. ug is 1e-6 of ``gravity_mps2`` (sysid's g). ``accel_extras``: none by default
    (``psins19_extras`` gives PSINS's)."""
    T_a = np.linalg.inv(PSINS_KA)
    accel = TriadModel.from_T(np.tril(T_a), T_a @ PSINS_DB_UG * MICRO_G_FRACTION * gravity_mps2)
    M_g = np.linalg.inv(PSINS_KG)
    T_g, C_d_b = lower_times_rotation(M_g)
    gyro = TriadModel.from_T(np.tril(T_g), M_g @ PSINS_EB_DPH * DEG_PER_H)
    return ImuModel(accel=accel, gyro=gyro, lambda4=-log_so3(C_d_b),
                    accel_extras=accel_extras or AccelExtras())


def psins19_extras(gravity_mps2: float) -> AccelExtras:
    """PSINS's imuclbt.m default Ka2 (10, 20, 30 ug/g^2), lever arms rx = (1, 2, 3) cm,
    ry = (4, 5, 6) cm (rz = 0: z is the reference) and tGA = 5 ms, as sysid's truth."""
    return AccelExtras(PSINS_KA2_UG_PER_G2 * MICRO_G_FRACTION / gravity_mps2,
                       PSINS_LEVER_ARMS_M, PSINS_TGA_S)


def psins19_config(**overrides) -> SimConfig:
    """The 19-position demo's setting: latitude 34 N, 100 Hz, PSINS's white noise (ARW
    0.001 deg/sqrt(h), VRW 10 ug/sqrt(Hz)), an ideal table, fractional pulses (PSINS's
    increments are not quantised)."""
    g = normal_gravity_mps2(34.0 * DEG)
    noise = NoiseSpec(accel_density=10.0 * MICRO_G_FRACTION * g,
                      gyro_density=0.001 * DEG / math.sqrt(HOUR))
    return SimConfig(**{"latitude_deg": 34.0, "sample_rate_hz": 100.0, "noise": noise,
                        "quantise": False, **overrides})


def psins19_simulator(rng: np.random.Generator, plan: Plan | str = "psins19",
                      truth: ImuModel | None = None, angle_error_rad: float = 0.0,
                      **config_overrides) -> Simulator:
    """PSINS's 19-position scenario, ready to stream (truth ``psins19_truth`` without extras
    unless given)."""
    plan = load_plan(plan) if isinstance(plan, str) else plan
    config = psins19_config(**config_overrides)
    return Simulator(plan, truth or psins19_truth(config.gravity),
                     Turntable(TurntableErrors(angle_error_rad=angle_error_rad)), config, rng)
