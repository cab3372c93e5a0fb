"""Sensor error models: one triad (eqs 5, 9), the IMU with its mounting angles (eqs 13, 18)
and the body-frame gyro matrix (eqs 22-24); truth parameters and estimation priors.

A triad maps its input u (in its parameter frame, SI) to the output
``N = T u + b`` with ``T = [[1+dKx, 0, 0], [yx, 1+dKy, 0], [zx, zy, 1+dKz]]``.
The 9-parameter vector of a triad is ``[dKx, dKy, dKz, yx, zx, zy, bx, by, bz]`` (bias in the
input's SI unit), the order used by every estimator and every covariance in the toolkit.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike

from sysid.model.frames import Array, exp_so3, flip_lower_cholesky, skew
from sysid.model.units import ARCSEC, DEG_PER_H

#: Names of the 9 triad parameters, in vector order.
TRIAD_PARAMS = ("dKx", "dKy", "dKz", "yx", "zx", "zy", "bx", "by", "bz")
#: Index pairs (row, col) of the misalignment entries of T, in vector order (yx, zx, zy).
MISALIGNMENT_INDEX = ((1, 0), (2, 0), (2, 1))
MISALIGNMENT_KEYS = ("yx", "zx", "zy")


def _vec3(v: ArrayLike, name: str, allow_nan: bool = False) -> Array:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (3,):
        raise ValueError(f"{name} must have 3 elements, got shape {np.shape(v)}")
    if not np.all(np.isfinite(a) | (allow_nan & np.isnan(a))):
        raise ValueError(f"{name} must be finite, got {a.tolist()}")
    return a


@dataclass(frozen=True)
class TriadModel:
    """Error model of one sensor triad (eq 5 for accelerometers, eq 9 for gyros).

    scale_factor_error: dK, shape (3,), dimensionless.
    misalignment: (yx, zx, zy) off-diagonal entries of T, rad.
    bias: shape (3,), in the unit of the input (m/s^2 or rad/s).
    """

    scale_factor_error: Array = field(default_factory=lambda: np.zeros(3))
    misalignment: Array = field(default_factory=lambda: np.zeros(3))
    bias: Array = field(default_factory=lambda: np.zeros(3))

    #: NaN entries allowed (``UnknownTriad``): the plain model refuses them as bad input
    allows_unknown: ClassVar[bool] = False

    def __post_init__(self) -> None:
        for name in ("scale_factor_error", "misalignment", "bias"):
            object.__setattr__(self, name, _vec3(getattr(self, name), name,
                                                 self.allows_unknown))
        if np.any(self.scale_factor_error <= -1.0):
            raise ValueError("scale_factor_error must be > -1 (a positive scale)")

    @staticmethod
    def unknown(p: ArrayLike | None = None) -> TriadModel:
        """A triad whose NaN entries are unknown (not yet observable): from a 9-vector that may
        hold NaN (every entry NaN without one). A finite vector gives the plain model."""
        v = np.full(9, np.nan) if p is None else np.asarray(p, float).reshape(-1)
        if v.shape != (9,):
            raise ValueError(f"a triad parameter vector has 9 elements, got shape {v.shape}")
        cls = TriadModel if np.all(np.isfinite(v)) else UnknownTriad
        return cls(v[0:3], v[3:6], v[6:9])

    @property
    def T(self) -> Array:
        """Lower-triangular scale and misalignment matrix T, shape (3, 3)."""
        T = np.diag(1.0 + self.scale_factor_error)
        for (i, j), m in zip(MISALIGNMENT_INDEX, self.misalignment, strict=True):
            T[i, j] = m
        return T

    def to_vector(self) -> Array:
        """The 9-vector ``[dK(3), misalignment(3), bias(3)]``."""
        return np.concatenate([self.scale_factor_error, self.misalignment, self.bias])

    @classmethod
    def from_vector(cls, p: ArrayLike) -> TriadModel:
        p = np.asarray(p, dtype=float)
        if p.shape != (9,):
            raise ValueError(f"a triad parameter vector has 9 elements, got shape {p.shape}")
        return cls(p[0:3], p[3:6], p[6:9])

    @classmethod
    def from_T(cls, T: ArrayLike, bias: ArrayLike) -> TriadModel:
        T = np.asarray(T, dtype=float)
        if T.shape != (3, 3) or np.any(np.triu(T, 1) != 0.0):
            raise ValueError("T must be a lower-triangular 3x3 matrix")
        mis = np.array([T[i, j] for i, j in MISALIGNMENT_INDEX])
        return cls(np.diag(T) - 1.0, mis, np.asarray(bias, float))

    def apply(self, u: ArrayLike) -> Array:
        """Output ``N = T u + b`` for inputs u, shape (..., 3)."""
        return np.asarray(u, float) @ self.T.T + self.bias

    def compensate(self, N: ArrayLike) -> Array:
        """Input ``u = T^-1 (N - b)`` from outputs N, shape (..., 3)."""
        # solve is stubbed as floating[Any]; float64 in, float64 out (asarray does not copy)
        return np.asarray(np.linalg.solve(self.T, (np.asarray(N, float) - self.bias).T).T,
                          np.float64)

    def to_k_vector(self, r0: float) -> Array:
        """The paper's K1..K9 (eqs 7, 11) for outputs normalised by the norm r0, exactly.

        ``x^T A' x - 2 g'^T x = 1`` with ``x = N / r0``; K = [A'11, A'22, A'33, -A'12, -A'13,
        -A'23, g'1, g'2, g'3]. (docs/method.md: the printed column order of N_s is wrong.)
        """
        Ti = np.linalg.inv(self.T)
        A = Ti.T @ Ti
        b = self.bias / r0
        Ap = A / (1.0 - b @ A @ b)
        g = Ap @ b
        return np.array([Ap[0, 0], Ap[1, 1], Ap[2, 2], -Ap[0, 1], -Ap[0, 2], -Ap[1, 2], *g])

    @classmethod
    def from_k_vector(cls, K: ArrayLike, r0: float) -> TriadModel:
        """Exact recovery of the triad from K1..K9 (docs/method.md, 'the same 9-column fit is
        exact').

        Raises ``numpy.linalg.LinAlgError`` if K does not describe an ellipsoid.
        """
        Ap, g = k_vector_to_ellipsoid(K)
        b = np.linalg.solve(Ap, g)
        A = Ap / (1.0 + b @ Ap @ b)
        T = np.linalg.inv(flip_lower_cholesky(A))
        return cls.from_T(np.tril(T), b * r0)

    @classmethod
    def from_k_vector_paper(cls, K: ArrayLike, r0: float) -> TriadModel:
        """The paper's first-order recovery formulas (below eqs 8 and 12), kept to reproduce it."""
        K = np.asarray(K, dtype=float)
        dK = K[0:3] ** -0.5 - 1.0
        mis = np.array(
            [K[3] * K[0] ** -0.5 / K[1], K[4] * K[0] ** -0.5 / K[2], K[5] * K[1] ** -0.5 / K[2]]
        )
        bias = K[6:9] / K[0:3]
        return cls(dK, mis, bias * r0)


@dataclass(frozen=True)
class UnknownTriad(TriadModel):
    """A triad with unknown (NaN) entries, made by ``TriadModel.unknown``: an estimate that the
    data do not determine yet. Infinite entries are still refused."""

    allows_unknown: ClassVar[bool] = True


def k_vector_to_ellipsoid(K: ArrayLike) -> tuple[Array, Array]:
    """Symmetric A' (3x3) and g' (3,) of ``x^T A' x - 2 g'^T x = 1`` from K1..K9."""
    K = np.asarray(K, dtype=float)
    if K.shape != (9,):
        raise ValueError(f"a K vector has 9 elements, got shape {K.shape}")
    Ap = np.array([[K[0], -K[3], -K[4]], [-K[3], K[1], -K[5]], [-K[4], -K[5], K[2]]])
    return Ap, K[6:9].copy()


def k_vector_rows(x: ArrayLike) -> Array:
    """Regressor rows of eqs 7/11: ``[x^2, y^2, z^2, -2xy, -2xz, -2yz, -2x, -2y, -2z]``.

    x: normalised outputs, shape (n, 3) -> rows, shape (n, 9).
    """
    x = np.atleast_2d(np.asarray(x, dtype=float))
    X, Y, Z = x[:, 0], x[:, 1], x[:, 2]
    return np.column_stack([X * X, Y * Y, Z * Z, -2 * X * Y, -2 * X * Z, -2 * Y * Z,
                            -2 * X, -2 * Y, -2 * Z])


def mounting_dcm(angles: ArrayLike) -> Array:
    """``C_b_k = expm(-[dtheta4 x])`` (eq 13 exactly), or ``C_d_k`` from dlambda4 (eq 18)."""
    return exp_so3(-_vec3(angles, "mounting angles"))


@dataclass(frozen=True)
class PulseScale:
    """Nominal pulse scale factors of the output counters.

    accel_pps_per_g: pulses per second per g (g := local gravity), shape (3,).
    gyro_pulses_per_arcsec: pulses per arcsec of rotation, shape (3,).
    """

    accel_pps_per_g: Array = field(default_factory=lambda: np.array([10800.0, 10400.0, 10600.0]))
    gyro_pulses_per_arcsec: Array = field(default_factory=lambda: np.full(3, 1.1866))

    def __post_init__(self) -> None:
        for name in ("accel_pps_per_g", "gyro_pulses_per_arcsec"):
            v = _vec3(getattr(self, name), name)
            if np.any(v <= 0):
                raise ValueError(f"{name} must be positive, got {v.tolist()}")
            object.__setattr__(self, name, v)

    def accel_pulses_per_mps2_s(self, gravity_mps2: float) -> Array:
        """Pulses per (m/s^2 * s): multiply the integral of N_a (SI) over a sample."""
        return self.accel_pps_per_g / gravity_mps2

    def gyro_pulses_per_rad(self) -> Array:
        """Pulses per rad: multiply the integral of N_g (SI) over a sample."""
        return self.gyro_pulses_per_arcsec / ARCSEC


@dataclass(frozen=True)
class AccelExtras:
    """The accelerometer triad's errors beyond eq 5, zero by default (PSINS ``sysclbt``'s Ka2,
    rx/ry/rz and tGA, stated here as the sensor's truth, not as a compensation).

    quadratic_per_mps2: ka2, shape (3,), 1/(m/s^2): accelerometer i outputs
        ``N_i = u_i + ka2_i u_i^2 + b_i`` with ``u = T_a f`` (m/s^2); documents and the CLI
        state it in ug/g^2 (``ka2 * g`` in ug per g).
    lever_arms_b_m: shape (3, 3), m: row i is the position of accelerometer i (x, y, z)
        relative to the IMU's reference point, in b. Accelerometer i senses the specific force
        at its own position, ``f + dw/dt x r_i + w x (w x r_i)`` (w the inertial angular rate
        in b), along row i of T_a. The systematic estimators take the z accelerometer as the
        reference point, so a truth meant for recovery keeps row z zero (as PSINS does).
    time_offset_s: tau, s: the accelerometer samples lag the gyro's; a sample stamped t
        integrates the specific force over ``[t - dt - tau, t - tau]``, to first order in tau:
        ``f(t - tau) = f(t) - tau df/dt`` (``df/dt = -w x f`` for gravity seen by a turning
        body: PSINS's ``tGA w x f``).
    """

    quadratic_per_mps2: Array = field(default_factory=lambda: np.zeros(3))
    lever_arms_b_m: Array = field(default_factory=lambda: np.zeros((3, 3)))
    time_offset_s: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "quadratic_per_mps2",
                           _vec3(self.quadratic_per_mps2, "quadratic_per_mps2"))
        r = np.asarray(self.lever_arms_b_m, float)
        if r.shape != (3, 3) or not np.all(np.isfinite(r)):
            raise ValueError(f"lever_arms_b_m must be a finite 3x3 array, got shape {r.shape}")
        object.__setattr__(self, "lever_arms_b_m", r)
        if not np.isfinite(self.time_offset_s):
            raise ValueError(f"time_offset_s must be finite, got {self.time_offset_s}")
        object.__setattr__(self, "time_offset_s", float(self.time_offset_s))

    @property
    def is_zero(self) -> bool:
        return not (np.any(self.quadratic_per_mps2) or np.any(self.lever_arms_b_m)
                    or self.time_offset_s)

    def lever_arm_outputs(self, T_a: Array, d_omega_b: Array, S_b: Array) -> Array:
        """What the lever arms add to u = T_a f, shape (n, 3): accelerometer i gets
        ``T_a[i] . (d_omega_b x r_i + (S_b - tr(S_b) I) r_i)``, the specific force at r_i less
        that at the reference point (``w x (w x r) = (w w^T - |w|^2 I) r``).

        For one instant, d_omega_b is dw/dt and S_b = w w^T; for a sample, their integrals
        over it (``Delta w`` and ``integral of w w^T dt``), and the result is the integral.
        d_omega_b: (n, 3), rad/s^2 (or rad/s); S_b: (n, 3, 3), rad^2/s^2 (or rad^2/s)."""
        tr = np.trace(S_b, axis1=1, axis2=2)[:, None]
        out = np.empty((len(d_omega_b), 3))
        for i, r in enumerate(self.lever_arms_b_m):
            out[:, i] = (np.cross(d_omega_b, r) + S_b @ r - tr * r) @ T_a[i]
        return out


