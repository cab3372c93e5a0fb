"""Calibrations other tools read: writers for Kalibr, OpenVINS, IMU-TK and imucal, readers for
IMU-TK and imucal, all through one raw-output model of the SIMU.

The raw model (frames: b the sysid body frame = the accelerometer frame, x_b along the x
accelerometer, y_b in the x-y accelerometer plane; d the gyro frame; docs/conventions.md)::

    raw_a = A f_b + a0                 A = D_a T_a              (lower triangular)
    raw_g = G w_b + S f_b + g0         G = D_g T_g C_d_b = D_g M_g

f_b specific force (m/s^2) and w_b rate (rad/s) in b; raw outputs either in SI (``unit="si"``:
D = I, the nominal outputs N of ``Calibration.apply``) or in raw counts (``unit="counts"``:
D the ``scale_counts_per_mps2`` / ``scale_counts_per_radps`` keys of a ``calibrate-log``
document, a0 and g0 its ``bias_counts``); S the gyro's g-sensitivity (raw gyro units per m/s^2;
zero unless the document states one). ``RawModel.compensate`` inverts it; with S = 0 it gives
exactly ``Calibration.apply``.

Every writer keeps the frame b as the tool's IMU frame, so each tool's own model equation,
applied to the raw samples, gives the same f_b and w_b (tests/test_exports.py writes each
equation out). The readers accept a tool's own frame (IMU-TK's and imucal's accelerometer
matrices need not be lower triangular): they factor ``A_t = T C_b_t`` and re-express the
gyro in b, ``G_b = G_t C_b_t^T``; ``C_b_t`` is kept in the document's diagnostics.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from sysid.io.calibration import Calibration
from sysid.model.chunk import ACCEL_NOISE_KEY, GYRO_NOISE_KEY, SessionMeta
from sysid.model.errors import CalibrationFormatError
from sysid.model.frames import Array, lower_times_rotation
from sysid.model.sensors import TriadModel
from sysid.model.units import DEG

UNITS = ("si", "counts")
FORMATS = ("kalibr", "openvins", "imutk", "imucal")
#: The imucal JSON format version written (imucal/calibration_info.py:15, ``Version("2.0.0")``).
IMUCAL_FORMAT_VERSION = "2.0.0"
RAW_MODEL_TEXT = ("raw_a = A f_b + a0, raw_g = G w_b + S f_b + g0 (b: the accelerometer frame); "
                  "A = D_a T_a, G = D_g T_g C_d_b; D = diag(scale_counts_per_mps2 | "
                  "scale_counts_per_radps) for raw counts, identity for SI outputs")


def _m3(x: Any, what: str) -> Array:
    a = np.asarray(x, float)
    if a.shape != (3, 3) or not np.all(np.isfinite(a)):
        raise CalibrationFormatError(f"{what}: expected a finite 3x3 matrix, got {np.shape(a)}")
    return a


def _v3(x: Any, what: str) -> Array:
    a = np.asarray(x, float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise CalibrationFormatError(f"{what}: expected 3 finite numbers, got {np.shape(x)}")
    return a


@dataclass(frozen=True)
class RawModel:
    """The SIMU as raw outputs of f_b and w_b (module docstring). A, G, S: (3, 3); a0, g0: (3,);
    ``unit``: "si" (m/s^2 and rad/s) or "counts"; gravity_mps2: the local g of the document."""

    A: Array
    a0: Array
    G: Array
    g0: Array
    S: Array = field(default_factory=lambda: np.zeros((3, 3)))
    unit: str = "si"
    gravity_mps2: float = 9.80665
    method: str = "sysid"

    def __post_init__(self) -> None:
        for name in ("A", "G", "S"):
            object.__setattr__(self, name, _m3(getattr(self, name), name))
        for name in ("a0", "g0"):
            object.__setattr__(self, name, _v3(getattr(self, name), name))
        if self.unit not in UNITS:
            raise CalibrationFormatError(f"raw unit {self.unit!r}: expected one of {UNITS}")

    @property
    def unit_names(self) -> tuple[str, str]:
        """(accelerometer, gyro) raw unit names."""
        return ("counts", "counts") if self.unit == "counts" else ("m/s^2", "rad/s")

    def compensate(self, raw_acc: ArrayLike, raw_gyro: ArrayLike) -> tuple[Array, Array]:
        """f_b (m/s^2) and w_b (rad/s) from raw outputs, each shape (n, 3)."""
        f_b = np.linalg.solve(self.A, (np.asarray(raw_acc, float) - self.a0).T).T
        w_b = np.linalg.solve(self.G, (np.asarray(raw_gyro, float) - self.g0 - f_b @ self.S.T).T).T
        # solve is stubbed as floating[Any]; float64 in, float64 out (asarray does not copy)
        return np.asarray(f_b, np.float64), np.asarray(w_b, np.float64)

    def measure(self, f_b: ArrayLike, w_b: ArrayLike) -> tuple[Array, Array]:
        """Raw outputs of f_b and w_b, each (n, 3) (the forward model)."""
        f = np.asarray(f_b, float)
        return f @ self.A.T + self.a0, np.asarray(w_b, float) @ self.G.T + f @ self.S.T + self.g0

    def gyro_split(self) -> tuple[Array, Array]:
        """``G = L C_d_b``: the lower-triangular L (raw per rad/s, in d) and C_d_b."""
        return lower_times_rotation(self.G)

    # -- the sysid-calibration/1 document ----------------------------------------------------
    @classmethod
    def from_document(cls, doc: dict[str, Any], unit: str = "auto",
                      source: str = "<document>") -> RawModel:
        """The raw model of a calibration document. unit: "auto" (counts when the document has
        the raw-count keys of ``sysid calibrate-log --counts``, else SI), "si" or "counts"."""
        cal = Calibration.from_document(doc, source)
        if not (np.all(np.isfinite(cal.accel.to_vector()))
                and np.all(np.isfinite(cal.gyro.bias)) and np.all(np.isfinite(cal.gyro_matrix))):
            raise CalibrationFormatError(f"{source}: the calibration lacks the accelerometer or "
                                         "the gyro (null values): nothing to export")
        acc, gyr = doc.get("accel", {}), doc.get("gyro", {})
        has_counts = "scale_counts_per_mps2" in acc and "scale_counts_per_radps" in gyr
        if unit == "auto":
            unit = "counts" if has_counts else "si"
        if unit == "counts" and not has_counts:
            raise CalibrationFormatError(f"{source}: no raw-count scale (accel."
                                         "scale_counts_per_mps2, gyro.scale_counts_per_radps): "
                                         "export with unit si")
        if unit not in UNITS:
            raise CalibrationFormatError(f"raw unit {unit!r}: expected auto, si or counts")
        counts = unit == "counts"
        Da = _v3(acc["scale_counts_per_mps2"], "accel.scale_counts_per_mps2") if counts \
            else np.ones(3)
        Dg = _v3(gyr["scale_counts_per_radps"], "gyro.scale_counts_per_radps") if counts \
            else np.ones(3)
        S = gyr.get("g_sensitivity_counts_per_mps2" if counts else "g_sensitivity_radps_per_mps2")
        return cls(Da[:, None] * cal.accel.T, Da * cal.accel.bias, Dg[:, None] * cal.gyro_matrix,
                   Dg * cal.gyro.bias, np.zeros((3, 3)) if S is None else S, unit,
                   cal.gravity_mps2, cal.method)

    def to_calibration(self, method: str | None = None) -> Calibration:
        """The toolkit's Calibration (triads of N = D^-1 raw; for counts D = diag(A) and the
        gyro's diag(L), so that dK = 0 as ``calibrate-log --counts`` writes it)."""
        L, C = self.gyro_split()
        Da, Dg = (np.diag(self.A).copy(), np.diag(L).copy()) if self.unit == "counts" \
            else (np.ones(3), np.ones(3))
        accel = TriadModel.from_T(self.A / Da[:, None], self.a0 / Da)
        gyro = TriadModel.from_T(L / Dg[:, None], self.g0 / Dg)
        cal = Calibration(method or self.method, accel, gyro, gravity_mps2=self.gravity_mps2,
                          gyro_matrix=self.G / Dg[:, None])
        cal.diagnostics["raw_model"] = {"unit": self.unit, "C_d_b": C.tolist()}
        return cal

    def to_document(self, method: str | None = None,
                    diagnostics: dict[str, Any] | None = None) -> dict[str, Any]:
        """A ``sysid-calibration/1`` document; for counts with the raw-count keys that
        ``from_document`` reads back (``scale_counts_per_*``, ``bias_counts``)."""
        cal = self.to_calibration(method)
        cal.diagnostics.update(diagnostics or {})
        doc = cal.to_document()
        L, C = self.gyro_split()
        doc["gyro"]["C_d_b"] = C.tolist()
        if self.unit == "counts":
            doc["model"] = RAW_MODEL_TEXT
            doc["accel"]["scale_counts_per_mps2"] = np.diag(self.A).tolist()
            doc["accel"]["scale_counts_per_g"] = (np.diag(self.A) * self.gravity_mps2).tolist()
            doc["accel"]["bias_counts"] = self.a0.tolist()
            doc["gyro"]["scale_counts_per_radps"] = np.diag(L).tolist()
            doc["gyro"]["bias_counts"] = self.g0.tolist()
        if np.any(self.S != 0.0):  # per N = D^-1 raw, and for counts also per count
            Dg = np.diag(L) if self.unit == "counts" else np.ones(3)
            doc["gyro"]["g_sensitivity_radps_per_mps2"] = (self.S / Dg[:, None]).tolist()
            if self.unit == "counts":
                doc["gyro"]["g_sensitivity_counts_per_mps2"] = self.S.tolist()
        return doc

    def without_g_sensitivity(self) -> RawModel:
        """The same model with S = 0 (for tools without a g-sensitivity term)."""
        return RawModel(self.A, self.a0, self.G, self.g0, np.zeros((3, 3)), self.unit,
                        self.gravity_mps2, self.method)

    def in_body_frame(self) -> tuple[RawModel, Array]:
        """The same sensor with b = the accelerometer frame: factor ``A = T C_b_t`` (t: the
        frame this model's A and G were expressed in) and return the model in b and C_b_t."""
        T, C = lower_times_rotation(self.A)
        T = np.tril(T)
        return RawModel(T, self.a0, self.G @ C.T, self.g0, self.S @ C.T, self.unit,
                        self.gravity_mps2, self.method), C


