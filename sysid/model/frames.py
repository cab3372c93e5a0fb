"""Rotations and small-angle algebra.

Rotations are active and right-handed; ``C_a_b`` maps coordinates in frame b to frame a
(``v_a = C_a_b @ v_b``). All angles in rad. Arrays of vectors have shape ``(..., 3)``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def rot_axis(axis: int, a: ArrayLike) -> Array:
    """Active rotations about coordinate axis ``axis`` (0 x, 1 y, 2 z) by angles ``a`` (rad):
    shape a.shape + (3, 3); about z ``[[c, -s, 0], [s, c, 0], [0, 0, 1]]``."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[..., axis, axis] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


def rot_x(a: ArrayLike) -> Array:
    """Active rotation(s) about x by ``a`` rad: ``[[1,0,0],[0,c,-s],[0,s,c]]``."""
    return rot_axis(0, a)


def rot_y(a: ArrayLike) -> Array:
    """Active rotation(s) about y by ``a`` rad."""
    return rot_axis(1, a)


def rot_z(a: ArrayLike) -> Array:
    """Active rotation(s) about z by ``a`` rad."""
    return rot_axis(2, a)


def skew(v: ArrayLike) -> Array:
    """Cross-product matrices ``[v x]`` of 3-vectors, shape (..., 3) -> (..., 3, 3), so
    ``skew(v) @ w == cross(v, w)``."""
    v = np.asarray(v, dtype=float)
    if v.shape == (3,):  # the common case, without the stacking
        x, y, z = v
        return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    out = np.zeros(v.shape + (3,))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def exp_so3(phi: ArrayLike) -> Array:
    """Rotation matrix ``expm([phi x])`` of rotation vectors ``phi`` (rad), shape (..., 3) ->
    (..., 3, 3), by Rodrigues' formula in numpy (its series below 1e-4 rad keeps it exact to
    rounding). scipy's Rotation costs about 40 us a call, which the factor graphs' inner loops
    and the simulator's per-sample increments felt."""
    phi = np.asarray(phi, dtype=float)
    if phi.shape == (3,):  # one vector: scalars, not masked arrays (the factors' inner loop)
        t2 = float(phi @ phi)
        t = math.sqrt(t2)
        a1, b1 = ((1.0 - t2 / 6.0, 0.5 - t2 / 24.0) if t2 < 1e-8
                  else (math.sin(t) / t, (1.0 - math.cos(t)) / t2))
        K1 = skew(phi)
        return np.eye(3) + a1 * K1 + b1 * (K1 @ K1)
    th2 = np.einsum("...i,...i->...", phi, phi)[..., None, None]
    small = th2 < 1e-8
    th = np.sqrt(th2)
    safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    K = skew(phi)
    return np.eye(3) + a * K + b * (K @ K)


def log_so3(C: ArrayLike) -> Array:
    """Rotation vector ``phi`` with ``exp_so3(phi) == C``, shape (..., 3, 3) -> (..., 3). The
    angle is atan2(|sin|, cos), exact for small angles; rotations above 3 rad, where the axis
    is ill-conditioned from the skew part, go to scipy."""
    C = np.asarray(C, dtype=float)
    v = 0.5 * np.stack([C[..., 2, 1] - C[..., 1, 2], C[..., 0, 2] - C[..., 2, 0],
                        C[..., 1, 0] - C[..., 0, 1]], axis=-1)  # sin(theta) * axis
    s = np.linalg.norm(v, axis=-1)
    th = np.arctan2(s, 0.5 * (np.trace(C, axis1=-2, axis2=-1) - 1.0))
    small = s < 1e-8
    phi = v * np.where(small, 1.0 + th**2 / 6.0, th / np.where(small, 1.0, s))[..., None]
    near_pi = th > 3.0
    if np.any(near_pi):
        from scipy.spatial.transform import Rotation  # here: scipy.spatial costs 0.3 s to import

        phi[near_pi] = Rotation.from_matrix(C[near_pi]).as_rotvec()
    return phi


def wahba(v_a: ArrayLike, v_b: ArrayLike, weights: ArrayLike | None = None) -> Array:
    """Exact least-squares rotation ``C_a_b`` minimising ``sum w |v_a - C_a_b v_b|^2`` (SVD of
    ``sum w v_a v_b^T``, the sign of its last singular vector chosen for a proper rotation:
    Kabsch; scipy's ``Rotation.align_vectors`` costs 0.3 s to import).

    ``v_a``, ``v_b``: shape ``(n, 3)``, n >= 2 non-parallel directions.
    """
    a, b = np.asarray(v_a, float), np.asarray(v_b, float)
    w = np.ones(len(a)) if weights is None else np.asarray(weights, float)
    U, _, Vt = np.linalg.svd((w[:, None] * a).T @ b)
    d = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    return U @ np.diag([1.0, 1.0, d]) @ Vt


def block_diag(*blocks: ArrayLike) -> Array:
    """The block-diagonal matrix of 2-D ``blocks`` (scipy.linalg's, without its 0.3 s import)."""
    mats = [np.atleast_2d(np.asarray(m, float)) for m in blocks]
    out = np.zeros((sum(m.shape[0] for m in mats), sum(m.shape[1] for m in mats)))
    r = c = 0
    for m in mats:
        out[r:r + m.shape[0], c:c + m.shape[1]] = m
        r, c = r + m.shape[0], c + m.shape[1]
    return out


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
