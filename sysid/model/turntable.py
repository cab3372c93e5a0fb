"""Three-axis turntable kinematics with its error sources (docs/method.md, 'Turntable chain').

``C_n_k = Rx(tilt_x0) Ry(tilt_y0) Rz(gamma) Ry(perp_mo) Rx(alpha + zero_mid + e_alpha)
Rz(perp_mi) Ry(beta + zero_in + e_beta)``; gamma outer, alpha middle, beta inner, rad.
The outer axis is z of the first factor pair, so in n it is ``Rx(tilt_x0) Ry(tilt_y0) e_z``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from sysid.model.frames import Array, rot_axis
from sysid.model.units import ARCMIN, ARCSEC


@dataclass(frozen=True)
class TurntableErrors:
    """Geometric errors of the turntable, rad. ``angle_error_rad`` is the half-width of the
    uniform random angular-position error drawn once per axis per position."""

    tilt_x0: float = 0.0
    tilt_y0: float = 0.0
    perp_mo: float = 0.0
    perp_mi: float = 0.0
    zero_mid: float = 0.0
    zero_in: float = 0.0
    angle_error_rad: float = 0.0

    @classmethod
    def paper2018(cls, angle_error_rad: float = 1.0 * ARCMIN) -> TurntableErrors:
        """Section 4: every geometric error 5 arcsec, angular-position errors in [-1', 1']."""
        e = 5.0 * ARCSEC
        return cls(e, e, e, e, e, e, angle_error_rad)

    def draw_position_errors(self, rng: np.random.Generator) -> tuple[float, float]:
        """One random (e_alpha, e_beta) draw for one position."""
        e = self.angle_error_rad
        return tuple(rng.uniform(-e, e, size=2)) if e > 0 else (0.0, 0.0)


@dataclass(frozen=True)
class Turntable:
    errors: TurntableErrors = TurntableErrors()

    @property
    def C_n_o(self) -> Array:
        """Outer-axis base frame o (tilted vertical) to n; the outer axis is z_o."""
        e = self.errors
        return rot_axis(0, e.tilt_x0) @ rot_axis(1, e.tilt_y0)

    def C_o_k(self, alpha: ArrayLike, beta: ArrayLike, e_alpha: ArrayLike = 0.0,
              e_beta: ArrayLike = 0.0) -> Array:
        """Fixture frame k to the outer gimbal's rotating frame (everything below Rz(gamma))."""
        e = self.errors
        middle = np.asarray(alpha, float) + e.zero_mid + np.asarray(e_alpha, float)
        inner = np.asarray(beta, float) + e.zero_in + np.asarray(e_beta, float)
        return (rot_axis(1, e.perp_mo) @ rot_axis(0, middle) @ rot_axis(2, e.perp_mi)
                @ rot_axis(1, inner))

    def C_n_k(self, gamma: ArrayLike, alpha: ArrayLike, beta: ArrayLike,
              e_alpha: ArrayLike = 0.0, e_beta: ArrayLike = 0.0) -> Array:
        """Fixture frame k to n for true gimbal angles (rad); arrays broadcast to (..., 3, 3)."""
        return self.C_n_o @ rot_axis(2, gamma) @ self.C_o_k(alpha, beta, e_alpha, e_beta)

    def outer_axis_k(self, alpha: ArrayLike, beta: ArrayLike, e_alpha: ArrayLike = 0.0,
                     e_beta: ArrayLike = 0.0) -> Array:
        """Unit outer-axis direction in k, shape (..., 3); independent of gamma."""
        return np.swapaxes(self.C_o_k(alpha, beta, e_alpha, e_beta), -1, -2)[..., :, 2]

    @property
    def outer_axis_n(self) -> Array:
        return self.C_n_o[:, 2]


def ideal_up_k(alpha: ArrayLike, beta: ArrayLike, gamma: ArrayLike = 0.0) -> Array:
    """Direction of 'up' (specific force at rest) in k on an ideal turntable, shape (..., 3)."""
    C = Turntable().C_n_k(gamma, alpha, beta)
    return np.swapaxes(C, -1, -2)[..., :, 2]


def ideal_outer_axis_k(alpha: ArrayLike, beta: ArrayLike) -> Array:
    """Outer-axis direction in k on an ideal turntable, shape (..., 3)."""
    return Turntable().outer_axis_k(alpha, beta)


def ideal_gimbal_angles(C_n_k: ArrayLike) -> tuple[Array, Array, Array]:
    """The commanded angles (gamma, alpha, beta), rad, of an ideal turntable that holds the
    attitude ``C_n_k = Rz(gamma) Rx(alpha) Ry(beta)`` (the chain without errors), for
    rotation matrices of shape (..., 3, 3); each output has shape (...,).

    alpha = asin(C[2, 1]) in [-pi/2, pi/2]; gamma from the second column; beta from what is
    left, ``Ry(beta) = Rx(alpha)^T Rz(gamma)^T C``, so the angles rebuild C to rounding even
    at gimbal lock (|alpha| = pi/2), where gamma is taken as 0.
    """
    C = np.asarray(C_n_k, float)
    alpha = np.arctan2(C[..., 2, 1], np.hypot(C[..., 0, 1], C[..., 1, 1]))
    locked = np.hypot(C[..., 0, 1], C[..., 1, 1]) < 1e-12
    gamma = np.where(locked, 0.0, np.arctan2(-C[..., 0, 1], C[..., 1, 1]))
    rest = np.swapaxes(rot_axis(2, gamma) @ rot_axis(0, alpha), -1, -2) @ C
    beta = np.arctan2(rest[..., 0, 2], rest[..., 0, 0])
    return gamma, alpha, beta
