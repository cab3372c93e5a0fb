"""The real recordings shipped in tests/data (T265 hand poses, imucal's Ferraris session)
through ``sysid calibrate-log`` as a user runs it, with assertions on what the recordings
show physically: the static norms meet g, the gyro carries the gravity direction from pose
to pose and turns whole turns, and the data that do not determine a parameter are refused."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest

from sysid.cli import main

DATA = Path(__file__).parent / "data"
T265 = DATA / "t265-realsense"
FERRARIS = DATA / "imucal-ferraris"
T265_ARGS = ["--accel", str(T265 / "t265_acc.txt.gz"), "--gyro", str(T265 / "t265_gyro.txt.gz"),
             "--gravity", "9.8016"]  # the local gravity its authors used (README)
FERRARIS_ARGS = ["--accel", str(FERRARIS / "example_ferraris_session.csv.gz"), "--rate-hz",
                 "102.4", "--gyro-unit", "deg/s"]


def _run(args: list[str], out: Path) -> tuple[int, str, str]:
    o, e = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(o), contextlib.redirect_stderr(e):
        code = main(["calibrate-log", *args, "--out", str(out)])
    return code, o.getvalue(), e.getvalue()


@pytest.fixture(scope="module")
def t265(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, str]:
    out = tmp_path_factory.mktemp("t265") / "t265.json"
    code, text, err = _run([*T265_ARGS, "--fix", "accel.misalignment=0"], out)
    assert code == 0, err
    return json.loads(out.read_text()), text


@pytest.fixture(scope="module")
def ferraris(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, str]:
    out = tmp_path_factory.mktemp("ferraris") / "ferraris.json"
    code, text, err = _run([*FERRARIS_ARGS, "--fix", "accel.misalignment=0"], out)
    assert code == 0, err
    return json.loads(out.read_text()), text


# ---------------------------------------------------------------------------------- T265


def test_t265_clock_rebuilt_from_the_sample_index(t265: tuple[dict, str]) -> None:
    doc, text = t265
    clock = doc["diagnostics"]["clock"]
    assert clock["action"] == "rebuilt"
    n = 64797
    assert 0.4 * n < clock["repeated_stamps"] < 0.6 * n  # printed to 0.01 s at 200 Hz
    assert clock["rate_hz"] == pytest.approx(200.0, rel=0.005)
    assert clock["resolution_s"] == pytest.approx(0.01, rel=0.01)
    assert "times rebuilt from the sample index" in text


def test_t265_short_hand_poses_found_without_tuning(t265: tuple[dict, str]) -> None:
    doc, _ = t265
    spans = np.array(doc["diagnostics"]["static_intervals"])
    det = doc["diagnostics"]["detector"]
    assert 36 <= len(spans) <= 44  # about 40 poses and the initial rest (README)
    durations = spans[:, 1] - spans[:, 0]
    assert durations.max() > 45.0  # the initial rest, about 58 s
    assert np.sum(durations < 1.5) >= 5  # poses of 1-2 s
    assert det["rest_s"] is None and "quietest" in det["noise_reference"]
    assert det["rate_hz"] == pytest.approx(200.0, rel=0.005)


def test_t265_accelerometer_norms_and_low_gains(t265: tuple[dict, str]) -> None:
    doc, _ = t265
    fit = doc["diagnostics"]["accel_stats"]
    assert 0.2 < fit["norm_residual_rms_mg"] < 2.0
    # the raw accelerometer reads about 9.42 m/s^2 at rest: its gains are below 1
    gains = 1.0 + np.array(doc["accel"]["scale_factor_error"])
    assert np.all((gains > 0.95) & (gains < 0.999)), gains
    assert doc["accel"]["misalignment_rad"] == {"yx": 0.0, "zx": 0.0, "zy": 0.0}
    assert doc["diagnostics"]["fixed"] == {f"accel.misalignment.{k}": 0.0
                                           for k in ("yx", "zx", "zy")}


def test_t265_gyro_carries_the_gravity_direction(t265: tuple[dict, str]) -> None:
    doc, text = t265
    g = doc["diagnostics"]["gyro_stats"]
    # the bound (a published tool on this recording): 1.73 deg RMS
    assert 0.3 < g["direction_residual_rms_deg"] <= 1.73
    assert g["motions_used"] == g["motions"] == len(doc["diagnostics"]["static_intervals"]) - 1
    assert all(m["kind"] == "tilt" for m in g["per_motion"])  # hand poses, no whole turns
    gains = 1.0 + np.array(doc["gyro"]["scale_factor_error"])
    assert np.all(np.abs(gains - 1.0) < 0.01)  # a factory-scaled MEMS gyro
    assert "gravity-direction residual RMS" in text


def test_t265_axis_aligned_poses_refused_without_fix(tmp_path: Path) -> None:
    code, _, err = _run(T265_ARGS, tmp_path / "x.json")
    assert code == 2
    assert "accel: not determined by the data: accel.misalignment" in err
    assert "--fix" in err and err.count("\n") == 1
    assert not (tmp_path / "x.json").exists()


# ---------------------------------------------------------------------------------- Ferraris


def _annotated() -> dict[str, tuple[float, float]]:
    regions = json.loads((FERRARIS / "example_ferraris_session_list.json").read_text())
    return {k: (v["start"] / 102.4, v["end"] / 102.4) for k, v in regions.items()}


def test_ferraris_poses_and_turns_found_without_the_list(ferraris: tuple[dict, str]) -> None:
    doc, text = ferraris
    spans = np.array(doc["diagnostics"]["static_intervals"])
    ann = _annotated()
    for name in ("x_p", "x_a", "y_p", "y_a", "z_p", "z_a"):  # each pose inside one interval
        lo, hi = ann[name]
        overlap = np.minimum(spans[:, 1], hi) - np.maximum(spans[:, 0], lo)
        assert overlap.max() > 0.8 * (hi - lo), name
    motions = doc["diagnostics"]["gyro_stats"]["per_motion"]
    turns = [m for m in motions if m["turns"]]
    assert len(turns) == 3 and all(m["kind"] == "turn" for m in turns)
    for m, name in zip(turns, ("x_rot", "y_rot", "z_rot"), strict=True):
        lo, hi = ann[name]
        assert m["t_start_s"] <= lo + 0.5 and m["t_end_s"] >= hi - 0.5, name
        assert abs(m["turns"]) == 1
    assert doc["diagnostics"]["clock"]["action"] == "from rate"
    assert "3 whole turns" in text


def test_ferraris_turn_angles_and_directions(ferraris: tuple[dict, str]) -> None:
    doc, _ = ferraris
    g = doc["diagnostics"]["gyro_stats"]
    res = [m["turn_residual_deg"] for m in g["per_motion"] if m["turns"]]
    assert max(abs(r) for r in res) < 8.0  # a turn by hand against an edge
    assert 0.1 < g["turn_residual_rms_deg"] < 6.0
    assert 0.1 < g["direction_residual_rms_deg"] < 1.0
    # the scale from the whole turns: gains of a nominally scaled gyro near 1, each axis
    gains = 1.0 + np.array(doc["gyro"]["scale_factor_error"])
    assert np.all(np.abs(gains - 1.0) < 0.05), gains
    fit = doc["diagnostics"]["accel_stats"]
    assert 0.05 < fit["norm_residual_rms_mg"] < 1.0


def test_ferraris_undetermined_misalignment_refused(tmp_path: Path) -> None:
    code, _, err = _run(FERRARIS_ARGS, tmp_path / "x.json")
    assert code == 2
    assert "accel: not determined by the data" in err
    for k in ("yx", "zx", "zy"):
        assert f"accel.misalignment.{k}" in err


def test_ferraris_rates_in_the_wrong_unit_named(tmp_path: Path) -> None:
    args = [a for a in FERRARIS_ARGS if a not in ("--gyro-unit", "deg/s")]
    code, _, err = _run([*args, "--fix", "accel.misalignment=0"], tmp_path / "x.json")
    assert code == 2
    assert "gyro: the rates as read in rad/s turn the gravity direction" in err
    assert "looks like deg/s (give --gyro-unit deg/s)" in err
