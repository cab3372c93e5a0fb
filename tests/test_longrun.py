"""Long runs: a stream 100x the paper2018 session, streamed from the simulator (never held
whole), through the stream guard into the EKF (fast path) and the iSAM2 graph in lockstep.

- The result equals the batch solvers' on the same segments (measured at 100x: EKF vs
  norm-exact max |z| 0.0014, sigmas within 7e-5; iSAM2 vs the batch graph max |z| 1e-5,
  sigmas within 8e-7; the bounds below are about 3x those).
- A checkpoint written to JSON mid-run (guard and both estimators, mid-segment) and resumed
  gives the identical result (the EKF bit for bit, the iSAM2 graph to rounding).
- Memory: the tracemalloc peak is working memory (chunks, the segment the guard holds), which
  does not grow with the stream, plus the per-segment statistics the estimators keep
  (``segments``), a few kilobytes per segment. Asserted as a shape at 1x and 10x (flat against
  linear growth); the figures are printed by ``python examples/benchmark.py --only longrun_memory``
  (and 10x vs 100x by ``python tests/test_longrun.py 10 100``).
"""

from __future__ import annotations

import json
import math
import sys
import time
import tracemalloc
from typing import Any

import numpy as np
import pytest

from sysid.estimators import make_estimator, restore_estimator
from sysid.estimators.norm.batch import calibrate_segments
from sysid.estimators.norm.graph import calibrate_graph
from sysid.io.atomic import atomic_write_text
from sysid.io.calibration import PARAMETER_NAMES, SENSOR_PARAMETERS
from sysid.model.chunk import MOVE
from sysid.model.plans import load_plan
from sysid.stream.guard import StreamGuard
from sysid.stream.simulate import paper2018_simulator

REPEAT = 100
METHODS = ("ekf", "graph-incremental")
CHUNK = 8192
SESSION_SAMPLES = 83990  # one paper2018 session at 100 Hz, moves included


def _simulator(repeat: int):
    return paper2018_simulator(np.random.default_rng(7),
                               plan=load_plan("paper2018").repeated(repeat))


class _Pipeline:
    """A guard feeding estimators in lockstep (what run_estimator does for one)."""

    def __init__(self, guard: StreamGuard, estimators: dict[str, Any]) -> None:
        self.guard, self.estimators = guard, estimators

    def push(self, chunk) -> None:
        for out in self.guard.push(chunk):
            for est in self.estimators.values():
                est.update(out)

    def finish(self) -> None:
        for out in self.guard.close():
            for est in self.estimators.values():
                est.update(out)
        for est in self.estimators.values():
            est.finish()

    def checkpoint(self) -> dict[str, Any]:
        return {"guard": self.guard.get_state(),
                "estimators": {m: e.get_state() for m, e in self.estimators.items()}}

    @classmethod
    def resume(cls, meta, state: dict[str, Any]) -> _Pipeline:
        return cls(StreamGuard.from_state(meta, state["guard"]),
                   {m: restore_estimator(s) for m, s in state["estimators"].items()})


@pytest.fixture(scope="module")
def long_run(tmp_path_factory):
    sim = _simulator(REPEAT)
    meta = sim.meta
    a = _Pipeline(StreamGuard(meta), {m: make_estimator(m, meta) for m in METHODS})
    b = None
    seen, at = 0, None
    path = tmp_path_factory.mktemp("longrun") / "checkpoint.json"
    t0 = time.perf_counter()
    for chunk in sim.chunks(CHUNK):
        seen += len(chunk)
        a.push(chunk)
        if b is not None:
            b.push(chunk)
        elif chunk.segment.max() >= 15 * REPEAT and chunk.mode[-1] != MOVE:
            # half the segments, the chunk ending inside one: the guard holds part of it
            state = a.checkpoint()
            at = (seen, state["guard"]["buffer_id"])  # the segment the guard holds
            atomic_write_text(path, json.dumps(state))
            b = _Pipeline.resume(meta, json.loads(path.read_text()))
    a.finish()
    b.finish()
    seconds = time.perf_counter() - t0
    return {"meta": meta, "a": a, "b": b, "at": at, "samples": seen, "seconds": seconds,
            "checkpoint_bytes": path.stat().st_size,
            "estimates": {m: e.estimate() for m, e in a.estimators.items()},
            "resumed": {m: e.estimate() for m, e in b.estimators.items()}}


def _z(cal, ref, names) -> dict[str, float]:
    v, r, s = cal.values(), ref.values(), ref.sigmas()
    return {n: (v[n] - r[n]) / s[n] for n in names if math.isfinite(s[n]) and s[n] > 0}


def _ratio(cal, ref, names) -> dict[str, float]:
    s, r = cal.sigmas(), ref.sigmas()
    return {n: s[n] / r[n] for n in names if math.isfinite(r[n]) and r[n] > 0}


def test_the_long_stream_is_clean_and_whole(long_run):
    a = long_run["a"]
    assert not a.guard.report(), a.guard.report().format()
    assert all(e.samples_seen == long_run["samples"] for e in a.estimators.values())
    segs = {m: e.segments for m, e in a.estimators.items()}
    assert len(segs["ekf"]) == 30 * REPEAT
    assert [s.to_dict() for s in segs["ekf"]] == [s.to_dict() for s in segs["graph-incremental"]]


