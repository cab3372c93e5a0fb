"""Throughput and memory of the streaming estimators, measured side by side in one run.

    python examples/benchmark.py             # the paper2018 session: 84k samples, 14 min at 100 Hz
    python examples/benchmark.py --quick     # a tiny smoke run (CI)

Prints one table. Throughput is samples per second of the streaming part (update every chunk,
finish) and of the whole run (streaming + the final estimate, whose body-frame unification is
the same batch code for every EKF path), best of ``--repeats`` runs by the whole run, each
also as a multiple of real time at the session's sample rate:

- the EKF's filterpy per-sample path: the reference path (filterpy ``ExtendedKalmanFilter``)
  with a provisional estimate at every sample (``trace=True``);
- the EKF's fast path, with the same per-sample estimates vectorised over the chunk, and with an
  estimate at every chunk end only (``state_vector()``);
- the batch solvers (``norm-exact`` from chunks in memory and from a session file,
  ``norm-linear``, ``traditional``) and the factor graph (batch and iSAM2).

Then: where the time of a file -> norm-exact calibration goes (read, statistics, solve); the
iSAM2 per-segment update cost at the start and at the end of a 10x stream; the rerun logging
overhead; the live path (pipe -> estimates and a rerun gRPC stream per segment) as a multiple
of real time; the fast path's peak memory (tracemalloc) as the stream grows 1x -> 10x
(``Plan.repeated``); one Monte Carlo trial of every method (simulation, the shared pass, each
method) and what a 1,000-trial sweep costs on 2 workers; the whole-process CPU time of
``sysid calibrate-log`` on the Xsens recording (tests/data/xsens-mti, unpacked; a subprocess,
CPU from ``resource.getrusage`` of children); the figures the test suite leaves to this script
(``suite_figures``: the long-run memory, the connection waits); the systematic family on the
19-position sequence as a multiple of real time (``systematic``). Each section is a function
``(Bench) -> list[Row]`` listed in ``SECTIONS``.
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import os
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sysid.estimators import make_estimator
from sysid.estimators.norm.batch import calibrate_segments
from sysid.estimators.norm.ekf import EkfEstimator
from sysid.io.session import iter_session, read_meta, write_session
from sysid.model.chunk import Chunk, SessionMeta, concat_chunks
from sysid.model.plans import Plan, load_plan
from sysid.stream.segments import segment_stats
from sysid.stream.simulate import paper2018_simulator


@dataclass
class Row:
    """One line of the table. Throughput rows give samples and seconds; others a value."""

    section: str
    item: str
    samples: int | None = None
    stream_s: float | None = None
    estimate_s: float | None = None
    value: str = ""
    note: str = ""

    @property
    def seconds(self) -> float | None:
        if self.stream_s is None:
            return None
        return self.stream_s + (self.estimate_s or 0.0)


@dataclass
class Bench:
    """The sessions every section measures, simulated once (seeded)."""

    plan: Plan
    meta: SessionMeta
    chunks: list[Chunk]
    chunk_size: int
    repeats: int
    workdir: Path
    grow: int = 10
    _session: Path | None = field(default=None, repr=False)

    @property
    def samples(self) -> int:
        return sum(len(c) for c in self.chunks)

    @property
    def session_file(self) -> Path:
        """The same session written as NAME.csv + NAME.json (written on first use)."""
        if self._session is None:
            self._session = self.workdir / f"{self.plan.name}.csv"
            write_session(self._session, self.meta, self.chunks)
        return self._session


def simulate(plan: Plan, seed: int, chunk_size: int, fast_moves: bool) -> tuple[SessionMeta,
                                                                                 list[Chunk]]:
    moves = {"slew_rate_dps": 360.0, "slew_accel_dps2": 720.0, "settle_s": 0.1} if fast_moves \
        else {}
    sim = paper2018_simulator(np.random.default_rng(seed), plan=plan, **moves)
    return sim.meta, list(sim.chunks(chunk_size))


def quick_plan() -> Plan:
    """icosahedron12 with 1 s dwells and 90 deg/s rate runs: about 8,000 samples."""
    base = load_plan("icosahedron12")
    steps = tuple(dataclasses.replace(s, dwell_s=1.0) if s.mode == "static"
                  else dataclasses.replace(s, rate_dps=90.0) for s in base.steps)
    return Plan("quick", steps, base.description)


# -- timing -----------------------------------------------------------------------------------

def time_run(make: Callable[[], object], chunks: Callable[[], Iterable[Chunk]],
             per_chunk: Callable[[object], object] | None, repeats: int) -> tuple[float, float]:
    """Best (streaming seconds, final-estimate seconds) over ``repeats`` runs of a fresh
    estimator: update every chunk (then ``per_chunk(est)``), finish, estimate()."""
    best: tuple[float, float] | None = None
    for _ in range(repeats):
        est = make()
        t0 = time.perf_counter()
        for c in chunks():
            est.update(c)
            if per_chunk is not None:
                per_chunk(est)
        est.finish()
        t1 = time.perf_counter()
        est.estimate()
        t2 = time.perf_counter()
        if best is None or (t2 - t0) < sum(best):
            best = (t1 - t0, t2 - t1)
    return best


def throughput(b: Bench) -> list[Row]:
    """The EKF's two paths and the batch solver on the same session."""
    meta, sec = b.meta, "throughput"

    def in_memory() -> Iterable[Chunk]:
        return b.chunks

    def from_file() -> Iterable[Chunk]:
        return iter_session(b.session_file, b.chunk_size)

    cases = [
        ("EKF filterpy per-sample path (reference, trace=True)",
         lambda: EkfEstimator(meta, fast=False, trace=True), in_memory, None,
         "filterpy update on a copy at every sample"),
        ("EKF fast path, per-sample estimates (trace=True)",
         lambda: EkfEstimator(meta, trace=True), in_memory, None,
         "the same estimates, vectorised over each chunk"),
        ("EKF fast path, estimate at every chunk end",
         lambda: EkfEstimator(meta), in_memory, lambda e: e.state_vector(),
         f"chunks of {b.chunk_size}"),
        ("batch norm-exact, chunks in memory",
         lambda: make_estimator("norm-exact", meta), in_memory, None, "solved once at the end"),
        ("batch norm-exact, from the session file",
         lambda: make_estimator("norm-exact", read_meta(b.session_file)), from_file, None,
         "CSV read included"),
        ("EKF fast path, from the session file",
         lambda: EkfEstimator(read_meta(b.session_file)), from_file, None, "CSV read included"),
        ("batch norm-linear, chunks in memory",
         lambda: make_estimator("norm-linear", meta), in_memory, None, "the paper as printed"),
        ("batch traditional, chunks in memory",
         lambda: make_estimator("traditional", meta), in_memory, None, "commanded attitudes"),
        ("factor graph (batch LM), chunks in memory",
         lambda: make_estimator("graph", meta), in_memory, None, "solved once at the end"),
        ("factor graph incremental (iSAM2), chunks in memory",
         lambda: make_estimator("graph-incremental", meta), in_memory, None,
         "one iSAM2 update per segment"),
    ]
    rows = []
    for item, make, chunks, per_chunk, note in cases:
        stream_s, est_s = time_run(make, chunks, per_chunk, b.repeats)
        rows.append(Row(sec, item, b.samples, stream_s, est_s, note=note))
    ref, trace, ends = rows[0], rows[1], rows[2]
    for fast in (trace, ends):
        rows.append(Row("ratio", f"{fast.item.removeprefix('EKF ')} / filterpy path",
                        value=f"{ref.stream_s / fast.stream_s:.1f}x",
                        note=f"streaming; {ref.seconds / fast.seconds:.1f}x with the final "
                             "estimate"))
    return rows


