"""The calibration document of an unlabelled log (``sysid-calibration/1``) and its text summary.

Besides the toolkit's usual keys the document holds the raw-count model (``forms``), the full
model matrices, the gyro's g-sensitivity and, under ``diagnostics``: the static intervals and
the motions used (times in s from the log's first sample, ``t0_s``), each position's norm
residual, each motion's kind, gravity-direction miss and whole-turn residual, the detector
settings, what was done to the clock, the units and what was fixed (``--fix``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sysid.estimators.shared.lsq import numeric_jacobian
from sysid.fieldlogs.accel import SensorResult
from sysid.fieldlogs.detect import StaticInterval
from sysid.fieldlogs.forms import MODEL_COUNTS, model_matrix
from sysid.fieldlogs.motions import Motion, matrix_rotvec, rotvec_matrix
from sysid.io.atomic import atomic_write_text
from sysid.io.calibration import M_INDEX, M_KEYS, Calibration, FitCheck, format_table
from sysid.model.frames import Array
from sysid.model.sensors import MISALIGNMENT_INDEX, TriadModel
from sysid.model.units import DEG


@dataclass
class LogCalibration:
    """Everything ``calibrate_log`` found: the intervals, the calibration and, from the pose
    method, both sensors' fits (None from the other methods)."""

    t_s: Array
    flags: np.ndarray
    intervals: list[StaticInterval]
    accel: SensorResult | None
    gyro: SensorResult | None
    counts: bool
    calibration: Calibration
    seconds: float = 0.0
    motions: list[Motion] = field(default_factory=list)

    def document(self) -> dict[str, Any]:
        """The ``sysid-calibration/1`` document with the raw-count keys (module docstring),
        the full model matrices and, when fitted, the gyro's g-sensitivity."""
        doc = self.calibration.to_document()
        g = self.calibration.gravity_mps2
        unit = "counts" if self.counts else "si"
        if self.counts:
            doc["model"] = MODEL_COUNTS
        for name, res, per in (("accel", self.accel, "mps2"), ("gyro", self.gyro, "radps")):
            if res is None:
                continue
            m, s, d, ds = res.model, res.sigma, doc[name], doc["sigma"][name]
            d[f"matrix_{unit}_per_{per}"] = m.matrix.tolist()
            if self.counts:
                d[f"scale_counts_per_{per}"], ds[f"scale_counts_per_{per}"] = \
                    m.scale.tolist(), s[0:3].tolist()
                d["bias_counts"], ds["bias_counts"] = m.bias.tolist(), s[6:9].tolist()
            if name == "accel" and self.counts:
                d["scale_counts_per_g"] = (m.scale * g).tolist()
                ds["scale_counts_per_g"] = (s[0:3] * g).tolist()
            if name == "gyro":
                d["C_d_b"], ds["C_d_b_rotvec_rad"] = m.rotation.tolist(), s[9:12].tolist()
                G = res.stats.get("g_sensitivity_per_mps2")
                if G is not None:
                    Gs = np.array(res.stats["g_sensitivity_sigma_per_mps2"])
                    ref = m.scale[:, None] if self.counts else 1.0
                    d["g_sensitivity_radps_per_mps2"] = (np.array(G) / ref).tolist()
                    ds["g_sensitivity_radps_per_mps2"] = (Gs / ref).tolist()
                    if self.counts:
                        d["g_sensitivity_counts_per_mps2"] = G
                        ds["g_sensitivity_counts_per_mps2"] = Gs.tolist()
        return doc

    def save(self, path: str | Path) -> None:
        """Write the document atomically."""
        atomic_write_text(path, json.dumps(self.document(), indent=2, allow_nan=False) + "\n")

    def summary(self) -> str:
        """The parameters with one-sigmas, in the log's units, and the fit statistics (the
        calibration's table for a method without the pose fits)."""
        if self.accel is None:
            return format_table(self.calibration)
        lines = [f"{'parameter':<28}{'x':>14}{'y':>14}{'z':>14}"]

        def row(name: str, v: Array, s: Array, fmt: str = ".6g") -> None:
            lines.append(f"{name:<28}" + "".join(f"{x:>14{fmt}}" for x in v))
            lines.append(f"{'  sigma':<28}" + "".join(f"{x:>14.2g}" for x in s))

        for name, res in (("accel", self.accel), ("gyro", self.gyro)):
            if res is None:
                continue
            m, s = res.model, res.sigma
            su = ("counts/(m/s^2)" if name == "accel" else "counts/(rad/s)") if self.counts \
                else "1 + dK"
            row(f"{name} scale {su}", m.scale, s[0:3])
            row(f"{name} misalign yx zx zy rad", m.misalignment, s[3:6], ".3e")
            unit = "counts" if self.counts else "m/s^2" if name == "accel" else "rad/s"
            row(f"{name} bias {unit}", m.bias, s[6:9], ".7g")
            if name == "gyro":
                row("gyro C_d_b rotvec rad", matrix_rotvec(m.rotation),
                    s[9:12], ".3e")
                G = res.stats.get("g_sensitivity_per_mps2")
                if G is not None:  # per row: the output axis; (deg/s)/g
                    k = self.calibration.gravity_mps2 / DEG / (m.scale if self.counts
                                                                else np.ones(3))
                    Gs = np.array(res.stats["g_sensitivity_sigma_per_mps2"])
                    for i, axis in enumerate("xyz"):
                        row(f"gyro {axis} g-sens (deg/s)/g", np.array(G[i]) * k[i], Gs[i] * k[i],
                            ".3e")
        a = self.accel.stats
        lines.append(f"accel: {a['positions']} positions, norm residual RMS "
                     f"{a['norm_residual_rms_mg']:.3f} mg (max {a['norm_residual_max_mg']:.3f} mg),"
                     f" chi2/dof {_chi2_dof(self.accel.check)}, gravity "
                     f"{a['gravity_mps2']:.5f} m/s^2")
        if self.gyro is not None:
            gs = self.gyro.stats
            turns = (f", {gs['turns']} whole turns with turn-angle residual RMS "
                     f"{gs['turn_residual_rms_deg']:.3f} deg" if gs["turns"] else "")
            lines.append(f"gyro: {gs['motions']} motions ({gs['motions_used']} used), "
                         "gravity-direction residual RMS "
                         f"{gs['direction_residual_rms_deg']:.3f} deg (max "
                         f"{gs['direction_residual_max_deg']:.3f} deg){turns}, chi2/dof "
                         f"{_chi2_dof(self.gyro.check)}")
        return "\n".join(lines)


