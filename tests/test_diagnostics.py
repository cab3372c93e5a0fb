"""The typed diagnostics of a calibration document: fit checks, unobservable parameters,
rejections and convergence records are written with ``dataclasses.asdict`` and read back as the
same frozen records by ``Calibration.from_document``; documents written before they were typed
still load."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sysid.estimators.norm.batch import calibrate_segments
from sysid.estimators.norm.graph import calibrate_graph
from sysid.io.calibration import (
    Calibration,
    Convergence,
    FitCheck,
    Rejection,
    Unobservable,
)
from sysid.model.errors import CalibrationFormatError
from sysid.model.sensors import TriadModel
from sysid.stream.segments import segment_stats
from sysid.stream.simulate import paper2018_simulator


@pytest.fixture(scope="module")
def session():
    sim = paper2018_simulator(np.random.default_rng(11))
    return sim.meta, segment_stats(list(sim.chunks(5000)), sim.meta.sample_rate_hz)


def _reloaded(cal: Calibration, tmp_path) -> Calibration:
    cal.save(tmp_path / "cal.json")
    return Calibration.load(tmp_path / "cal.json")


def test_estimator_records_round_trip_to_the_same_typed_objects(session, tmp_path):
    meta, segs = session
    # the first 12 segments: dwells only, so the gyro and the body frame are unobservable
    partial = calibrate_segments(segs[:12], meta, partial=True)
    assert [u.what for u in partial.unobservable] == ["gyro", "body"]
    back = _reloaded(partial, tmp_path)
    assert back.unobservable == partial.unobservable
    assert all(isinstance(u, Unobservable) for u in back.unobservable)
    # the robust graph on the whole session: fit checks, convergence, down-weighted segments
    # (a clean session: the Huber loss still down-weights the largest residuals a little)
    cal = calibrate_graph(segs, meta, huber_k=1.0)
    assert cal.diagnostics["rejections"] and cal.unobservable == []
    back = _reloaded(cal, tmp_path)
    for sensor in ("accel", "gyro"):
        check = back.fit_check(sensor)
        assert isinstance(check, FitCheck) and check == cal.fit_check(sensor)
        assert check.dof == (16 - 9 if sensor == "accel" else 14 - 9)
    assert back.diagnostics["convergence"] == cal.diagnostics["convergence"]
    assert isinstance(back.diagnostics["convergence"][0], Convergence)
    assert back.diagnostics["rejections"] == cal.diagnostics["rejections"]
    assert isinstance(back.diagnostics["rejections"][0], Rejection)
    assert back.diagnostics["unification"]["fit"] == cal.diagnostics["unification"]["fit"]
    # the document holds plain asdict records
    doc = json.loads((tmp_path / "cal.json").read_text())["diagnostics"]
    assert set(doc["accel_fit"]) == {"chi2", "dof", "p_value", "consistent", "scale",
                                     "noise_dof", "warning"}
    assert set(doc["rejections"][0]) == {"segment", "sensor", "status", "quantity", "value",
                                         "gate", "weight", "samples"}


def test_a_document_of_every_record_round_trips(tmp_path):
    cal = Calibration("norm-exact", TriadModel(), TriadModel.unknown(), diagnostics={
        "accel_fit": FitCheck(12.5, 7, 0.085, True, 1.0, 40, None),
        "gyro_fit": FitCheck(31.0, 5, 1e-5, False, 2.49, 0, "residuals disagree"),
        "unification": {"variant": "angle-free", "fit": FitCheck(20.0, 18)},
        "unobservable": [Unobservable("gyro", "no rate run yet"),
                         Unobservable("body", "the frame unification needs both triads")],
        "rejections": [Rejection(3, "accel", "gated", "nis", 40.0, 15.1, samples=3600)],
        "convergence": [Convergence("norm-exact: Gauss-Newton", True, 4, 1e-9, 1e-6)]})
    back = _reloaded(cal, tmp_path)
    assert back.diagnostics == cal.diagnostics
    assert back.fit_check("gyro") == FitCheck(31.0, 5, 1e-5, False, 2.49, 0,
                                              "residuals disagree")


def test_a_document_written_before_the_records_were_typed_still_loads():
    """The layout of sysid-calibration/1 documents written before: unobservable as what ->
    reason, fit checks without ``warning``, a field-log fit's statistics merged into its check
    (with ``covariance_scaled_by``, a variance factor), the unification's chi2 and dof flat."""
    doc = Calibration("calibrate-log", TriadModel(), TriadModel.unknown()).to_document()
    doc["diagnostics"] = {
        "accel_fit": {"positions": 17, "norm_residual_rms_mg": 0.21, "chi2": 30.5, "dof": 8,
                      "p_value": 2e-4, "consistent": False, "covariance_scaled_by": 3.8125},
        "gyro_fit": {"chi2": None, "dof": 0, "p_value": None, "consistent": None},
        "unification": {"variant": "angle-free", "rate_runs": 12, "chi2": 39.5, "dof": 30,
                        "fit": {"chi2": 39.5, "dof": 30, "noise_dof": 0, "p_value": 0.11,
                                "consistent": True, "scale": 1.0}},
        "unobservable": {"gyro": "no gyro log given", "body": "needs both triads"},
        "rejections": [{"segment": 10, "sensor": "accel", "status": "gated", "quantity": "nis",
                        "value": 52.0, "gate": 15.1, "weight": None, "samples": 3000}],
        "convergence": [{"solver": "graph: Levenberg-Marquardt", "converged": True,
                         "iterations": 3, "last_step_sigma": 1e-5, "tolerance_sigma": 1e-3}],
        "timing": {"estimate_s": 0.1}}
    cal = Calibration.from_document(json.loads(json.dumps(doc)))
    d = cal.diagnostics
    assert cal.fit_check("accel") == FitCheck(30.5, 8, 2e-4, False, pytest.approx(1.9525, 1e-4))
    assert d["accel_stats"] == {"positions": 17, "norm_residual_rms_mg": 0.21}
    assert cal.fit_check("gyro") == FitCheck(None, 0) and "gyro_stats" not in d
    assert d["unification"]["fit"] == FitCheck(39.5, 30, 0.11, True, 1.0, 0)
    assert d["unification"]["chi2"] == 39.5  # the old flat keys stay as they were
    assert cal.unobservable == [Unobservable("gyro", "no gyro log given"),
                                Unobservable("body", "needs both triads")]
    assert d["rejections"] == [Rejection(10, "accel", "gated", "nis", 52.0, 15.1, None, 3000)]
    assert d["convergence"][0].converged and d["convergence"][0].iterations == 3
    assert d["timing"] == {"estimate_s": 0.1}


def test_a_malformed_record_is_refused_with_the_document_named():
    doc = Calibration("ekf", TriadModel(), TriadModel()).to_document()
    doc["diagnostics"] = {"rejections": [{"segment": 1, "sensor": "accel", "colour": "red"}]}
    with pytest.raises(CalibrationFormatError, match=r"^cal\.json: malformed calibration "
                                                     r"document: TypeError: .*colour"):
        Calibration.from_document(doc, "cal.json")