def memory(b: Bench) -> list[Row]:
    """Peak traced memory of the fast path as the stream grows: while streaming (update and an
    estimate at every chunk end) and in the final estimate (whose batch frame unification works
    on all segments at once). The chunks are simulated before tracing starts."""
    rows, peaks = [], []

    def stream(meta: SessionMeta, chunks: list[Chunk]) -> EkfEstimator:
        est = EkfEstimator(meta)
        for c in chunks:
            est.update(c)
            est.state_vector()
        est.finish()
        return est

    stream(b.meta, b.chunks).estimate()  # untraced: first-call caches are not the stream's
    for times in (1, b.grow):
        plan = b.plan.repeated(times) if times > 1 else b.plan
        meta, chunks = simulate(plan, 1, b.chunk_size, fast_moves=b.plan.name == "quick")
        n = sum(len(c) for c in chunks)
        tracemalloc.start()
        est = stream(meta, chunks)
        stream_peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.reset_peak()
        est.estimate()
        final_peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        peaks.append((stream_peak, final_peak, len(est.segments)))
        note = f"{len(est.segments)} segments kept; chunks of {b.chunk_size}"
        rows.append(Row("peak memory", f"EKF fast path streaming, stream {times}x", n,
                        value=f"{stream_peak / 2**20:.2f} MiB", note=note))
        rows.append(Row("peak memory", f"EKF final estimate (body frame), stream {times}x", n,
                        value=f"{final_peak / 2**20:.2f} MiB", note="batch unification"))
        del chunks
    (s1, f1, n1), (s10, f10, n10) = peaks
    rows.append(Row("peak memory", f"growth {b.grow}x / 1x, streaming", value=f"{s10 / s1:.2f}x",
                    note=f"the kept segment list: {(s10 - s1) / (n10 - n1) / 1024:.1f} KiB per "
                         "segment; nothing per sample"))
    rows.append(Row("peak memory", f"growth {b.grow}x / 1x, final estimate",
                    value=f"{f10 / f1:.2f}x", note="the unification's covariances over all "
                                                    "segments"))
    return rows


