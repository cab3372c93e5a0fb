"""The calibration document ``sysid-calibration/1``: what every method produces.

A ``Calibration`` holds the estimated SIMU (accelerometer triad in the body frame b, gyro triad
in its parameter frame d, the mounting angles), the body-frame gyro matrix M_g (eq 24), the
outer-axis tilt, one-sigma uncertainties, and diagnostics. It saves and loads the JSON document,
applies itself to pulses (-> specific force and rate in b), and diffs against another document.

Every estimated quantity also has a flat name (``PARAMETERS``), used by tables, comparisons and
Monte Carlo summaries; values there are in document units (g, deg/h, rad, dimensionless).
A value that is not (yet) observable is NaN inside and ``null`` in the document.
"""

from __future__ import annotations

import html
import json
import math
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from sysid.io.atomic import atomic_write_text
from sysid.model.errors import CalibrationFormatError, ConfigError
from sysid.model.frames import Array
from sysid.model.sensors import (
    MISALIGNMENT_KEYS,
    AccelExtras,
    ImuModel,
    PulseScale,
    TriadModel,
)
from sysid.model.units import ARCSEC, DEG_PER_H, MICRO_G_FRACTION

CALIBRATION_FORMAT = "sysid-calibration/1"
AXES = "xyz"
M_KEYS = ("m12", "m13", "m21", "m23", "m31", "m32")
M_INDEX = ((0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1))


def _names() -> list[tuple[str, str]]:
    out = []
    for s in ("accel", "gyro"):
        out += [(f"{s}.dK{a}", "1") for a in AXES]
        out += [(f"{s}.{k}", "rad") for k in MISALIGNMENT_KEYS]
        out += [(f"{s}.b{a}", "g" if s == "accel" else "deg/h") for a in AXES]
    out += [(f"body.theta4_{a}", "rad") for a in AXES]
    out += [(f"body.lambda4_{a}", "rad") for a in AXES]
    out += [("body.tilt_x0", "rad"), ("body.tilt_y0", "rad")]
    out += [(f"body.{k}", "rad") for k in M_KEYS]
    return out


#: Flat parameter names in display order, with their document unit.
PARAMETERS: tuple[tuple[str, str], ...] = tuple(_names())
PARAMETER_NAMES = tuple(n for n, _ in PARAMETERS)
SENSOR_PARAMETERS = PARAMETER_NAMES[:18]
#: How a table shows each flat parameter to a reader: (unit, factor from the document unit).
#: Angles in arcsec, as the simulator's flags and the paper state them; the document stays SI.
DISPLAY_UNITS: dict[str, tuple[str, float]] = {
    n: ("arcsec", 1.0 / ARCSEC) if u == "rad" else (u, 1.0) for n, u in PARAMETERS}


#: ``diagnostics["noise"]["weights"]``: which noise estimate weighted a method's observations
NOISE_WEIGHTS_FINAL = "final: every observation weighted by the noise estimate of the whole session"
NOISE_WEIGHTS_PROVISIONAL = ("provisional: each observation weighted by the noise estimate when "
                             "its segment completed (re-weighted at finish())")


@dataclass(frozen=True)
class Rejection:
    """A segment whose observation an estimator set aside or down-weighted. In the document
    under ``diagnostics["rejections"]`` (a list, ``dataclasses.asdict``).

    status: ``gated`` (not applied: its innovation failed the gate) or ``downweighted`` (a
    robust loss gave it a weight below 1); quantity: what ``value`` is, ``nis`` (normalised
    innovation squared) or ``residual_sigma`` (whitened residual); gate: the threshold on that
    quantity (NIS quantile, Huber k); weight: the weight applied (None when not applied);
    samples: the segment's samples."""

    segment: int
    sensor: str
    status: str
    quantity: str
    value: float
    gate: float | None
    weight: float | None = None
    samples: int | None = None


