"""sysid.lab: simulated sessions stripped of their labels and perturbed (each tolerance of the
matching alone and all together) are labelled back: the original kinds on >= 99 % of the dwell
and rate-run rows, a calibration within 0.1 sigma of the truly labelled session's, and a
refusal of what is ambiguous that says what to do. The same with the turntable's own log (50
Hz, on a clock of its own): the clock offset recovered, a gyro too biased to tell gamma = 0
from 180 no longer ambiguous, and an ambiguity even the table cannot resolve (two identical
steps, one missing) refused."""

from __future__ import annotations

import gzip
import json
from dataclasses import replace

import numpy as np
import pytest

from sysid.cli.app import main
from sysid.estimators import make_estimator
from sysid.estimators.runner import run_estimator
from sysid.io.calibration import Calibration
from sysid.io.logs import write_log
from sysid.io.session import meta_to_dict, read_session
from sysid.lab.label import LabelConfig, label
from sysid.lab.table import TableLog, label_with_table, read_table_log
from sysid.model.chunk import MOVE, RATE, STATIC, Chunk, SessionMeta
from sysid.model.errors import SessionError
from sysid.model.plans import Plan, Step, load_plan
from sysid.stream.simulate import NoiseSpec, paper2018_simulator

PLAN = load_plan("paper2018")
#: An attitude no step of the plan has (its up is 30 deg or more from every step's).
ODD = Step("static", alpha_deg=45.0, beta_deg=17.0, gamma_deg=0.0)


def simulate(steps: list[Step], seed: int = 3, jitter_s: float = 0.0
             ) -> tuple[SessionMeta, Chunk]:
    """A session of ``steps`` (the plan as run) with its true labels."""
    kw = {}
    if jitter_s:
        g = 9.80619776937321
        kw["noise"] = NoiseSpec.position_sigma(1e-5, 10.0, 0.01, 36.0, g, sample_jitter_s=jitter_s)
    sim = paper2018_simulator(np.random.default_rng(seed),
                              plan=Plan("as-run", tuple(steps)), **kw)
    return sim.meta, sim.run()


def rig_of(meta: SessionMeta) -> SessionMeta:
    """The rig's sidecar: the session's without its plan."""
    return replace(meta, plan=None, description="")


def unplanned_to_move(chunk: Chunk, steps: list[Step]) -> Chunk:
    """The truly labelled session with the rows of steps that are not the plan's relabelled
    move: what a labelling should give."""
    bad = [k for k, s in enumerate(steps) if s.alpha_deg == ODD.alpha_deg]
    out = chunk[np.arange(len(chunk))]
    rows = np.isin(out.segment, bad)
    out.mode[rows], out.segment[rows] = MOVE, -1
    return out


def calibrate(meta: SessionMeta, chunk: Chunk) -> Calibration:
    est = make_estimator("norm-exact", meta, unification="auto", noise="auto")
    return run_estimator(est, [chunk]).calibration


def kinds_kept(original: Chunk, labelled: Chunk, whole: np.ndarray | None = None) -> float:
    """Share of the original's dwell and rate-run rows (of whole steps, when given) labelled
    with the same kind."""
    rows = np.isin(original.mode, (STATIC, RATE))
    if whole is not None:
        rows &= np.isin(original.segment, whole)
    return float(np.mean(labelled.mode[rows] == original.mode[rows]))


def assert_same_calibration(a: Calibration, b: Calibration, k: float = 0.1) -> None:
    va, vb, sb = a.values(), b.values(), b.sigmas()
    worst = max(abs(va[n] - vb[n]) / sb[n] for n in vb if np.isfinite(sb[n]) and sb[n] > 0)
    assert worst < k, worst


def perturbed_steps(rng: np.random.Generator, which: set[str]) -> list[Step]:
    """The plan as a lab may have run it: the named tolerances applied."""
    steps = list(PLAN.steps)
    if "repeat" in which:  # step 2 run again after a move away and back, and rate run 18
        steps[18:18] = [steps[17]]
        steps[2:2] = [replace(ODD, dwell_s=1.0), steps[1]]
    if "missing" in which:  # steps 7 (static) and 25 (rate) never ran
        steps = [s for s in steps if s not in (PLAN.steps[6], PLAN.steps[24])]
    if "extra" in which:  # an unplanned dwell after step 4
        steps.insert(steps.index(PLAN.steps[3]) + 1, ODD)
    if "dwell" in which:  # dwells 0.7 to 1.5 times as long as planned
        steps = [replace(s, dwell_s=s.dwell_s * rng.uniform(0.7, 1.5))
                 if s.mode == "static" and s.dwell_s > 1.0 else s for s in steps]
    return steps