def read_solve(b: Bench) -> list[Row]:
    """norm-exact from the session file, imports excluded: where the time goes (reading the CSV,
    the segment statistics, the solve) and the whole as a multiple of the session's duration."""
    best = None
    for _ in range(b.repeats):
        t0 = time.perf_counter()
        meta = read_meta(b.session_file)
        chunks = list(iter_session(b.session_file, b.chunk_size))
        t1 = time.perf_counter()
        segs = segment_stats(chunks, meta.sample_rate_hz)
        t2 = time.perf_counter()
        calibrate_segments(segs, meta, "norm-exact")
        t3 = time.perf_counter()
        split = (t1 - t0, t2 - t1, t3 - t2)
        if best is None or sum(split) < sum(best):
            best = split
    duration = b.samples / b.meta.sample_rate_hz
    rows = [Row("file -> norm-exact", f"{what}", value=f"{sec * 1e3:.1f} ms",
                note=f"{sec / sum(best):.0%} of the total")
            for what, sec in zip(("read the CSV", "segment statistics", "solve"), best,
                                 strict=True)]
    rows.append(Row("file -> norm-exact", "session duration / calibration time",
                    value=f"{duration / sum(best):,.0f}x", note="target >= 1000x"))
    return rows


def logging_overhead(b: Bench) -> list[Row]:
    """norm-exact with and without a rerun log (an estimate at every segment end, batched
    ``send_columns``, blueprint, atomic write), alternated, best of the repeats."""
    from sysid.estimators.runner import run_estimator
    from sysid.viz.logger import RunLogger

    def run(log: bool) -> float:
        est = make_estimator("norm-exact", b.meta)
        t0 = time.perf_counter()
        if log:
            logger = RunLogger(b.workdir / "bench.rrd", meta=b.meta)
            obs = logger.observer("norm-exact")
            res = run_estimator(est, b.chunks, on_segment=obs.on_segment, on_chunk=obs.on_chunk)
            obs.finish(est, res.calibration)
            logger.close()
        else:
            run_estimator(est, b.chunks)
        return time.perf_counter() - t0

    plain, logged = [], []
    for _ in range(b.repeats):
        plain.append(run(False))
        logged.append(run(True))
    return [Row("rerun logging", "norm-exact without / with a log",
                value=f"{min(plain) * 1e3:.0f} / {min(logged) * 1e3:.0f} ms"),
            Row("rerun logging", "overhead ratio (with / without)",
                value=f"{min(logged) / min(plain):.2f}x", note="same estimator, same chunks")]