@dataclass(frozen=True)
class Convergence:
    """Did an iterative solver converge? solver: what ran; iterations taken; last_step_sigma:
    the step still pending when it stopped, in sigmas of the estimate; tolerance_sigma: the
    step below which it counts as converged. In the document under
    ``diagnostics["convergence"]`` (a list, ``dataclasses.asdict``)."""

    solver: str
    converged: bool
    iterations: int
    last_step_sigma: float
    tolerance_sigma: float

    def message(self) -> str:
        return (f"{self.solver} did not converge in {self.iterations} iterations (pending step "
                f"{self.last_step_sigma:.2g} sigma, tolerance {self.tolerance_sigma:g})")


@dataclass(frozen=True)
class FitCheck:
    """Do a fit's residuals agree with the noise model (a chi-square test)? chi2: the sum of
    the squared whitened residuals (None before there are any); dof: their degrees of freedom
    (observations - unknowns); p_value: the upper-tail probability of chi2 (None: not tested,
    no dof); consistent: p_value inside the test's two-sided band (None: not tested); scale:
    the factor the fit's sigmas were multiplied by (the Birge ratio sqrt(chi2 / dof) when the
    residuals scatter more than the model says, else 1); noise_dof: the degrees of freedom of
    a noise estimated from the data (0: stated noise, chi2 ~ chi-square(dof); else chi2 / dof ~
    F(dof, noise_dof)); warning: what a failed test means (None when it passed). In the
    document under ``diagnostics["accel_fit"]``, ``["gyro_fit"]`` and
    ``["unification"]["fit"]`` (``dataclasses.asdict``)."""

    chi2: float | None
    dof: int
    p_value: float | None = None
    consistent: bool | None = None
    scale: float = 1.0
    noise_dof: int = 0
    warning: str | None = None

    def note(self, what: str) -> str | None:
        """The one way every command says a failed fit check (None when the fit agrees with
        its noise model): what it found and what it means for the result. what: the fit
        (``accel fit``)."""
        if self.chi2 is None or self.dof <= 0:
            return None
        stat = f"chi2/dof {self.chi2:.1f}/{self.dof}"
        if self.scale > 1.0:
            return (f"warning: {what}: residuals {self.scale:.3g}x the noise model's RMS "
                    f"({stat}): the data hold something the model lacks (a drifting bias, "
                    "motion in a pose, unmodelled errors); its sigmas are scaled by "
                    f"{self.scale:.3g} to cover it")
        if self.consistent is False and self.chi2 < self.dof:
            return (f"warning: {what}: the residuals scatter less than the noise model says "
                    f"({stat}): the stated noise is likely too large, so the sigmas are too "
                    "(not reduced)")
        return None


@dataclass(frozen=True)
class Unobservable:
    """Something the data cannot give (yet), which the calibration leaves NaN. what: a sensor
    (``accel``, ``gyro``), one parameter (``gyro.dKx``) or a step (``noise``, ``sensors``,
    ``body``, ``convergence``); reason: why, one line. In the document under
    ``diagnostics["unobservable"]`` (a list, ``dataclasses.asdict``)."""

    what: str
    reason: str

    def __str__(self) -> str:
        return f"{self.what}: {self.reason}"


#: the diagnostics keys of the triads' fit checks (the unification's is ``unification.fit``)
FIT_CHECK_KEYS = ("accel_fit", "gyro_fit")
#: the diagnostics key of a joint fit's check (both triads at once: the systematic family)
JOINT_FIT_KEY = "fit"
#: the diagnostics keys that hold lists of typed records, and their type
_RECORD_LISTS: dict[str, type] = {"rejections": Rejection, "convergence": Convergence,
                                  "unobservable": Unobservable}


def _nan3() -> Array:
    return np.full(3, np.nan)