#: With sample-time jitter a dwell's edge can land one sample off the simulator's (when the
#: motion's end falls within the ramp fit's error of a half-sample tie), and one sample moves
#: the estimate by up to 0.4 sigma through the counter's carried fraction (measured 0.37).
JITTER_K = 0.5

CASES = ["clean", "dwell", "repeat", "missing", "extra", "origin", "jitter"]


@pytest.mark.parametrize("case", CASES)
def test_each_tolerance_alone(case: str) -> None:
    steps = perturbed_steps(np.random.default_rng(5), {case})
    meta, chunk = simulate(steps, jitter_s=1e-4 if case == "jitter" else 0.0)
    truth = unplanned_to_move(chunk, steps)
    t = chunk.t_s + (1.7e9 if case == "origin" else 0.0)
    out = label(t, chunk.acc, chunk.gyro, rig_of(meta), PLAN)
    assert kinds_kept(truth, out.chunk) >= 0.99
    statuses = out.report.counts()
    expected = {"repeat": {"repeat": 2}, "missing": {"missing": 2},
                "extra": {"unplanned": 1}}.get(case, {})
    for status, count in expected.items():
        assert statuses.get(status) == count, out.report.format()
    assert statuses["matched"] == len(PLAN.steps) - statuses.get("missing", 0)
    assert_same_calibration(calibrate(out.meta, out.chunk), calibrate(meta, truth),
                            JITTER_K if case == "jitter" else 0.1)


def test_all_tolerances_together_and_a_run_stopped_part_way() -> None:
    steps = perturbed_steps(np.random.default_rng(6), {"dwell", "repeat", "missing", "extra"})
    meta, chunk = simulate(steps, seed=4, jitter_s=1e-4)
    truth = unplanned_to_move(chunk, steps)
    # stopped 60 % into the last rate run
    stop = int(np.flatnonzero(chunk.segment == len(steps) - 1)[0]) + int(0.6 * 3600)
    truth, chunk = truth[:stop], chunk[:stop]
    out = label(chunk.t_s + 1.7e9, chunk.acc, chunk.gyro, rig_of(meta), PLAN)
    assert kinds_kept(truth, out.chunk, np.arange(len(steps) - 1)) >= 0.99
    c = out.report.counts()
    assert (c["missing"], c["repeat"], c["unplanned"], c["cut short"]) == (3, 2, 1, 1), \
        out.report.format()
    assert_same_calibration(calibrate(out.meta, out.chunk), calibrate(meta, truth), JITTER_K)


def test_a_mems_grade_sensor_with_every_tolerance() -> None:
    """300 times the paper's noise (3e-3 g over a 10 s dwell, 3 deg/h over a rate run) and a
    gyro biased by 41 deg/h, past the Earth rate: the kinds still come back."""
    steps = perturbed_steps(np.random.default_rng(6), {"dwell", "repeat", "missing", "extra"})
    noise = NoiseSpec.position_sigma(3e-3, 10.0, 3.0, 36.0, 9.80619776937321,
                                     sample_jitter_s=1e-4)
    sim = paper2018_simulator(np.random.default_rng(4), plan=Plan("as-run", tuple(steps)),
                              noise=noise)
    sim.truth = replace(sim.truth, gyro=replace(sim.truth.gyro, bias=np.full(3, 2e-4)))
    chunk = sim.run()
    out = label(chunk.t_s, chunk.acc, chunk.gyro, rig_of(sim.meta), PLAN)
    assert kinds_kept(unplanned_to_move(chunk, steps), out.chunk) >= 0.99
    assert out.report.counts() == {"matched": 28, "repeat": 2, "unplanned": 1, "missing": 2}