@dataclass(frozen=True)
class ImuModel:
    """True (or estimated) parameters of the whole SIMU.

    accel: triad in the body frame b (bias in m/s^2); gyro: triad in the gyro parameter frame d
    (bias in rad/s); theta4: dtheta4, b relative to the fixture frame k (``C_b_k =
    expm(-[theta4 x])``); lambda4: dlambda4, ``C_d_k = expm(-[lambda4 x])``; rad;
    accel_extras: the accelerometers' quadratic scale factor, lever arms and time offset.
    """

    accel: TriadModel = field(default_factory=TriadModel)
    gyro: TriadModel = field(default_factory=TriadModel)
    theta4: Array = field(default_factory=lambda: np.zeros(3))
    lambda4: Array = field(default_factory=lambda: np.zeros(3))
    accel_extras: AccelExtras = field(default_factory=AccelExtras)

    def __post_init__(self) -> None:
        object.__setattr__(self, "theta4", _vec3(self.theta4, "theta4"))
        object.__setattr__(self, "lambda4", _vec3(self.lambda4, "lambda4"))

    @property
    def C_b_k(self) -> Array:
        return mounting_dcm(self.theta4)

    @property
    def C_d_k(self) -> Array:
        return mounting_dcm(self.lambda4)

    @property
    def C_d_b(self) -> Array:
        """Gyro parameter frame from body frame, ``C_d_b = C_d_k C_k_b`` (eq 22)."""
        return self.C_d_k @ self.C_b_k.T

    @property
    def gyro_matrix(self) -> Array:
        """Body-frame gyro matrix ``M_g = T_g C_d_b`` (eq 24), shape (3, 3)."""
        return self.gyro.T @ self.C_d_b

    def replace(self, **changes) -> ImuModel:
        return replace(self, **changes)