# ------------------------------------------------------------------------------- noise figures


@dataclass(frozen=True)
class NoiseFigures:
    """What Kalibr's and OpenVINS's imu.yaml state (continuous time, SI): white-noise densities
    (accel m/s^2/sqrt(Hz), gyro rad/s/sqrt(Hz)), bias random walks (m/s^3/sqrt(Hz),
    rad/s^2/sqrt(Hz)) and the update rate (Hz)."""

    accel_noise_density: float
    accel_random_walk: float
    gyro_noise_density: float
    gyro_random_walk: float
    update_rate_hz: float
    source: str = ""

    def __post_init__(self) -> None:
        for k, v in self.__dict__.items():
            if k != "source" and not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise CalibrationFormatError(f"noise figure {k} = {v!r}: must be a positive "
                                             "number (Kalibr refuses zero)")


#: The noise document written by ``sysid noise`` (sysid.analysis.noise): per-axis Allan figures
#: plus, at the top level, the sidecar keys the estimators read (sysid.model.chunk).
NOISE_FORMAT = "sysid-noise/1"
ACCEL_RANDOM_WALK_KEY = "accel_random_walk_mps3_sqrt_s"
GYRO_RANDOM_WALK_KEY = "gyro_random_walk_radps2_sqrt_s"


def read_json(path: str | Path, what: str = "file") -> Any:
    """A JSON file's content; ``CalibrationFormatError`` naming the file if it is missing or
    not JSON."""
    p = Path(path)
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CalibrationFormatError(f"{p}: no such {what}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CalibrationFormatError(f"{p}: not a JSON document: {exc}") from None


def read_noise_document(path: str | Path) -> dict[str, Any]:
    """Load a ``sysid-noise/1`` document in SI units; ``CalibrationFormatError`` otherwise."""
    p = Path(path)
    doc = read_json(p, "noise file")
    if not isinstance(doc, dict) or doc.get("format") != NOISE_FORMAT:
        found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise CalibrationFormatError(f"{p}: format is {found!r}, expected {NOISE_FORMAT!r} "
                                     "(written by sysid noise)")
    keys = (ACCEL_NOISE_KEY, GYRO_NOISE_KEY)
    bad = [k for k in keys if not (isinstance(doc.get(k), int | float) and doc[k] > 0)]
    if bad:
        raise CalibrationFormatError(f"{p}: no positive {', '.join(bad)}: the noise was "
                                     "identified in raw counts (run sysid noise with --cal)")
    return doc


def noise_figures(doc: dict[str, Any], source: str = "") -> NoiseFigures:
    """Kalibr's figures from a ``sysid-noise/1`` document (random walks: the fitted K, or its
    upper bound where the record was too short to resolve it)."""
    try:
        return NoiseFigures(doc[ACCEL_NOISE_KEY], doc[ACCEL_RANDOM_WALK_KEY],
                            doc[GYRO_NOISE_KEY], doc[GYRO_RANDOM_WALK_KEY],
                            doc["sample_rate_hz"], source)
    except KeyError as exc:
        raise CalibrationFormatError(f"{source or 'noise document'}: missing key {exc}") from None


def sidecar_noise(meta: SessionMeta, source: str = "sidecar") -> NoiseFigures:
    """Kalibr's figures from a session's sidecar (a turntable calibration's): its white-noise
    densities (``ACCEL_NOISE_KEY``, ``GYRO_NOISE_KEY``) and bias random walks (the noise
    document's ``ACCEL_RANDOM_WALK_KEY``, ``GYRO_RANDOM_WALK_KEY``, the datasheet's when no
    Allan analysis gave them), at its sample rate; ``CalibrationFormatError`` naming the keys
    it lacks."""
    extra = meta.extra
    lacking = [k for k in (ACCEL_NOISE_KEY, GYRO_NOISE_KEY) if k not in extra]
    if lacking:
        raise CalibrationFormatError(f"{source}: no noise densities ({', '.join(lacking)})")
    walks = (ACCEL_RANDOM_WALK_KEY, GYRO_RANDOM_WALK_KEY)
    lacking = [k for k in walks if not (_is_positive(extra.get(k)))]
    if lacking:
        raise CalibrationFormatError(
            f"{source}: states the noise densities but no bias random walk: add "
            f"{' and '.join(lacking)} (m/s^3/sqrt(Hz), rad/s^2/sqrt(Hz): the datasheet's), or "
            "pass --noise FILE from sysid noise")
    return NoiseFigures(float(extra[ACCEL_NOISE_KEY]), float(extra[ACCEL_RANDOM_WALK_KEY]),
                        float(extra[GYRO_NOISE_KEY]), float(extra[GYRO_RANDOM_WALK_KEY]),
                        meta.sample_rate_hz, source)


def _is_positive(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v > 0


# ------------------------------------------------------------------------------- text helpers


def _g(x: float) -> str:
    return f"{float(x):.17g}"


def _yaml_matrix(M: Array, indent: str) -> str:
    return "".join(f"{indent}- [{', '.join(_g(x) for x in row)}]\n" for row in M)


def _header(model: RawModel, tool: str) -> str:
    ua, ug = model.unit_names
    return (f"# {tool} calibration exported by sysid from {model.method!r}.\n"
            f"# IMU frame = sysid body frame b (x along the x accelerometer, y in the x-y "
            f"accelerometer plane);\n# raw outputs in {ua} (accel) and {ug} (gyro).\n")


# ------------------------------------------------------------------------------- Kalibr


def write_kalibr(model: RawModel, noise: NoiseFigures, rostopic: str = "/imu0") -> str:
    """Kalibr's imu.yaml with the intrinsics of its ``scale-misalignment`` IMU model.

    Keys and units (ethz-asl/kalibr @ 1f60227, aslam_offline_calibration/kalibr/python/
    kalibr_common/ConfigReader.py:428-495, class ImuParameters): ``rostopic``, ``update_rate``
    (Hz), ``accelerometer_noise_density``, ``accelerometer_random_walk``,
    ``gyroscope_noise_density``, ``gyroscope_random_walk`` (continuous time; the discrete sigma
    is density / sqrt(1 / update_rate), line 473), all > 0 (lines 463-467).
    Intrinsics (kalibr_imu_camera_calibration/IccSensors.py:912-1062, IccScaledMisalignedImu):
    ``accelerometers: M`` and ``gyroscopes: M, A, C_gyro_i`` (setIntrisicsMatrices, line 933);
    both M lower triangular (lines 955-961); the model ``a_m = M C_i_b a_b + b`` (line 999)
    and ``w_m = M C_gyro_i w_i + A C_gyro_i a_i + b`` (lines 1043-1049), i the IMU frame.
    Here i = b, so ``accelerometers.M = A``, ``gyroscopes.M = L`` and ``C_gyro_i = C_d_b``
    (``G = L C_d_b``), ``gyroscopes.A = S C_d_b^T``. Kalibr estimates the biases online; the
    calibrated ones are written as ``sysid_bias`` (ignored by Kalibr) so the file is complete.
    """
    L, C = model.gyro_split()
    return (_header(model, "Kalibr (scale-misalignment)")
            + f"rostopic: {rostopic}\n"
            + f"update_rate: {noise.update_rate_hz:.10g}  # Hz\n"
            + f"accelerometer_noise_density: {_g(noise.accel_noise_density)}  # m/s^2/sqrt(Hz)\n"
            + f"accelerometer_random_walk: {_g(noise.accel_random_walk)}  # m/s^3/sqrt(Hz)\n"
            + f"gyroscope_noise_density: {_g(noise.gyro_noise_density)}  # rad/s/sqrt(Hz)\n"
            + f"gyroscope_random_walk: {_g(noise.gyro_random_walk)}  # rad/s^2/sqrt(Hz)\n"
            + "model: scale-misalignment\n"
            + "accelerometers:\n  M:\n" + _yaml_matrix(model.A, "    ")
            + f"  sysid_bias: [{', '.join(_g(x) for x in model.a0)}]\n"
            + "gyroscopes:\n  M:\n" + _yaml_matrix(L, "    ")
            + "  A:\n" + _yaml_matrix(model.S @ C.T, "    ")
            + "  C_gyro_i:\n" + _yaml_matrix(C, "    ")
            + f"  sysid_bias: [{', '.join(_g(x) for x in model.g0)}]\n")


# ------------------------------------------------------------------------------- OpenVINS


def write_openvins(model: RawModel, noise: NoiseFigures, rostopic: str = "/imu0") -> str:
    """OpenVINS's kalibr_imu_chain.yaml (``model: "kalibr"``) with the IMU intrinsics.

    rpng/open_vins @ 6948812: config/euroc_mav/kalibr_imu_chain.yaml:1-44 (layout, the
    ``%YAML:1.0`` line OpenCV's FileStorage wants, Tw, R_IMUtoGYRO, Ta, R_IMUtoACC, Tg);
    docs/propagation.dox:31-37 (``w_m = T_w R_I^w w_I + T_g a_I + b_g``, ``a_m = T_a R_I^a
    f_I + b_a``); ov_msckf/src/core/VioManagerOptions.h:306-350 (``Dw = Tw^-1``, ``Da =
    Ta^-1``; the kalibr model keeps the lower triangles of Dw and Da and R_GYROtoIMU);
    ov_msckf/src/state/Propagator.cpp:184-190 (``a_I = R_ACCtoIMU Da (a_m - b_a)``, ``w_I =
    R_GYROtoIMU Dw (w_m - b_g - Tg a_I)``). Here I = b: ``Ta = A``, ``R_IMUtoACC = I``,
    ``Tw = L``, ``R_IMUtoGYRO = C_d_b``, ``Tg = S``. OpenVINS initialises the biases itself;
    the calibrated ones are written as ``sysid_bias_a`` / ``sysid_bias_g`` (ignored).
    """
    L, C = model.gyro_split()
    head = "%YAML:1.0\n\n" + _header(model, "OpenVINS (kalibr model)")
    return (head + "imu0:\n  T_i_b:\n" + _yaml_matrix(np.eye(4), "    ")
            + f"  accelerometer_noise_density: {_g(noise.accel_noise_density)}\n"
            + f"  accelerometer_random_walk: {_g(noise.accel_random_walk)}\n"
            + f"  gyroscope_noise_density: {_g(noise.gyro_noise_density)}\n"
            + f"  gyroscope_random_walk: {_g(noise.gyro_random_walk)}\n"
            + f"  rostopic: {rostopic}\n  time_offset: 0.0\n"
            + f"  update_rate: {noise.update_rate_hz:.10g}\n  model: \"kalibr\"\n"
            + "  Tw:\n" + _yaml_matrix(L, "    ")
            + "  R_IMUtoGYRO:\n" + _yaml_matrix(C, "    ")
            + "  Ta:\n" + _yaml_matrix(model.A, "    ")
            + "  R_IMUtoACC:\n" + _yaml_matrix(np.eye(3), "    ")
            + "  Tg:\n" + _yaml_matrix(model.S, "    ")
            + f"  sysid_bias_a: [{', '.join(_g(x) for x in model.a0)}]\n"
            + f"  sysid_bias_g: [{', '.join(_g(x) for x in model.g0)}]\n")


# ------------------------------------------------------------------------------- IMU-TK


def _imutk_text(T: Array, K: Array, b: Array) -> str:
    rows = [" ".join(_g(x) for x in row) for row in T]
    rows += [""] + [" ".join(_g(x) for x in row) for row in np.diag(K)]
    rows += [""] + [_g(x) for x in b]
    return "\n".join(rows) + "\n\n"


def write_imutk(model: RawModel) -> tuple[str, str]:
    """IMU-TK's two ``.calib`` files (accelerometer, gyro): T (3x3), K (3x3 diagonal) and B
    (3), whitespace-separated, as ``CalibratedTriad_::save`` writes and ``::load`` reads them
    (Kyle-ak/imu_tk @ 7780270, include/imu_tk/calibration.h:386-429; rows of T and K
    row-major). The model (lines 42-72): ``X' = T K (X - B)``, T with unit diagonal.

    Here ``T K = A^-1`` (gyro: G^-1), so K = diag(A^-1) and X' = f_b exactly. IMU-TK's own
    estimator gives the accelerometer an upper-triangular T (its "body" frame: z along the
    z accelerometer, lines 53-56); these files keep sysid's b instead, a general unit-diagonal
    T, which ``load`` and ``unbiasNormalize`` take as they are. IMU-TK has no g-sensitivity:
    refused when S is not zero.
    """
    if np.any(model.S != 0.0):
        raise CalibrationFormatError("IMU-TK has no gyro g-sensitivity term and this calibration "
                                     "has one: drop it (export --g-sensitivity drop) or export "
                                     "kalibr, openvins or imucal")
    out = []
    for M, b in ((model.A, model.a0), (model.G, model.g0)):
        Mi = np.linalg.inv(M)
        K: Array = np.diag(Mi).astype(float)
        out.append(_imutk_text(Mi / K[None, :], K, b))
    return out[0], out[1]


def _read_imutk_triad(text: str, what: str) -> tuple[Array, Array]:
    try:
        v = np.array(text.split(), float)
    except ValueError:
        raise CalibrationFormatError(f"{what}: not an IMU-TK .calib file (a field is not a "
                                     "number)") from None
    if v.shape != (21,):
        raise CalibrationFormatError(f"{what}: an IMU-TK .calib file holds 21 numbers (T 3x3, "
                                     f"K 3x3, B 3), found {v.size}")
    T, K = v[0:9].reshape(3, 3), v[9:18].reshape(3, 3)
    if np.any(K != np.diag(np.diag(K))):
        raise CalibrationFormatError(f"{what}: the scale matrix K is not diagonal")
    return np.linalg.inv(T @ K), v[18:21]


def read_imutk(acc_text: str, gyro_text: str, unit: str = "counts",
               gravity_mps2: float = 9.80665, names: tuple[str, str] = ("acc", "gyro")
               ) -> tuple[RawModel, Array]:
    """The raw model of IMU-TK's two ``.calib`` texts (``write_imutk``), expressed in sysid's
    b, and C_b_t (t: IMU-TK's frame). unit: the raw unit IMU-TK was fed (it does not say)."""
    A, a0 = _read_imutk_triad(acc_text, names[0])
    G, g0 = _read_imutk_triad(gyro_text, names[1])
    return RawModel(A, a0, G, g0, unit=unit, gravity_mps2=gravity_mps2,
                    method="imutk").in_body_frame()


# ------------------------------------------------------------------------------- imucal


def write_imucal(model: RawModel) -> dict[str, Any]:
    """imucal's ``FerrarisCalibrationInfo`` JSON (format 2.0.0).

    mad-lab-fau/imucal @ 8716e4c: imucal/calibration_info.py:15 (``_CAL_FORMAT_VERSION``),
    :36-40 (``acc_unit``, ``gyr_unit``, ``from_acc_unit``, ``from_gyr_unit``, ``comment``),
    :156-159 (``cal_type``, ``_format_version``); imucal/ferraris_calibration_info.py:34-46
    (K_a, R_a, b_a, K_g, R_g, K_ga, b_g; ``gyr_unit`` "deg/s"), :108-134 (``acc = R_a^-1
    K_a^-1 (raw_a - b_a)``, ``gyr = R_g^-1 K_g^-1 (raw_g - K_ga acc - b_g)``); the Ferraris
    fit makes R's rows unit vectors (imucal/ferraris_calibration.py:244-249). Here K_a R_a = A,
    K_g R_g = G DEG (output in deg/s, as imucal's), K_ga = S; frame b.
    """
    Gd = model.G * DEG  # raw per deg/s
    Ka, Kg = np.linalg.norm(model.A, axis=1), np.linalg.norm(Gd, axis=1)
    ua, ug = ("a.u.", "a.u.") if model.unit == "counts" else model.unit_names
    return {"acc_unit": "m/s^2", "gyr_unit": "deg/s", "from_acc_unit": ua, "from_gyr_unit": ug,
            "comment": f"exported by sysid from {model.method!r}; frame: sysid body frame b "
                       "(x along the x accelerometer, y in the x-y accelerometer plane)",
            "K_a": np.diag(Ka).tolist(), "R_a": (model.A / Ka[:, None]).tolist(),
            "b_a": model.a0.tolist(), "K_g": np.diag(Kg).tolist(),
            "R_g": (Gd / Kg[:, None]).tolist(), "K_ga": model.S.tolist(),
            "b_g": model.g0.tolist(), "cal_type": "Ferraris",
            "_format_version": IMUCAL_FORMAT_VERSION}


_IMUCAL_UNITS = {"a.u.": ("counts", 1.0), "m/s^2": ("si", 1.0), "rad/s": ("si", 1.0),
                 "deg/s": ("si", DEG)}


def read_imucal(doc: dict[str, Any], gravity_mps2: float = 9.80665, source: str = "<imucal>"
                ) -> tuple[RawModel, Array]:
    """The raw model of an imucal Ferraris (or Turntable) JSON, in sysid's b, and C_b_t."""
    if not isinstance(doc, dict) or doc.get("cal_type") not in ("Ferraris", "Turntable"):
        found = doc.get("cal_type") if isinstance(doc, dict) else type(doc).__name__
        raise CalibrationFormatError(f"{source}: cal_type {found!r}: only imucal's Ferraris "
                                     "and Turntable calibrations are read")
    version = str(doc.get("_format_version", ""))
    if version.split(".")[0] != "2":
        raise CalibrationFormatError(f"{source}: _format_version {version!r}: only imucal's "
                                     "format 2.x is read (convert older files with imucal's "
                                     "legacy module)")
    try:
        Ka, Ra, Kg, Rg = (_m3(doc[k], f"{source}: {k}") for k in ("K_a", "R_a", "K_g", "R_g"))
        ba, bg = _v3(doc["b_a"], f"{source}: b_a"), _v3(doc["b_g"], f"{source}: b_g")
        Kga = _m3(doc["K_ga"], f"{source}: K_ga")
        units = [_IMUCAL_UNITS[doc[k]] for k in ("from_acc_unit", "from_gyr_unit")]
        out_g = {"deg/s": DEG, "rad/s": 1.0}[doc.get("gyr_unit", "deg/s")]
    except KeyError as exc:
        raise CalibrationFormatError(f"{source}: missing or unknown key or unit {exc}") from None
    if doc.get("acc_unit", "m/s^2") != "m/s^2":
        raise CalibrationFormatError(f"{source}: acc_unit {doc['acc_unit']!r}: expected m/s^2")
    if units[0][0] != units[1][0]:
        raise CalibrationFormatError(f"{source}: from_acc_unit and from_gyr_unit mix raw counts "
                                     "and physical units: not supported")
    gin = units[1][1]  # a raw gyro in deg/s: x DEG gives rad/s
    model = RawModel(Ka @ Ra, ba, Kg @ Rg * gin / out_g, bg * gin, Kga * gin, units[0][0],
                     gravity_mps2, "imucal")
    return model.in_body_frame()


def imucal_text(doc: dict[str, Any]) -> str:
    """The imucal JSON text (indent 4, as ``CalibrationInfo.to_json``)."""
    return json.dumps(doc, indent=4) + "\n"


__all__ = ["ACCEL_RANDOM_WALK_KEY", "FORMATS", "GYRO_RANDOM_WALK_KEY", "IMUCAL_FORMAT_VERSION",
           "NOISE_FORMAT", "NoiseFigures", "RawModel", "UNITS", "imucal_text", "noise_figures",
           "read_imucal", "read_imutk", "read_json", "read_noise_document", "write_imucal",
           "write_imutk", "write_kalibr", "write_openvins"]
