"""``sysid calibrate-log`` on PSINS's 19-position sequence as an unlabelled log: every method
(pose and the systematic family) with no flags but the site's latitude and gravity, against
the simulator's truth; the systematic methods against each other; what they refuse."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from sysid.cli.app import main
from sysid.fieldlogs import calibrate, simulate
from sysid.fieldlogs.detect import detect_static
from sysid.fieldlogs.methods import METHODS, POSE
from sysid.fieldlogs.systematic import LOG_NOISE_SOURCE
from sysid.io.calibration import Calibration
from sysid.io.logs import write_log
from sysid.model.errors import CalibrationError
from sysid.model.units import DEG

SYSTEMATIC = [m for m in METHODS if m.startswith("systematic")]


def _example() -> ModuleType:
    path = Path(__file__).resolve().parent.parent / "examples" / "psins19_log.py"
    spec = importlib.util.spec_from_file_location("examples_psins19_log", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


EXAMPLE = _example()


@pytest.fixture(scope="module")
def stream(tmp_path_factory: pytest.TempPathFactory) -> tuple[simulate.SimulatedLog, Path]:
    """The 19-position stream (988 s at 100 Hz, lat 34), labels dropped, as
    ``examples/psins19_log.py`` writes it (two ``t x y z`` logs in SI: m/s^2, rad/s; the
    truth), and as raw counts."""
    d = tmp_path_factory.mktemp("psins19")
    assert EXAMPLE.main(["--out-dir", str(d), "--seed", "0"]) == 0
    log = EXAMPLE.psins19_log(0)
    write_log(d / "acc_counts.txt", log.t_s, log.acc)
    write_log(d / "gyro_counts.txt", log.t_s, log.gyro)
    return log, d


def _cli(d: Path, g: float, *flags: str) -> list[str]:
    return ["calibrate-log", "--accel", str(d / "acc.txt"), "--gyro", str(d / "gyro.txt"),
            "--latitude", "34", "--gravity", repr(g), *flags]


@pytest.fixture(scope="module")
def calibrations(stream: tuple[simulate.SimulatedLog, Path]) -> dict[str, Calibration]:
    """Every method's document from the CLI, flags: --latitude, --gravity (and --method)."""
    log, d = stream
    out = {}
    for method in METHODS:
        path = d / f"{method}.cal.json"
        assert main(_cli(d, log.sim.g, "--method", method, "--out", str(path))) == 0
        out[method] = Calibration.load(path)
    return out


def _estimated(cal: Calibration) -> list[str]:
    """The sensor parameters and the body-frame gyro matrix the calibration gives."""
    s = cal.sigmas()
    return [n for n in s if n.startswith(("accel.", "gyro.", "body.m")) and s[n] > 0]


@pytest.mark.parametrize("method", list(METHODS))
def test_every_method_within_3p5_sigma_of_the_truth(
        method: str, calibrations: dict[str, Calibration],
        stream: tuple[simulate.SimulatedLog, Path]) -> None:
    _, d = stream
    cal = calibrations[method]
    names = _estimated(cal)
    assert len(names) == 24  # accel 9, gyro triad in d 9, M_g's off-diagonals 6
    truth = Calibration.load(d / "truth.cal.json").values()
    v, s = cal.values(), cal.sigmas()
    z = {n: (v[n] - truth[n]) / s[n] for n in names}
    assert all(abs(x) < 3.5 for x in z.values()), z
    # sigmas that mean it: not 5-30x conservative (RMS of z over 24 values of one draw)
    rms = math.sqrt(sum(x * x for x in z.values()) / len(z))
    assert 0.3 < rms < 2.0, rms
    assert cal.method == {POSE: "calibrate-log"}.get(method, method)
    assert len(cal.diagnostics["static_intervals"]) == 19


