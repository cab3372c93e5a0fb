"""The body-frame values of a calibration from the fitted triads: the unification variant for a
method (``choose_unification``), the unification solved with the session's sidecar
(``unify_segments``), and M_g = T_g C_d_b, the mounting angles, the tilt and their sigmas written
into the ``Calibration`` (``set_body``)."""

from __future__ import annotations

import numpy as np

from sysid.estimators.shared import unify
from sysid.estimators.shared.triadfit import TriadFit
from sysid.io.calibration import M_INDEX, M_KEYS, Calibration
from sysid.model.chunk import TURNTABLE_ANGLE_SIGMA_KEY, SessionMeta
from sysid.model.errors import ConfigError
from sysid.model.frames import Array
from sysid.model.sensors import TriadModel, gyro_matrix_jacobians
from sysid.stream.segments import SegmentArrays

#: the unification option: ``auto`` picks per method (``choose_unification``), or a variant
UNIFICATIONS = ("auto", *unify.VARIANTS)


def check_unification(unification: str) -> None:
    """Refuse an unknown unification option with a ConfigError listing the choices."""
    if unification not in UNIFICATIONS:
        raise ConfigError(f"unification must be one of {UNIFICATIONS}, got {unification!r}")


def choose_unification(seg: SegmentArrays, method: str, requested: str) -> str:
    """The unification variant for ``method``: the requested one, or for ``auto`` the paper's
    eqs 25-27 for norm-linear and the angle-free variant whenever the rate runs allow it."""
    check_unification(requested)
    if requested != "auto":
        return requested
    if method == "norm-linear":
        return "table2-linear"
    return "angle-free" if unify.angle_free_axes_ok(seg) else "table2-exact"


def unify_segments(seg: SegmentArrays, meta: SessionMeta, variant: str, accel: TriadFit,
                   gyro: TriadFit) -> unify.Unification:
    """Run one unification variant with the session's gravity, latitude and the turntable
    error sigmas of its sidecar (``unify.TurntableSigma.from_extra``: the angular scatter
    estimated from the dwells when not stated, 5 arcsec zero and perpendicularity errors)."""
    ts = unify.TurntableSigma.from_extra(meta.extra, TURNTABLE_ANGLE_SIGMA_KEY)
    return unify.UNIFIERS[variant](seg, accel, gyro, meta.gravity_mps2, meta.latitude_rad, ts)


def gyro_matrix_sigma(gyro_cov: Array, gyro: TriadModel, C_d_b: Array, cov_C: Array) -> Array:
    """One-sigma (6,) of the off-diagonals of M_g = T_g C_d_b (m12 ... m32), treating the triad
    and the rotation as independent (analytic Jacobians, ``sensors.gyro_matrix_jacobians``)."""
    _, dp, dphi = gyro_matrix_jacobians(gyro, C_d_b)
    rows, cols = zip(*M_INDEX, strict=True)
    Jp, Jphi = dp[rows, cols], dphi[rows, cols]  # (6, 9), (6, 3)
    var = np.einsum("ij,jk,ik->i", Jp, gyro_cov, Jp) + np.einsum("ij,jk,ik->i", Jphi, cov_C, Jphi)
    return np.sqrt(np.clip(var, 0.0, None))


def set_body(cal: Calibration, u: unify.Unification, fg: TriadFit) -> None:
    """Fill the body-frame values of ``cal`` (M_g = T_g C_d_b, mounting angles, tilt) and their
    sigmas from a unification and the gyro triad fit; the unification's ``Convergence`` records
    join ``diagnostics["convergence"]``."""
    cal.theta4, cal.lambda4, cal.outer_tilt_rad = u.theta4, u.lambda4, u.tilt
    cal.gyro_matrix = fg.model.T @ u.C_d_b
    sig_m = gyro_matrix_sigma(fg.covariance, fg.model, u.C_d_b, u.cov_C_d_b)
    cal.sigma.update({f"body.{k}": float(s) for k, s in zip(M_KEYS, sig_m, strict=True)})
    st = np.sqrt(np.clip(np.diag(u.cov_theta4_tilt), 0.0, None))
    sl = np.sqrt(np.clip(np.diag(u.cov_lambda4), 0.0, None))
    for i, a in enumerate("xyz"):
        cal.sigma[f"body.theta4_{a}"] = float(st[i])
        cal.sigma[f"body.lambda4_{a}"] = float(sl[i])
    cal.sigma["body.tilt_x0"], cal.sigma["body.tilt_y0"] = float(st[3]), float(st[4])
    cal.covariance["C_d_b_rotvec"] = u.cov_C_d_b
    cal.diagnostics["unification"] = {"variant": u.variant, "definition": unify.DEFINITION,
                                      **u.diagnostics}
    if u.lever_arm_b_m is not None:
        cal.diagnostics["unification"]["lever_arm_b_m"] = u.lever_arm_b_m.tolist()
    cal.diagnostics.setdefault("convergence", []).extend(u.convergence)
