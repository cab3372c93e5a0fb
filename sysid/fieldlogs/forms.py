"""The raw-count model of a triad and its other forms.

``c = D (I + L) C u + b_c``: u the input (specific force in m/s^2 in the body frame b, or the
rate in rad/s in b), C a rotation (C_d_b for the gyro, identity for the accelerometer, whose
axes define b), then the lower-triangular misalignment ``L = [[0,0,0],[yx,0,0],[zx,zy,0]]``
(rad), then the diagonal scale ``D`` (counts per m/s^2 or per rad/s; ``scale_counts_per_mps2``,
``scale_counts_per_radps``), then the bias ``b_c`` in counts (``bias_counts``). Dividing by D
gives the toolkit's triad ``N = D^-1 c = T u + b`` with ``T = I + L``: a calibration document's
usual keys hold that triad (``scale_factor_error`` 0 by construction, its sigma the relative
sigma of D; ``misalignment_rad`` = L; bias = D^-1 b_c) and ``body.gyro_matrix`` =
``(I + L_g) C_d_b``. For an SI log the same form holds with D near 1. ``model_matrix`` /
``lower_form`` convert to and from the full 3x3 matrix ``M = D (I+L) C``; ``upper_form`` /
``from_upper_form`` to and from the compensation form used by IMU-TK,
``u' = (I + U) K (c - b_c)`` with U strictly upper triangular, K diagonal (SI per count) and
``u' = R u`` in that form's own frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from sysid.fieldlogs.motions import matrix_rotvec
from sysid.model.frames import Array, lower_times_rotation
from sysid.model.sensors import MISALIGNMENT_INDEX, TriadModel

MODEL_COUNTS = ("c = D (I + L) C u + b_c: u in b (m/s^2 or rad/s); C = C_d_b (gyro), identity "
                "(accel); L = [[0,0,0],[yx,0,0],[zx,zy,0]] rad (lower triangular, applied "
                "after C); D = diag(scale_counts_per_mps2 | scale_counts_per_radps); b_c = "
                "bias_counts. The usual triad keys describe N = D^-1 c = (I + L) C u + D^-1 b_c "
                "(scale_factor_error 0 by construction; its sigma is the relative sigma of D); "
                "body.gyro_matrix = (I + L_g) C_d_b")

def _lower(mis: ArrayLike) -> Array:
    L = np.zeros((3, 3))
    for (i, j), m in zip(MISALIGNMENT_INDEX, np.asarray(mis, float), strict=True):
        L[i, j] = m
    return L


def model_matrix(scale: ArrayLike, misalignment: ArrayLike, rotation: ArrayLike | None = None
                 ) -> Array:
    """The full 3x3 matrix ``M = D (I + L) C`` of ``c = M u + b_c`` (counts per SI unit)."""
    C = np.eye(3) if rotation is None else np.asarray(rotation, float)
    return np.diag(np.asarray(scale, float)) @ (np.eye(3) + _lower(misalignment)) @ C


def lower_form(M: ArrayLike) -> tuple[Array, Array, Array]:
    """Split a full matrix into ``(D, L, C)``: diagonal scale (3,), misalignment (yx, zx, zy)
    and the rotation C (identity when M is lower triangular)."""
    T, C = lower_times_rotation(np.asarray(M, float))
    D = np.diag(T).copy()
    Ln = T / D[:, None]
    return D, np.array([Ln[i, j] for i, j in MISALIGNMENT_INDEX]), C


def upper_form(M: ArrayLike) -> tuple[Array, Array, Array]:
    """The compensation form ``u' = (I + U) K (c - b_c)``, ``u' = R u``: returns K (3,) (SI per
    count), U's (xy, xz, yz) entries and R (the rotation from b to that form's frame)."""
    Q, Rm = np.linalg.qr(np.linalg.inv(np.asarray(M, float)))  # M^-1 = Q Rm, Rm upper
    S = np.diag(np.sign(np.diag(Rm)))
    Q, Rm = Q @ S, S @ Rm
    if np.linalg.det(Q) < 0:
        raise ValueError("matrix has a negative determinant: not a scale and a rotation")
    K = np.diag(Rm).copy()
    U = Rm / K[None, :]
    return K, np.array([U[0, 1], U[0, 2], U[1, 2]]), Q.T


def from_upper_form(K: ArrayLike, U: ArrayLike, R: ArrayLike | None = None) -> Array:
    """The full matrix M of ``c = M u + b_c`` from the compensation form (see ``upper_form``)."""
    u01, u02, u12 = np.asarray(U, float)
    Up = np.array([[1.0, u01, u02], [0.0, 1.0, u12], [0.0, 0.0, 1.0]])
    Rm = np.eye(3) if R is None else np.asarray(R, float)
    return np.linalg.inv(Rm.T @ Up @ np.diag(np.asarray(K, float)))


@dataclass(frozen=True)
class CountsTriad:
    """One triad in the raw-count model ``c = D (I + L) C u + b_c`` (module docstring).

    scale: D, counts per SI unit, (3,); misalignment: (yx, zx, zy), rad; bias: b_c, counts;
    rotation: C (3, 3), identity for the accelerometer.
    """

    scale: Array
    misalignment: Array
    bias: Array
    rotation: Array = field(default_factory=lambda: np.eye(3))

    @property
    def matrix(self) -> Array:
        return model_matrix(self.scale, self.misalignment, self.rotation)

    @classmethod
    def from_matrix(cls, M: ArrayLike, bias: ArrayLike) -> CountsTriad:
        D, L, C = lower_form(M)
        return cls(D, L, np.asarray(bias, float).copy(), C)

    def apply(self, u: ArrayLike) -> Array:
        """Counts c for inputs u (SI), shape (..., 3)."""
        return np.asarray(u, float) @ self.matrix.T + self.bias

    def compensate(self, c: ArrayLike) -> Array:
        """Inputs u (SI) from counts c, shape (..., 3)."""
        u = np.linalg.solve(self.matrix, (np.asarray(c, float) - self.bias).T).T
        return np.asarray(u, np.float64)  # stubs: floating

    def triad(self) -> TriadModel:
        """The toolkit's triad of ``N = D^-1 c``: T = I + L, bias D^-1 b_c (SI)."""
        return TriadModel(np.zeros(3), self.misalignment, self.bias / self.scale)

    def vector(self) -> Array:
        """[D (3), L (3), b_c (3), rotation vector of C (3)]."""
        return np.concatenate([self.scale, self.misalignment, self.bias,
                               matrix_rotvec(self.rotation)])




__all__ = ["MODEL_COUNTS", "CountsTriad", "from_upper_form", "lower_form", "model_matrix",
           "upper_form"]
