"""Rotations and small-angle algebra.

Rotations are active and right-handed; ``C_a_b`` maps coordinates in frame b to frame a
(``v_a = C_a_b @ v_b``). All angles in rad. Arrays of vectors have shape ``(..., 3)``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def rot_x(a: float) -> Array:
    """Active rotation about x by ``a`` rad: ``[[1,0,0],[0,c,-s],[0,s,c]]``."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> Array:
    """Active rotation about y by ``a`` rad."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> Array:
    """Active rotation about z by ``a`` rad."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def skew(v: ArrayLike) -> Array:
    """Cross-product matrix ``[v x]`` of a 3-vector, so ``skew(v) @ w == cross(v, w)``."""
    x, y, z = np.asarray(v, dtype=float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def exp_so3(phi: ArrayLike) -> Array:
    """Rotation matrix ``expm([phi x])`` of a rotation vector ``phi`` (rad)."""
    from scipy.spatial.transform import Rotation  # here: scipy.spatial costs 0.3 s to import

    return Rotation.from_rotvec(np.asarray(phi, dtype=float)).as_matrix()


def log_so3(C: ArrayLike) -> Array:
    """Rotation vector ``phi`` with ``exp_so3(phi) == C``."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(C, dtype=float)).as_rotvec()


def exp_so3_many(phi: ArrayLike) -> Array:
    """``exp_so3`` of many rotation vectors, shape (n, 3) -> (n, 3, 3), in numpy (Rodrigues;
    the series below 1e-4 rad keeps it exact to rounding). For the simulator's per-sample
    increments, where scipy's per-call overhead dominated."""
    phi = np.asarray(phi, dtype=float)
    th2 = np.einsum("ni,ni->n", phi, phi)
    small = th2 < 1e-8
    th = np.sqrt(th2)
    safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(safe)) / np.where(small, 1.0, th2))
    K = np.zeros(phi.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -phi[..., 2], phi[..., 1], -phi[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = phi[..., 2], -phi[..., 1], phi[..., 0]
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


def log_so3_many(C: ArrayLike) -> Array:
    """``log_so3`` of many rotations whose angles are below about 3 rad, shape (n, 3, 3) ->
    (n, 3); angle from atan2(|sin|, cos), so it stays exact for small angles. Nearer pi
    (the axis is then ill-conditioned from the skew part) use ``log_so3``."""
    C = np.asarray(C, dtype=float)
    v = 0.5 * np.stack([C[:, 2, 1] - C[:, 1, 2], C[:, 0, 2] - C[:, 2, 0],
                        C[:, 1, 0] - C[:, 0, 1]], axis=-1)  # sin(theta) * axis
    s = np.linalg.norm(v, axis=-1)
    c = 0.5 * (C[:, 0, 0] + C[:, 1, 1] + C[:, 2, 2] - 1.0)
    th = np.arctan2(s, c)
    if np.any(th > 3.0):
        raise ValueError("log_so3_many: a rotation angle above 3 rad; use log_so3")
    small = s < 1e-8
    k = np.where(small, 1.0 + th**2 / 6.0, th / np.where(small, 1.0, s))
    return v * k[:, None]


def wahba(v_a: ArrayLike, v_b: ArrayLike, weights: ArrayLike | None = None) -> Array:
    """Exact least-squares rotation ``C_a_b`` minimising ``sum w |v_a - C_a_b v_b|^2`` (SVD).

    ``v_a``, ``v_b``: shape ``(n, 3)``, n >= 2 non-parallel directions.
    """
    from scipy.spatial.transform import Rotation

    C, _ = Rotation.align_vectors(np.asarray(v_a, float), np.asarray(v_b, float), weights)
    return C.as_matrix()


def flip_lower_cholesky(A: ArrayLike) -> Array:
    """Lower-triangular ``L`` with positive diagonal and ``A = L.T @ L`` (a reversed Cholesky).

    Used to recover ``T^-1`` from the ellipsoid matrix ``A = T^-T T^-1`` with T lower
    triangular. Raises ``numpy.linalg.LinAlgError`` if A is not positive definite.
    """
    A = np.asarray(A, dtype=float)
    J = np.eye(3)[::-1]
    C = np.linalg.cholesky(J @ A @ J)  # J A J = C C^T, C lower
    return (J @ C @ J).T


def lower_times_rotation(M: ArrayLike) -> tuple[Array, Array]:
    """Factor a 3x3 matrix as ``M = T @ C`` with T lower triangular (positive diagonal) and C
    a proper rotation. This splits a body-frame gyro matrix ``M_g = T_g C_d_b`` (eq 24) into
    the triad model and the frame rotation.
    """
    M = np.asarray(M, dtype=float)
    # M^T = Q R (QR) -> M = R^T Q^T; R^T is lower triangular, Q^T orthogonal.
    Q, R = np.linalg.qr(M.T)
    D = np.diag(np.sign(np.diag(R)))
    T, C = (D @ R).T, (Q @ D).T
    if np.linalg.det(C) < 0:
        raise ValueError("matrix has a negative determinant: not a scale and a rotation")
    return T, C