class _Pipe:
    """The session file's bytes handed out ``piece`` bytes per ``read1``, as a pipe would."""

    def __init__(self, data: bytes, piece: int = 1 << 16) -> None:
        self.data, self.pos, self.piece = data, 0, piece

    def read1(self, n: int) -> bytes:
        out = self.data[self.pos:self.pos + min(n, self.piece)]
        self.pos += len(out)
        return out


def live_path(b: Bench) -> list[Row]:
    """The live path of ``sysid calibrate - --estimates F --rerun-connect URL --rrd F``: session
    CSV bytes through the live reader (64 kB reads), norm-exact with the estimate after every
    segment (body frame included) to a JSON-lines file and to a rerun gRPC server in this
    process (one batch per entity per segment), and the .rrd written at the end."""
    import rerun as rr

    from sysid.estimators.runner import run_estimator
    from sysid.stream.source import iter_lines
    from sysid.viz.live import EstimatesWriter, SegmentTap
    from sysid.viz.logger import RunLogger

    data = b.session_file.read_bytes()
    server = rr.RecordingStream("sysid-bench-viewer")
    url = server.serve_grpc(grpc_port=_free_port())
    times = []
    for _ in range(b.repeats):
        t0 = time.perf_counter()
        logger = RunLogger(b.workdir / "live.rrd", meta=b.meta, connect=url)
        obs = logger.observer("norm-exact")
        est = make_estimator("norm-exact", b.meta)
        with open(b.workdir / "live.jsonl", "w") as f:
            tap = SegmentTap([EstimatesWriter(f), obs.record])
            res = run_estimator(est, iter_lines(_Pipe(data), "<pipe>"), on_segment=tap,
                                on_chunk=obs.on_chunk)
        obs.finish(est, res.calibration)
        logger.close()
        times.append(time.perf_counter() - t0)
    server.disconnect()
    duration = b.samples / b.meta.sample_rate_hz
    return [Row("live path", "pipe -> norm-exact -> estimates + rerun gRPC + .rrd",
                samples=b.samples, stream_s=min(times)),
            Row("live path", "session duration / live-path time",
                value=f"{duration / min(times):,.0f}x", note="target >= 100x")]


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def segment_chunks(chunks: list[Chunk]) -> Iterator[Chunk]:
    """The stream re-cut so that each chunk starts where a segment starts (moves stay with the
    segment before them): feeding chunk k completes segment k - 1."""
    whole = concat_chunks(chunks)
    starts = np.flatnonzero((whole.segment >= 0) & (np.diff(whole.segment, prepend=-2) != 0))
    edges = [0, *starts[1:].tolist(), len(whole)]
    for a, c in zip(edges[:-1], edges[1:], strict=True):
        yield whole[a:c]


def isam2_cost(b: Bench) -> list[Row]:
    """The incremental graph's per-segment update time over the first and the last pass of a
    stream ``b.grow`` times the plan (bounded cost: the ratio must stay below 2)."""
    meta, chunks = simulate(b.plan.repeated(b.grow), 2, b.chunk_size,
                            fast_moves=b.plan.name == "quick")
    est = make_estimator("graph-incremental", meta)
    times = []
    for chunk in segment_chunks(chunks):
        t0 = time.perf_counter()
        done = est.update(chunk)
        if done:
            times.append(time.perf_counter() - t0)
    per_pass = len(b.plan.steps)
    start, end = np.mean(times[:per_pass]), np.mean(times[-per_pass:])
    return [Row("iSAM2 update", f"per segment, first {per_pass} of {len(times)}",
                value=f"{start * 1e3:.2f} ms"),
            Row("iSAM2 update", f"per segment, last {per_pass} of {len(times)}",
                value=f"{end * 1e3:.2f} ms"),
            Row("iSAM2 update", "end / start", value=f"{end / start:.2f}x",
                note="must stay below 2")]


