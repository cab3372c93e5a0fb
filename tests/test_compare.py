"""``sysid compare``: every method on one session, with and without a truth, files, rerun
observers, skipped methods."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from sysid.analysis.compare import available_methods, run_compare
from sysid.cli import main as cli_main
from sysid.estimators import METHODS
from sysid.io.calibration import PARAMETER_NAMES, SENSOR_PARAMETERS, Calibration
from sysid.io.session import truth_path, write_session
from sysid.stream.simulate import paper2018_simulator, paper2018_truth

BATCH = ["norm-exact", "norm-linear", "traditional"]


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("compare") / "s.csv"
    sim = paper2018_simulator(np.random.default_rng(11))
    e = sim.turntable.errors
    truth = Calibration.from_truth(sim.truth, sim.meta.gravity_mps2, (e.tilt_x0, e.tilt_y0))
    write_session(path, sim.meta, sim.chunks(), truth=truth.to_document())
    return path


def test_every_method_side_by_side(session: Path, tmp_path: Path):
    res = run_compare(session, BATCH, out_dir=tmp_path)
    assert [r.method for r in res.runs] == BATCH
    assert all(r.error is None and r.seconds > 0 and r.read_seconds > 0 for r in res.runs)
    assert res.duration_s == pytest.approx(res.runs[0].samples / 100.0)
    truth = Calibration.load(truth_path(session)).values()
    rows = res.rows()
    assert len(rows) == len(BATCH) * len(PARAMETER_NAMES)
    for r in rows:
        assert r["truth"] == truth[r["parameter"]]
        assert r["error"] == pytest.approx(r["value"] - r["truth"], abs=0.0)
    exact = [r for r in rows if r["method"] == "norm-exact" and r["parameter"] in SENSOR_PARAMETERS]
    assert max(abs(r["normalised"]) for r in exact) < 5.0
    for kind in ("markdown", "csv", "figure"):
        assert res.files[kind].stat().st_size > 0
    with res.files["csv"].open() as f:
        back = list(csv.DictReader(f))
    assert len(back) == len(rows) and float(back[0]["value"]) == rows[0]["value"]
    assert res.files["figure"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = res.files["markdown"].read_text()
    assert "| `accel.dKx` |" in md and "norm-exact err/σ" in md
    text = res.format()
    assert all(len(line) <= 120 for line in text.splitlines()[:35])
    assert "error = estimate - truth" in text and "unification: angle-free" in text


def test_without_truth_shows_estimates_and_sigmas(session: Path, tmp_path: Path):
    copy = tmp_path / "bare.csv"
    copy.write_bytes(session.read_bytes())
    (tmp_path / "bare.json").write_bytes(session.with_suffix(".json").read_bytes())
    res = run_compare(copy, ["norm-exact"])
    assert res.truth is None and res.files == {}  # files only when asked
    assert "estimate ± one-sigma" in res.format()
    assert all(np.isnan(r["error"]) for r in res.rows())


def test_skipped_and_refused_methods(monkeypatch):
    monkeypatch.setitem(METHODS, "nope", "sysid.estimators.no_such_module:Nope")
    names, skipped = available_methods(None)
    assert "nope" not in names and "norm-exact" in names
    assert skipped["nope"].startswith("ModuleNotFoundError: No module named "
                                      "'sysid.estimators.no_such_module'")
    with pytest.raises(ValueError, match="method 'nope' is not available: No module named"):
        available_methods(["norm-exact", "nope"])


def test_rrd_gets_one_observer_per_method(session: Path, tmp_path: Path):
    calls: list[tuple] = []

    class Observer:
        def __init__(self, name: str) -> None:
            self.name = name

        def on_chunk(self, est, chunk) -> None:
            calls.append(("chunk", self.name))

        def on_segment(self, est, seg) -> None:
            calls.append(("segment", self.name))

        def finish(self, est, cal) -> None:
            calls.append(("finish", self.name, cal.method))

    class RunLogger:
        def __init__(self, path, meta, truth) -> None:
            calls.append(("open", str(path), truth is not None))

        def observer(self, name: str) -> Observer:
            return Observer(name)

        def close(self) -> None:
            calls.append(("close",))

    rrd = tmp_path / "log.rrd"
    run_compare(session, ["norm-exact", "traditional"], out_dir=tmp_path,
                observe=lambda meta, truth: RunLogger(rrd, meta, truth))
    assert calls[0] == ("open", str(rrd), True) and calls[-1] == ("close",)
    finishes = [c for c in calls if c[0] == "finish"]
    assert finishes == [("finish", "norm-exact", "norm-exact"),
                        ("finish", "traditional", "traditional")]
    n_segments = sum(1 for c in calls if c == ("segment", "norm-exact"))
    assert n_segments == 30  # the 30 steps of the paper2018 plan (moves are not segments)
    assert ("chunk", "traditional") in calls


def test_cli_compare(session: Path, tmp_path: Path, capsys):
    assert cli_main(["compare", str(session), "--methods", "norm-exact", "traditional",
                     "--out-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "norm-exact" in out and "traditional" in out and "x real time" in out
    assert (tmp_path / "s.compare.png").stat().st_size > 0


def test_terminal_cells_never_touch():
    """A cell that fills its column (a negative error in exponent form) keeps a space before the
    next one, in the comparison table and in the single-method table."""
    from dataclasses import replace

    from sysid.io.calibration import format_table

    truth = Calibration.from_truth(paper2018_truth(), 9.8)
    off = replace(truth.accel, bias=truth.accel.bias - [5.30271e-06 * 9.8, 0.0, 0.0])
    cal = replace(truth, method="x", accel=off)
    row = next(line for line in format_table(cal, truth).splitlines()
               if line.startswith("accel.bx"))
    v, t = cal.values()["accel.bx"], truth.values()["accel.bx"]
    assert row.split()[2:] == [f"{v:.6g}", "-", f"{t:.6g}", f"{v - t:.6g}", "-"], row
    assert f"{v - t:.6g}" == "-5.30271e-06"


def test_angles_are_shown_in_arcsec_and_the_values_stay_in_rad():
    from sysid.io.calibration import format_table
    from sysid.model.units import ARCSEC

    truth = Calibration.from_truth(paper2018_truth(), 9.8)
    row = next(line for line in format_table(truth).splitlines() if line.startswith("accel.yx"))
    assert row.split()[1:3] == ["arcsec", f"{truth.values()['accel.yx'] / ARCSEC:.6g}"]
    assert truth.values()["accel.yx"] == pytest.approx(1e-4)  # the paper's 1e-4 rad


def _refuse_or_break(monkeypatch, exc: Exception, method: str = "norm-linear") -> None:
    """``method``'s batch solver raises ``exc``; the other methods run as ever."""
    from sysid.estimators.norm import batch

    solve = batch.calibrate_segments

    def patched(segments, meta, method_="norm-exact", *args, **kwargs):
        if method_ == method:
            raise exc
        return solve(segments, meta, method_, *args, **kwargs)

    monkeypatch.setattr(batch, "calibrate_segments", patched)


def test_a_refusal_is_counted_and_named_and_the_others_run(session: Path, monkeypatch):
    from sysid.model.errors import CalibrationError

    _refuse_or_break(monkeypatch, CalibrationError("gyro: rank-deficient plan"))
    res = run_compare(session, BATCH)
    assert res.refused == {"norm-linear": "CalibrationError: gyro: rank-deficient plan"}
    assert [r.calibration is not None for r in res.runs] == [True, False, True]
    text = res.format()
    assert ("refused: 1 of 3 methods: norm-linear (CalibrationError: gyro: rank-deficient "
            "plan)") in text
    assert "refused: 1 of 3 methods" in res.markdown()


def test_a_bug_in_a_method_propagates(session: Path, monkeypatch):
    _refuse_or_break(monkeypatch, np.linalg.LinAlgError("Singular matrix"))
    with pytest.raises(np.linalg.LinAlgError, match="Singular matrix"):
        run_compare(session, BATCH)