def test_an_ambiguous_match_is_refused_with_the_candidates_and_what_to_do() -> None:
    # steps 13 and 15 (attitude statics at gamma 0 and 180) have the same 'up', and so do 14
    # and 16: with 14 and 15 missing, the Earth rate tells them apart, but not through a gyro
    # biased past it
    steps = [s for k, s in enumerate(PLAN.steps) if k not in (13, 14)]
    sim = paper2018_simulator(np.random.default_rng(2), plan=Plan("as-run", tuple(steps)))
    chunk = sim.run()
    out = label(chunk.t_s, chunk.acc, chunk.gyro, rig_of(sim.meta), PLAN)
    assert out.report.counts() == {"matched": 28, "missing": 2}
    sim = paper2018_simulator(np.random.default_rng(2), plan=Plan("as-run", tuple(steps)))
    sim.truth = replace(sim.truth, gyro=replace(sim.truth.gyro, bias=np.full(3, 2e-4)))
    chunk = sim.run()
    with pytest.raises(SessionError, match=r"ambiguous match: the static at .* fits step \d+ "
                       r".*step \d+ .*Say which plan steps did not run with --skip STEP"):
        label(chunk.t_s, chunk.acc, chunk.gyro, rig_of(sim.meta), PLAN)
    out = label(chunk.t_s, chunk.acc, chunk.gyro, rig_of(sim.meta), PLAN,
                LabelConfig(skip=(14, 15)))
    assert out.report.counts() == {"matched": 28, "skipped": 2}
    assert kinds_kept(chunk, out.chunk) >= 0.99


def test_rate_runs_at_two_speeds_both_ways_and_two_revolutions() -> None:
    steps = [replace(s, rate_dps=-20.0 if k % 2 else 10.0, revolutions=2 if k % 3 else 1)
             if s.mode == "rate" else s for k, s in enumerate(PLAN.steps)]
    plan = Plan("mixed", tuple(steps))
    meta, chunk = simulate(steps)
    out = label(chunk.t_s, chunk.acc, chunk.gyro, rig_of(meta), plan)
    assert out.report.counts() == {"matched": 30}
    assert np.array_equal(out.chunk.segment, chunk.segment)
    rate = chunk.mode == RATE
    assert np.allclose(out.chunk.outer_rate_dps[rate], chunk.outer_rate_dps[rate])


def test_a_rotation_sequence_of_turns_with_one_missing() -> None:
    """PSINS's 19 positions (turns about the IMU's axes, each rest starting when its turn
    stops): the rests labelled to the sample, a turn after a missing step written as a
    static rest in the plan as run."""
    plan = load_plan("psins19")
    steps = [s for k, s in enumerate(plan.steps) if k != 5]
    sim = paper2018_simulator(np.random.default_rng(1),
                              plan=Plan("as-run", tuple(steps), starts_at_rest=True))
    chunk = sim.run()
    out = label(chunk.t_s, chunk.acc, chunk.gyro, rig_of(sim.meta), plan)
    assert out.report.counts() == {"matched": 18, "missing": 1}
    assert np.array_equal(out.chunk.mode, chunk.mode)
    assert np.array_equal(out.chunk.segment, chunk.segment)
    as_run = Plan.from_dict(out.meta.plan)
    assert [s.mode for s in as_run.steps] == ["static"] + ["turn"] * 4 + ["static"] + \
        ["turn"] * 12


def test_a_stream_of_another_plan_is_refused() -> None:
    meta, chunk = simulate([ODD, replace(ODD, alpha_deg=-45.0)])
    with pytest.raises(SessionError, match="no dwell or rate run of the stream matches"):
        label(chunk.t_s, chunk.acc, chunk.gyro, rig_of(meta), PLAN)


def test_label_then_calibrate_equals_calibrate_with_plan(tmp_path, capsys) -> None:
    """The CLI on a lab's log of rates in SI units (t, named columns, a Unix time origin):
    ``sysid label`` then ``sysid calibrate`` gives the document ``sysid calibrate LOG --plan``
    gives."""
    meta, chunk = simulate(list(PLAN.steps))
    dt = np.diff(chunk.t_s, prepend=0.0)[:, None]
    rates = np.column_stack([chunk.acc / (dt * meta.scale.accel_pulses_per_mps2_s(
        meta.gravity_mps2)), chunk.gyro / (dt * meta.scale.gyro_pulses_per_rad())])
    log = tmp_path / "run.csv.gz"
    write_log(log.with_suffix(""), chunk.t_s + 1.7e9, rates, ",", "time,ax,ay,az,gx,gy,gz")
    log.write_bytes(gzip.compress(log.with_suffix("").read_bytes()))
    rig = tmp_path / "rig.json"
    rig.write_text(json.dumps(meta_to_dict(rig_of(meta))))
    session = tmp_path / "labelled.csv"
    assert main(["label", str(log), "--plan", "paper2018", "--sidecar", str(rig),
                 "--out", str(session)]) == 0
    printed = capsys.readouterr().out
    assert "plan paper2018: 30 matched; 83990 samples" in printed
    assert main(["calibrate", str(session), "--out", str(tmp_path / "a.json")]) == 0
    assert main(["calibrate", str(log), "--plan", "paper2018", "--sidecar", str(rig),
                 "--out", str(tmp_path / "b.json")]) == 0
    a, b = (json.loads((tmp_path / n).read_text()) for n in ("a.json", "b.json"))
    assert (a["accel"], a["gyro"], a["body"]) == (b["accel"], b["gyro"], b["body"])
    side = json.loads(session.with_suffix(".json").read_text())
    assert side["label"]["time_origin_s"] == pytest.approx(1.7e9, abs=1.0)
    assert [s["plan_step"] for s in side["plan"]["steps"]] == list(range(1, 31))
    assert_same_calibration(Calibration.load(tmp_path / "a.json"), calibrate(meta, chunk))