def test_ekf_equals_norm_exact_on_the_same_segments(long_run):
    est = long_run["a"].estimators["ekf"]
    ref = calibrate_segments(est.segments, long_run["meta"], "norm-exact")
    cal = long_run["estimates"]["ekf"]
    z = _z(cal, ref, PARAMETER_NAMES)
    assert len(z) == len(PARAMETER_NAMES)
    assert max(abs(v) for v in z.values()) < 0.005, z
    ratio = _ratio(cal, ref, SENSOR_PARAMETERS)
    assert all(abs(r - 1) < 2e-4 for r in ratio.values()), ratio


def test_isam2_equals_the_batch_graph_on_the_same_segments(long_run):
    est = long_run["a"].estimators["graph-incremental"]
    ref = calibrate_graph(est.segments, long_run["meta"])
    cal = long_run["estimates"]["graph-incremental"]
    z = _z(cal, ref, PARAMETER_NAMES)
    assert len(z) == len(PARAMETER_NAMES)
    assert max(abs(v) for v in z.values()) < 3e-5, z
    ratio = _ratio(cal, ref, PARAMETER_NAMES)
    assert all(abs(r - 1) < 3e-6 for r in ratio.values()), ratio
    # a bounded graph: the summary prior and one live factor per triad
    assert max(cal.diagnostics["graph"]["live_factors"].values()) <= 1


def test_checkpoint_mid_run_resumes_to_the_uninterrupted_result(long_run):
    seen, holding = long_run["at"]
    assert 0.4 < seen / long_run["samples"] < 0.6 and holding is not None  # mid-segment
    a, b = long_run["estimates"]["ekf"], long_run["resumed"]["ekf"]
    assert a.values() == b.values() and a.sigmas() == b.sigmas()  # its state: bit for bit
    # the iSAM2 keeps linearisation points that a checkpoint does not hold (reading one must
    # not re-base the run): the resumed run agrees to rounding (measured max |z| 4e-14)
    a, b = long_run["estimates"]["graph-incremental"], long_run["resumed"]["graph-incremental"]
    z = _z(b, a, PARAMETER_NAMES)
    assert len(z) == len(PARAMETER_NAMES) and max(map(abs, z.values())) < 1e-10, z
    ratio = _ratio(b, a, PARAMETER_NAMES)
    assert max(abs(r - 1.0) for r in ratio.values()) < 1e-10, ratio
    ga, gb = long_run["a"].guard.report(), long_run["b"].guard.report()
    assert ga == gb


def measure_memory(repeat: int) -> dict[str, float]:
    """The pipeline (guard, EKF, iSAM2) over ``repeat`` x paper2018 under tracemalloc:
    peak and end-of-run traced bytes, their difference (working memory), segments."""
    sim = _simulator(repeat)
    tracemalloc.start()
    try:
        p = _Pipeline(StreamGuard(sim.meta), {m: make_estimator(m, sim.meta) for m in METHODS})
        for chunk in sim.chunks(CHUNK):
            p.push(chunk)
        p.finish()
        current, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return {"repeat": repeat, "peak": peak, "retained": current, "working": peak - current,
            "segments": len(p.estimators["ekf"].segments)}


def _warm_up() -> None:
    """Import and run everything once, so that module loading is not traced."""
    measure_memory(1)


def test_memory_is_flat_but_for_the_segment_statistics():
    _warm_up()
    small, large = measure_memory(1), measure_memory(10)
    # Shapes, not figures (the figures vary with the machine and the package versions; they
    # are printed by examples/benchmark.py). Each bound lies at least 3x from what is measured
    # (about 1x; 5 kB) and at least 3x from the failure it guards against (10x; 290 kB).
    # Working memory (chunks, the guard's segment, solver temporaries) does not grow with
    # the stream: flat reads 1, linear growth would read 10 / 1 = 10.
    assert 1 / 3 < large["working"] / small["working"] < 3, (small, large)
    # What does grow is the per-segment statistics the two estimators keep, about 5 kB a
    # segment, against 290 kB of raw samples a segment (13 float64 fields).
    raw_per_segment = SESSION_SAMPLES / 30 * 13 * 8
    per_segment = (large["retained"] - small["retained"]) / (large["segments"]
                                                             - small["segments"])
    assert 0 < per_segment < raw_per_segment / 10, per_segment
    # against the data: 9 more sessions of raw samples would be 79 MB; 1.2 MB measured
    assert large["peak"] - small["peak"] < 0.1 * 9 * SESSION_SAMPLES * 13 * 8


def main(argv: list[str]) -> None:
    """Print the memory figures at the given repeats (default 10 and 100)."""
    _warm_up()
    for repeat in map(int, argv or ["10", "100"]):
        t = time.perf_counter()
        m = measure_memory(repeat)
        print(f"{repeat:4d}x paper2018: {m['segments']:5d} segments, tracemalloc peak "
              f"{m['peak'] / 1e6:.2f} MB = working {m['working'] / 1e6:.2f} MB + retained "
              f"{m['retained'] / 1e6:.2f} MB ({time.perf_counter() - t:.0f} s)")


if __name__ == "__main__":
    main(sys.argv[1:])
