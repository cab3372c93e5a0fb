"""Unlabelled logs (sysid.logs): the importer and its errors, static detection, the raw-count
model forms, and calibration of the shipped Xsens recording and of simulated unlabelled logs
against their truth."""

from __future__ import annotations

import contextlib
import gzip
import io
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sysid.cli import main
from sysid.fieldlogs import calibrate, detect, document, forms, methods, motions, simulate
from sysid.io import logs
from sysid.io.calibration import Calibration
from sysid.model.chunk import RATE
from sysid.model.errors import CalibrationError, ConfigError, SessionError

#: the Xsens MTi recording shipped with the tests (gzipped; origin and licence in its README)
XSENS = Path(__file__).parent / "data" / "xsens-mti"
FACTORY_ACCEL = np.array([415.0, 413.0, 415.0])  # counts per m/s^2
FACTORY_GYRO = np.array([4778.0, 4758.0, 4766.0])  # counts per rad/s


# ---------------------------------------------------------------------------------- importer


def _write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize("text", [
    "0.01 1 2 3\n0.02 4 5 6\n0.03 7 8 9\n",
    "t,ax,ay,az\n0.01,1,2,3\n0.02,4,5,6\n0.03,7,8,9\n",
    "# comment\n\n0.01;1;2;3\r\n0.02;4;5;6\r\n\n0.03;7;8;9",
    "time\tx\ty\tz\n  0.01\t1\t 2 \t3\n0.02\t4\t5\t6\n% note\n0.03\t7\t8\t9\n",
    "0.01, 1, 2, 3\n0.02, 4, 5, 6\n0.03, 7, 8, 9\n",
])
def test_read_log_any_delimiter_header_comments(tmp_path: Path, text: str) -> None:
    log = logs.read_log(_write(tmp_path / "a.txt", text))
    np.testing.assert_array_equal(log.t_s, [0.01, 0.02, 0.03])
    np.testing.assert_array_equal(log.values, [[1, 2, 3], [4, 5, 6], [7, 8, 9]])


def test_write_log_reads_back_exactly(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.009, 0.011, 500))
    v = rng.standard_normal((500, 3)) * 1e4
    for delim, header in ((" ", None), (",", "t,x,y,z"), (";", None), ("\t", "t x y z")):
        path = tmp_path / f"log{ord(delim)}.txt"
        logs.write_log(path, t, v, delimiter=delim, header=header)
        back = logs.read_log(path)
        np.testing.assert_array_equal(back.t_s, t)
        np.testing.assert_array_equal(back.values, v)