OFFSET_S = 3.217


def table_log(chunk: Chunk, offset_s: float = OFFSET_S) -> TableLog:
    """The commanded angles and rate of a simulated session at half its rate, stamped on a
    clock ``offset_s`` ahead of the IMU's."""
    k = slice(1, None, 2)
    return TableLog(chunk.t_s[k] + offset_s, chunk.outer_deg[k], chunk.middle_deg[k],
                    chunk.inner_deg[k], chunk.outer_rate_dps[k], "table.csv")


def test_every_tolerance_with_a_table_log_and_a_clock_offset() -> None:
    steps = perturbed_steps(np.random.default_rng(6), {"dwell", "repeat", "missing", "extra"})
    meta, chunk = simulate(steps, seed=4, jitter_s=1e-4)
    truth = unplanned_to_move(chunk, steps)
    out = label_with_table(chunk.t_s + 1.7e9, chunk.acc, chunk.gyro, rig_of(meta), PLAN,
                           table_log(chunk))
    # a 50 Hz table: its speed between samples against the gyro's mean over each sample
    assert out.report.clock_offset_s == pytest.approx(OFFSET_S - 1.7e9, abs=2e-3)
    assert kinds_kept(truth, out.chunk) >= 0.99
    c = out.report.counts()
    assert (c["missing"], c["repeat"], c["unplanned"]) == (2, 2, 1), out.report.format()
    assert "table clock offset" in out.report.format()
    assert_same_calibration(calibrate(out.meta, out.chunk), calibrate(meta, truth), JITTER_K)


def test_the_table_resolves_what_the_gyro_cannot() -> None:
    steps = [s for k, s in enumerate(PLAN.steps) if k not in (13, 14)]
    sim = paper2018_simulator(np.random.default_rng(2), plan=Plan("as-run", tuple(steps)))
    sim.truth = replace(sim.truth, gyro=replace(sim.truth.gyro, bias=np.full(3, 2e-4)))
    chunk = sim.run()
    with pytest.raises(SessionError, match="ambiguous match"):
        label(chunk.t_s, chunk.acc, chunk.gyro, rig_of(sim.meta), PLAN)
    out = label_with_table(chunk.t_s, chunk.acc, chunk.gyro, rig_of(sim.meta), PLAN,
                           table_log(chunk, -40.0))
    assert out.report.counts() == {"matched": 28, "missing": 2}
    assert [e.step for e in out.report.entries if e.status == "missing"] == [14, 15]
    assert out.report.clock_offset_s == pytest.approx(-40.0, abs=2e-3)


def test_two_identical_steps_one_missing_is_ambiguous_even_with_the_table() -> None:
    plan = Plan("twice", PLAN.steps[:1] + PLAN.steps)  # step 1 listed twice
    meta, chunk = simulate(list(PLAN.steps))
    with pytest.raises(SessionError, match=r"fits step 1 .*step 2 .*--skip STEP"):
        label_with_table(chunk.t_s, chunk.acc, chunk.gyro, rig_of(meta), plan,
                         table_log(chunk))