def montecarlo_trial(b: Bench) -> list[Row]:
    """One Monte Carlo trial of every method on the plan's session, serial, as
    ``montecarlo.run_trial`` runs it: simulate, one shared pass (guard and segment statistics),
    each method on the shared segments. Median over ``max(3, repeats)`` trials after a warm-up,
    wall and CPU time; the cost of a 1,000-trial sweep on 2 workers follows. Then one trial
    through the CLI (``sysid montecarlo --workers 0``, the default methods: 12 trials against
    2, the difference over 10, so that start-up and imports cancel; not with ``--quick``)."""
    from sysid.analysis.compare import available_methods
    from sysid.analysis.montecarlo import Scenario, TrialSpec, run_trial
    from sysid.estimators import NORM_METHODS

    methods = tuple(available_methods(None, NORM_METHODS)[0])
    sc = Scenario(plan=b.plan)
    run_trial(TrialSpec(0, 0, 999, sc, methods))  # imports, caches
    wall, cpu, parts = [], [], []
    for i in range(max(3, b.repeats)):
        t0, c0 = time.perf_counter(), time.process_time()
        table = run_trial(TrialSpec(0, 0, i, sc, methods))
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        first = table["parameter"] == table["parameter"][0]
        parts.append({"simulation + shared pass": float(table["pass_s"][0])}
                     | dict(zip(table["method"][first], table["time_s"][first], strict=True)))
    t = float(np.median(wall))
    rows = [Row("Monte Carlo trial", f"{len(methods)} methods, serial, wall", b.samples,
                value=f"{t:.3f} s", note="target <= 0.25 s"),
            Row("Monte Carlo trial", "the same, CPU", value=f"{np.median(cpu):.3f} s"),
            Row("Monte Carlo trial", "1,000-trial sweep on 2 workers",
                value=f"{1000 * t / 2 / 60:.1f} min", note="1,000 x wall / 2")]
    for name in parts[0]:
        rows.append(Row("Monte Carlo trial", f"  of which {name}",
                        value=f"{np.median([p[name] for p in parts]) * 1e3:.1f} ms",
                        note="wall" if name == "simulation + shared pass" else
                        "wall, its segments and final estimate"))
    if b.plan.name == "quick":
        return rows
    mc = [*SYSID, "montecarlo", "--workers", "0", "--plan", b.plan.name, "--out",
          str(b.workdir / "mc.parquet")]
    few, many = (_child_cpu([*mc, "--runs", str(n)], b.workdir) for n in (2, 12))
    rows.append(Row("Monte Carlo trial", f"through the CLI ({', '.join(methods)})",
                    value=f"{(many[0] - few[0]) / 10:.3f} s wall, "
                          f"{(many[1] - few[1]) / 10:.3f} s CPU",
                    note="(12 trials - 2 trials) / 10, serial; target <= 0.2 s"))
    return rows


#: the real recording ``calibrate_log_cpu`` runs (shipped with the tests)
XSENS = Path(__file__).resolve().parents[1] / "tests" / "data" / "xsens-mti"