def _chi2_dof(check: FitCheck) -> str:
    return f"{check.chi2:.1f}/{check.dof}"


def make_calibration(accel: SensorResult, gyro: SensorResult | None, counts: bool,
                 gravity: float, diagnostics: dict[str, Any]) -> Calibration:
    """The toolkit's Calibration: triads of N = D^-1 c (counts) or the SI triads."""
    def triad(res: SensorResult) -> tuple[TriadModel, Array, Array]:
        m = res.model
        if counts:
            ref = m.scale
            tri = m.triad()
        else:
            ref = np.ones(3)
            tri = TriadModel(m.scale - 1.0, m.scale[[1, 2, 2]] * m.misalignment, m.bias)
        # [D/ref - 1, L or T_ij, bias / ref] is linear in [D, L, b_c] to first order
        Jm = np.zeros((9, 12))
        Jm[0:3, 0:3] = np.diag(1.0 / ref)
        Jm[3:6, 3:6] = np.eye(3) if counts else np.diag(m.scale[[1, 2, 2]])
        if not counts:  # d(D_i L_ij) = D_i dL_ij + L_ij dD_i
            for k, (i, _) in enumerate(MISALIGNMENT_INDEX):
                Jm[3 + k, i] += m.misalignment[k]
        Jm[6:9, 6:9] = np.diag(1.0 / ref)
        return tri, Jm @ res.covariance[:12, :12] @ Jm.T, ref

    acc_tri, acc_cov, _ = triad(accel)
    if gyro is None:
        cal = Calibration("calibrate-log", acc_tri, TriadModel.unknown(), gravity_mps2=gravity,
                          gyro_matrix=np.full((3, 3), np.nan), diagnostics=diagnostics)
        cal.set_unobservable({"gyro": "no gyro log given"})
    else:
        gyr_tri, gyr_cov, ref = triad(gyro)
        Mg = np.diag(1.0 / ref) @ gyro.model.matrix
        cal = Calibration("calibrate-log", acc_tri, gyr_tri, gravity_mps2=gravity,
                          gyro_matrix=Mg, diagnostics=diagnostics)
        cal.set_triad_sigma("gyro", gyr_cov)

        def offdiag(v: Array) -> Array:
            M = model_matrix(v[0:3], v[3:6], rotvec_matrix(v[9:12]))
            return np.array([M[i, j] / ref[i] for i, j in M_INDEX])

        v = gyro.model.vector()
        Jo = numeric_jacobian(offdiag, v, np.abs(v) * 1e-7 + 1e-9)
        so = np.sqrt(np.diag(Jo @ gyro.covariance[:12, :12] @ Jo.T))
        cal.sigma.update({f"body.{k}": float(x) for k, x in zip(M_KEYS, so, strict=True)})
    cal.set_triad_sigma("accel", acc_cov)
    return cal


__all__ = ["LogCalibration", "make_calibration"]