def test_systematic_methods_agree_within_0p1_sigma(
        calibrations: dict[str, Calibration]) -> None:
    """Batch, EKF, LM graph and iSAM2 on the same log (the same noise densities): within 0.1
    sigma of each other (the filter is 0.035 sigma from the batch here), sigmas within 1%."""
    ref = calibrations["systematic-batch"]
    names = _estimated(ref)
    v0, s0 = ref.values(), ref.sigmas()
    for method in SYSTEMATIC[1:]:
        v, s = calibrations[method].values(), calibrations[method].sigmas()
        diff = {n: (v[n] - v0[n]) / s0[n] for n in names}
        assert all(abs(x) < 0.1 for x in diff.values()), (method, diff)
        assert all(abs(s[n] / s0[n] - 1.0) < 0.01 for n in names), method


def test_systematic_fit_consistent_with_the_noise(calibrations: dict[str, Calibration]) -> None:
    """The chi-square of the batch's whitened rest and motion residuals agrees with the noise
    stated from the log's rests (unscaled sigmas)."""
    diag = calibrations["systematic-batch"].diagnostics
    fit = diag["fit"]  # a FitCheck (typed on load)
    assert fit.consistent and fit.scale == 1.0
    assert fit.chi2 is not None and 0.7 < fit.chi2 / fit.dof < 1.3
    # the densities stated from the log: PSINS's ARW 0.001 deg/sqrt(h), VRW 10 ug/sqrt(Hz)
    noise = diag["systematic"]["noise_density"]
    assert noise["source"] == LOG_NOISE_SOURCE
    np.testing.assert_allclose(noise["arw_rad_sqrt_s"], 0.001 * DEG / 60.0, rtol=0.1)
    np.testing.assert_allclose(noise["vrw_mps_sqrt_s"], 10e-6 * 9.7965, rtol=0.1)


def test_extras_reach_the_systematic_methods(stream: tuple[simulate.SimulatedLog, Path],
                                            tmp_path: Path) -> None:
    """--extras time_offset: estimated (none in the truth: within 3.5 sigma of zero) and
    recorded in the document."""
    log, d = stream
    out = tmp_path / "cal.json"
    assert main(_cli(d, log.sim.g, "--method", "systematic-batch", "--extras", "time_offset",
                     "--out", str(out))) == 0
    tau = json.loads(out.read_text())["diagnostics"]["systematic"]["extras"]["time_offset"]
    assert 0 < tau["sigma_s"] < 1e-3 and abs(tau["value_s"]) < 3.5 * tau["sigma_s"], tau


def test_extras_refused_for_pose_and_unknown(stream: tuple[simulate.SimulatedLog, Path],
                                            capsys: pytest.CaptureFixture) -> None:
    log, d = stream
    assert main(_cli(d, log.sim.g, "--extras", "time_offset")) == 2
    assert capsys.readouterr().err.strip() == (
        "sysid calibrate-log: error: the pose method estimates no extras (time_offset): "
        "--extras is for the systematic methods")
    assert main(_cli(d, log.sim.g, "--method", "systematic-ekf", "--extras", "ka2")) == 2
    assert capsys.readouterr().err.strip() == (
        "sysid calibrate-log: error: unknown extra(s) 'ka2'; choose from quadratic, "
        "lever_arms, time_offset")


def test_counts_log_refused_by_the_systematic_methods(
        stream: tuple[simulate.SimulatedLog, Path], capsys: pytest.CaptureFixture) -> None:
    """The systematic model linearises about a unit scale: raw counts are refused, saying
    what to give."""
    log, d = stream
    assert main(["calibrate-log", "--accel", str(d / "acc_counts.txt"), "--gyro",
                 str(d / "gyro_counts.txt"), "--counts", "--latitude", "34", "--gravity",
                 repr(log.sim.g), "--method", "systematic-graph"]) == 2
    assert capsys.readouterr().err.strip() == (
        "sysid calibrate-log: error: systematic-graph: the systematic model linearises about "
        "a unit scale: give the log in SI units (--accel-unit m/s^2 or g, --gyro-unit rad/s "
        "or deg/s), not raw counts")