@pytest.mark.parametrize(("text", "match"), [
    ("", r"a\.txt: empty log: no samples"),
    ("t x y z\n\n", r"a\.txt: empty log: no samples"),
    ("0.01 1 2 3\n0.02 4 5\n", r"a\.txt:2: found 3 fields, expected 4 \(t x y z\)"),
    ("0.01,1,2,3\n0.02,4,,6\n", r"a\.txt:2: found 3 fields, expected 4"),
    ("0.01 1 2 3\n0.02 4 5 6 7\n", r"a\.txt:2: found 5 fields, expected 4"),
    ("t x y z\n0.01 1 2 3\n0.02 4 five 6\n", r"a\.txt:3: column 'y': not a number: 'five'"),
    ("0.01 1 2 3\n0.02 4 5 nan\n", r"a\.txt:2: column 'z': value nan is not finite"),
    ("0.01 1 2 3\n0.02 inf 5 6\n", r"a\.txt:2: column 'x': value inf is not finite"),
    ("0.02 1 2 3\n\n0.01 4 5 6\n", r"a\.txt:3: time runs backwards: 0\.01 after 0\.02 on line 1"),
])
def test_read_log_bad_input_one_line_error(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(SessionError, match=match) as e:
        logs.read_log(_write(tmp_path / "a.txt", text))
    assert "\n" not in str(e.value)


def test_read_log_missing_file(tmp_path: Path) -> None:
    with pytest.raises(SessionError, match=r"nope\.txt: log file not found"):
        logs.read_log(tmp_path / "nope.txt")


def test_read_log_error_deep_in_a_large_file_names_its_line(tmp_path: Path) -> None:
    lines = [f"{0.01 * (k + 1):.2f} 1 2 3" for k in range(20000)]
    lines[15432] = "154.33 1 2 x3"
    path = _write(tmp_path / "a.txt", "\n".join(lines) + "\n")
    with pytest.raises(SessionError, match=r"a\.txt:15433: column 'z': not a number: 'x3'"):
        logs.read_log(path)


def test_read_logs_time_stamps_must_match(tmp_path: Path) -> None:
    a = _write(tmp_path / "acc.txt", "0.01 1 2 3\n0.02 4 5 6\n0.03 7 8 9\n")
    g = _write(tmp_path / "gyr.txt", "0.01 1 2 3\n0.025 4 5 6\n0.03 7 8 9\n")
    with pytest.raises(SessionError, match=r"gyr\.txt:2: time 0\.025 does not match .*acc\.txt:2 "
                       r"\(0\.02\): the accel and gyro time stamps must match"):
        logs.read_logs(a, g)
    short = _write(tmp_path / "short.txt", "t x y z\n0.01 1 2 3\n0.02 4 5 6\n")
    with pytest.raises(SessionError, match=r"short\.txt: 2 samples, .*acc\.txt has 3: the accel "
                       "and gyro time stamps must match"):
        logs.read_logs(a, short)


def test_cli_bad_input_exit_2_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    a = _write(tmp_path / "acc.txt", "0.01 1 2 3\n0.02 4 5\n")
    assert main(["calibrate-log", "--accel", str(a), "--counts"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("acc.txt:2: found 3 fields, expected 4 (t x y z)")
    assert "\n" not in err


# ---------------------------------------------------------------------------------- model forms


def _random_matrix(rng: np.random.Generator, scale: float) -> np.ndarray:
    rot = Rotation.from_rotvec(rng.normal(0, 0.03, 3)).as_matrix()
    return forms.model_matrix(scale * rng.uniform(0.95, 1.05, 3), rng.normal(0, 0.02, 3), rot)


def test_model_forms_round_trip() -> None:
    rng = np.random.default_rng(7)
    for _ in range(20):
        M = _random_matrix(rng, 415.0)
        D, L, C = forms.lower_form(M)
        np.testing.assert_allclose(forms.model_matrix(D, L, C), M, rtol=1e-13, atol=1e-12)
        K, U, R = forms.upper_form(M)
        np.testing.assert_allclose(forms.from_upper_form(K, U, R), M, rtol=1e-12)
        # lower -> upper -> lower
        D2, L2, C2 = forms.lower_form(forms.from_upper_form(K, U, R))
        np.testing.assert_allclose(np.r_[D2, L2], np.r_[D, L], rtol=1e-11, atol=1e-14)
        np.testing.assert_allclose(C2, C, atol=1e-13)
    # An IMU-TK-style matrix (u = (I + U) K (c - b), R = I) comes back as itself.
    K0, U0 = np.array([1 / 415.0, 1 / 413.0, 1 / 415.0]), np.array([-0.01, 0.02, -0.01])
    K, U, R = forms.upper_form(forms.from_upper_form(K0, U0))
    np.testing.assert_allclose(K, K0, rtol=1e-13)
    np.testing.assert_allclose(U, U0, atol=1e-15)
    np.testing.assert_allclose(R, np.eye(3), atol=1e-15)


def test_counts_triad_apply_compensate_and_si_triad() -> None:
    rng = np.random.default_rng(8)
    M = _random_matrix(rng, 4770.0)
    tri = forms.CountsTriad.from_matrix(M, [32768.0, 32500.0, 32600.0])
    u = rng.standard_normal((50, 3))
    c = tri.apply(u)
    np.testing.assert_allclose(c, u @ M.T + tri.bias, rtol=1e-14)
    np.testing.assert_allclose(tri.compensate(c), u, atol=1e-10)
    si = tri.triad()  # N = D^-1 c = (I + L) C u + D^-1 b_c
    np.testing.assert_allclose(c / tri.scale, (u @ tri.rotation.T) @ si.T.T + si.bias,
                               rtol=1e-12)
    assert np.all(si.scale_factor_error == 0)


def test_compose_increments_matches_sequential_product() -> None:
    rng = np.random.default_rng(9)
    lengths = [1, 31, 32, 33, 200, 7]
    offsets, table = motions.motion_blocks(lengths)
    flat = np.zeros(((table.max() + 1) * motions.BLOCK, 3))
    expected = []
    for off, n in zip(offsets, lengths, strict=True):
        v = rng.normal(0, 0.05, (n, 3))
        flat[off:off + n] = v
        R = Rotation.identity()
        for vk in v:
            R = R * Rotation.from_rotvec(vk)
        expected.append(R.as_matrix())
    np.testing.assert_allclose(motions.compose_increments(flat, table), expected, atol=1e-13)


# ---------------------------------------------------------------------------------- Xsens


@pytest.fixture(scope="module")
def xsens(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, str]:
    tmp = tmp_path_factory.mktemp("xsens")
    out = tmp / "xsens.json"
    for name in ("xsens_acc.txt", "xsens_gyro.txt"):
        (tmp / name).write_bytes(gzip.decompress((XSENS / f"{name}.gz").read_bytes()))
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["calibrate-log", "--accel", str(tmp / "xsens_acc.txt"), "--gyro",
                     str(tmp / "xsens_gyro.txt"), "--counts", "--out", str(out)])
    assert code == 0
    return json.loads(out.read_text()), buf.getvalue()


def test_xsens_scale_factors_near_factory(xsens: tuple[dict, str]) -> None:
    doc, text = xsens
    acc = np.array(doc["accel"]["scale_counts_per_mps2"])
    gyr = np.array(doc["gyro"]["scale_counts_per_radps"])
    # Gravity is the default WGS-84 normal gravity at 45 deg (the recording is from Padova,
    # 45.4 N); an error in it scales the accelerometer scale factors by the same ratio.
    assert doc["gravity_mps2"] == pytest.approx(9.80620, abs=1e-5)
    np.testing.assert_array_less(np.abs(acc / FACTORY_ACCEL - 1), 0.005)
    np.testing.assert_array_less(np.abs(gyr / FACTORY_GYRO - 1), 0.005)
    fit = doc["diagnostics"]["accel_stats"]
    assert fit["norm_residual_rms_mg"] < 0.3
    assert doc["diagnostics"]["gyro_stats"]["direction_residual_rms_deg"] < 0.3
    n = len(doc["diagnostics"]["static_intervals"])
    assert 36 <= n <= 40 and fit["positions"] == n
    assert f"{n} static intervals;" in text  # the tables of intervals and motions: --verbose
    assert "warning: accel fit: residuals " in text and "sigmas are scaled by" in text
    assert "norm residual RMS" in text and " mg" in text


def test_xsens_document_keys_and_model(xsens: tuple[dict, str]) -> None:
    doc, _ = xsens
    for sensor, per in (("accel", "mps2"), ("gyro", "radps")):
        d = doc[sensor]
        assert len(d[f"scale_counts_per_{per}"]) == 3 and len(d["bias_counts"]) == 3
        assert set(d["misalignment_rad"]) == {"yx", "zx", "zy"}
        assert d["scale_factor_error"] == [0.0, 0.0, 0.0]
        assert all(s > 0 for s in doc["sigma"][sensor][f"scale_counts_per_{per}"])
        # the full matrix is D (I + L) C, the same numbers in another form
        M = forms.model_matrix(d[f"scale_counts_per_{per}"],
                              [d["misalignment_rad"][k] for k in ("yx", "zx", "zy")],
                              d.get("C_d_b"))
        np.testing.assert_allclose(d[f"matrix_counts_per_{per}"], M, rtol=1e-12)
    assert "c = D (I + L) C u + b_c" in doc["model"]
    biases = np.array(doc["accel"]["bias_counts"])
    assert np.all(np.abs(biases - 32768) < 4000)  # 16-bit counts, zero near 32768
    cal = Calibration.from_document(doc)
    np.testing.assert_allclose(cal.accel.misalignment,
                               [doc["accel"]["misalignment_rad"][k] for k in ("yx", "zx", "zy")])


# ---------------------------------------------------------------------------------- simulated


@pytest.fixture(scope="module")
def simulated() -> simulate.SimulatedLog:
    return simulate.simulated_log(np.random.default_rng(1), quantise=False)


def _assert_within(result: document.LogCalibration, sim: simulate.SimulatedLog, counts: bool,
                   k: float = 3.0) -> None:
    true_acc, true_gyr = sim.truth(counts)
    for res, truth, n in ((result.accel, true_acc, 9), (result.gyro, true_gyr, 12)):
        err = (res.model.vector() - truth.vector())[:n] / res.sigma[:n]
        assert np.all(np.abs(err) < k), err


def _doc_vector(doc: dict, sensor: str, per: str) -> tuple[np.ndarray, np.ndarray]:
    """[D, L, b_c, rotvec C] and its sigmas from a raw-count calibration document."""
    d, s = doc[sensor], doc["sigma"][sensor]
    keys = ("yx", "zx", "zy")
    rot = Rotation.from_matrix(d["C_d_b"]).as_rotvec() if "C_d_b" in d else np.zeros(3)
    value = np.r_[d[f"scale_counts_per_{per}"], [d["misalignment_rad"][k] for k in keys],
                  d["bias_counts"], rot]
    sigma = np.r_[s[f"scale_counts_per_{per}"], [s["misalignment_rad"][k] for k in keys],
                  s["bias_counts"], s.get("C_d_b_rotvec_rad", [np.inf] * 3)]
    return value, sigma


def test_simulated_unlabelled_log_within_3_sigma(simulated: simulate.SimulatedLog, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture) -> None:
    sim = simulated
    acc_path, gyr_path, out = tmp_path / "acc.csv", tmp_path / "gyro.txt", tmp_path / "cal.json"
    logs.write_log(acc_path, sim.t_s, sim.acc, delimiter=",", header="t,ax,ay,az")
    logs.write_log(gyr_path, sim.t_s, sim.gyro)
    rrd = tmp_path / "log.rrd"
    assert main(["calibrate-log", "--accel", str(acc_path), "--gyro", str(gyr_path), "--counts",
                 "--gravity", repr(sim.sim.g), "--latitude", "45", "--out", str(out),
                 "--rrd", str(rrd)]) == 0
    text = capsys.readouterr().out
    assert "17 static intervals" in text
    assert rrd.is_file() or "no rerun log of the static intervals yet" in text
    doc = json.loads(out.read_text())
    # the initial rest and the 16 static positions; no sample of a constant-rate run is static
    spans = np.array(doc["diagnostics"]["static_intervals"])
    assert len(spans) == 17
    t_rate = sim.t_s[sim.mode == RATE]
    assert not np.any((t_rate[:, None] > spans[:, 0]) & (t_rate[:, None] <= spans[:, 1]))
    for sensor, per, truth, n in (("accel", "mps2", sim.truth()[0], 9),
                                  ("gyro", "radps", sim.truth()[1], 12)):
        value, sigma = _doc_vector(doc, sensor, per)
        err = (value - truth.vector())[:n] / sigma[:n]
        assert np.all(np.abs(err) < 3), (sensor, err)
    fit, gfit = doc["diagnostics"]["accel_fit"], doc["diagnostics"]["gyro_fit"]
    assert doc["diagnostics"]["accel_stats"]["norm_residual_rms_mg"] < 0.02
    assert fit["consistent"] and gfit["consistent"]  # chi2 agrees with the noise model


def test_simulated_log_in_si_units(simulated: simulate.SimulatedLog) -> None:
    sim = simulated
    result = calibrate.calibrate_log(sim.t_s, sim.acc / sim.accel_scale, sim.gyro / sim.gyro_scale,
                                gravity_mps2=sim.sim.g, latitude_deg=45.0)
    _assert_within(result, sim, counts=False)
    # an SI log gives the toolkit's usual triads: N = T u + b with dK away from zero
    truth = sim.sim.truth.accel
    err = result.calibration.accel.to_vector() - truth.to_vector()
    sig = np.sqrt(np.diag(result.calibration.covariance["accel"]))
    assert np.all(np.abs(err / sig) < 3)


def test_static_detection_and_calibration_survive_spikes(simulated: simulate.SimulatedLog) -> None:
    sim = simulated
    clean = detect.detect_static(sim.t_s, sim.acc, sim.gyro).intervals
    rng = np.random.default_rng(5)
    acc, gyro = sim.acc.copy(), sim.gyro.copy()
    for iv in clean:  # one or two spikes of 1000 sigma in the middle of every interval
        mid = (iv.start + iv.stop) // 2
        for k in rng.choice(np.arange(mid - iv.n // 4, mid + iv.n // 4), 2, replace=False):
            acc[k, rng.integers(3)] += rng.choice([-1, 1]) * 3400.0
            gyro[k, rng.integers(3)] += rng.choice([-1, 1]) * 700.0
    spiky = detect.detect_static(sim.t_s, acc, gyro).intervals
    assert [(iv.start, iv.stop) for iv in spiky] == [(iv.start, iv.stop) for iv in clean]
    result = calibrate.calibrate_log(sim.t_s, acc, gyro, counts=True, gravity_mps2=sim.sim.g)
    _assert_within(result, sim, counts=True)


def test_log_must_start_at_rest(simulated: simulate.SimulatedLog) -> None:
    sim = simulated
    late = sim.t_s > 31.0  # drop the initial rest: the log starts with a move
    with pytest.raises(CalibrationError, match="does not start at rest"):
        detect.detect_static(sim.t_s[late], sim.acc[late], sim.gyro[late],
                             detect.StaticConfig(rest_s=30.0))


# ---------------------------------------------------------------------------------- quarter turns


def psins19_log(rng: np.random.Generator, rate_dps: float | None = None,
                dwell_s: float | None = None) -> simulate.SimulatedLog:
    """An unlabelled log of PSINS's 19-position sequence (``sysid simulate --preset psins19``:
    lat 34, 100 Hz, ARW 0.001 deg/sqrt(h), VRW 10 ug/sqrt(Hz)); with rate_dps and dwell_s,
    its turns at that rate, a first rest of 20 s and rests of dwell_s between the turns."""
    from dataclasses import replace

    from sysid.model.plans import Plan, load_plan
    from sysid.stream.simulate import psins19_simulator

    plan = load_plan("psins19")
    if rate_dps is not None:
        plan = Plan(plan.name, (replace(plan.steps[0], dwell_s=20.0), *(
            replace(st, rate_dps=rate_dps, dwell_s=dwell_s) for st in plan.steps[1:])))
    return simulate.unlabelled_log(psins19_simulator(rng, plan=plan))


def _si(log: simulate.SimulatedLog) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return log.t_s, log.acc / log.accel_scale, log.gyro / log.gyro_scale


@pytest.mark.parametrize("rate_dps", [10.0, 12.0, 14.0])
def test_quarter_turns_pass_the_unit_check(rate_dps: float) -> None:
    """The end directions of quarter turns read 5, 9, ... 21 times too far land where the right
    ones do (1/21, 1/13 and 1/5 were picked at these rates); the gravity track through the
    motions tells them apart."""
    log = psins19_log(np.random.default_rng(2), rate_dps, 10.0)
    result = calibrate.calibrate_log(*_si(log), gravity_mps2=log.sim.g, latitude_deg=34.0)
    assert result.gyro is not None
    assert result.gyro.stats["nominal_scale"] == 1.0
    np.testing.assert_allclose(result.gyro.model.scale, 1.0, atol=1e-4)


@pytest.mark.parametrize(("factor", "unit", "hint"), [
    (180.0 / np.pi, "rad/s", r"57\.\d times too far .* looks like deg/s \(give --gyro-unit "
                             r"deg/s\)"),
    (np.pi / 180.0, "deg/s", r"0\.0175 times too far .* looks like rad/s read as deg/s \(give "
                             r"--gyro-unit rad/s\)"),
    (4778.0, "rad/s", r"looks like raw counts \(give --gyro-unit counts, or --counts\)"),
])
def test_quarter_turn_gyro_unit_mistakes_named(factor: float, unit: str, hint: str) -> None:
    """A quarter-turn log in deg/s given as rad/s, one in rad/s given as deg/s (the reader
    converts: the rates come 57 times too small) and raw counts given as rad/s are refused."""
    log = psins19_log(np.random.default_rng(3), 10.0, 10.0)
    t, acc, gyro = _si(log)
    with pytest.raises(CalibrationError, match=f"gyro: the rates as read in {unit} turn.*{hint}"):
        calibrate.calibrate_log(t, acc, gyro * factor, gravity_mps2=log.sim.g, latitude_deg=34.0,
                                units=("m/s^2", unit))


@pytest.fixture(scope="module")
def psins19() -> tuple:
    """The whole 19-position stream (988 s at 100 Hz) and its calibration by the pose method."""
    log = psins19_log(np.random.default_rng(0))
    result = calibrate.calibrate_log(*_si(log), gravity_mps2=log.sim.g, latitude_deg=34.0)
    return log, result


def test_pose_fit_joint_on_the_19_position_sequence(psins19: tuple) -> None:
    """The accelerometer's direction parameters, free in the gyro's residuals, come from the
    motions too: its misalignment sigma drops from 8-11" (norms of near-axis poses) to a
    quarter of an arcsec, and the gyro no longer absorbs its error (M12, M13 were 32-38" off,
    the gyro chi-square 53,496 for 72)."""
    from sysid.model.units import ARCSEC

    log, result = psins19
    _assert_within(result, log, counts=False, k=3.5)
    assert result.accel.check.consistent and result.gyro.check.consistent
    assert result.accel.check.scale == 1.0 and result.gyro.check.scale == 1.0
    sig_mis = result.accel.sigma[3:6] / ARCSEC
    assert np.all((0.08 < sig_mis) & (sig_mis < 0.8)), sig_mis
    t, acc, _ = _si(log)
    alone = calibrate.calibrate_log(t, acc, None, gravity_mps2=log.sim.g, latitude_deg=34.0)
    sig_alone = alone.accel.sigma[3:6] / ARCSEC
    assert np.all((4.0 < sig_alone) & (sig_alone < 30.0)), sig_alone
    M, M_true = result.gyro.model.matrix, log.truth(counts=False)[1].matrix
    sig_m = np.array([result.calibration.sigma[f"body.{k}"] for k in ("m12", "m13")])
    err_m = np.array([M[0, 1] - M_true[0, 1], M[0, 2] - M_true[0, 2]])
    assert np.all(sig_m < 1.0 * ARCSEC) and np.all(np.abs(err_m) < 3.5 * sig_m)


def test_pose_fit_sigmas_consistent_over_seeds() -> None:
    """Over seeded quarter-turn logs the errors over sigma scatter as N(0, 1) (RMS 1.04 over
    30 seeds, 630 values; here 3 seeds, 63 values, whose RMS is 1 +- 0.09)."""
    z, chi2 = [], []
    for seed in range(3):
        log = psins19_log(np.random.default_rng(100 + seed), 10.0, 10.0)
        result = calibrate.calibrate_log(*_si(log), gravity_mps2=log.sim.g, latitude_deg=34.0)
        for res, truth, n in zip((result.accel, result.gyro), log.truth(counts=False), (9, 12),
                                 strict=True):
            z.append((res.model.vector() - truth.vector())[:n] / res.sigma[:n])
            chi2.append(res.check.chi2 / res.check.dof)
    rms = float(np.sqrt(np.mean(np.concatenate(z) ** 2)))
    assert 0.7 < rms < 1.35, rms
    assert 0.5 < np.mean(chi2) < 1.5, chi2


# ---------------------------------------------------------------------------------- clock, units


def test_coarse_stamps_on_a_regular_clock_rebuilt() -> None:
    k = np.arange(2000)
    t = np.floor((1000.0 + k / 200.0) * 100.0) / 100.0  # 200 Hz printed to 0.01 s
    out, rep = logs.repair_clock(t, len(t))
    assert rep.action == "rebuilt" and rep.repeated == int(np.sum(np.diff(t) == 0))
    assert rep.rate_hz == pytest.approx(200.0, rel=1e-3)
    np.testing.assert_allclose(np.diff(out), 1 / rep.rate_hz, rtol=1e-9)
    assert np.max(np.abs(out - (1000.0 + k / 200.0))) < 0.01
    assert "times rebuilt from the sample index" in rep.note


def test_clock_backwards_gaps_and_rate() -> None:
    t = np.arange(100) * 0.01
    t[50] = t[48]
    with pytest.raises(SessionError, match=r"log sample 50: time runs backwards"):
        logs.repair_clock(t, len(t))
    t = np.concatenate([np.arange(100) * 0.01, 5.0 + np.arange(100) * 0.01])
    out, rep = logs.repair_clock(t, len(t))
    assert rep.action == "as recorded" and rep.gaps == [(0.99, pytest.approx(4.01))]
    np.testing.assert_array_equal(out, t)
    t = np.repeat(np.arange(50) * 0.01, 2)
    t[60:] += 0.5  # repeats and a jump: not one regular clock
    with pytest.raises(SessionError, match="gaps or an irregular clock cannot be rebuilt"):
        logs.repair_clock(t, len(t))
    out, rep = logs.repair_clock(None, 5, rate_hz=102.4)
    np.testing.assert_allclose(out, np.arange(5) / 102.4)
    with pytest.raises(SessionError, match=r"no time column: give the sample rate \(--rate-hz\)"):
        logs.repair_clock(None, 5)


def test_one_file_csv_columns_by_name_or_given(tmp_path: Path) -> None:
    text = "n_samples,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z\n0,1,2,3,4,5,6\n1,7,8,9,10,11,12\n"
    path = _write(tmp_path / "f.csv", text)
    log = logs.load_log(path, rate_hz=100.0, gyro_unit="deg/s")
    np.testing.assert_array_equal(log.acc, [[4, 5, 6], [10, 11, 12]])
    np.testing.assert_allclose(log.gyro, np.radians([[1, 2, 3], [7, 8, 9]]))
    assert log.units_read == ("m/s^2", "deg/s") and log.gyro_unit == "rad/s"
    np.testing.assert_allclose(log.t_s, [0.0, 0.01])
    gz = tmp_path / "f.csv.gz"
    gz.write_bytes(gzip.compress(path.read_bytes()))
    np.testing.assert_array_equal(logs.load_log(gz, rate_hz=100.0).acc, log.acc)
    bare = _write(tmp_path / "b.txt", "0.0 1 2 3 4 5 6\n0.01 7 8 9 10 11 12\n")
    log = logs.load_log(bare, columns="t,gx,gy,gz,ax,ay,az", accel_unit="g")
    np.testing.assert_allclose(log.acc, np.array([[4, 5, 6], [10, 11, 12]]) * 9.80665)
    with pytest.raises(SessionError, match=r"no header line to name the columns: give --columns"):
        logs.load_log(bare)
    with pytest.raises(SessionError, match=r"--columns: unknown name\(s\) q"):
        logs.load_log(bare, columns="t,q,gy,gz,ax,ay,az")


def test_unit_mistakes_named(tmp_path: Path) -> None:
    from sysid.fieldlogs.accel import check_unit

    check_unit(9.42, 9.80)  # 4 % low: a sensor, not a unit
    for norm, unit, hint in ((1.0, "m/s^2", "give --accel-unit g"),
                             (96.2, "g", r"give --accel-unit m/s\^2"),
                             (4000.0, "m/s^2", "give --accel-unit counts")):
        with pytest.raises(CalibrationError, match=hint):
            check_unit(norm, 9.80665, unit)


def test_xsens_counts_without_counts_flag_names_the_unit(tmp_path: Path,
                                                          capsys: pytest.CaptureFixture) -> None:
    args = ["calibrate-log", "--accel", str(XSENS / "xsens_acc.txt.gz"), "--gyro",
            str(XSENS / "xsens_gyro.txt.gz"), "--out", str(tmp_path / "x.json")]
    assert main(args) == 2
    assert "looks like raw counts (give --accel-unit counts, or --counts)" in \
        capsys.readouterr().err


def test_fix_names_checked() -> None:
    from sysid.fieldlogs.params import UndeterminedError, parse_fixes

    assert parse_fixes(["gyro.misalignment=0"]) == {f"gyro.matrix.{a}{b}": 0.0 for a in "xyz"
                                                   for b in "xyz" if a != b}
    assert parse_fixes(["accel.bias.x=0.1"]) == {"accel.bias.x": 0.1}
    with pytest.raises(UndeterminedError, match="--fix 'accel.tilt': unknown parameter"):
        parse_fixes(["accel.tilt=0"])
    with pytest.raises(UndeterminedError, match="expected NAME=VALUE with a number"):
        parse_fixes(["accel.bias=x"])
    for bad in ("accel.bias.x=nan", "gyro.g_sensitivity=inf"):  # were a LinAlgError, a crash
        with pytest.raises(UndeterminedError, match=f"--fix '{bad}': the value must be a finite"):
            parse_fixes([bad])
    with pytest.raises(UndeterminedError, match="a scale-factor error must be above -1"):
        parse_fixes(["accel.scale_factor_error.y=-1"])


def test_accelerometer_alone(simulated: simulate.SimulatedLog) -> None:
    sim = simulated
    result = calibrate.calibrate_log(sim.t_s, sim.acc, None, counts=True, gravity_mps2=sim.sim.g)
    assert result.gyro is None
    err = (result.accel.model.vector() - sim.truth()[0].vector())[:9] / result.accel.sigma[:9]
    assert np.all(np.abs(err) < 3), err
    doc = result.document()
    assert doc["gyro"]["scale_factor_error"] == [None, None, None]
    assert doc["diagnostics"]["unobservable"] == [{"what": "gyro", "reason": "no gyro log given"}]


def test_clock_gap_in_a_motion_leaves_that_motion_out(tmp_path: Path,
                                                       xsens: tuple[dict, str]) -> None:
    doc, _ = xsens
    acc, gyr = logs.read_logs(XSENS / "xsens_acc.txt.gz", XSENS / "xsens_gyro.txt.gz")
    spans = np.array(doc["diagnostics"]["static_intervals"]) + doc["diagnostics"]["t0_s"]
    mid = 0.5 * (spans[5, 1] + spans[6, 0])  # inside the motion after pose 5
    keep = np.abs(acc.t_s - mid) > 0.3  # 0.6 s of samples lost
    for name, log in (("acc.txt", acc), ("gyro.txt", gyr)):
        logs.write_log(tmp_path / name, log.t_s[keep], log.values[keep])
    out = tmp_path / "cal.json"
    assert main(["calibrate-log", "--accel", str(tmp_path / "acc.txt"), "--gyro",
                 str(tmp_path / "gyro.txt"), "--counts", "--out", str(out)]) == 0
    gap = json.loads(out.read_text())["diagnostics"]
    assert gap["clock"]["action"] == "as recorded" and len(gap["clock"]["gaps"]) == 1
    assert gap["clock"]["gaps"][0][1] == pytest.approx(0.61, abs=0.02)
    fit = gap["gyro_stats"]
    kinds = [m["kind"] for m in fit["per_motion"]]
    assert kinds.count("gap") == 1 and fit["motions_used"] == fit["motions"] - 1
    lost = fit["per_motion"][kinds.index("gap")]
    assert lost["direction_miss_deg"] is None
    assert lost["t_start_s"] < mid - gap["t0_s"] < lost["t_end_s"]
    assert fit["direction_residual_rms_deg"] < 0.3  # the rest still carry the directions


def test_a_turntable_session_given_as_a_log_is_named(tmp_path: Path) -> None:
    """A sysid session file passed where a sensor log belongs (calibrate-log, noise) is named as
    such, not refused at its first non-numeric field."""
    from sysid.io.session import write_session
    from sysid.stream.simulate import paper2018_simulator

    sim = paper2018_simulator(np.random.default_rng(0), plan="table2")
    path = tmp_path / "s.csv"
    write_session(path, sim.meta, sim.chunks())
    with pytest.raises(SessionError, match=r"s\.csv: a sysid turntable session \(header "
                                           r"t_s,segment,mode,\.\.\.\): `sysid calibrate` reads"):
        logs.read_table(path)


# ---------------------------------------------------------------------------------- methods


def _echo_method(data: methods.LogData) -> Calibration:
    """A registered method that reports what it was given."""
    from sysid.model.sensors import TriadModel

    return Calibration("echo", TriadModel(), TriadModel(), gravity_mps2=data.gravity_mps2,
                       diagnostics={"given": {
                           "samples": len(data.t_s), "poses": len(data.intervals),
                           "gyro_rms": float(np.sqrt(np.mean(data.gyro ** 2))),
                           "latitude_deg": data.latitude_deg, "gaps": int(data.gaps.sum()),
                           "fixes": data.fixes, "units": data.units}})


def test_a_registered_method_gets_the_log_and_the_static_intervals(
        simulated: simulate.SimulatedLog, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    sim = simulated
    monkeypatch.setitem(methods.METHODS, "echo", f"{__name__}:_echo_method")
    gyro = sim.gyro / sim.gyro_scale
    result = calibrate.calibrate_log(sim.t_s, sim.acc / sim.accel_scale, gyro,
                                     gravity_mps2=sim.sim.g, latitude_deg=30.0,
                                     fixes={"accel.bias.x": 0.0}, method="echo")
    cal = result.calibration
    assert cal.method == "echo" and result.accel is None and result.gyro is None
    assert cal.diagnostics["given"] == {
        "samples": len(sim.t_s), "poses": 17, "gyro_rms": pytest.approx(
            float(np.sqrt(np.mean(gyro ** 2)))), "latitude_deg": 30.0, "gaps": 0,
        "fixes": {"accel.bias.x": 0.0}, "units": ("m/s^2", "rad/s")}
    assert len(cal.diagnostics["static_intervals"]) == 17  # the detector's record goes along
    assert cal.diagnostics["gravity_source"] == "given"
    assert "method: echo" in result.summary()
    with pytest.raises(ConfigError, match=r"unknown calibrate-log method 'nope'; "
                       r"choose from pose, systematic-batch, .*, echo$"):
        calibrate.calibrate_log(sim.t_s, sim.acc, sim.gyro, counts=True, method="nope")
    with pytest.raises(SystemExit):
        main(["calibrate-log", "--help"])
    assert "--method {" + ",".join(methods.METHODS) + "}" in capsys.readouterr().out
    acc_path, gyr_path, out = tmp_path / "acc.txt", tmp_path / "gyro.txt", tmp_path / "cal.json"
    logs.write_log(acc_path, sim.t_s, sim.acc / sim.accel_scale)
    logs.write_log(gyr_path, sim.t_s, gyro)
    assert main(["calibrate-log", "--accel", str(acc_path), "--gyro", str(gyr_path),
                 "--method", "echo", "--out", str(out)]) == 0
    assert "method: echo" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc["method"] == "echo" and doc["diagnostics"]["given"]["poses"] == 17


# ---------------------------------------------------------------------------------- convergence


def test_fits_record_their_convergence_and_refuse_at_the_cap(
        psins19: tuple, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every iterative fit of the pose method stops by the toolkit's rule (a step in sigma
    units) and leaves its record in the document; one that reaches its cap is refused, named."""
    from sysid.estimators.shared import convergence
    from sysid.fieldlogs import accel as accel_fit
    from sysid.fieldlogs import gyro as gyro_fit

    log, result = psins19
    records = result.document()["diagnostics"]["convergence"]
    assert [r["solver"] for r in records] == [
        "accel: norm fit (Gauss-Newton)", "gyro: start (Levenberg-Marquardt)",
        "gyro: alone (Levenberg-Marquardt)", "pose: accel and gyro, pass 1 (Levenberg-Marquardt)",
        "pose: accel and gyro, pass 2 (Levenberg-Marquardt)"]
    assert all(r["converged"] and r["last_step_sigma"] <= r["tolerance_sigma"] for r in records)

    def capped(what: str, rule: convergence.StoppingRule | None = None) -> convergence.Iterations:
        return convergence.Iterations(what, convergence.StoppingRule(1e-12, 1))

    for module, name in ((gyro_fit, r"pose: accel and gyro, pass 2 \(Levenberg-Marquardt\)"),
                         (accel_fit, r"accel: norm fit \(Gauss-Newton\)")):
        monkeypatch.setattr(module, "Iterations", capped)
        with pytest.raises(CalibrationError, match=f"^{name} did not converge in 1 iterations "
                           r"\(pending step .* sigma, tolerance 1e-12\)$"):
            calibrate.calibrate_log(*_si(log), gravity_mps2=log.sim.g, latitude_deg=34.0)
