"""The strapdown navigation equations of systematic calibration and their error model, written
once for the batch fit, the navigation-error Kalman filter and the factor graph
(``sysid.estimators.systematic``).

Model (frames and rotations as docs/conventions.md; n = ENU, fixed to the Earth):
- Compensation of the raw outputs of one sample (``compensate``), inverse of the sensor model
  N_a,i = u_i + ka2_i u_i^2 + b_a,i with u = T_a f (each accelerometer at its own position) and
  N_g = M_g w_b + b_g (eq 24):
      w_b = M_g^-1 (N_g - b_g)
      f_b = T_a^-1 (a0 - ka2 * a0^2) - lever(w_b, dw_b/dt) - tau w_b x f_m,  a0 = N_a - b_a
  ``lever``: the x and y accelerometers sit at r_x, r_y from the z accelerometer (the reference
  point of the velocity): component i of dw/dt x r_i + w x (w x r_i). ``tau``: the
  accelerometer samples lag the gyro's by tau, f(t - tau) = f(t) + tau w x f to first order.
  The quadratic term is inverted to first order in ka2 (the next term is ka2^2 u^3, below
  1e-8 g at 30 ug/g^2). At rest the lever-arm and time-offset terms vanish (``at_rest``).
- Attitude C_n_b and velocity v_n per sample of length dt (``integrate``):
      C_n_b(k+1) = E(dt) C_n_b(k) exp([w_b dt x]),  E(t) = exp(-[w_ie^n t x])
      v_n(k+1)   = v_n(k) + C_n_b(mid) f_b dt + g_n dt,  C_n_b(mid) = E C_n_b(k) exp([w_b dt/2 x])
  The Earth-rate factors commute to the left, so over an interval C_end = E(T) C_0 A_N with A_N
  the product of the body increments. Single-axis turns have no coning; the increments are
  taken as the rotation vector of each sample (exact for sysid's simulator and for a table
  turning one axis at a time). Velocities are tiny (the IMU stays on the table), so Coriolis
  and transport terms are left out.
- Residuals: a rest k (the IMU still, attitude C_k constant) gives the mean specific force
  and rate in b, r_a = mean f_b - C_k^T (0, 0, g) and r_g = mean w_b - C_k^T w_ie^n
  (``rest_residual``); a motion between rests k and k+1 gives the attitude closure
  r_rot = log(C_k+1^T E(T) C_k A_N) and the velocity closure r_v = sum C_n_b f_b dt + g_n T
  (``motion_residual``): zero velocity at both rests.

First-order error model (``Interval``): perturbations of the parameter vector p and a left
perturbation psi of the start attitude (C_0 -> exp([psi x]) C_0, rad in n) move the end
attitude by a right perturbation eps (rad, in the end body frame) and the velocity change by
dV (m/s in n): eps = eps_p dp, dV = dV_p dp + dV_psi psi. White sensor noise (densities per
axis: ARW rad/sqrt(s), VRW m/s/sqrt(s)) gives the covariance of (eps, dV), shape (6, 6).
The filter chains these over short blocks; the batch and the graph over whole motions.

Parameter vector p (``Layout``; SI): accelerometer triad [dK(3), yx, zx, zy, bias(3) m/s^2]
(T_a lower triangular in b), the gyro matrix M_g - I (9, row-major, in b), gyro bias b_g
(3, rad/s); then the extras switched on by name: ``quadratic`` ka2 (3, 1/(m/s^2)),
``lever_arms`` r_x, r_y (6, m, in b), ``time_offset`` tau (1, s).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sysid.model.errors import ConfigError
from sysid.model.frames import Array, exp_so3, log_so3, skew
from sysid.model.sensors import MISALIGNMENT_INDEX

#: The extras a systematic fit can switch on, by name, and their sizes.
EXTRAS: dict[str, int] = {"quadratic": 3, "lever_arms": 6, "time_offset": 1}
CORE_SIZE = 21


@dataclass(frozen=True)
class Layout:
    """Where each group sits in the parameter vector p. ``extras``: names from ``EXTRAS``, in
    ``EXTRAS`` order whatever order they were given in."""

    extras: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        unknown = [e for e in self.extras if e not in EXTRAS]
        if unknown:
            raise ConfigError(f"unknown systematic extra(s) {', '.join(map(repr, unknown))}; "
                              f"choose from {', '.join(EXTRAS)}")
        object.__setattr__(self, "extras", tuple(e for e in EXTRAS if e in self.extras))

    @property
    def size(self) -> int:
        return CORE_SIZE + sum(EXTRAS[e] for e in self.extras)

    @staticmethod
    def core(group: str) -> slice:
        """The slice of a core group: ``accel``, ``gyro_matrix`` or ``gyro_bias``."""
        return {"accel": slice(0, 9), "gyro_matrix": slice(9, 18),
                "gyro_bias": slice(18, 21)}[group]

    def slice(self, group: str) -> slice | None:
        """The slice of ``group`` (a core group or an extra), None for an extra that is
        off."""
        if group in ("accel", "gyro_matrix", "gyro_bias"):
            return self.core(group)
        start = CORE_SIZE
        for e in self.extras:
            if e == group:
                return slice(start, start + EXTRAS[e])
            start += EXTRAS[e]
        return None

    def names(self) -> list[str]:
        """One name per entry of p (document-style: accel.dKx, gyro.M12, accel.ka2x, ...)."""
        out = [f"accel.{n}" for n in ("dKx", "dKy", "dKz", "yx", "zx", "zy", "bx", "by", "bz")]
        out += [f"gyro.M{i + 1}{j + 1}" for i in range(3) for j in range(3)]
        out += [f"gyro.b{a}" for a in "xyz"]
        for e in self.extras:
            if e == "quadratic":
                out += [f"accel.ka2{a}" for a in "xyz"]
            elif e == "lever_arms":
                out += [f"accel.r{s}{a}" for s in "xy" for a in "xyz"]
            else:
                out += ["accel.tau"]
        return out


@dataclass(frozen=True)
class Raw:
    """Raw outputs of consecutive samples in SI: gyro increments dtheta (rad) and accelerometer
    increments dv (m/s), shape (n, 3); sample lengths dt_s (n,); the raw gyro's time derivative
    dw_dt (rad/s^2, (n, 3): central differences over the stream, for the lever-arm term)."""

    dtheta: Array
    dv: Array
    dt_s: Array
    dw_dt: Array

    def __len__(self) -> int:
        return int(self.dt_s.shape[0])

    def __getitem__(self, index: slice) -> Raw:
        return Raw(self.dtheta[index], self.dv[index], self.dt_s[index], self.dw_dt[index])


def rate_derivative(w_radps: Array, t_s: Array, before: tuple[Array, float] | None = None,
                    after: tuple[Array, float] | None = None) -> Array:
    """Central differences of a piece of the raw rate stream, rad/s^2, shape (n, 3): w_radps
    (n, 3) at times t_s (n,); ``before`` and ``after`` the (rate (3,), time) of the samples
    beside the piece, None where the stream ends there (one-sided; 0 for a lone sample)."""
    n = len(w_radps)
    if n == 0:
        return np.zeros((0, 3))
    w = np.vstack([before[0][None] if before else w_radps[:1], w_radps,
                   after[0][None] if after else w_radps[-1:]])
    t = np.concatenate([[before[1] if before else t_s[0]], t_s,
                        [after[1] if after else t_s[-1]]])
    span = t[2:] - t[:-2]
    dw = np.zeros((n, 3))
    ok = span > 0.0
    dw[ok] = (w[2:] - w[:-2])[ok] / span[ok, None]
    return dw


@dataclass(frozen=True)
class Compensated:
    """Compensated samples: body increments phi (rad, (n, 3)) and specific force f_b (m/s^2,
    (n, 3)) at the reference point, and their derivatives by p, shape (n, 3, P)."""

    phi: Array
    f_b: Array
    dphi_dp: Array
    df_dp: Array


def _unpack(p: Array, layout: Layout) -> tuple[Array, Array, Array, Array, Array, Array, float]:
    a = p[layout.core("accel")]
    T = np.diag(1.0 + a[0:3])
    for (i, j), m in zip(MISALIGNMENT_INDEX, a[3:6], strict=True):
        T[i, j] = m
    M = np.eye(3) + p[layout.core("gyro_matrix")].reshape(3, 3)
    sq, sl, st = layout.slice("quadratic"), layout.slice("lever_arms"), layout.slice("time_offset")
    ka2 = p[sq] if sq is not None else np.zeros(3)
    arms = p[sl].reshape(2, 3) if sl is not None else np.zeros((2, 3))
    tau = float(p[st][0]) if st is not None else 0.0
    return T, a[6:9], M, p[layout.core("gyro_bias")], ka2, arms, tau


def compensate(p: Array, raw: Raw, layout: Layout, at_rest: bool = False) -> Compensated:
    """The compensated body increments and specific force of each sample and their
    derivatives by p (module docstring). ``at_rest``: the samples of a rest, where the lever
    arms and the time offset have no effect (the body does not turn relative to the Earth:
    taking the gyro's inertial rate there would put tau w_ie x g, 0.4 ug at 5 ms, into the
    rest; while turning, w_ie is below 1e-3 of the rate)."""
    T, b_a, M, b_g, ka2, arms, tau = _unpack(p, layout)
    n, P = len(raw), layout.size
    dt = raw.dt_s[:, None]
    Ti, Mi = np.linalg.inv(T), np.linalg.inv(M)
    w = (raw.dtheta / dt - b_g) @ Mi.T
    a0 = raw.dv / dt - b_a
    u = a0 - ka2 * a0**2
    f_m = u @ Ti.T
    dphi = np.zeros((n, 3, P))
    sg = layout.core("gyro_matrix")
    # d(M^-1 x)/dM_ab = -M^-1[:, a] w_b: column (a, b) of the row-major block
    dw_dM = -Mi[None, :, :, None] * w[:, None, None, :]  # (n, 3, a, b)
    dphi[:, :, sg] = dw_dM.reshape(n, 3, 9) * dt[:, :, None]
    dphi[:, :, layout.core("gyro_bias")] = -Mi[None] * dt[:, :, None]
    df = np.zeros((n, 3, P))
    sa = layout.core("accel")
    cols = np.zeros((n, 3, 9))
    for k, (i, j) in enumerate(((0, 0), (1, 1), (2, 2), *MISALIGNMENT_INDEX)):
        cols[:, :, k] = -Ti[None, :, i] * f_m[:, j:j + 1]  # d(T^-1 u)/dT_ij
    cols[:, :, 6:9] = -Ti[None] * (1.0 - 2.0 * ka2 * a0)[:, None, :]
    df[:, :, sa] = cols
    sq = layout.slice("quadratic")
    if sq is not None:
        df[:, :, sq] = -Ti[None] * (a0**2)[:, None, :]
    f_b = f_m.copy()
    if at_rest:
        tau, sl, st = 0.0, None, None
    else:
        sl, st = layout.slice("lever_arms"), layout.slice("time_offset")
    if tau != 0.0:  # d(w x f_m) = dw x f_m + w x df_m, before the lever and tau columns
        wxf = np.cross(w, f_m)
        f_b -= tau * wxf
        df -= tau * (skew(w) @ df - skew(f_m) @ (dphi / dt[:, :, None]))
    if st is not None:
        df[:, :, st.start] = -np.cross(w, f_m)
    if sl is not None:
        dw = raw.dw_dt @ Mi.T
        W = skew(dw) + skew(w) @ skew(w)  # (n, 3, 3): the acceleration of r relative to 0
        f_b[:, 0] -= W[:, 0, :] @ arms[0]
        f_b[:, 1] -= W[:, 1, :] @ arms[1]
        df[:, 0, sl.start:sl.start + 3] = -W[:, 0, :]
        df[:, 1, sl.start + 3:sl.stop] = -W[:, 1, :]
        # through the gyro calibration: d(dw x r + w x (w x r)) = d(dw) x r + dw_p x (w x r)
        # + w x (dw_p x r)
        dw_p = dphi / dt[:, :, None]
        ddw_p = np.zeros_like(dw_p)
        ddw_p[:, :, sg] = (-Mi[None, :, :, None] * dw[:, None, None, :]).reshape(n, 3, 9)
        Wx = skew(w)
        for i in (0, 1):
            rx = skew(arms[i])
            dl = -(rx @ ddw_p) - skew(np.cross(w, arms[i])) @ dw_p - Wx @ (rx @ dw_p)
            df[:, i, :] -= dl[:, i, :]
    return Compensated(w * dt, f_b, dphi, df)


def right_jacobian(phi: Array) -> Array:
    """Right Jacobian of SO(3), exp(phi + d) ~ exp(phi) exp(J_r(phi) d), shape (..., 3) ->
    (..., 3, 3)."""
    phi = np.asarray(phi, float)
    t2 = np.einsum("...i,...i->...", phi, phi)[..., None, None]
    t = np.sqrt(t2)
    small = t2 < 1e-8
    safe = np.where(small, 1.0, t)
    a = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    b = np.where(small, 1.0 / 6.0 - t2 / 120.0, (safe - np.sin(safe)) / safe**3)
    K = skew(phi)
    return np.eye(3) - a * K + b * (K @ K)


def right_jacobian_inverse(phi: Array) -> Array:
    """Inverse of ``right_jacobian`` for one rotation vector, shape (3,) -> (3, 3)."""
    t2 = float(phi @ phi)
    K = skew(phi)
    if t2 < 1e-8:
        c = 1.0 / 12.0 + t2 / 720.0
    else:
        t = np.sqrt(t2)
        c = 1.0 / t2 - (1.0 + np.cos(t)) / (2.0 * t * np.sin(t))
    return np.eye(3) + 0.5 * K + c * (K @ K)


def prefix_products(R: Array) -> Array:
    """Inclusive running products R_0 R_1 ... R_i of rotation matrices, shape (n, 3, 3), by a
    doubling scan (log2 n batched products instead of n small ones)."""
    P = np.array(R, dtype=float, copy=True)
    shift = 1
    while shift < len(P):
        P[shift:] = P[:-shift] @ P[shift:]
        shift *= 2
    return P


@dataclass(frozen=True)
class Interval:
    """The strapdown solution over consecutive samples from attitude C_0 (module docstring).

    A_end: body-frame rotation over the interval, (3, 3); E_end: the Earth's rotation over it
    in n, (3, 3), so C_end = E_end C_0 A_end; dV: sum C_n_b f_b dt without gravity, m/s (3,);
    duration_s; eps_p (3, P), dV_p (3, P), dV_psi (3, 3): first-order error model; cov: (6, 6)
    covariance of (eps, dV) from white sensor noise (None without densities); q_start, q_end:
    derivatives of (eps, dV) by the rounding a pulse counter carries at the interval's start and
    end (``Rounding``), (6, 6) each (None for unquantised outputs)."""

    A_end: Array
    E_end: Array
    dV: Array
    duration_s: float
    eps_p: Array
    dV_p: Array
    dV_psi: Array
    cov: Array | None
    q_start: Array | None = None
    q_end: Array | None = None


@dataclass(frozen=True)
class Rounding:
    """Pulse counters that carry their fraction: the sum of a sample run's pulse increments
    misses the true one by ``e_start - e_end``, the fractions left in the counter at the run's
    two ends (each uniform in [0, 1) pulse, variance 1/12, shared by the runs on either side).
    gyro_rad, accel_mps: one pulse in SI (rad, m/s), shape (3,); columns of ``q_start`` and
    ``q_end``: the fractions of the gyro x, y, z and the accelerometer x, y, z counters."""

    gyro_rad: Array
    accel_mps: Array

    #: variance of one fraction, pulses^2
    VARIANCE = 1.0 / 12.0


def integrate(comp: Compensated, C_n_b0: Array, w_ie_n: Array, dt_s: Array,
              arw: Array | None = None, vrw: Array | None = None,
              rounding: Rounding | None = None) -> Interval:
    """Attitude and velocity change over the compensated samples ``comp`` from C_n_b0, with
    the first-order error model and, given the densities ``arw`` (rad/sqrt(s)) and ``vrw``
    (m/s/sqrt(s)), shape (3,), the noise covariance; with ``rounding``, the derivatives by the
    counters' fractions at the two ends (the first sample's increment carries +e_start, the
    last one's -e_end; the fractions inside telescope, their rotation by one sample's turn,
    below 1e-2 of these, left out)."""
    if len(dt_s) == 0:
        raise ConfigError("strapdown: an interval needs at least one sample")
    phi = comp.phi
    A_next = prefix_products(exp_so3(phi))  # A_{i+1}
    A_prev = np.concatenate([np.eye(3)[None], A_next[:-1]])
    A_mid = A_prev @ exp_so3(0.5 * phi)
    t_end = np.cumsum(dt_s)
    E_mid = exp_so3(-np.outer(t_end - 0.5 * dt_s, w_ie_n))
    CE = E_mid @ C_n_b0  # (n, 3, 3)
    M_mid = CE @ A_mid   # C_n_b at mid-sample
    f_n = np.einsum("nij,nj->ni", M_mid, comp.f_b)
    dV = (f_n * dt_s[:, None]).sum(axis=0)
    A_end = A_next[-1]
    # attitude: G_j = A_{j+1} J_r(phi_j) dphi_j/dp in the start body frame
    G = A_next @ right_jacobian(phi) @ comp.dphi_dp
    S = np.cumsum(G, axis=0) - G  # exclusive sums
    eps_p = A_end.T @ G.sum(axis=0)
    fx = skew(f_n) * dt_s[:, None, None]  # [f_n x] dt
    H = S + 0.5 * (A_mid @ comp.dphi_dp)
    dV_p = np.einsum("nij,njp->ip", M_mid, comp.df_dp * dt_s[:, None, None]) \
        - np.einsum("nij,njk,nkp->ip", fx, CE, H)
    dV_psi = -np.einsum("nij,njk->ik", fx, E_mid)
    cov = q_start = q_end = None
    if (arw is not None and vrw is not None) or rounding is not None:
        # gyro error of sample j: eps <- A_end^T A_{j+1}; dV <- -(sum_{i>j} [f_n,i x] E_i dt
        # + [f_n,j x] E_j dt / 2) C_0 A_{j+1}; accelerometer error: dV <- C_n_b(mid) dt
        FE = fx @ E_mid
        F_after = FE[::-1].cumsum(axis=0)[::-1] - FE
        B = np.concatenate([A_end.T[None] @ A_next,
                            -(F_after + 0.5 * FE) @ (C_n_b0 @ A_next)], axis=1)  # (n, 6, 3)
        if arw is not None and vrw is not None:
            cov = np.einsum("nia,a,nja->ij", B, arw**2, B * dt_s[:, None, None])
            cov[3:, 3:] += np.einsum("nia,a,nja->ij", M_mid, vrw**2,
                                     M_mid * dt_s[:, None, None])
        if rounding is not None:
            def ends(j: int) -> Array:
                G = np.zeros((6, 6))
                G[:, :3] = B[j] * rounding.gyro_rad[None, :]
                G[3:, 3:] = M_mid[j] * rounding.accel_mps[None, :]
                return G

            q_start, q_end = ends(0), -ends(-1)
    T = float(t_end[-1])
    return Interval(A_end, exp_so3(-T * w_ie_n), dV, T, eps_p, dV_p, dV_psi, cov, q_start,
                    q_end)


@dataclass(frozen=True)
class Residual:
    """A residual r (m,), its derivatives by p (m, P) and by the left attitude perturbations
    of the rests it ties (one (m, 3) block per rest), its noise covariance (m, m), and its
    derivatives by the counters' fractions at its start and end (``Rounding``; (m, 6) each,
    None for unquantised outputs)."""

    r: Array
    J_p: Array
    J_att: tuple[Array, ...]
    cov: Array
    J_q: tuple[Array, Array] | None = None


def motion_residual(it: Interval, C_k: Array, C_k1: Array, gravity_n: Array) -> Residual:
    """Attitude and velocity closure of a motion between rests with attitudes C_k, C_k1
    (C_n_b, held through each rest), shape (6,): [log(C_k1^T E C_k A_end) (rad), velocity
    change (m/s)]. ``it`` must be integrated from C_k."""
    Q = C_k1.T @ it.E_end @ C_k @ it.A_end
    r_rot = log_so3(Q)
    Ji = right_jacobian_inverse(r_rot)
    J_p = np.vstack([Ji @ it.eps_p, it.dV_p])
    J_k = np.vstack([Ji @ it.A_end.T @ C_k.T, it.dV_psi])
    J_k1 = np.vstack([-Ji @ Q.T @ C_k1.T, np.zeros((3, 3))])
    r = np.concatenate([r_rot, it.dV + gravity_n * it.duration_s])
    if it.cov is None:
        raise ConfigError("motion residual: the interval was integrated without noise densities")
    J_q = None
    if it.q_start is not None and it.q_end is not None:
        J_q = (np.vstack([Ji @ it.q_start[:3], it.q_start[3:]]),
               np.vstack([Ji @ it.q_end[:3], it.q_end[3:]]))
    return Residual(r, J_p, (J_k, J_k1), it.cov, J_q)


def rest_residual(comp: Compensated, dt_s: Array, C_k: Array, gravity_n: Array,
                  w_ie_n: Array, arw: Array, vrw: Array,
                  rounding: Rounding | None = None) -> Residual:
    """Mean specific force and rate of a rest against gravity and the Earth rate seen at
    attitude C_k (C_n_b), shape (6,): [f_b - C_k^T (-g_n) (m/s^2), w_b - C_k^T w_ie^n
    (rad/s)]; with ``rounding``, the means' derivatives by the counters' end fractions."""
    T = float(dt_s.sum())
    wts = dt_s[:, None] / T
    f = (comp.f_b * wts).sum(axis=0)
    w = (comp.phi / T).sum(axis=0)
    up = -gravity_n
    r = np.concatenate([f - C_k.T @ up, w - C_k.T @ w_ie_n])
    J_p = np.vstack([np.einsum("n,nip->ip", wts[:, 0], comp.df_dp),
                     comp.dphi_dp.sum(axis=0) / T])
    J_k = np.vstack([-C_k.T @ skew(up), -C_k.T @ skew(w_ie_n)])
    cov = np.diag(np.concatenate([vrw**2, arw**2]) / T)
    J_q = None
    if rounding is not None:
        Js = np.zeros((6, 6))
        Js[:3, 3:] = np.diag(rounding.accel_mps) / T
        Js[3:, :3] = np.diag(rounding.gyro_rad) / T
        J_q = (Js, -Js)
    return Residual(r, J_p, (J_k,), cov, J_q)


__all__ = ["CORE_SIZE", "EXTRAS", "Compensated", "Interval", "Layout", "Raw", "Residual",
           "Rounding",
           "compensate", "integrate", "motion_residual", "prefix_products",
           "rate_derivative", "rest_residual", "right_jacobian", "right_jacobian_inverse"]