def test_fixes_refused_by_name(stream: tuple[simulate.SimulatedLog, Path]) -> None:
    log, _ = stream
    with pytest.raises(CalibrationError, match=r"^systematic-ekf: cannot hold "
                       r"accel\.misalignment, gyro\.bias\.x: the systematic methods estimate "
                       r"every parameter \(drop --fix\)$"):
        calibrate.calibrate_log(log.t_s, log.acc / log.accel_scale, log.gyro / log.gyro_scale,
                                gravity_mps2=log.sim.g, latitude_deg=34.0,
                                method="systematic-ekf",
                                fixes={"gyro.bias.x": 0.0, "accel.misalignment": 0.0})



def test_gap_in_a_motion_refused(stream: tuple[simulate.SimulatedLog, Path]) -> None:
    """Five samples lost in the first turn (the rest ends at 70 s): the strapdown solution
    cannot be integrated through it."""
    log, _ = stream
    keep = np.ones(len(log.t_s), bool)
    keep[7200:7205] = False
    with pytest.raises(CalibrationError, match=r"^systematic-batch: 1 clock gap\(s\) in the "
                       r"motions \(the first before t = 72\.050 s\): the strapdown solution "
                       r"through a motion needs every sample$"):
        calibrate.calibrate_log(log.t_s[keep], log.acc[keep] / log.accel_scale,
                                log.gyro[keep] / log.gyro_scale, gravity_mps2=log.sim.g,
                                latitude_deg=34.0, method="systematic-batch")


def test_systematic_batch_on_the_paper2018_log() -> None:
    """The paper's plan as an unlabelled log (an opening rest of 30 s, 16 poses, the moves
    between them and constant-rate revolutions, all motions here): within 3.5 sigma."""
    log = simulate.simulated_log(np.random.default_rng(1), quantise=False)
    result = calibrate.calibrate_log(log.t_s, log.acc / log.accel_scale,
                                     log.gyro / log.gyro_scale, gravity_mps2=log.sim.g,
                                     latitude_deg=45.0, method="systematic-batch")
    cal = result.calibration
    truth = Calibration.from_truth(log.sim.truth, log.sim.g).values()
    v, s = cal.values(), cal.sigmas()
    z = {n: (v[n] - truth[n]) / s[n] for n in _estimated(cal)}
    assert len(z) == 24 and all(abs(x) < 3.5 for x in z.values()), z
    assert cal.diagnostics["systematic"]["sequence"]["rests"] == 17


def test_spikes_at_rest_caught_by_the_guard(stream: tuple[simulate.SimulatedLog, Path]) -> None:
    """30 spikes of 5 m/s^2 (5e4 sample sigmas) on the accelerometer and 0.1 rad/s on the gyro,
    in the rests: the guard replaces them (a pulse of 1e-9 SI keeps its spike test awake), so
    the noise from the rests and the calibration stay as on the clean log."""
    log, _ = stream
    acc, gyro = log.acc / log.accel_scale, log.gyro / log.gyro_scale
    rng = np.random.default_rng(5)
    det = detect_static(log.t_s, acc, gyro).intervals
    rest = np.concatenate([np.arange(iv.start + 100, iv.stop - 100) for iv in det])
    for k in rng.choice(rest, 30, replace=False):
        acc[k, rng.integers(3)] += rng.choice([-1, 1]) * 5.0
        gyro[k, rng.integers(3)] += rng.choice([-1, 1]) * 0.1
    cal = calibrate.calibrate_log(log.t_s, acc, gyro, gravity_mps2=log.sim.g,
                                  latitude_deg=34.0, method="systematic-batch").calibration
    assert cal.diagnostics["faults"]["samples"]["spike"] == 60
    noise = cal.diagnostics["systematic"]["noise_density"]
    np.testing.assert_allclose(noise["vrw_mps_sqrt_s"], 10e-6 * 9.7965, rtol=0.1)
    truth = Calibration.from_truth(log.sim.truth, log.sim.g).values()
    v, s = cal.values(), cal.sigmas()
    z = {n: (v[n] - truth[n]) / s[n] for n in _estimated(cal)}
    assert all(abs(x) < 3.5 for x in z.values()), z
