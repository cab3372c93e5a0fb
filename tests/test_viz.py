"""Rerun logs: a real paper2018 run written, read back with ``rerun.chunk.RrdReader`` and
checked against the estimator's own numbers; the summary and ``sysid review``."""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader
from scipy.spatial.transform import Rotation

from sysid.cli import main, review
from sysid.estimators import make_estimator
from sysid.estimators.norm.batch import calibrate_segments
from sysid.estimators.runner import run_estimator
from sysid.io.calibration import PARAMETER_NAMES, SENSOR_PARAMETERS, Calibration, Rejection
from sysid.model.chunk import RATE, STATIC, concat_chunks
from sysid.model.errors import InputError
from sysid.model.frames import exp_so3
from sysid.model.plans import icosahedron_vertices
from sysid.model.turntable import Turntable, ideal_up_k
from sysid.model.units import ARCSEC
from sysid.stream.simulate import paper2018_simulator
from sysid.viz import logger as viz
from sysid.viz.blueprint import param_path
from sysid.viz.logger import RunLogger
from sysid.viz.review import format_summary, read_blueprint, summarize_rrd

NAME = "norm-exact"


def read_rrd(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """Temporal data per entity: column name -> values (list columns as a 2-D array), rows
    sorted by ``t``; static chunks under the entity name + ' static'."""
    out: dict[str, dict[str, list]] = {}
    for ch in RrdReader(path).stream().to_chunks():
        key = ch.entity_path + (" static" if ch.is_static else "")
        rb = ch.to_record_batch()
        cols = out.setdefault(key, {})
        for name in rb.schema.names:
            col = rb.column(name)
            if name in ("t", "segment"):
                vals = col.cast("int64").to_pylist()
            else:
                vals = col.to_pylist()
            cols.setdefault(name, []).extend(vals)
    table: dict[str, dict[str, np.ndarray]] = {}
    for key, cols in out.items():
        order = np.argsort(cols["t"], kind="stable") if "t" in cols else None
        table[key] = {}
        for name, vals in cols.items():
            if name == "t":
                arr = np.array(vals, float) / 1e9
            elif name == "segment":
                arr = np.array(vals, np.int64)
            else:
                arr = np.array(vals, dtype=object)
                if name == "Scalars:scalars":
                    arr = np.array([np.asarray(v, float) for v in vals])
                elif name in ("Transform3D:quaternion", "TextLog:text"):  # one per row
                    arr = np.array([v[0] for v in vals])
            table[key][name] = arr[order] if order is not None else arr
    return table


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    sim = paper2018_simulator(np.random.default_rng(1))
    chunks = list(sim.chunks())
    e = sim.turntable.errors
    truth = Calibration.from_truth(sim.truth, sim.meta.gravity_mps2, (e.tilt_x0, e.tilt_y0))
    path = tmp_path_factory.mktemp("viz") / "run.rrd"
    logger = RunLogger(path, meta=sim.meta, truth=truth)
    obs = logger.observer(NAME)
    est = make_estimator(NAME, sim.meta)
    result = run_estimator(est, chunks, on_segment=obs.on_segment, on_chunk=obs.on_chunk)
    obs.finish(est, result.calibration)
    logger.close()
    return {"sim": sim, "stream": concat_chunks(chunks), "truth": truth, "path": path,
            "result": result, "cal": result.calibration, "log": read_rrd(path)}


def test_entity_tree_and_blueprint(run):
    log = run["log"]
    expected = {param_path(NAME, n) for n in PARAMETER_NAMES}
    expected |= {f"/estimators/{NAME}/error_sigma/{n.replace('.', '/')}" for n in PARAMETER_NAMES}
    expected |= {f"/estimators/{NAME}/residuals/accel", f"/estimators/{NAME}/residuals/gyro",
                 "/rig/outer", "/rig/outer/middle", "/rig/outer/middle/inner",
                 "/stream/segments", "/stream/angles_deg", "/stream/rejected_samples"}
    assert expected <= set(log)
    static = {f"/sphere/{NAME}/specific_force", f"/sphere/{NAME}/rate", "/sphere/icosahedron",
              "/sphere/plan/up", "/sphere/plan/axis", f"/estimators/{NAME}/final",
              f"/estimators/{NAME}/diagnostics", "/rig/outer/middle/inner/imu"}
    assert {s + " static" for s in static} <= set(log)
    reader = RrdReader(run["path"])
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
    assert not [p for p in run["path"].parent.iterdir() if p.name.endswith(".tmp")]


def test_final_logged_estimate_is_the_estimators(run):
    cal, log = run["cal"], run["log"]
    v, s, t = cal.values(), cal.sigmas(), run["truth"].values()
    last_end = run["result"].segments[-1].t_end_s
    for n in PARAMETER_NAMES:
        rows = log[param_path(NAME, n)]
        final = rows["Scalars:scalars"][-1]
        assert rows["t"][-1] == pytest.approx(last_end, abs=1e-9)
        assert final[0] == v[n]  # float64 written and read back bit for bit
        assert final[1] == pytest.approx(v[n] - 3 * s[n], rel=1e-12, abs=1e-18)
        assert final[2] == pytest.approx(v[n] + 3 * s[n], rel=1e-12, abs=1e-18)
        assert final[3] == t[n]
        err = log[f"/estimators/{NAME}/error_sigma/{n.replace('.', '/')}"]["Scalars:scalars"]
        assert err[-1, 0] == pytest.approx((v[n] - t[n]) / s[n], rel=1e-9)


def prefix_estimates(run) -> list[dict[str, float]]:
    """The batch solution on the segments completed by each segment end."""
    segs, meta = run["result"].segments, run["sim"].meta
    return [calibrate_segments(segs[:k + 1], meta, NAME, partial=True, body=False).values()
            for k in range(len(segs))]


def test_estimates_at_every_segment_end_from_the_first_observable_one(run):
    """Each row is the estimate on the segments completed by its time; NaN (unobservable)
    estimates are not logged, so each triad's series starts where its own data first determine
    it (9 dwells for the accelerometer, 9 rate runs for the gyro) and runs to the last segment
    end."""
    segs, log = run["result"].segments, run["log"]
    ends = np.array([s.t_end_s for s in segs])
    ref = prefix_estimates(run)
    for n in SENSOR_PARAMETERS:
        finite = [k for k, v in enumerate(ref) if math.isfinite(v[n])]
        mode = STATIC if n.startswith("accel.") else RATE
        assert finite == list(range(finite[0], len(segs))), n
        assert sum(s.mode == mode for s in segs[:finite[0] + 1]) == 9, n
        rows = log[param_path(NAME, n)]
        np.testing.assert_allclose(rows["t"], ends[finite], atol=1e-9)
        np.testing.assert_array_equal(rows["segment"], [segs[k].segment for k in finite])
        logged = rows["Scalars:scalars"][:-1, 0]  # the last row is the final estimate
        np.testing.assert_array_equal(logged, [ref[k][n] for k in finite[:-1]])


def test_time_axis_covers_the_session(run):
    segs, log, stream = run["result"].segments, run["log"], run["stream"]
    ends = np.array([s.t_end_s for s in segs])
    stream_rows = log["/stream/segments"]
    np.testing.assert_allclose(stream_rows["t"], ends, atol=1e-9)
    np.testing.assert_array_equal(stream_rows["segment"], [s.segment for s in segs])
    # the rig follows the whole stream, moves included, at 10 Hz
    rig = log["/rig/outer"]["t"]
    assert rig[0] == pytest.approx(stream.t_s[0]) and rig[-1] == pytest.approx(stream.t_s[-1])
    assert np.diff(rig).max() <= 0.1 + 1e-6 and len(rig) < len(stream) / 9


def test_rig_transforms_follow_the_gimbal_chain(run):
    """outer Rz(gamma) . middle Rx(alpha) . inner Ry(beta) is the ideal C_n_k of docs/method.md."""
    log, stream = run["log"], run["stream"]
    t = log["/rig/outer"]["t"]
    q = [log[p]["Transform3D:quaternion"] for p in
         ("/rig/outer", "/rig/outer/middle", "/rig/outer/middle/inner")]
    for i in np.linspace(0, len(t) - 1, 25).astype(int):
        j = int(np.argmin(np.abs(stream.t_s - t[i])))
        C = np.linalg.multi_dot([Rotation.from_quat(qq[i]).as_matrix() for qq in q])
        ref = Turntable().C_n_k(*np.deg2rad([stream.outer_deg[j], stream.middle_deg[j],
                                             stream.inner_deg[j]]))
        np.testing.assert_allclose(C, ref, atol=1e-6)  # rerun keeps quaternions in float32


def test_residuals_are_the_fit_residuals(run):
    """Segment residuals over sigma under the final calibration: their squares sum to the fit's
    chi-square, one per static (accel) and rate (gyro) segment."""
    log, cal, segs = run["log"], run["cal"], run["result"].segments
    for sensor, key, mode in (("accel", "accel_fit", 0), ("gyro", "gyro_fit", 1)):
        r = log[f"/estimators/{NAME}/residuals/{sensor}"]["Scalars:scalars"][:, 0]
        assert len(r) == sum(s.mode == mode for s in segs)
        assert np.sum(r**2) == pytest.approx(cal.diagnostics[key].chi2, rel=1e-9)


def test_directions_on_the_unit_sphere(run):
    """Compensated specific-force directions in b are the commanded 'up' in k turned by the
    true mounting C_b_k, to the turntable's angular-position errors (1 arcmin)."""
    log, segs, truth = run["log"], run["result"].segments, run["sim"].truth
    d = log[f"/sphere/{NAME}/specific_force static"]["Points3D:positions"]
    d = np.array([np.asarray(v, float) for v in d[0]])
    st = [s for s in segs if s.mode == STATIC]
    up_k = ideal_up_k(*np.deg2rad([[s.middle_deg for s in st], [s.inner_deg for s in st],
                                   [s.outer_deg for s in st]]))
    up_b = up_k @ exp_so3(-truth.theta4).T
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    assert np.degrees(np.arccos(np.clip(np.sum(d * up_b, axis=1), -1, 1))).max() < 2.5 / 60
    ico = log["/sphere/icosahedron static"]["Points3D:positions"][0]
    np.testing.assert_allclose(np.array(ico, float), icosahedron_vertices(), atol=1e-6)


def test_summary_lists_entities_time_range_and_final_estimates(run):
    s = summarize_rrd(run["path"])
    cal, stream = run["cal"], run["stream"]
    assert param_path(NAME, "gyro.bz") in s["entities"] and "/rig/outer" in s["entities"]
    lo, hi = s["timelines"]["t"]
    assert lo == pytest.approx(stream.t_s[0]) and hi == pytest.approx(stream.t_s[-1])
    assert s["timelines"]["segment"] == (0, run["result"].segments[-1].segment)
    final = s["estimators"][NAME]
    assert list(final) == list(PARAMETER_NAMES)
    for n in ("accel.dKx", "gyro.bz", "body.m12", "body.theta4_x"):
        assert final[n]["value"] == cal.values()[n]
        assert final[n]["sigma"] == pytest.approx(cal.sigmas()[n], rel=1e-9)
        assert final[n]["truth"] == run["truth"].values()[n]
    text = format_summary(s)
    # per estimator the final table and the events, not the entity list
    t_end = run["result"].segments[-1].t_end_s
    assert f"{NAME}: final estimates (t = {t_end:.6g} s)" in text and "t: 0.01 .. 839.9 s" in text
    assert param_path(NAME, "accel.dKx") not in text and "/rig/outer" not in text
    v, sg, tr = cal.values()["gyro.bz"], cal.sigmas()["gyro.bz"], run["truth"].values()["gyro.bz"]
    row = next(line for line in text.splitlines() if line.strip().startswith("gyro.bz "))
    assert row.split()[1:] == ["deg/h", f"{v:.6g}", f"{sg:.3g}", f"{tr:.6g}",
                               f"{(v - tr) / sg:+.2f}", "ok" if abs((v - tr) / sg) <= 3 else "OUT"]
    # angles as the tables show them: arcsec (the log and the document stay in rad)
    row = next(line for line in text.splitlines() if line.strip().startswith("body.theta4_x "))
    v = cal.values()["body.theta4_x"]
    assert row.split()[1:3] == ["arcsec", f"{v / ARCSEC:.6g}"]
    assert "events: none" in text


def test_review_without_display_prints_the_summary(run, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(review.sys, "platform", "linux")
    assert main(["review", str(run["path"])]) == 0
    out = capsys.readouterr().out
    assert out.startswith("no display (DISPLAY and WAYLAND_DISPLAY are unset)")
    assert f"  {NAME}: " in out and "within 3 sigma" in out and "events" in out
    assert f"{NAME}: final estimates" not in out  # the tables: --verbose
    assert main(["review", str(run["path"]), "--verbose"]) == 0
    assert f"{NAME}: final estimates" in capsys.readouterr().out


def test_review_with_display_opens_the_viewer(run, monkeypatch, capsys):
    monkeypatch.setenv("DISPLAY", ":99")
    calls = []

    class Done:
        returncode = 0

    monkeypatch.setattr(review.subprocess, "run", lambda cmd, check: calls.append(cmd) or Done())
    assert review.run(argparse.Namespace(rrd=str(run["path"]), summary=False)) == 0
    assert calls and calls[0][-1] == str(run["path"]) and "rerun" in " ".join(calls[0])
    assert review.run(argparse.Namespace(rrd=str(run["path"]), summary=True)) == 0
    assert len(calls) == 1 and "within 3 sigma" in capsys.readouterr().out
    png = run["path"].parent / "pngs"
    assert review.run(argparse.Namespace(rrd=str(run["path"]), summary=False, png=str(png))) == 0
    assert len(calls) == 1 and "wrote 4 figures" in capsys.readouterr().out


def test_review_missing_or_unreadable_file(tmp_path, capsys):
    missing = tmp_path / "none.rrd"
    assert main(["review", str(missing)]) == 2
    assert capsys.readouterr().err == f"sysid review: error: {missing}: no such file\n"
    with pytest.raises(InputError, match="no such file"):
        summarize_rrd(missing)
    bad = tmp_path / "bad.rrd"
    bad.write_bytes(b"not a log at all" * 4)
    assert main(["review", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"sysid review: error: {bad}: not a readable rerun log (")
    assert err.count("\n") == 1


def test_review_png_of_a_log_sysid_did_not_write(tmp_path, capsys):
    """A readable rerun log without sysid's series: a one-line refusal, exit 2 (was a
    ValueError traceback)."""
    import rerun as rr

    other = tmp_path / "other.rrd"
    rec = rr.RecordingStream("someone-else")
    rec.save(str(other))
    rec.log("a", rr.Scalars(1.0))
    rec.flush()
    del rec
    assert main(["review", str(other), "--png", str(tmp_path / "png")]) == 2
    assert capsys.readouterr().err == (f"sysid review: error: {other}: no estimator series in "
                                       "this log (was it written by sysid?)\n")


def test_estimators_side_by_side_with_reported_rejections(tmp_path):
    """Two observers on one logger, no truth. Rejections reported as typed records
    (``calibration.Rejection`` under ``diagnostics["rejections"]``: the EKF's gated segment,
    the robust graph's down-weighted one) become series and events at the segments' end times;
    the rig is logged once."""
    sim = paper2018_simulator(np.random.default_rng(2))
    chunks = list(sim.chunks())
    path = tmp_path / "two.rrd"
    logger = RunLogger(path, meta=sim.meta)
    with pytest.raises(ValueError, match="observer name must be"):
        logger.observer("a/b")
    reports = {
        "norm-exact": {"rejections": [Rejection(3, "accel", "downweighted", "residual_sigma",
                                                2.7, 1.345, 0.5)]},
        "norm-linear": {"rejections": [Rejection(20, "gyro", "gated", "nis", 40.0, 15.1,
                                                 samples=3600)]}}
    results = {}
    for method in ("norm-exact", "norm-linear"):
        obs = logger.observer(method)
        est = make_estimator(method, sim.meta)
        results[method] = run_estimator(est, chunks, on_segment=obs.on_segment,
                                        on_chunk=obs.on_chunk)
        results[method].calibration.diagnostics.update(reports[method])
        obs.finish(est, results[method].calibration)
    with pytest.raises(ValueError, match="already exists"):
        logger.observer("norm-exact")
    logger.close()
    log = read_rrd(path)
    for method, res in results.items():
        rows = log[param_path(method, "gyro.dKy")]["Scalars:scalars"]
        assert rows[-1, 0] == res.calibration.values()["gyro.dKy"]
        assert rows.shape[1] == 3  # estimate and band, no truth
    assert not [p for p in log if "error_sigma" in p]
    t_end = {s.segment: s.t_end_s for s in results["norm-linear"].segments}
    for path, values, segments in (
            ("norm-exact/innovations/accel", [[2.7, 1.345]], [3]),
            ("norm-linear/innovations/gyro", [[40.0, 15.1]], [20])):
        rows = log[f"/estimators/{path}"]
        np.testing.assert_array_equal(rows["Scalars:scalars"], values)
        np.testing.assert_allclose(rows["t"], [t_end[k] for k in segments])
    for name, text, segments in (
            ("norm-exact", ["norm-exact: segment 3 accel: downweighted (residual_sigma 2.7, "
                            "gate 1.34, weight 0.5)"], [3]),
            ("norm-linear", ["norm-linear: segment 20 gyro: gated (nis 40, gate 15.1)"], [20])):
        events = log[f"/estimators/{name}/events"]
        assert list(events["TextLog:text"]) == text
        np.testing.assert_allclose(events["t"], [t_end[k] for k in segments])
    assert len(log["/rig/outer"]["t"]) == len(set(log["/rig/outer"]["t"])) > 8000


def test_close_is_atomic(run, tmp_path, monkeypatch):
    """A failure while writing leaves the previous file untouched and no temporary behind."""
    path = tmp_path / "keep.rrd"
    path.write_bytes(b"previous")
    logger = RunLogger(path, meta=run["sim"].meta)
    logger.observer("x")

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(viz.Observer, "send_final", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        logger.close()
    assert path.read_bytes() == b"previous" and os.listdir(tmp_path) == ["keep.rrd"]


def test_spacing_thins_intermediate_estimates_on_long_streams(run):
    """Up to 1/spacing segments every segment end is estimated, then every spacing*n-th, so a
    re-solving estimator costs O(n) over a long stream; spacing 0 estimates every segment."""

    class Fixed:
        calls = 0

        def estimate(self, body=True):
            Fixed.calls += 1
            return run["cal"]

    seg = run["result"].segments[0]
    for spacing, calls in ((0.05, 75), (0.0, 200)):  # 0.05: 20 at first, then gaps int(0.05 n)
        Fixed.calls = 0
        obs = RunLogger(run["path"].parent / "thin.rrd", meta=run["sim"].meta,
                        spacing=spacing).observer(NAME)
        for _ in range(200):
            obs.on_segment(Fixed(), seg)
        assert Fixed.calls == calls
    with pytest.raises(ValueError, match="spacing must be in"):
        RunLogger("x.rrd", meta=run["sim"].meta, spacing=1.0)


def test_static_interval_log_is_a_compact_step_function(tmp_path):
    t = np.arange(1, 20001) / 100.0
    flags = (t < 30) | ((t > 50) & (t < 60.005)) | (t > 150)
    intervals = [(0.01, 29.99), (50.01, 60.0), (150.01, 200.0)]
    path = tmp_path / "log.rrd"
    viz.log_static_intervals(path, t, flags, intervals)
    log = read_rrd(path)
    rows = log["/log/static"]
    assert len(rows["t"]) == 2 + 2 * 4  # the ends and both sides of 4 transitions
    i = np.rint(rows["t"] * 100).astype(int) - 1
    np.testing.assert_array_equal(rows["Scalars:scalars"][:, 0], flags[i].astype(float))
    assert rows["t"][0] == pytest.approx(t[0]) and rows["t"][-1] == pytest.approx(t[-1])
    assert list(log["/log/intervals"]["TextLog:text"]) == [
        "static interval 0: 0.01 .. 29.99 s (29.98 s)",
        "static interval 1: 50.01 .. 60 s (9.99 s)",
        "static interval 2: 150.01 .. 200 s (49.99 s)"]
    assert len(RrdReader(path).blueprints()) == 1
    with pytest.raises(ValueError, match="one length"):
        viz.log_static_intervals(path, t, flags[:-1], intervals)


def test_default_layout_read_back_from_the_rrd(run, tmp_path):
    """The blueprint's settings as the viewer reads them from the file: whole session on x, no
    legend over the data, error from truth with a zero line, one estimator in focus (the others
    in the view, hidden), the baseline in views of its own, +-3 guides, a summary document."""
    whole_t = [{"timeline": "t", "range": {"start": None, "end": None}}]
    angles = "commanded angles, wrapped to ±180 deg"
    views = read_blueprint(run["path"])
    series = {n: v for n, v in views.items() if v["kind"] == "TimeSeries"}
    assert len(series) == 32 + 10 + 2 + 1  # parameters, error/sigma kinds, residuals, angles
    for name, v in series.items():
        assert v["time_ranges"] == whole_t and v["x_range"] == [{"start": None, "end": None}]
        assert v["legend"] is (name == angles), name
    bx = views[f"accel.bx [g] error ±3σ · {NAME}"]
    assert bx["contents"] == [f"/estimators/{NAME}/error/accel/bx", "/stream/zero"]
    assert bx["hidden"] == []
    # scaled to the end of the run: 2.5 x (|final error| + 3 sigma) either side of zero
    v, sg, t = (d["accel.bx"] for d in (run["cal"].values(), run["cal"].sigmas(),
                                         run["truth"].values()))
    np.testing.assert_allclose(bx["y_range"], [[-2.5 * (abs(v - t) + 3 * sg),
                                                2.5 * (abs(v - t) + 3 * sg)]], rtol=1e-12)
    assert views[angles]["y_range"] is None
    assert views[f"gyro scale factor: error / σ · {NAME}"]["contents"][0] == "/stream/three_sigma"
    assert views["final estimates of every estimator"]["kind"] == "TextDocument"

    logger = RunLogger(tmp_path / "bp.rrd", meta=run["sim"].meta, truth=run["truth"])
    for name in ("traditional", "norm-exact", "ekf"):
        logger.observer(name)
    logger.close()
    views = read_blueprint(tmp_path / "bp.rrd")
    focus = views["gyro.bz [deg/h] error ±3σ · norm-exact"]
    assert focus["contents"] == ["/estimators/norm-exact/error/gyro/bz",
                                 "/estimators/ekf/error/gyro/bz", "/stream/zero"]
    assert focus["hidden"] == ["/estimators/ekf/error/gyro/bz"]
    assert views["gyro.bz [deg/h] error ±3σ"]["contents"] == [
        "/estimators/traditional/error/gyro/bz", "/stream/zero"]
    assert not [v for n, v in views.items() if "traditional" in " ".join(v["contents"])
                and "±3σ ·" in n]


def test_guides_angles_body_rows_and_summary_table(run):
    log, segs = run["log"], run["result"].segments
    guides = log["/stream/three_sigma"]
    np.testing.assert_allclose(guides["t"], [s.t_end_s for s in segs])
    np.testing.assert_array_equal(guides["Scalars:scalars"], [[-3.0, 3.0]] * len(segs))
    angles = log["/stream/angles_deg"]["Scalars:scalars"]
    assert angles.min() >= -180.0 and angles.max() < 180.0 and np.ptp(angles[:, 0]) > 350.0
    # body parameters: a row per segment end once observable, not one at the end
    body = log[param_path(NAME, "body.m12")]
    sensor = log[param_path(NAME, "gyro.bz")]
    assert len(body["t"]) == len(sensor["t"]) > 5
    err = log[f"/estimators/{NAME}/error/body/m12"]["Scalars:scalars"]
    truth = run["truth"].values()["body.m12"]
    np.testing.assert_allclose(err, body["Scalars:scalars"][:, :3] - truth, rtol=1e-12)
    table = log["/summary static"]["TextDocument:text"][0][0]
    z = (run["cal"].values()["gyro.bz"] - run["truth"].values()["gyro.bz"]) / \
        run["cal"].sigmas()["gyro.bz"]
    assert f"| gyro.bz | deg/h | -0.02 | {z:+.2f} {'✓' if abs(z) <= 3 else '✗'} |" in table