def calibrate_log_cpu(b: Bench) -> list[Row]:
    """Whole-process CPU time (user + system: start-up, imports, reading, detection, both fits,
    the document) of ``sysid calibrate-log --counts`` on the Xsens recording, best of the
    repeats (one run with --quick); the C++ IMU-TK tool takes 0.65 s on the same file."""
    if not XSENS.is_dir():
        return [Row("calibrate-log", "Xsens MTi, whole process", value="-",
                    note=f"skipped: {XSENS} not found")]
    paths = []
    for name in ("xsens_acc.txt", "xsens_gyro.txt"):
        paths.append(b.workdir / name)
        paths[-1].write_bytes(gzip.decompress((XSENS / f"{name}.gz").read_bytes()))
    cmd = [sys.executable, "-m", "sysid", "calibrate-log", "--accel", str(paths[0]), "--gyro",
           str(paths[1]), "--counts", "--out", str(b.workdir / "xsens.cal.json")]
    best = None
    for _ in range(1 if b.plan.name == "quick" else max(b.repeats, 3)):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        best = cpu if best is None else min(best, cpu)
    return [Row("calibrate-log", "Xsens MTi, whole process (51,175 samples)",
                value=f"{best:.2f} s CPU", note="target <= 0.65 s (the C++ tool, same file)")]


def systematic(b: Bench) -> list[Row]:
    """The systematic family on PSINS's 19-position sequence (988 s at 100 Hz, PSINS's noise;
    with --quick its rests shortened to 2 s), chunks in memory, one process: targets 100x real
    time for the EKF, 50x for the batch fit and the graphs (PSINS: 5.5 min of CPU for 982 s);
    then with the three extras (ka2, lever arms, time offset; with --quick the batch fit
    alone)."""
    from sysid.stream.simulate import psins19_extras, psins19_simulator, psins19_truth

    plan = load_plan("psins19")
    quick = b.repeats == 1 and b.samples < 20_000
    if quick:
        plan = plan.scaled(dwell_s=2.0)
    sim = psins19_simulator(np.random.default_rng(0), plan=plan)
    chunks = list(sim.chunks(b.chunk_size))
    g = sim.config.gravity
    sim_x = psins19_simulator(np.random.default_rng(0), plan=plan,
                              truth=psins19_truth(g, psins19_extras(g)))
    chunks_x = list(sim_x.chunks(b.chunk_size))
    n = sum(len(c) for c in chunks)
    targets = {"systematic-ekf": 100, "systematic-batch": 50, "systematic-graph": 50,
               "systematic-graph-incremental": 50}
    rows = []
    for extras, meta, cs in (((), sim.meta, chunks),
                             (("quadratic", "lever_arms", "time_offset"), sim_x.meta, chunks_x)):
        for method, target in targets.items():
            if quick and extras and method != "systematic-batch":
                continue
            stream_s, est_s = time_run(lambda m=method, e=extras, mt=meta: make_estimator(
                m, mt, extras=e), lambda c=cs: c, None, b.repeats)
            rows.append(Row("systematic", f"{method}{' + extras' if extras else ''}", n,
                            stream_s, est_s, note=f"target >= {target}x real time"))
    return rows


#: the test files whose figures ``suite_figures`` prints (the tests assert shapes only)
TESTS = Path(__file__).resolve().parents[1] / "tests"


