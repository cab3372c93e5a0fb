"""Monte Carlo engine: Dask equals serial bit for bit, trials reproducible from their seed,
summary statistics right on a hand-made table, Parquet round trip, CLI."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from sysid.analysis.montecarlo import (
    NEES_DOF,
    Scenario,
    TrialSpec,
    concat_columns,
    dask_client,
    load_results,
    nees,
    parse_sweep,
    run_montecarlo,
    run_trial,
    summarise,
    sweep_points,
    tables_equal,
)
from sysid.cli.montecarlo import run as cli_montecarlo
from sysid.io.calibration import PARAMETER_NAMES, SENSOR_PARAMETERS, Calibration
from sysid.model.errors import ConfigError
from sysid.model.plans import load_plan
from sysid.stream.simulate import paper2018_truth

METHODS = ["norm-exact", "norm-linear", "traditional"]
SEED = 7


@pytest.fixture(scope="module")
def points() -> list[Scenario]:
    plan = load_plan("icosahedron12").scaled(dwell_s=2.0)
    return sweep_points(Scenario(plan=plan), "angle_error_arcsec", [60.0, 600.0])


@pytest.fixture(scope="module")
def serial(points):
    return run_montecarlo(points, 3, METHODS, seed=SEED, progress=False, bound_draws=2,
                          sweep="angle_error_arcsec")


def test_dask_local_cluster_equals_serial_exactly(points, serial):
    with dask_client(workers=2) as client:
        assert len(client.nthreads()) == 2
        par = run_montecarlo(points, 3, METHODS, seed=SEED, client=client, batch_size=2,
                             progress=False, bound_draws=2, sweep="angle_error_arcsec")
    assert par.workers == 2
    n = 2 * 3 * len(METHODS) * len(PARAMETER_NAMES)
    assert len(serial.table["error"]) == n
    assert tables_equal(serial.table, par.table)  # every float identical, timings aside
    assert par.bounds == serial.bounds
    # row order is (point, trial, method, parameter) whatever the completion order
    key = serial.table["point"] * 10 + serial.table["trial"]
    assert np.all(np.diff(key) >= 0)


def test_trial_reproducible_from_its_seed_alone(points, serial):
    spec = TrialSpec(SEED, 1, 2, points[1], tuple(METHODS))
    alone = run_trial(spec)
    t = serial.table
    sel = (t["point"] == 1) & (t["trial"] == 2)
    assert tables_equal({k: v[sel] for k, v in t.items() if k != "crb"}, alone)
    other = run_trial(TrialSpec(SEED, 1, 1, points[1], tuple(METHODS)))
    assert not np.array_equal(other["estimate"], alone["estimate"], equal_nan=True)


def test_trial_records(serial):
    t = serial.table
    ok = (t["method"] == "norm-exact") & np.isin(t["parameter"], SENSOR_PARAMETERS)
    assert set(t["status"][ok]) == {"ok"}
    assert set(t["variant"][ok]) == {"angle-free"}
    np.testing.assert_array_equal(t["error"], t["estimate"] - t["truth"])
    # norm-linear has no Table 2 dwells on this plan: body NaN, the reason recorded
    lin = (t["method"] == "norm-linear") & (t["parameter"] == "body.m12")
    assert np.all(np.isnan(t["estimate"][lin]))
    assert all("Table 2 dwells" in s for s in t["status"][lin])
    # the errors are honest at the 5-sigma level for the norm-exact sensor parameters
    assert np.max(np.abs(t["normalised"][ok])) < 5.0
    assert np.all(t["time_s"] > 0)
    crb = t["crb"][ok]
    assert np.all(crb > 0) and np.all(np.isnan(t["crb"][~np.isin(t["parameter"],
                                                                 SENSOR_PARAMETERS)]))


def _hand_table(errors: dict[tuple[str, str], list[float]], nees_by_method: dict[str, list]):
    parts = []
    for (method, param), errs in errors.items():
        n = len(errs)
        e = np.array(errs, float)
        sigma = np.full(n, 2.0)
        parts.append({"point": np.zeros(n, np.int32), "trial": np.arange(n, dtype=np.int32),
                      "method": np.full(n, method, object), "parameter": np.full(n, param, object),
                      "estimate": 10.0 + e, "truth": np.full(n, 10.0), "error": e,
                      "sigma": sigma, "normalised": e / sigma,
                      "nees": np.array(nees_by_method[method], float),
                      "time_s": np.full(n, 0.5), "status": np.full(n, "ok", object)})
    return concat_columns(parts)


def test_summary_statistics_on_a_hand_made_table():
    table = _hand_table({("a", "accel.dKx"): [1.0, -1.0, 3.0, 1.0],
                         ("a", "gyro.bx"): [2.0, 2.0, math.nan, 2.0],
                         ("b", "accel.dKx"): [0.0, 0.0, 0.0, 4.0],
                         ("b", "gyro.bx"): [1.0, 1.0, 1.0, 1.0]},
                        {"a": [10.0, 20.0, 30.0, math.nan], "b": [40.0, 40.0, 40.0, 40.0]})
    s = summarise(table, [{"accel.dKx": 1.0, "gyro.bx": 0.5}])
    r = s.get(0, "a", "accel.dKx")
    assert r["n"] == 4 and r["failed"] == 0
    assert r["rms"] == pytest.approx(math.sqrt((1 + 1 + 9 + 1) / 4))
    assert r["bias"] == pytest.approx(1.0)
    assert r["std"] == pytest.approx(np.std([1, -1, 3, 1], ddof=1))
    assert r["rms_over_crb"] == pytest.approx(math.sqrt(3.0))
    assert r["efficiency"] == pytest.approx(1.0 / 3.0)
    assert r["z_rms"] == pytest.approx(math.sqrt(3.0) / 2.0)
    assert r["sigma_rms"] == pytest.approx(2.0)
    g = s.get(0, "a", "gyro.bx")
    assert (g["n"], g["failed"], g["rms"], g["bias"]) == (3, 1, 2.0, 2.0)
    assert g["efficiency"] == pytest.approx(0.0625)
    b = s.get(0, "b", "accel.dKx")
    assert b["rms"] == pytest.approx(2.0) and b["bias"] == pytest.approx(1.0)
    na, nb = s.get_nees(0, "a"), s.get_nees(0, "b")
    assert na["n"] == 3 and na["mean"] == pytest.approx(20.0)
    assert na["lo"] == pytest.approx(chi2.ppf(0.025, NEES_DOF * 3) / 3)
    assert na["hi"] == pytest.approx(chi2.ppf(0.975, NEES_DOF * 3) / 3)
    assert na["consistent"]  # 20 inside [11.9, 25.4]
    assert nb["n"] == 4 and nb["mean"] == 40.0 and not nb["consistent"]


def test_nees_uses_the_triad_covariances():
    truth = Calibration.from_truth(paper2018_truth(), 9.8)
    cal = Calibration.from_truth(paper2018_truth(), 9.8)
    va, vg = cal.accel.to_vector(), cal.gyro.to_vector()
    da, dg = np.arange(1, 10) * 1e-6, np.arange(1, 10) * 1e-8
    cal.accel = type(cal.accel).from_vector(va + da)
    cal.gyro = type(cal.gyro).from_vector(vg + dg)
    Pa = np.diag(np.full(9, 4e-12))
    Pg = np.diag(np.full(9, 1e-16))
    cal.set_triad_sigma("accel", Pa)
    cal.set_triad_sigma("gyro", Pg)
    expected = float(da @ da / 4e-12 + dg @ dg / 1e-16)
    assert nees(cal, truth) == pytest.approx(expected, rel=1e-6)
    cal.covariance.clear()  # falls back on the one-sigmas
    assert nees(cal, truth) == pytest.approx(expected, rel=1e-6)


def test_dwell_sweep_keeps_the_noise_density():
    a, b = sweep_points(Scenario(plan="icosahedron12"), "dwell_s", [2.0, 20.0])
    sa, sb = a.simulator(np.random.default_rng(0)), b.simulator(np.random.default_rng(0))
    assert sa.config.noise == sb.config.noise
    assert {s.dwell_s for s in sa.plan.static_steps} == {2.0}
    assert {s.dwell_s for s in sb.plan.static_steps} == {20.0}


def test_parse_sweep_messages():
    assert parse_sweep("angle_error_arcsec=1,60,600") == ("angle_error_arcsec", [1.0, 60.0, 600.0])
    with pytest.raises(ValueError, match="--sweep must be NAME=V1,V2,... with NAME one of"):
        parse_sweep("speed=1,2")
    with pytest.raises(ValueError, match=r"--sweep dwell_s: values must be numbers, got 'a,b'"):
        parse_sweep("dwell_s=a,b")


def test_parquet_round_trip(serial, tmp_path: Path):
    out = tmp_path / "mc.parquet"
    serial.write(out)
    back = load_results(out)
    assert tables_equal(back.table, serial.table, ignore=())
    assert [p.to_dict() for p in back.points] == [p.to_dict() for p in serial.points]
    assert back.bounds == serial.bounds
    assert back.methods == METHODS and back.sweep == "angle_error_arcsec"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mc.parquet"]  # no temp file left


def test_cli_serial(tmp_path: Path, capsys):
    out = tmp_path / "cli.parquet"
    args = argparse.Namespace(runs=1, sweep="gyro_noise_dph=0.01,0.02", methods=["traditional"],
                              scheduler=None, workers=0, seed=3, plan="icosahedron12",
                              out=str(out))
    assert cli_montecarlo(args) == 0
    text = capsys.readouterr().out
    assert "## point 1: gyro_noise_dph = 0.02 (plan icosahedron12)" in text
    assert "2 trials in" in text and "serially" in text
    for p in (out, tmp_path / "cli.summary.md", tmp_path / "cli.summary.csv"):
        assert p.stat().st_size > 0
    res = load_results(out)
    assert sorted(set(res.table["gyro_noise_dph"])) == [0.01, 0.02]


def test_without_dask_the_default_runs_serially_and_says_so(tmp_path: Path, capsys,
                                                             monkeypatch):
    """``pip install sysid`` has no dask: the default ``--workers`` runs serially, with a note
    on what to install; an explicit worker count still needs the extra."""
    import sys

    monkeypatch.setitem(sys.modules, "distributed", None)
    monkeypatch.setattr("sysid.analysis.montecarlo.distributed_installed", lambda: False)
    args = argparse.Namespace(runs=1, sweep=None, methods=["traditional"], scheduler=None,
                              workers=None, seed=3, plan="icosahedron12",
                              out=str(tmp_path / "m.parquet"))
    assert cli_montecarlo(args) == 0
    out, err = capsys.readouterr()
    assert err.startswith("montecarlo: dask is not installed (pip install "
                          "'sysid[distributed]'): running the trials serially\n")
    assert "1 trials in" in out and "serially" in out
    args.workers = 2
    with pytest.raises(ConfigError, match=r"needs the distributed extra"):
        cli_montecarlo(args)


def test_cli_on_an_existing_scheduler(tmp_path: Path, capsys):
    from distributed import LocalCluster

    out = tmp_path / "sched.parquet"
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                      dashboard_address=":0") as cluster:
        args = argparse.Namespace(runs=2, sweep=None, methods=["traditional"],
                                  scheduler=cluster.scheduler_address, workers=None, seed=5,
                                  plan="icosahedron12", out=str(out))
        assert cli_montecarlo(args) == 0
    assert "2 trials in" in capsys.readouterr().out
    res = load_results(out)
    assert res.workers == 1 and sorted(set(res.table["trial"])) == [0, 1]


def test_the_sweep_help_names_every_sweep():
    from sysid.analysis import montecarlo
    from sysid.cli import montecarlo as cli

    assert cli.SWEEPS == montecarlo.SWEEPS


def _crb_table(scale: float, runs: int = 200, refused: int = 0) -> tuple[dict, list]:
    """Errors of every sensor parameter ``scale`` x a unit CRB, ``refused`` trials refused."""
    rng = np.random.default_rng(5)
    n = runs * len(SENSOR_PARAMETERS)
    err = rng.standard_normal(n) * scale
    status = np.full(n, "ok", object)
    trial = np.repeat(np.arange(runs), len(SENSOR_PARAMETERS))
    err[trial < refused] = math.nan
    status[trial < refused] = "refused: CalibrationError: gyro: rank-deficient plan"
    table = {"point": np.zeros(n, np.int32), "trial": trial.astype(np.int32),
             "method": np.full(n, "norm-exact", object),
             "parameter": np.tile(np.array(SENSOR_PARAMETERS, object), runs),
             "error": err, "sigma": np.ones(n), "normalised": err, "nees": np.full(n, 18.0),
             "time_s": np.zeros(n), "status": status}
    return table, [dict.fromkeys(SENSOR_PARAMETERS, 1.0)]


def test_efficiency_check_is_two_sided_and_fails_on_refused_trials():
    from sysid.analysis.compare import check_crb

    assert check_crb(summarise(*_crb_table(1.0)), 0, "x").passed
    assert not check_crb(summarise(*_crb_table(1.3)), 0, "x").passed  # above the bound
    low = check_crb(summarise(*_crb_table(0.8)), 0, "x")  # below the bound: impossible
    assert not low.passed and "outside" in low.detail
    table, bounds = _crb_table(1.0, refused=2)
    s = summarise(table, bounds)
    assert s.get(0, "norm-exact", "accel.dKx")["refused"] == 2
    assert s.get(0, "norm-exact", "accel.dKx")["n"] == 198
    c = check_crb(s, 0, "x")
    assert not c.passed and "2 trial(s) refused" in c.detail


def _refuse_or_break(monkeypatch, exc: Exception, method: str = "norm-linear") -> None:
    """``method``'s batch solver raises ``exc``; the other methods run as ever."""
    from sysid.estimators.norm import batch

    solve = batch.calibrate_segments

    def patched(segments, meta, method_="norm-exact", *args, **kwargs):
        if method_ == method:
            raise exc
        return solve(segments, meta, method_, *args, **kwargs)

    monkeypatch.setattr(batch, "calibrate_segments", patched)


def test_a_refused_trial_is_counted_by_name_and_a_bug_propagates(points, monkeypatch):
    from sysid.model.errors import CalibrationError

    spec = TrialSpec(SEED, 0, 0, points[0], tuple(METHODS))
    _refuse_or_break(monkeypatch, CalibrationError("gyro: rank-deficient plan"))
    t = run_trial(spec)
    lin = t["method"] == "norm-linear"
    assert set(t["status"][lin]) == {"refused: CalibrationError: gyro: rank-deficient plan"}
    assert np.all(np.isnan(t["estimate"][lin]))
    assert set(t["status"][(t["method"] == "norm-exact")
                           & np.isin(t["parameter"], SENSOR_PARAMETERS)]) == {"ok"}
    s = summarise(t)
    assert s.get(0, "norm-linear", "accel.dKx")["refused"] == 1
    assert s.get(0, "norm-exact", "accel.dKx")["refused"] == 0
    _refuse_or_break(monkeypatch, ZeroDivisionError("a bug"))
    with pytest.raises(ZeroDivisionError, match="a bug"):
        run_trial(spec)
