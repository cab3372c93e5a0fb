"""The rerun log and the estimates file of a systematic run: a shortened 19-position sequence
(every rest 10 s) calibrated by ``sysid calibrate --method systematic-ekf --rrd --estimates``,
read back with ``rerun.chunk.RrdReader``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_viz import read_rrd

from sysid.analysis.compare import run_compare
from sysid.cli import main
from sysid.estimators.systematic.result import PARAMETERS
from sysid.io.calibration import Calibration
from sysid.io.session import write_session
from sysid.model.plans import Plan, load_plan
from sysid.stream.simulate import psins19_simulator
from sysid.viz.blueprint import GUIDES_PATH, SEQUENCE_PATH, ZERO_PATH
from sysid.viz.live import NOT_DETERMINED
from sysid.viz.logger import RunLogger
from sysid.viz.review import read_blueprint

METHOD = "systematic-ekf"
DWELL_S = 10.0


def _session(folder: Path, plan: Plan) -> Path:
    sim = psins19_simulator(np.random.default_rng(3), plan=plan)
    path = folder / "s.csv"
    write_session(path, sim.meta, sim.chunks(), truth=sim.truth_calibration().to_document())
    return path


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sysviz")
    plan = load_plan("psins19").scaled(dwell_s=DWELL_S)
    session = _session(folder, plan)
    rrd, estimates = folder / "s.rrd", folder / "s.jsonl"
    assert main(["calibrate", str(session), "--method", METHOD, "--rrd", str(rrd),
                 "--estimates", str(estimates), "--out", str(folder / "cal.json")]) == 0
    return {"plan": plan, "session": session, "rrd": rrd, "log": read_rrd(rrd),
            "views": read_blueprint(rrd),
            "lines": [json.loads(x) for x in estimates.read_text().splitlines()],
            "cal": Calibration.load(folder / "cal.json")}


def test_estimates_one_line_per_rest_over_the_stated_parameters(run):
    lines, rests = run["lines"], run["plan"].static_steps
    assert len(lines) == len(rests) == 19
    # at the end of each rest: the first after its 10 s, then after every turn (90 deg at
    # 10 deg/s, with its ramps) and rest
    t = np.array([r["t_s"] for r in lines])
    assert t[0] == pytest.approx(DWELL_S) and np.ptp(np.diff(t)) < 0.02
    assert DWELL_S + 9.0 < np.diff(t)[0] < DWELL_S + 10.0
    for r in lines:
        assert r["mode"] == "static" and list(r["estimates"]) == list(PARAMETERS)
        assert sorted(r["observable"] + r["unobservable"]) == sorted(PARAMETERS)
    # the filter starts at the first rest: nothing determined by one or two rests, the gyro
    # (and M_g) by three, the accelerometer once the sequence has turned it about x too
    groups = [sorted({n.split(".")[0] for n in r["observable"]}) for r in lines]
    assert [r["status"] for r in lines[:2]] == [NOT_DETERMINED] * 2 and groups[:2] == [[], []]
    assert all(r["why"] for r in lines[:2])
    assert groups[2] == ["body", "gyro"] and lines[2]["status"] == "partial"
    first = next(k for k, r in enumerate(lines) if r["status"] == "complete")
    assert 3 <= first <= 10
    assert all(r["status"] == "complete" and not r["why"] for r in lines[first:])
    final = run["cal"].values()
    assert lines[-1]["estimates"]["gyro.bz"]["value"] == pytest.approx(final["gyro.bz"],
                                                                       rel=1e-9)


def test_every_view_shows_logged_data(run):
    """No empty panel: every view has an entity with data besides the guides, and no view of a
    parameter the method does not state (the table angles)."""
    log, views = run["log"], run["views"]
    entities = {k.removesuffix(" static") for k in log}
    for name, v in views.items():
        if v["kind"] not in ("TimeSeries", "TextLog"):
            continue
        data = [c for c in v["contents"] if c not in (GUIDES_PATH, ZERO_PATH)]
        assert set(data) & entities, name
    assert not [n for n in views if "theta4" in n or "lambda4" in n or "tilt" in n]
    assert not [n for n in views if n.startswith("gyro segment residual")]  # no rate runs
    for p in PARAMETERS:
        assert f"/estimators/{METHOD}/error/{p.replace('.', '/')}" in log, p


def test_error_band_after_each_rest_from_the_first_observable_one(run):
    log, lines = run["log"], run["lines"]
    err = log[f"/estimators/{METHOD}/error/gyro/bz"]
    seen = [r["t_s"] for r in lines if r["estimates"]["gyro.bz"]["value"] is not None]
    np.testing.assert_allclose(err["t"], seen, atol=1e-6)
    e, lo, hi = err["Scalars:scalars"].T
    np.testing.assert_allclose(hi - e, e - lo, rtol=1e-9)  # +-3 sigma about the error
    assert np.all(hi > lo)
    est = log[f"/estimators/{METHOD}/gyro/bz"]["Scalars:scalars"]
    assert est[-1, 0] == pytest.approx(run["cal"].values()["gyro.bz"], rel=1e-9)  # the final


def test_fit_check_and_the_sequence_on_the_timeline(run):
    log, views = run["log"], run["views"]
    fit = log[f"/estimators/{METHOD}/fit"]
    chi2_dof, one = fit["Scalars:scalars"].T
    assert len(chi2_dof) >= 10 and np.all(one == 1.0)
    check = run["cal"].diagnostics["fit"]
    assert chi2_dof[-1] == pytest.approx(check.chi2 / check.dof, rel=1e-9)  # typed on load
    assert 0.5 < chi2_dof[-1] < 2.0  # the noise model holds
    fit_view = next(v for n, v in views.items() if n.startswith("fit check"))
    assert fit_view["contents"] == [f"/estimators/{METHOD}/fit"]
    assert SEQUENCE_PATH in views["events"]["contents"]
    seq = log[SEQUENCE_PATH]
    text = list(seq["TextLog:text"])
    rests = [x for x in text if x.startswith("rest ")]
    motions = [x for x in text if x.startswith("motion ")]
    assert len(rests) == 19 and len(motions) == 18 and text[0].startswith("rest 1: 10 s")
    assert rests[-1].startswith("rest 19: ")
    # a motion turns one gimbal angle by about 90 deg, or several across gimbal lock
    turned = [max(abs(float(a.split()[1])) for a in m.split(", ")[1:4]) for m in motions]
    assert all(60.0 < x <= 180.0 for x in turned)
    np.testing.assert_array_equal(np.diff(seq["t"]) > 0, True)
    rig = log["/rig/outer/middle/inner"]
    assert rig["t"][0] < 1.0 and rig["t"][-1] == pytest.approx(run["lines"][-1]["t_s"],
                                                               abs=0.02)


def test_a_sequence_that_never_determines_everything(tmp_path):
    """The batch's refusals before the sequence determines everything are estimate lines
    saying so (the run goes on); the final estimate of a sequence too short is refused."""
    plan = load_plan("psins19").scaled(dwell_s=5.0)
    short = Plan(plan.name, plan.steps[:4], plan.description, plan.source,
                 plan.starts_at_rest)
    session = _session(tmp_path, short)
    estimates = tmp_path / "b.jsonl"
    assert main(["calibrate", str(session), "--method", "systematic-batch", "--estimates",
                 str(estimates), "--out", str(tmp_path / "b.cal.json")]) == 2
    lines = [json.loads(x) for x in estimates.read_text().splitlines()]
    assert len(lines) == 4
    assert all(r["status"] == NOT_DETERMINED and not r["observable"] for r in lines)
    assert all("does not determine" in r["why"][0] for r in lines)
    assert not (tmp_path / "b.cal.json").exists()


def test_compare_log_of_both_families(run, tmp_path):
    """Both families on one pass: the first of each in focus, both in every view of what
    either estimated; no shared view of what neither did (the norm EKF has no rate runs here;
    the baseline's table angles are in its own tab)."""
    rrd = tmp_path / "c.rrd"
    result = run_compare(run["session"], ["ekf", "traditional", METHOD],
                         observe=lambda meta, truth: RunLogger(rrd, meta, truth))
    assert [r.error for r in result.runs] == [None, None, None]
    views, log = read_blueprint(rrd), read_rrd(rrd)
    bx = views[f"accel.bx [g] error ±3σ · ekf, {METHOD}"]
    assert bx["contents"] == ["/estimators/ekf/error/accel/bx",
                              f"/estimators/{METHOD}/error/accel/bx", ZERO_PATH]
    assert bx["hidden"] == []
    assert {"/estimators/ekf/error/accel/bx", f"/estimators/{METHOD}/error/accel/bx"} <= set(log)
    assert f"gyro.bz [deg/h] error ±3σ · ekf, {METHOD}" in views
    assert not [n for n in views if "·" in n and ("theta4" in n or "tilt" in n)]
    assert "/estimators/traditional/error/body/theta4_x" in log
    assert "body.theta4_x [rad] error ±3σ" in views
    assert next(v for n, v in views.items() if n.startswith("fit check"))["contents"] == [
        f"/estimators/{METHOD}/fit"]


def test_calibrate_says_a_failed_joint_fit():
    from sysid.cli.calibrate import fit_notes
    from sysid.estimators.shared.fitcheck import chi2_check
    from sysid.estimators.systematic.base import Chi2
    from sysid.model.sensors import TriadModel

    cal = Calibration("systematic-ekf", TriadModel.unknown(), TriadModel.unknown(),
                      gravity_mps2=9.8, diagnostics={"fit": chi2_check(Chi2(4000.0, 400))})
    assert fit_notes(cal) == ["warning: joint fit: residuals 3.16x the noise model's RMS "
                              "(chi2/dof 4000.0/400): the data hold something the model lacks "
                              "(a drifting bias, motion in a pose, unmodelled errors); its "
                              "sigmas are scaled by 3.16 to cover it"]
    cal.diagnostics["fit"] = chi2_check(Chi2(400.0, 400))
    assert fit_notes(cal) == []


def test_a_re_solving_estimator_is_logged_as_the_stream_grows_by_half(run, tmp_path):
    """The systematic batch solves every rest again at each estimate: its log takes one after
    segment 1, 2, 3, 5, 8, 12, ... (the stream grown by ``RESOLVE_GROWTH``) and the final one,
    so the solves cost O(n) in all; the EKF beside it is logged after every segment (here
    from the 8th of 19, the first that determines accel.bx)."""
    from sysid.viz.logger import RESOLVE_GROWTH

    rrd = tmp_path / "c.rrd"
    result = run_compare(run["session"], ["systematic-batch", METHOD],
                         observe=lambda meta, truth: RunLogger(rrd, meta, truth))
    assert [r.error for r in result.runs] == [None, None]
    log = read_rrd(rrd)
    seg = {m: log[f"/estimators/{m}/error/accel/bx"]["segment"] for m in ("systematic-batch",
                                                                          METHOD)}
    ekf = np.asarray(seg[METHOD])
    assert len(ekf) >= 10 and np.all(np.diff(ekf) == 1)  # every segment once determined
    n = int(ekf[-1]) + 1
    logged = np.asarray(seg["systematic-batch"])
    grown = logged[1:-1] + 1 >= RESOLVE_GROWTH * (logged[:-2] + 1)
    assert grown.all() and len(logged) <= 3 + np.log(n) / np.log(RESOLVE_GROWTH)