def suite_figures(b: Bench) -> list[Row]:
    """The figures the test suite does not assert because they depend on the machine and the
    package versions: the long-run pipeline's memory (tests/test_longrun.py, guard + EKF +
    iSAM2 under tracemalloc at 1x and 10x paper2018, or 1x and ``b.grow`` x the quick plan's
    simulator), and the waits that end a live connection to a port nobody listens on and a Dask
    scheduler that does not answer (tests/test_live.py, tests/test_errors.py)."""
    import importlib.util
    import socket

    from sysid.analysis import montecarlo
    from sysid.model.errors import SysidError
    from sysid.stream import source

    spec = importlib.util.spec_from_file_location("tests_longrun", TESTS / "test_longrun.py")
    assert spec is not None and spec.loader is not None
    longrun = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(longrun)
    quick = b.plan.name == "quick"
    small_x, large_x = (1, 2) if quick else (1, 10)
    if not quick:
        longrun.measure_memory(1)  # imports and first-call caches are not the stream's
    small, large = longrun.measure_memory(small_x), longrun.measure_memory(large_x)
    per_segment = (large["retained"] - small["retained"]) / (large["segments"]
                                                             - small["segments"])
    rows = [Row("suite figures", f"long-run working memory {large_x}x / {small_x}x",
                value=f"{large['working'] / small['working']:.3f}x",
                note=f"{small['working'] / 2**20:.2f} -> {large['working'] / 2**20:.2f} MiB; "
                     "the test asserts 1/3 .. 3"),
            Row("suite figures", "long-run retained bytes per segment",
                value=f"{per_segment:,.0f} B", note="guard + EKF + iSAM2; the test asserts "
                                                    "< 1/10 of the raw samples (29 kB)"),
            Row("suite figures", f"long-run peak growth {large_x}x - {small_x}x",
                value=f"{(large['peak'] - small['peak']) / 2**20:.2f} MiB")]
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    for module, name, wait, run in (
            (source, "CONNECT_WAIT_S", 0.3,
             lambda: source.open_live(f"tcp://127.0.0.1:{port}")),
            (montecarlo, "CONNECT_TIMEOUT_S", 1.0,
             lambda: montecarlo.dask_client("tcp://127.0.0.1:1").__enter__())):
        saved = getattr(module, name)
        setattr(module, name, wait)
        t0 = time.perf_counter()
        try:
            run()
        except SysidError:
            pass
        finally:
            setattr(module, name, saved)
        rows.append(Row("suite figures", f"{module.__name__}.{name} = {wait:g} s: gave up after",
                        value=f"{time.perf_counter() - t0:.2f} s"))
    return rows


SYSID = [sys.executable, "-m", "sysid"]
#: A child's environment as an installed package runs: bytecode cached (an environment that
#: sets PYTHONDONTWRITEBYTECODE would recompile every sysid module on every start).
_CHILD_ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def _child_cpu(cmd: list[str], cwd: Path) -> tuple[float, float]:
    """(wall s, CPU s: user + system) of one subprocess run of ``cmd``."""
    before, t0 = resource.getrusage(resource.RUSAGE_CHILDREN), time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   cwd=cwd, env=_CHILD_ENV)
    wall, after = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def newcomer_paths(b: Bench) -> list[Row]:
    """What a user's commands cost whole-process, start-up and imports included: ``sysid
    calibrate FILE`` on the session file (median of ``max(3, repeats)`` runs, as a multiple of
    real time over the plan's dwells and runs and over the file's span), its import time alone
    (``python -X importtime``: the sum of the top-level imports, the largest) and the heavy
    modules it must not import. Wall and CPU (user + system of the child processes), after a
    first run that caches the bytecode."""
    quick = b.plan.name == "quick"
    session = b.session_file
    calibrate = [*SYSID, "calibrate", str(session), "--out", str(b.workdir / "np.json")]
    _child_cpu(calibrate, b.workdir)  # caches the bytecode
    runs = [_child_cpu(calibrate, b.workdir) for _ in range(1 if quick else max(3, b.repeats))]
    wall, cpu = (float(np.median([r[i] for r in runs])) for i in (0, 1))
    planned_s = sum(step.duration_s for step in b.plan.steps)
    span_s = b.samples / b.meta.sample_rate_hz
    imp = subprocess.run([sys.executable, "-X", "importtime", *calibrate[1:]], check=True,
                         capture_output=True, text=True, cwd=b.workdir, env=_CHILD_ENV).stderr
    # "import time: self | cumulative | name", the name indented by its depth
    cells = [line.split("|") for line in imp.splitlines() if line.startswith("import time:")
             and line.count("|") == 2 and line.split("|")[1].strip().isdigit()]
    top = [(int(c[1]), c[2].strip()) for c in cells if not c[2].startswith("  ")]
    loaded = {c[2].strip() for c in cells}
    heavy = [m for m in ("sysid.stream.simulate", "scipy", "pyarrow.compute", "pandas")
             if m in loaded]
    biggest = ", ".join(f"{name} {us / 1e6:.2f} s" for us, name in sorted(top)[-3:][::-1])
    rows = [Row("newcomer paths", f"sysid calibrate FILE, whole process ({b.plan.name})",
                value=f"{wall:.2f} s wall, {cpu:.2f} s CPU",
                note=f"{planned_s / wall:,.0f}x real time over the plan's {planned_s:.0f} s "
                     f"({span_s / wall:,.0f}x over the file's {span_s:.0f} s); "
                     "target >= 1,000x on paper2018"),
            Row("newcomer paths", "  of which imports (python -X importtime)",
                value=f"{sum(us for us, _ in top) / 1e6:.2f} s",
                note=f"largest: {biggest}; heavy modules imported: {', '.join(heavy) or 'none'}")]
    return rows