def test_sysid_label_with_a_table_log_file(tmp_path, capsys) -> None:
    meta, chunk = simulate(list(PLAN.steps))
    imu = tmp_path / "imu.csv"
    write_log(imu, chunk.t_s, np.column_stack([chunk.acc, chunk.gyro]), ",",
              "t,ax,ay,az,gx,gy,gz")
    tab = table_log(chunk)
    table = tmp_path / "table.txt"  # no header: --table-columns names them, one skipped
    write_log(table, tab.t_s, np.column_stack([tab.inner_deg, tab.middle_deg, tab.outer_deg,
                                               tab.outer_rate_dps, tab.t_s]))
    rig = tmp_path / "rig.json"
    rig.write_text(json.dumps(meta_to_dict(rig_of(meta))))
    out = tmp_path / "s.csv"
    args = ["label", str(imu), "--plan", "paper2018", "--sidecar", str(rig), "--counts",
            "--increments", "--table-log", str(table), "--out", str(out)]
    assert main(args) == 2
    assert "no header line to name the columns: give --table-columns" in capsys.readouterr().err
    assert main([*args, "--table-columns", "t,inner,middle,outer,rate,-"]) == 0
    assert "table clock offset +3.21" in capsys.readouterr().out
    meta2, labelled = read_session(out)
    assert kinds_kept(chunk, labelled) >= 0.99
    assert meta2.extra["label"]["clock_offset_s"] == pytest.approx(OFFSET_S, abs=2e-3)
    assert read_table_log(table, "t,inner,middle,outer,rate,-").source == str(table)


def test_sysid_noise_reads_a_session(tmp_path, capsys) -> None:
    """``sysid noise`` takes a session (its longest rest, in SI through the sidecar's scale
    factors): on unquantised outputs its white-noise densities are the sidecar's."""
    from sysid.model.chunk import ACCEL_NOISE_KEY, GYRO_NOISE_KEY

    session = tmp_path / "s.csv"
    assert main(["simulate", "--seed", "2", "--no-quantise", "--out", str(session)]) == 0
    out = tmp_path / "s.noise.json"
    assert main(["noise", str(session), "--out", str(out), "--png",
                 str(tmp_path / "s.png")]) == 0
    doc, side = (json.loads(p.read_text()) for p in (out, session.with_suffix(".json")))
    for key in (ACCEL_NOISE_KEY, GYRO_NOISE_KEY):  # a 10 s rest: 1,000 samples an axis
        assert doc[key] == pytest.approx(side[key], rel=0.15)


def test_sysid_label_reads_two_text_files_of_pulses(tmp_path, capsys) -> None:
    """Two ``t x y z`` files (accelerometer and gyro) of pulse increments: the same labels."""
    meta, chunk = simulate(list(PLAN.steps))
    acc, gyro, rig = tmp_path / "acc.txt", tmp_path / "gyro.txt", tmp_path / "rig.json"
    write_log(acc, chunk.t_s, chunk.acc)
    write_log(gyro, chunk.t_s, chunk.gyro)
    rig.write_text(json.dumps(meta_to_dict(rig_of(meta))))
    out = tmp_path / "s.csv"
    assert main(["label", str(acc), "--gyro", str(gyro), "--counts", "--increments", "--plan",
                 "paper2018", "--sidecar", str(rig), "--out", str(out)]) == 0
    assert "plan paper2018: 30 matched" in capsys.readouterr().out
    _, labelled = read_session(out)
    assert np.array_equal(labelled.segment, chunk.segment)
    assert np.array_equal(labelled.acc, chunk.acc) and np.array_equal(labelled.gyro, chunk.gyro)


def test_calibrate_a_ros_bag_with_its_plan(tmp_path, capsys) -> None:
    """``sysid calibrate RUN.bag --plan PLAN --sidecar RIG.json``: a ROS 1 bag of the IMU's
    rates (sensor_msgs/Imu, SI) labels and calibrates as the session it came from."""
    from sysid.io.bags import write_bag

    meta, chunk = simulate(list(PLAN.steps))
    dt = np.diff(chunk.t_s, prepend=0.0)[:, None]
    bag = write_bag(tmp_path / "run.bag", chunk.t_s + 1.7e9,
                    chunk.acc / (dt * meta.scale.accel_pulses_per_mps2_s(meta.gravity_mps2)),
                    chunk.gyro / (dt * meta.scale.gyro_pulses_per_rad()), ros=1)
    rig = tmp_path / "rig.json"
    rig.write_text(json.dumps(meta_to_dict(rig_of(meta))))
    cal = tmp_path / "run.cal.json"
    assert main(["calibrate", str(bag), "--plan", "paper2018", "--sidecar", str(rig),
                 "--out", str(cal)]) == 0
    assert "plan paper2018: 30 matched" in capsys.readouterr().out
    assert_same_calibration(Calibration.load(cal), calibrate(meta, chunk))
