"""Exports and imports (sysid.io.exports): each tool's own model equation, written out here from
its documentation and source, applied to an exported calibration gives the corrected samples of
``Calibration.apply``; imports give back the document to 1e-12."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from sysid.cli.app import main
from sysid.io.calibration import Calibration
from sysid.io.exports import (
    NOISE_FORMAT,
    NoiseFigures,
    RawModel,
    read_imucal,
    read_imutk,
    write_imucal,
    write_imutk,
    write_kalibr,
    write_openvins,
)
from sysid.model.errors import CalibrationFormatError
from sysid.model.frames import exp_so3
from sysid.model.sensors import ImuModel, PulseScale, TriadModel
from sysid.model.units import ARCSEC, DEG, DEG_PER_H

G = 9.80665
NOISE = NoiseFigures(1.2e-3, 3.4e-5, 5.6e-4, 7.8e-6, 125.0)


def _triad(rng: np.random.Generator, bias: float) -> TriadModel:
    return TriadModel(rng.normal(0, 3e-3, 3), rng.normal(0, 2e-3, 3), rng.normal(0, bias, 3))


@pytest.fixture
def si_cal() -> Calibration:
    rng = np.random.default_rng(16)
    imu = ImuModel(_triad(rng, 0.05), _triad(rng, 50 * DEG_PER_H), rng.normal(0, 1e-3, 3),
                   rng.normal(0, 1e-3, 3))
    return Calibration.from_truth(imu, G)


@pytest.fixture
def counts_model() -> RawModel:
    """A raw-count SIMU like the Xsens one: ~415 counts/(m/s^2), ~4780 counts/(rad/s),
    offsets near 32768, a gyro frame 1 deg off and a g-sensitivity."""
    rng = np.random.default_rng(7)
    A = np.tril(rng.normal(0, 4, (3, 3)), -1) + np.diag(rng.uniform(410, 420, 3))
    L = np.tril(rng.normal(0, 60, (3, 3)), -1) + np.diag(rng.uniform(4750, 4790, 3))
    C = exp_so3(rng.normal(0, 1 * DEG, 3))
    S = rng.normal(0, 0.5, (3, 3))
    return RawModel(A, 32768 + rng.normal(0, 400, 3), L @ C, 32768 + rng.normal(0, 300, 3), S,
                    "counts", G, "test")


def _samples(model: RawModel, n: int = 50) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                    np.ndarray]:
    rng = np.random.default_rng(3)
    f = rng.normal(0, 9.0, (n, 3))
    w = rng.normal(0, 2.0, (n, 3))
    ra, rg = model.measure(f, w)
    return f, w, ra, rg


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def test_raw_model_is_calibration_apply(si_cal: Calibration, counts_model: RawModel) -> None:
    scale = PulseScale()
    dt = 0.01
    rng = np.random.default_rng(5)
    pa, pg = rng.normal(0, 1e3, (40, 3)), rng.normal(0, 1e3, (40, 3))
    f, w = si_cal.apply(pa, pg, dt, scale)
    N_a = pa / dt * G / scale.accel_pps_per_g
    N_g = pg / dt * ARCSEC / scale.gyro_pulses_per_arcsec
    f2, w2 = RawModel.from_document(si_cal.to_document()).compensate(N_a, N_g)
    assert _rel(f2, f) < 1e-13 and _rel(w2, w) < 1e-13
    # raw counts: Calibration.apply with the counts as pulses per second (no g-sensitivity)
    m = counts_model.without_g_sensitivity()
    doc = m.to_document()
    cal = Calibration.from_document(doc)
    Da, Dg = (np.array(doc[s][k]) for s, k in (("accel", "scale_counts_per_mps2"),
                                                ("gyro", "scale_counts_per_radps")))
    _, _, ra, rg = _samples(m)
    f, w = cal.apply(ra * dt, rg * dt, dt, PulseScale(Da * G, Dg * ARCSEC))
    f2, w2 = RawModel.from_document(doc).compensate(ra, rg)
    assert _rel(f2, f) < 1e-12 and _rel(w2, w) < 1e-12
    # with the gyro's g-sensitivity: Calibration.apply removes S f_b as the raw model does
    doc = counts_model.to_document()
    cal = Calibration.from_document(doc)
    assert cal.gyro_g_sensitivity is not None
    back = Calibration.from_document(cal.to_document()).gyro_g_sensitivity
    assert back is not None and np.array_equal(back, cal.gyro_g_sensitivity)
    f_true, w_true, ra, rg = _samples(counts_model)
    f, w = cal.apply(ra * dt, rg * dt, dt, PulseScale(Da * G, Dg * ARCSEC))
    assert _rel(f, f_true) < 1e-12 and _rel(w, w_true) < 1e-12
    cal.gyro_g_sensitivity = None  # ignoring it is visibly wrong (S f is 0.5 counts per m/s^2)
    assert _rel(cal.apply(ra * dt, rg * dt, dt, PulseScale(Da * G, Dg * ARCSEC))[1], w) > 1e-4


def _same(a: RawModel, b: RawModel, tol: float = 1e-12) -> None:
    for k in ("A", "a0", "G", "g0", "S"):
        ref = max(np.max(np.abs(getattr(b, k))), 1.0)
        assert np.max(np.abs(getattr(a, k) - getattr(b, k))) / ref < tol, k
    assert a.unit == b.unit


def test_document_round_trip(counts_model: RawModel, si_cal: Calibration) -> None:
    doc = counts_model.to_document()
    assert doc["accel"]["scale_factor_error"] == [0.0, 0.0, 0.0]  # as calibrate-log --counts
    _same(RawModel.from_document(json.loads(json.dumps(doc))), counts_model)
    si = RawModel.from_document(si_cal.to_document())
    _same(RawModel.from_document(si.to_document()), si)
    assert np.allclose(Calibration.from_document(si.to_document()).gyro_matrix,
                       si_cal.gyro_matrix, rtol=0, atol=1e-15)


def test_imutk_equation_and_round_trip(counts_model: RawModel) -> None:
    m = counts_model.without_g_sensitivity()
    acc_text, gyro_text = write_imutk(m)
    f, w, ra, rg = _samples(m)
    for text, raw, truth in ((acc_text, ra, f), (gyro_text, rg, w)):
        v = np.array(text.split(), float)  # CalibratedTriad_::load: T, K row-major, then B
        T, K, B = v[:9].reshape(3, 3), v[9:18].reshape(3, 3), v[18:]
        assert np.allclose(np.diag(T), 1.0, rtol=0, atol=1e-15)
        assert np.count_nonzero(K - np.diag(np.diag(K))) == 0
        corrected = (T @ K @ (raw - B).T).T  # X' = T K (X - B), calibration.h:72
        assert _rel(corrected, truth) < 1e-12
    back, C = read_imutk(acc_text, gyro_text, "counts", G)
    _same(back, m)
    assert np.abs(C - np.eye(3)).max() < 1e-15


def test_imutk_in_its_own_frame(counts_model: RawModel) -> None:
    """IMU-TK's estimator gives an upper-triangular accelerometer T (its frame t: z along the
    z accelerometer); the import re-expresses it in b and returns C_b_t."""
    m = counts_model.without_g_sensitivity()
    C_t_b = exp_so3([0.02, -0.01, 0.03])
    in_t = RawModel(m.A @ C_t_b.T, m.a0, m.G @ C_t_b.T, m.g0, unit="counts")
    acc_text, gyro_text = write_imutk(in_t)
    back, C_b_t = read_imutk(acc_text, gyro_text, "counts", G)
    _same(back, m, 1e-11)
    assert np.abs(C_b_t - C_t_b.T).max() < 1e-13


def test_imucal_equation_and_round_trip(counts_model: RawModel, si_cal: Calibration) -> None:
    for m in (counts_model, RawModel.from_document(si_cal.to_document())):
        doc = json.loads(json.dumps(write_imucal(m)))
        assert (doc["cal_type"], doc["_format_version"]) == ("Ferraris", "2.0.0")
        assert doc["gyr_unit"] == "deg/s"
        f, w, ra, rg = _samples(m)
        Ka, Ra, ba, Kg, Rg, Kga, bg = (np.array(doc[k]) for k in
                                       ("K_a", "R_a", "b_a", "K_g", "R_g", "K_ga", "b_g"))
        assert np.allclose(np.linalg.norm(Ra, axis=1), 1.0)
        # imucal/ferraris_calibration_info.py:108-134
        acc = (np.linalg.inv(Ra) @ np.linalg.inv(Ka) @ (ra - ba).T).T
        gyr = (np.linalg.inv(Rg) @ np.linalg.inv(Kg) @ (rg - (Kga @ acc.T).T - bg).T).T
        assert _rel(acc, f) < 1e-12
        assert _rel(gyr * DEG, w) < 1e-12
        back, C = read_imucal(doc, G)
        _same(back, m)


def _yaml(text: str) -> dict:
    return yaml.safe_load(text.removeprefix("%YAML:1.0\n"))


def test_kalibr_equation(counts_model: RawModel) -> None:
    m = RawModel.from_document(counts_model.to_document(), "si")
    assert np.abs(m.S).max() > 1e-4  # the g-sensitivity term is exercised
    y = _yaml(write_kalibr(m, NOISE, "/imu"))
    assert (y["rostopic"], y["update_rate"], y["model"]) == ("/imu", 125.0, "scale-misalignment")
    assert y["accelerometer_noise_density"] == NOISE.accel_noise_density
    assert y["gyroscope_random_walk"] == NOISE.gyro_random_walk
    Ma = np.array(y["accelerometers"]["M"])
    Mg, Ag, C = (np.array(y["gyroscopes"][k]) for k in ("M", "A", "C_gyro_i"))
    assert np.count_nonzero(np.triu(Ma, 1)) == 0 and np.count_nonzero(np.triu(Mg, 1)) == 0
    assert np.abs(C @ C.T - np.eye(3)).max() < 1e-14
    ba, bg = np.array(y["accelerometers"]["sysid_bias"]), np.array(y["gyroscopes"]["sysid_bias"])
    f, w, ra, rg = _samples(m)
    # IccSensors.py:999, 1049: a_m = M a_i + b; w_m = M C_gyro_i w_i + A C_gyro_i a_i + b
    a_i = np.linalg.solve(Ma, (ra - ba).T).T
    w_i = (C.T @ np.linalg.solve(Mg, (rg - bg - (Ag @ C @ a_i.T).T).T)).T
    assert _rel(a_i, f) < 1e-12 and _rel(w_i, w) < 1e-12


def test_openvins_equation(counts_model: RawModel) -> None:
    m = RawModel.from_document(counts_model.to_document(), "si")
    text = write_openvins(m, NOISE)
    assert text.startswith("%YAML:1.0\n")
    y = _yaml(text)["imu0"]
    assert y["model"] == "kalibr" and y["update_rate"] == 125.0
    Tw, Rw, Ta, Ra, Tg = (np.array(y[k]) for k in ("Tw", "R_IMUtoGYRO", "Ta", "R_IMUtoACC",
                                                   "Tg"))
    Dw, Da = np.linalg.inv(Tw), np.linalg.inv(Ta)
    assert np.count_nonzero(np.triu(Dw, 1)) == 0 and np.count_nonzero(np.triu(Da, 1)) == 0
    f, w, ra, rg = _samples(m)
    # Propagator.cpp:184-190: a = R_ACCtoIMU Da (am - ba); w = R_GYROtoIMU Dw (wm - bg - Tg a)
    a_I = (Ra.T @ Da @ (ra - np.array(y["sysid_bias_a"])).T).T
    w_I = (Rw.T @ Dw @ (rg - np.array(y["sysid_bias_g"]) - (Tg @ a_I.T).T).T).T
    assert _rel(a_I, f) < 1e-12 and _rel(w_I, w) < 1e-12


def test_refusals(counts_model: RawModel, si_cal: Calibration) -> None:
    with pytest.raises(CalibrationFormatError, match="g-sensitivity"):
        write_imutk(counts_model)
    with pytest.raises(CalibrationFormatError, match="21 numbers"):
        read_imutk("1 0 0\n0 1 0\n", "1 2 3", "counts")
    doc = write_imucal(counts_model)
    with pytest.raises(CalibrationFormatError, match="format 2.x"):
        read_imucal({**doc, "_format_version": "1.2.0"})
    with pytest.raises(CalibrationFormatError, match="cal_type"):
        read_imucal({**doc, "cal_type": "Magic"})
    with pytest.raises(CalibrationFormatError, match="raw-count scale"):
        RawModel.from_document(si_cal.to_document(), "counts")
    with pytest.raises(CalibrationFormatError, match="must be a positive"):
        NoiseFigures(1e-3, 0.0, 1e-4, 1e-5, 100.0)


def test_cli_export_import(tmp_path, counts_model: RawModel, capsys, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)  # the exports land in the working folder
    doc = counts_model.to_document("xsens-like")
    doc["diagnostics"]["allan_noise"] = {
        "format": NOISE_FORMAT, "sample_rate_hz": 100.0,
        "accel_noise_density_mps2_sqrt_s": 8e-4, "accel_random_walk_mps3_sqrt_s": 3e-4,
        "gyro_noise_density_radps_sqrt_s": 5.7e-4, "gyro_random_walk_radps2_sqrt_s": 1e-4}
    cal = tmp_path / "imu.json"
    cal.write_text(json.dumps(doc))
    for fmt in ("kalibr", "openvins", "imucal"):
        assert main(["export", str(cal), "--format", fmt]) == 0
    assert main(["export", str(cal), "--format", "imutk"]) == 2
    assert "g-sensitivity" in capsys.readouterr().err
    assert main(["export", str(cal), "--format", "imutk", "--g-sensitivity", "drop"]) == 0
    y = yaml.safe_load((tmp_path / "imu.kalibr.yaml").read_text())
    assert y["update_rate"] == 100.0 and y["gyroscope_noise_density"] == 5.7e-4
    assert main(["import", str(tmp_path / "imu.imucal.json"), "--out",
                 str(tmp_path / "back.json")]) == 0
    _same(RawModel.from_document(json.loads((tmp_path / "back.json").read_text())),
          counts_model)
    a, b = (Calibration.load(p).values() for p in (cal, tmp_path / "back.json"))
    # relative: the gyro bias of a raw-count triad is ~6.9 rad/s = 1.4e6 deg/h
    assert max(abs(a[k] - b[k]) / max(1.0, abs(a[k])) for k in a if np.isfinite(a[k])) < 1e-12
    assert main(["import", str(tmp_path / "imu_acc.calib"), str(tmp_path / "imu_gyro.calib"),
                 "--out", str(tmp_path / "back2.json")]) == 0
    _same(RawModel.from_document(json.loads((tmp_path / "back2.json").read_text())),
          counts_model.without_g_sensitivity())
    doc["diagnostics"].pop("allan_noise")
    cal.write_text(json.dumps(doc))
    assert main(["export", str(cal), "--format", "kalibr"]) == 2
    assert "no noise figures" in capsys.readouterr().err


def test_the_cli_offers_every_format() -> None:
    from sysid.cli.export import SUFFIXES
    from sysid.io.exports import FORMATS

    assert tuple(SUFFIXES) == FORMATS


def test_a_turntable_calibration_exports_the_noise_its_sidecar_states(tmp_path, capsys) -> None:
    """``sysid export`` of a session's calibration: Kalibr and OpenVINS get the sidecar's
    densities and bias random walks (found through diagnostics.session, or --sidecar); without
    random walks the refusal names the keys to add."""
    from sysid.io.exports import ACCEL_RANDOM_WALK_KEY, GYRO_RANDOM_WALK_KEY
    from sysid.model.chunk import ACCEL_NOISE_KEY, GYRO_NOISE_KEY

    session = tmp_path / "s.csv"
    assert main(["simulate", "--seed", "1", "--out", str(session)]) == 0
    cal = tmp_path / "s.cal.json"
    assert main(["calibrate", str(session), "--out", str(cal)]) == 0
    capsys.readouterr()
    assert main(["export", str(cal), "--format", "kalibr"]) == 2
    err = capsys.readouterr().err
    assert f"no bias random walk: add {ACCEL_RANDOM_WALK_KEY} and {GYRO_RANDOM_WALK_KEY}" in err
    side = json.loads(session.with_suffix(".json").read_text())
    side.update({ACCEL_RANDOM_WALK_KEY: 2e-5, GYRO_RANDOM_WALK_KEY: 3e-7})
    rig = tmp_path / "rig.json"
    rig.write_text(json.dumps(side))
    for fmt in ("kalibr", "openvins"):
        out = tmp_path / f"imu.{fmt}.yaml"
        assert main(["export", str(cal), "--format", fmt, "--sidecar", str(rig),
                     "--out", str(out)]) == 0
        text = out.read_text()
    y = yaml.safe_load((tmp_path / "imu.kalibr.yaml").read_text())
    assert (y["accelerometer_noise_density"], y["gyroscope_noise_density"]) == (
        side[ACCEL_NOISE_KEY], side[GYRO_NOISE_KEY])
    assert (y["accelerometer_random_walk"], y["gyroscope_random_walk"], y["update_rate"]) == (
        2e-5, 3e-7, 100.0)
    assert f"{side[GYRO_NOISE_KEY]:.17g}" in text  # the OpenVINS file
    session.with_suffix(".json").write_text(json.dumps(side))  # the session's own sidecar
    assert main(["export", str(cal), "--format", "kalibr", "--out",
                 str(tmp_path / "own.kalibr.yaml")]) == 0
