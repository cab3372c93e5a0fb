"""The motions of an unlabelled log: the rotation integrated over each motion between two
consecutive static poses, and what each motion can tell.

Integration: per-sample rotation vectors ``w dt`` (body frame) composed as quaternions,
vectorised in blocks of ``BLOCK`` samples (``compose_increments``: pairwise products;
``prefix_products``: the running product within each motion, which the gyro fit's analytic
Jacobian needs).

What a motion carries (``classify_motions``): every motion carries pose i's gravity direction
into pose i+1's (a ``tilt`` when that direction changes); a motion whose gravity direction
comes back (within ``TURN_MAX_TILT_DEG``) after a rotation about the vertical within
``TURN_WINDOW_DEG`` of a whole number of turns is a ``turn`` (the Ferraris protocol: a turn by
hand against a fixed edge): its angle about the vertical is that whole number of turns, which
fixes the gyro scale about that axis where the gravity direction says nothing. A motion across
a clock gap carries nothing (it cannot be integrated).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from sysid.model.frames import Array

#: Samples per block of the two-level products.
BLOCK = 32
TURN_WINDOW_DEG = 30.0
TURN_MAX_TILT_DEG = 10.0
_IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


def quat_mul(p: Array, q: Array) -> Array:
    """Hamilton product of scalar-last quaternions (scipy's order), shape (..., 4)."""
    px, py, pz, pw = np.moveaxis(p, -1, 0)
    qx, qy, qz, qw = np.moveaxis(q, -1, 0)
    return np.stack([pw * qx + px * qw + py * qz - pz * qy,
                     pw * qy - px * qz + py * qw + pz * qx,
                     pw * qz + px * qy - py * qx + pz * qw,
                     pw * qw - px * qx - py * qy - pz * qz], axis=-1)


def rotvec_quat(v: Array) -> Array:
    """Scalar-last quaternions of rotation vectors v (..., 3)."""
    a = np.sqrt(np.einsum("...i,...i->...", v, v))
    h = 0.5 * a
    small = a < 1e-4
    k = np.where(small, 0.5 - a * a / 48.0, np.sin(h) / np.where(small, 1.0, a))
    out = np.empty(v.shape[:-1] + (4,))
    out[..., :3] = v * k[..., None]
    out[..., 3] = np.cos(h)
    return out


def quat_matrix(q: Array) -> Array:
    """Rotation matrices (..., 3, 3) of unit scalar-last quaternions (..., 4)."""
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                     2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                     2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
                    axis=-1).reshape(q.shape[:-1] + (3, 3))


def rotvec_matrix(v: ArrayLike) -> Array:
    """Rotation matrices (..., 3, 3) of rotation vectors v (..., 3), rad: ``exp([v x])``."""
    return quat_matrix(rotvec_quat(np.asarray(v, float)))


def matrix_rotvec(C: ArrayLike) -> Array:
    """Rotation vector (3,) of a rotation matrix C (3, 3): ``log``; numpy only (this command
    avoids importing scipy.spatial), scipy's for angles within 1e-6 rad of pi."""
    C = np.asarray(C, float)
    c = float(np.clip(0.5 * (np.trace(C) - 1.0), -1.0, 1.0))
    a = math.acos(c)
    if a > math.pi - 1e-6:
        from sysid.model.frames import log_so3

        return log_so3(C)
    w = 0.5 * np.array([C[2, 1] - C[1, 2], C[0, 2] - C[2, 0], C[1, 0] - C[0, 1]])
    return w * (a / math.sin(a) if a > 1e-8 else 1.0)


def _reduce(q: Array) -> Array:
    """Ordered product of quaternions along axis 1 of (m, L, 4), pairwise: (m, 4)."""
    while q.shape[1] > 1:
        if q.shape[1] % 2:
            q = np.concatenate([q, np.broadcast_to(_IDENTITY, (len(q), 1, 4))], 1)
        q = quat_mul(q[:, 0::2], q[:, 1::2])
    return q[:, 0]