@dataclass
class Calibration:
    """An estimated (or true) SIMU calibration.

    accel: triad in b, bias in m/s^2; gyro: triad in d, bias in rad/s; theta4, lambda4 (rad);
    outer_tilt_rad: (tilt_x0, tilt_y0); gyro_matrix: M_g = T_g C_d_b, shape (3, 3);
    sigma: flat name -> one-sigma in document units (missing or NaN where not provided);
    gravity_mps2: the local g that ``bias_g`` refers to.
    """

    method: str
    accel: TriadModel
    gyro: TriadModel
    theta4: Array = field(default_factory=_nan3)
    lambda4: Array = field(default_factory=_nan3)
    outer_tilt_rad: Array = field(default_factory=lambda: np.full(2, np.nan))
    # None (the default) asks __post_init__ to derive it, so it is an Array on every instance;
    # a dataclass field cannot say "Optional in __init__, never None after"
    gyro_matrix: Array = None  # type: ignore[assignment]
    gravity_mps2: float = 9.80665
    sigma: dict[str, float] = field(default_factory=dict)
    covariance: dict[str, Array] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)
    #: the gyro's g-sensitivity S, rad/s per m/s^2, shape (3, 3): N_g = M_g w_b + S f_b + b_g
    #: (fitted from unlabelled logs; None where the method does not model it)
    gyro_g_sensitivity: Array | None = None
    #: the accelerometers' quadratic scale factor, lever arms and time offset (None where the
    #: method does not model them); the document states them under "accel_extras"
    accel_extras: AccelExtras | None = None

    def __post_init__(self) -> None:
        self.theta4 = np.asarray(self.theta4, float)
        self.lambda4 = np.asarray(self.lambda4, float)
        self.outer_tilt_rad = np.asarray(self.outer_tilt_rad, float)
        if self.gyro_matrix is None:
            self.gyro_matrix = self.imu.gyro_matrix if np.all(np.isfinite(self.lambda4)) \
                and np.all(np.isfinite(self.theta4)) else np.full((3, 3), np.nan)
        self.gyro_matrix = np.asarray(self.gyro_matrix, float)

    # -- construction ---------------------------------------------------------------------
    @property
    def imu(self) -> ImuModel:
        """The SIMU model (NaN mounting angles where unknown are replaced by zero)."""
        return ImuModel(self.accel, self.gyro, np.nan_to_num(self.theta4),
                        np.nan_to_num(self.lambda4), self.accel_extras or AccelExtras())

    @classmethod
    def from_truth(cls, truth: ImuModel, gravity_mps2: float,
                   outer_tilt_rad: ArrayLike = (0.0, 0.0), **diagnostics) -> Calibration:
        return cls("truth", truth.accel, truth.gyro, truth.theta4, truth.lambda4,
                   np.asarray(outer_tilt_rad, float), truth.gyro_matrix, gravity_mps2,
                   diagnostics=dict(diagnostics),
                   accel_extras=None if truth.accel_extras.is_zero else truth.accel_extras)

    @property
    def unobservable(self) -> list[Unobservable]:
        """What this calibration leaves NaN and why (empty when everything is estimated)."""
        return list(self.diagnostics.get("unobservable", []))

    def set_unobservable(self, why: dict[str, str]) -> None:
        """Record what is unobservable (what -> reason, in order); nothing when ``why`` is
        empty."""
        if why:
            self.diagnostics["unobservable"] = [Unobservable(k, v) for k, v in why.items()]
        else:
            self.diagnostics.pop("unobservable", None)

    def fit_check(self, sensor: str) -> FitCheck | None:
        """The chi-square check of a triad's fit (``accel``, ``gyro``), None without one."""
        check = self.diagnostics.get(f"{sensor}_fit")
        return check if isinstance(check, FitCheck) else None

    # -- flat view -------------------------------------------------------------------------
    def values(self) -> dict[str, float]:
        """Flat name -> value in document units."""
        out: dict[str, float] = {}
        for s, tri, bscale in (("accel", self.accel, 1.0 / self.gravity_mps2),
                               ("gyro", self.gyro, 1.0 / DEG_PER_H)):
            for a, v in zip(AXES, tri.scale_factor_error, strict=True):
                out[f"{s}.dK{a}"] = float(v)
            for k, v in zip(MISALIGNMENT_KEYS, tri.misalignment, strict=True):
                out[f"{s}.{k}"] = float(v)
            for a, v in zip(AXES, tri.bias * bscale, strict=True):
                out[f"{s}.b{a}"] = float(v)
        for a, v in zip(AXES, self.theta4, strict=True):
            out[f"body.theta4_{a}"] = float(v)
        for a, v in zip(AXES, self.lambda4, strict=True):
            out[f"body.lambda4_{a}"] = float(v)
        out["body.tilt_x0"], out["body.tilt_y0"] = map(float, self.outer_tilt_rad)
        for k, (i, j) in zip(M_KEYS, M_INDEX, strict=True):
            out[f"body.{k}"] = float(self.gyro_matrix[i, j])
        return out

    def sigmas(self) -> dict[str, float]:
        return {n: float(self.sigma.get(n, math.nan)) for n in PARAMETER_NAMES}

    def to_dataframe(self) -> Any:
        """A pandas DataFrame view, one row per parameter (index ``parameter``; columns
        ``unit``, ``value``, ``sigma`` in document units). Needs pandas
        (``pip install 'sysid[notebook]'``)."""
        import pandas as pd

        v, s = self.values(), self.sigmas()
        return pd.DataFrame({"unit": [u for _, u in PARAMETERS],
                             "value": [v[n] for n in PARAMETER_NAMES],
                             "sigma": [s[n] for n in PARAMETER_NAMES]},
                            index=pd.Index(PARAMETER_NAMES, name="parameter"))

    def _repr_html_(self) -> str:  # Jupyter shows a calibration as its table
        return "<pre>" + html.escape(format_table(self)) + "</pre>"

    def set_triad_sigma(self, sensor: str, covariance: Array) -> None:
        """Store a triad's 9x9 covariance (SI) and its one-sigmas in document units."""
        scale = np.ones(9)
        scale[6:] = 1.0 / self.gravity_mps2 if sensor == "accel" else 1.0 / DEG_PER_H
        cov = np.asarray(covariance, float)
        self.covariance[sensor] = cov
        sig = np.sqrt(np.clip(np.diag(cov), 0.0, None)) * scale
        names = [n for n in SENSOR_PARAMETERS if n.startswith(sensor + ".")]
        self.sigma.update({n: float(s) for n, s in zip(names, sig, strict=True)})

    # -- apply -----------------------------------------------------------------------------
    def apply(self, acc_pulses: ArrayLike, gyro_pulses: ArrayLike, dt_s: ArrayLike,
              scale: PulseScale) -> tuple[Array, Array]:
        """Compensate pulse increments: specific force f_b (m/s^2) and rate w_b (rad/s) in the
        body frame, shape (n, 3). ``dt_s``: sample intervals, shape (n,) or scalar. A
        calibration without the body-frame gyro matrix (NaN: unobservable) raises ConfigError."""
        dt = np.asarray(dt_s, float)
        dt = dt[:, None] if dt.ndim else dt
        N_a = np.asarray(acc_pulses, float) / dt * self.gravity_mps2 / scale.accel_pps_per_g
        N_g = np.asarray(gyro_pulses, float) / dt * ARCSEC / scale.gyro_pulses_per_arcsec
        if not np.all(np.isfinite(self.gyro_matrix)):
            raise ConfigError(f"calibration {self.method!r} has no body-frame gyro matrix: it "
                              "cannot compensate the gyro")
        f_b = self.accel.compensate(N_a)
        N_g = N_g - self.gyro.bias
        if self.gyro_g_sensitivity is not None:
            N_g = N_g - f_b @ self.gyro_g_sensitivity.T
        w_b = np.linalg.solve(self.gyro_matrix, N_g.T).T
        return f_b, w_b

    # -- document --------------------------------------------------------------------------
    def to_document(self) -> dict[str, Any]:
        v, s = self.values(), self.sigmas()

        def block(src: dict[str, float]) -> dict[str, Any]:
            def vec(names: list[str]) -> list[float | None]:
                return [_num(src[n]) for n in names]

            return {
                "accel": {"scale_factor_error": vec([f"accel.dK{a}" for a in AXES]),
                          "misalignment_rad": {k: _num(src[f"accel.{k}"])
                                               for k in MISALIGNMENT_KEYS},
                          "bias_g": vec([f"accel.b{a}" for a in AXES])},
                "gyro": {"scale_factor_error": vec([f"gyro.dK{a}" for a in AXES]),
                         "misalignment_rad": {k: _num(src[f"gyro.{k}"]) for k in MISALIGNMENT_KEYS},
                         "bias_deg_per_h": vec([f"gyro.b{a}" for a in AXES])},
                "body": {"theta4_rad": vec([f"body.theta4_{a}" for a in AXES]),
                         "lambda4_rad": vec([f"body.lambda4_{a}" for a in AXES]),
                         "outer_tilt_rad": vec(["body.tilt_x0", "body.tilt_y0"]),
                         "gyro_bias_deg_per_h": vec([f"gyro.b{a}" for a in AXES])},
            }

        doc = {"format": CALIBRATION_FORMAT, "method": self.method, **block(v)}
        doc["body"]["gyro_matrix"] = [[_num(x) for x in row] for row in self.gyro_matrix]
        sig = block(s)
        sig["body"]["gyro_matrix_offdiag_rad"] = {k: _num(s[f"body.{k}"]) for k in M_KEYS}
        doc["sigma"] = sig
        doc["gravity_mps2"] = self.gravity_mps2
        doc["model"] = ("N_a = T_a f_b + b_a, N_g = T_g w_d + b_g = M_g w_b + b_g; T lower "
                        "triangular [[1+dKx,0,0],[yx,1+dKy,0],[zx,zy,1+dKz]]; M_g = T_g C_d_b; "
                        "C_b_k = expm(-[theta4 x]), C_d_k = expm(-[lambda4 x])")
        if self.gyro_g_sensitivity is not None:
            doc["gyro"]["g_sensitivity_radps_per_mps2"] = self.gyro_g_sensitivity.tolist()
            doc["model"] += "; with the gyro's g-sensitivity S: N_g = M_g w_b + S f_b + b_g"
        if self.accel_extras is not None:
            ex = self.accel_extras
            doc["accel_extras"] = {
                "quadratic_ug_per_g2": (ex.quadratic_per_mps2 * self.gravity_mps2
                                        / MICRO_G_FRACTION).tolist(),
                "lever_arms_m": ex.lever_arms_b_m.tolist(), "time_offset_s": ex.time_offset_s}
            doc["model"] += ("; accel_extras: N_a,i = u_i + ka2_i u_i^2 + b_a,i with u = T_a f, "
                             "f the specific force at accelerometer i (lever_arms_m row i, in "
                             "b), its samples lagging the gyros' by time_offset_s")
        if self.covariance:
            doc["covariance_si"] = {k: np.asarray(c).tolist() for k, c in self.covariance.items()}
        if self.diagnostics:
            doc["diagnostics"] = _jsonable(self.diagnostics)
        return doc

    def save(self, path: str | Path) -> None:
        """Write the JSON document atomically."""
        atomic_write_text(path, json.dumps(self.to_document(), indent=2, allow_nan=False) + "\n")

    @classmethod
    def from_document(cls, doc: dict[str, Any], source: str = "<document>") -> Calibration:
        if not isinstance(doc, dict) or doc.get("format") != CALIBRATION_FORMAT:
            found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
            raise CalibrationFormatError(f"{source}: format is {found!r}, expected "
                                         f"{CALIBRATION_FORMAT!r}")
        try:
            g = float(doc.get("gravity_mps2", 9.80665))

            def triad(d: dict, bias_key: str, bscale: float) -> TriadModel:
                mis = [_val(d["misalignment_rad"][k]) for k in MISALIGNMENT_KEYS]
                return TriadModel.unknown(np.concatenate([_vals(d["scale_factor_error"]), mis,
                                                          _vals(d[bias_key]) * bscale]))

            accel = triad(doc["accel"], "bias_g", g)
            gyro = triad(doc["gyro"], "bias_deg_per_h", DEG_PER_H)
            body = doc["body"]
            cal = cls(str(doc["method"]), accel, gyro, _vals(body["theta4_rad"]),
                      _vals(body["lambda4_rad"]), _vals(body["outer_tilt_rad"]),
                      np.array([[_val(x) for x in row] for row in body["gyro_matrix"]]), g,
                      diagnostics=typed_diagnostics(doc.get("diagnostics", {})))
            S = doc["gyro"].get("g_sensitivity_radps_per_mps2")
            if S is not None:
                cal.gyro_g_sensitivity = np.array(S, float).reshape(3, 3)
            ex = doc.get("accel_extras")
            if ex is not None:
                cal.accel_extras = AccelExtras(
                    np.asarray(ex["quadratic_ug_per_g2"], float) * MICRO_G_FRACTION / g,
                    np.asarray(ex["lever_arms_m"], float), float(ex["time_offset_s"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationFormatError(f"{source}: malformed calibration document: "
                                         f"{type(exc).__name__}: {exc}") from None
        sig = doc.get("sigma")
        if isinstance(sig, dict):
            flat = Calibration._flatten_sigma(sig)
            cal.sigma = {k: v for k, v in flat.items() if not math.isnan(v)}
        for k, c in doc.get("covariance_si", {}).items():
            cal.covariance[k] = np.asarray(c, float)
        return cal

    @staticmethod
    def _flatten_sigma(sig: dict) -> dict[str, float]:
        out: dict[str, float] = {}
        for s, bkey in (("accel", "bias_g"), ("gyro", "bias_deg_per_h")):
            d = sig.get(s, {})
            for a, v in zip(AXES, d.get("scale_factor_error", [None] * 3), strict=True):
                out[f"{s}.dK{a}"] = _val(v)
            for k in MISALIGNMENT_KEYS:
                out[f"{s}.{k}"] = _val(d.get("misalignment_rad", {}).get(k))
            for a, v in zip(AXES, d.get(bkey, [None] * 3), strict=True):
                out[f"{s}.b{a}"] = _val(v)
        b = sig.get("body", {})
        for key, names in (("theta4_rad", [f"body.theta4_{a}" for a in AXES]),
                           ("lambda4_rad", [f"body.lambda4_{a}" for a in AXES]),
                           ("outer_tilt_rad", ["body.tilt_x0", "body.tilt_y0"])):
            for n, v in zip(names, b.get(key, [None] * len(names)), strict=True):
                out[n] = _val(v)
        for k in M_KEYS:
            out[f"body.{k}"] = _val(b.get("gyro_matrix_offdiag_rad", {}).get(k))
        return out

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        p = Path(path)
        try:
            doc = json.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise CalibrationFormatError(f"{p}: no such file") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise CalibrationFormatError(f"{p}: not a JSON document: {exc}") from None
        return cls.from_document(doc, str(p))

    def diff(self, other: Calibration) -> dict[str, dict[str, float]]:
        """Per flat parameter: this value, the other's, the difference (this - other), and the
        difference in units of this calibration's sigma."""
        a, b, s = self.values(), other.values(), self.sigmas()
        return {n: {"value": a[n], "other": b[n], "difference": a[n] - b[n],
                    "normalised": (a[n] - b[n]) / s[n] if s[n] > 0 else math.nan}
                for n in PARAMETER_NAMES}


def _num(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _val(x: Any) -> float:
    return math.nan if x is None else float(x)


def _vals(xs: Any) -> Array:
    return np.array([_val(x) for x in xs], float)


def typed_diagnostics(diag: dict[str, Any]) -> dict[str, Any]:
    """A document's diagnostics with the typed records read back: ``FitCheck`` at
    ``FIT_CHECK_KEYS``, ``JOINT_FIT_KEY`` and ``unification.fit``, lists of ``Rejection``,
    ``Convergence`` and ``Unobservable``. Also reads the layout before the records were
    typed: unobservable as what -> reason, and a field-log fit's statistics beside its check
    under ``accel_fit`` (moved to ``accel_stats``; ``covariance_scaled_by``, a variance
    factor, is ``scale`` squared)."""
    out = dict(diag)
    for key in FIT_CHECK_KEYS:
        if isinstance(out.get(key), dict):
            out[key], stats = _fit_check(out[key])
            if stats:
                out.setdefault(key.replace("_fit", "_stats"), stats)
    if isinstance(out.get(JOINT_FIT_KEY), dict):
        out[JOINT_FIT_KEY] = _fit_check(out[JOINT_FIT_KEY])[0]
    unification = out.get("unification")
    if isinstance(unification, dict) and isinstance(unification.get("fit"), dict):
        out["unification"] = {**unification, "fit": _fit_check(unification["fit"])[0]}
    why = out.get("unobservable")
    if isinstance(why, dict):  # the old layout
        out["unobservable"] = [{"what": k, "reason": v} for k, v in why.items()]
    for key, kind in _RECORD_LISTS.items():
        if key in out:
            out[key] = [kind(**rec) for rec in out[key]]
    return out


def _fit_check(d: dict[str, Any]) -> tuple[FitCheck, dict[str, Any]]:
    """The check in a document's fit record, and the record's other statistics (old layout)."""
    names = {f.name for f in fields(FitCheck)}
    known = {k: v for k, v in d.items() if k in names}
    if "covariance_scaled_by" in d and "scale" not in d:
        known["scale"] = math.sqrt(float(d["covariance_scaled_by"]))
    rest = {k: v for k, v in d.items() if k not in names and k != "covariance_scaled_by"}
    return FitCheck(**known), rest


def _jsonable(obj: Any) -> Any:
    """JSON-ready: the typed records by ``dataclasses.asdict``, NaN and inf as null."""
    if is_dataclass(obj) and not isinstance(obj, type):
        return _jsonable(asdict(obj))
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def format_table(cal: Calibration, truth: Calibration | None = None,
                 names: tuple[str, ...] = PARAMETER_NAMES) -> str:
    """A readable table: value, one-sigma and, with a truth, error and error / sigma, each in
    its display unit (``DISPLAY_UNITS``)."""
    v, s = cal.values(), cal.sigmas()
    t = truth.values() if truth is not None else None
    head = f"{'parameter':<18}{'unit':>7}{'value':>16}{'sigma':>12}"
    if t is not None:
        head += f"{'truth':>16}{'error':>12}{'err/sigma':>10}"
    lines = [f"method: {cal.method}", head]
    for n in names:
        unit, k = DISPLAY_UNITS[n]
        row = f"{n:<18}{unit:>7}{_fmt(k * v[n], 16)}{_fmt(k * s[n], 12)}"
        if t is not None:
            err = v[n] - t[n]
            row += f"{_fmt(k * t[n], 16)}{_fmt(k * err, 12)}"
            row += f"{err / s[n]:>10.2f}" if s[n] > 0 and math.isfinite(err) else f"{'-':>10}"
        lines.append(row)
    return "\n".join(lines)


def _fmt(x: float, width: int) -> str:
    """``x`` right-aligned in ``width`` characters, always after at least one space (a
    negative number in exponent form fills a column)."""
    return " " + (f"{x:>{width - 1}.6g}" if math.isfinite(x) else f"{'-':>{width - 1}}")


__all__ = ["CALIBRATION_FORMAT", "Calibration", "Convergence", "DISPLAY_UNITS", "FitCheck",
           "JOINT_FIT_KEY", "PARAMETERS",
           "PARAMETER_NAMES", "Rejection", "SENSOR_PARAMETERS", "Unobservable", "format_table",
           "typed_diagnostics"]