@dataclass(frozen=True)
class TriadPrior:
    """Gaussian prior of one triad (datasheet figures): mean model and one-sigma per group."""

    mean: TriadModel = field(default_factory=TriadModel)
    sigma_scale_factor: float = 1e-2
    sigma_misalignment_rad: float = 1e-2
    sigma_bias: float = 1e-1

    @property
    def sigma_vector(self) -> Array:
        return np.repeat(
            [self.sigma_scale_factor, self.sigma_misalignment_rad, self.sigma_bias], 3
        )

    @property
    def covariance(self) -> Array:
        return np.diag(self.sigma_vector**2)

    def draw(self, rng: np.random.Generator) -> TriadModel:
        """A random truth drawn from this prior."""
        p = self.mean.to_vector() + rng.standard_normal(9) * self.sigma_vector
        return TriadModel.from_vector(p)


@dataclass(frozen=True)
class ImuPrior:
    """Estimation prior for both triads: what an estimator assumes before seeing data.

    Defaults are loose navigation-grade datasheet figures: scale 1e-2, misalignment 1e-2 rad,
    accelerometer bias 0.1 m/s^2 (about 10 mg), gyro bias 1 deg/h... 100 deg/h.
    """

    accel: TriadPrior = field(default_factory=lambda: TriadPrior(sigma_bias=0.1))
    gyro: TriadPrior = field(default_factory=lambda: TriadPrior(sigma_bias=100.0 * DEG_PER_H))

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable: per sensor the mean 9-vector and the three sigmas (SI)."""
        return {s: {"mean": getattr(self, s).mean.to_vector().tolist(),
                    "sigma_scale_factor": getattr(self, s).sigma_scale_factor,
                    "sigma_misalignment_rad": getattr(self, s).sigma_misalignment_rad,
                    "sigma_bias": getattr(self, s).sigma_bias} for s in ("accel", "gyro")}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ImuPrior:
        return cls(**{s: TriadPrior(TriadModel.from_vector(d[s]["mean"]),
                                    d[s]["sigma_scale_factor"], d[s]["sigma_misalignment_rad"],
                                    d[s]["sigma_bias"]) for s in ("accel", "gyro")})


def gyro_matrix_jacobians(gyro: TriadModel, C_d_b: ArrayLike) -> tuple[Array, Array, Array]:
    """``M_g = T_g exp([phi x]) C_d_b`` (eq 24, C_d_b perturbed by a small rotation phi) and its
    analytic Jacobians at phi = 0: ``dM/dp`` (3, 3, 9) over the gyro triad vector (the bias
    does not enter) and ``dM/dphi`` (3, 3, 3), ``T_g [e_k x] C_d_b``."""
    C = np.asarray(C_d_b, float)
    T = gyro.T
    dp = np.zeros((3, 3, 9))
    for i in range(3):
        dp[i, :, i] = C[i]
    for k, (i, j) in enumerate(MISALIGNMENT_INDEX):
        dp[i, :, 3 + k] = C[j]
    dphi = np.stack([T @ skew(e) @ C for e in np.eye(3)], axis=2)
    return T @ C, dp, dphi


def skew_part(v: ArrayLike) -> Array:
    """First-order small-angle DCM ``I - [v x]`` (the form printed in eqs 13 and 18)."""
    return np.eye(3) - skew(v)
