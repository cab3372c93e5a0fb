"""The calibration document of a systematic fit: the parameter vector p and its covariance
(``sysid.model.strapdown.Layout``) as the toolkit's ``Calibration``.

The accelerometer triad is in b (T_a lower triangular); the gyro's body-frame matrix M_g is
split as M_g = T_g C_d_b (eq 24) for the gyro triad in d. No table angle is used, so the
mounting angles theta4, lambda4 and the outer-axis tilt stay NaN. The extras switched on are
under ``diagnostics["systematic"]["extras"]`` with their sigmas.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sysid.estimators.shared.lsq import numeric_jacobian
from sysid.io.calibration import M_INDEX, M_KEYS, SENSOR_PARAMETERS, Calibration
from sysid.model.frames import Array, lower_times_rotation
from sysid.model.sensors import MISALIGNMENT_INDEX, TriadModel
from sysid.model.strapdown import Layout

#: The flat names (``io.calibration``) a systematic document states: both triads and the
#: gyro's body-frame matrix; no table angle, so theta4, lambda4 and the tilts stay NaN.
PARAMETERS = SENSOR_PARAMETERS + tuple(f"body.{k}" for k in M_KEYS)


def _gyro_triad_vector(m: Array) -> Array:
    """[dK, yx, zx, zy] of T_g in M_g = T_g C_d_b for M_g - I = m (9, row-major)."""
    T, _ = lower_times_rotation(np.eye(3) + m.reshape(3, 3))
    return np.concatenate([np.diag(T) - 1.0, [T[i, j] for i, j in MISALIGNMENT_INDEX]])


def extras_document(p: Array, cov: Array, layout: Layout, gravity_mps2: float) -> dict[str, Any]:
    """The extras switched on, value and sigma, in document units."""
    out: dict[str, Any] = {}
    sig = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    for name in layout.extras:
        s = layout.slice(name)
        assert s is not None
        v, e = p[s], sig[s]
        if name == "quadratic":  # 1/(m/s^2) -> ug/g^2: ka2 g^2 / (1e-6 g)
            k = gravity_mps2 * 1e6
            out[name] = {"value_ug_per_g2": (v * k).tolist(), "sigma_ug_per_g2": (e * k).tolist()}
        elif name == "lever_arms":
            out[name] = {"value_m": {"x": v[:3].tolist(), "y": v[3:].tolist(), "z": [0.0] * 3},
                         "sigma_m": {"x": e[:3].tolist(), "y": e[3:].tolist()},
                         "reference": "the z accelerometer"}
        else:
            out[name] = {"value_s": float(v[0]), "sigma_s": float(e[0]),
                         "definition": "the accelerometer samples lag the gyro's by this"}
    return out


def calibration_from(method: str, p: Array, cov: Array, layout: Layout, gravity_mps2: float,
                     diagnostics: dict[str, Any]) -> Calibration:
    """The ``Calibration`` of parameter vector p with covariance ``cov`` (SI, (P, P))."""
    sa, sm, sb = layout.core("accel"), layout.core("gyro_matrix"), layout.core("gyro_bias")
    accel = TriadModel.from_vector(p[sa])
    m, b_g = p[sm], p[sb]
    M = np.eye(3) + m.reshape(3, 3)
    T_g, _ = lower_times_rotation(M)
    gyro = TriadModel.from_T(np.tril(T_g), b_g)
    diag = dict(diagnostics)
    diag.setdefault("systematic", {})["extras"] = extras_document(p, cov, layout, gravity_mps2)
    cal = Calibration(method, accel, gyro, gyro_matrix=M, gravity_mps2=gravity_mps2,
                      diagnostics=diag)
    cal.set_triad_sigma("accel", cov[sa, sa])
    J = np.zeros((9, 12))
    J[:6, :9] = numeric_jacobian(_gyro_triad_vector, m, 1e-7)
    J[6:, 9:] = np.eye(3)
    idx = np.r_[np.arange(sm.start, sm.stop), np.arange(sb.start, sb.stop)]
    cal.set_triad_sigma("gyro", J @ cov[np.ix_(idx, idx)] @ J.T)
    sm_diag = np.sqrt(np.clip(np.diag(cov[sm, sm]), 0.0, None)).reshape(3, 3)
    cal.sigma.update({f"body.{k}": float(sm_diag[i, j])
                      for k, (i, j) in zip(M_KEYS, M_INDEX, strict=True)})
    cal.covariance["systematic_p"] = np.asarray(cov, float)
    return cal


__all__ = ["PARAMETERS", "calibration_from", "extras_document"]