SECTIONS: list[Callable[[Bench], list[Row]]] = [throughput, read_solve, isam2_cost,
                                                logging_overhead, live_path, memory,
                                                calibrate_log_cpu, montecarlo_trial,
                                                systematic, suite_figures, newcomer_paths]


# -- the table --------------------------------------------------------------------------------

def _fmt(x: float | int | None, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def format_table(rows: list[Row], sample_rate_hz: float) -> str:
    """One table: throughput on the streaming part alone and with the final estimate."""
    head = ("section", "what", "samples", "stream s", "estimate s", "stream samples/s",
            "x real time", "all samples/s", "x real time", "value", "note")
    lines = []
    for r in rows:
        cells = [r.section, r.item, _fmt(r.samples, ","), _fmt(r.stream_s, ".3f"),
                 _fmt(r.estimate_s, ".3f")]
        for secs in (r.stream_s, r.seconds):
            rate = r.samples / secs if r.samples and secs else None
            cells += [_fmt(rate, ",.0f"), _fmt(rate / sample_rate_hz if rate else None, ",.0f")]
        lines.append((*cells, r.value or "-", r.note))
    widths = [max(len(h), *(len(line[i]) for line in lines)) for i, h in enumerate(head)]
    right = set(range(2, 10))

    def fmt(cells: tuple[str, ...]) -> str:
        return "  ".join(c.rjust(w) if i in right else c.ljust(w)
                         for i, (c, w) in enumerate(zip(cells, widths, strict=True))).rstrip()

    rule = "  ".join("-" * w for w in widths)
    return "\n".join([fmt(head), rule, *(fmt(line) for line in lines)])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="a tiny smoke run (CI)")
    p.add_argument("--plan", default="paper2018", help="plan name (default %(default)s)")
    p.add_argument("--chunk", type=int, default=10_000, help="samples per chunk")
    p.add_argument("--repeats", type=int, default=None, help="best of N runs (default 3, "
                   "1 with --quick)")
    p.add_argument("--seed", type=int, default=0)
    names = [f.__name__ for f in SECTIONS]
    p.add_argument("--only", nargs="+", choices=names, metavar="SECTION",
                   help=f"run these sections only ({', '.join(names)}; default all)")
    args = p.parse_args(argv)
    plan = quick_plan() if args.quick else load_plan(args.plan)
    repeats = args.repeats or (1 if args.quick else 3)
    meta, chunks = simulate(plan, args.seed, args.chunk, fast_moves=args.quick)
    with tempfile.TemporaryDirectory() as tmp:
        bench = Bench(plan, meta, chunks, args.chunk, repeats, Path(tmp))
        rows = [row for section in SECTIONS if not args.only or section.__name__ in args.only
                for row in section(bench)]
    print(f"plan {plan.name}: {bench.samples:,} samples at {meta.sample_rate_hz:g} Hz "
          f"({bench.samples / meta.sample_rate_hz:,.0f} s of data); best of {repeats}")
    print(format_table(rows, meta.sample_rate_hz))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