def motion_blocks(lengths: ArrayLike) -> tuple[Array, np.ndarray]:
    """Layout of motions of the given sample counts for ``compose_increments``: where each
    motion's samples go in a flat, block-padded array (start offsets, (m,)) and the block
    table (m, max blocks) of block indices, -1 past a motion's end."""
    nb = -(-np.asarray(lengths, int) // BLOCK)
    first = np.concatenate(([0], np.cumsum(nb)[:-1]))
    table = np.full((len(nb), int(nb.max())), -1)
    for k, (f, n) in enumerate(zip(first, nb, strict=True)):
        table[k, :n] = np.arange(f, f + n)
    return first * BLOCK, table


def compose_increments(rotvecs: Array, table: np.ndarray) -> Array:
    """Products ``exp(v_1) exp(v_2) ... exp(v_L)`` of each motion's body-frame increments.

    rotvecs: (n_blocks * BLOCK, 3) in the layout of ``motion_blocks`` (zero padding);
    table: its block table. Pairwise reduction within blocks, then over each motion's blocks
    (log2 vectorised steps each). Returns (m, 3, 3)."""
    return compose_blocks(rotvec_quat(rotvecs).reshape(-1, BLOCK, 4), table)


def compose_blocks(q: Array, table: np.ndarray) -> Array:
    """Products of quaternions q (n_blocks, L, 4) within each block, then over each motion's
    blocks (``motion_blocks``' table): (m, 3, 3)."""
    b = np.vstack([_reduce(q), _IDENTITY])  # index -1: identity
    return quat_matrix(_reduce(b[table]))


def prefix_products(rotvecs: Array, table: np.ndarray, block: int = BLOCK
                    ) -> tuple[Array, Array]:
    """Running products ``P_j = exp(v_1) ... exp(v_j)`` within each motion (inclusive), as
    matrices (n_blocks * block, 3, 3) in the layout of ``motion_blocks``, and each motion's
    total (m, 3, 3). A scan within the blocks, then over each motion's blocks. block: entries
    per block (``BLOCK``; fewer for increments summed over groups of samples)."""
    q = rotvec_quat(rotvecs).reshape(-1, block, 4)
    for i in range(1, block):
        q[:, i] = quat_mul(q[:, i - 1], q[:, i])
    last = np.vstack([q[:, -1], _IDENTITY])
    before = np.empty((len(q) + 1, 4))  # product of a block's predecessors in its motion
    before[-1] = _IDENTITY
    run = np.broadcast_to(_IDENTITY, (len(table), 4)).copy()
    for c in range(table.shape[1]):
        idx = table[:, c]
        ok = idx >= 0
        before[idx[ok]] = run[ok]
        run[ok] = quat_mul(run[ok], last[idx[ok]])
    P = quat_mul(before[:-1, None, :], q)
    return quat_matrix(P.reshape(-1, 4)), quat_matrix(run)


@dataclass(frozen=True)
class Motion:
    """The motion between static poses ``i`` and ``i + 1``: samples [start, stop), times (s),
    the change of the gravity direction (deg), the angle turned about the vertical (deg, by
    the nominal gyro), its kind (``tilt``, ``turn``, ``tilt+turn`` or ``gap``) and, for a
    turn, the whole number of turns it is taken to be."""

    i: int
    start: int
    stop: int
    t_start_s: float
    t_end_s: float
    tilt_deg: float
    vertical_deg: float
    kind: str
    turns: int = 0

    @property
    def carries_turn(self) -> bool:
        return self.turns != 0


def classify_motions(spans: list[tuple[int, int]], t_s: Array, u: Array, w_radps: Array,
                     gaps: np.ndarray) -> list[Motion]:
    """What each motion carries (module docstring). spans: samples [lo, hi) of each motion;
    u: unit up directions at the poses (m + 1, 3); w_radps: the nominally scaled gyro (n, 3);
    gaps: per-sample flags of a clock gap before the sample."""
    dt = np.diff(t_s, prepend=t_s[0] - (t_s[1] - t_s[0]))
    out = []
    for i, (lo, hi) in enumerate(spans):
        tilt = math.degrees(math.acos(float(np.clip(u[i] @ u[i + 1], -1.0, 1.0))))
        axis = u[i] + u[i + 1]
        axis /= max(float(np.linalg.norm(axis)), 1e-12)
        vert = math.degrees(float(np.sum((w_radps[lo:hi] @ axis) * dt[lo:hi])))
        turns = round(vert / 360.0)
        is_turn = (turns != 0 and tilt <= TURN_MAX_TILT_DEG
                   and abs(vert - 360.0 * turns) <= TURN_WINDOW_DEG)
        kind = "gap" if gaps[lo:hi + 1].any() else (
            "turn" if is_turn and tilt < 2.0 else "tilt+turn" if is_turn else "tilt")
        out.append(Motion(i, lo, hi, float(t_s[lo - 1]) if lo else float(t_s[0]),
                          float(t_s[hi - 1]), tilt, vert, kind,
                          turns if is_turn and kind != "gap" else 0))
    return out


__all__ = ["BLOCK", "TURN_MAX_TILT_DEG", "TURN_WINDOW_DEG", "Motion", "classify_motions",
           "compose_blocks", "compose_increments", "motion_blocks", "prefix_products",
           "matrix_rotvec", "quat_matrix", "quat_mul", "rotvec_matrix", "rotvec_quat"]
