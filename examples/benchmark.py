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
- the batch solver (``norm-exact``) from chunks in memory and from a session file.

Then the fast path's peak memory (tracemalloc) as the stream grows 1x -> 10x
(``Plan.repeated``). Each section is a function ``(Bench) -> list[Row]`` listed in
``SECTIONS``; add others (factor graph timings, logging overhead) the same way.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
import tracemalloc
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sysid.estimators import make_estimator
from sysid.estimators.ekf import EkfEstimator
from sysid.plans import Plan, load_plan
from sysid.session import iter_session, read_meta, write_session
from sysid.simulate import paper2018_simulator
from sysid.stream import Chunk, SessionMeta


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
    for times in (1, b.grow):
        plan = b.plan.repeated(times) if times > 1 else b.plan
        meta, chunks = simulate(plan, 1, b.chunk_size, fast_moves=b.plan.name == "quick")
        n = sum(len(c) for c in chunks)
        tracemalloc.start()
        est = EkfEstimator(meta)
        for c in chunks:
            est.update(c)
            est.state_vector()
        est.finish()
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


SECTIONS: list[Callable[[Bench], list[Row]]] = [throughput, memory]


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
    args = p.parse_args(argv)
    plan = quick_plan() if args.quick else load_plan(args.plan)
    repeats = args.repeats or (1 if args.quick else 3)
    meta, chunks = simulate(plan, args.seed, args.chunk, fast_moves=args.quick)
    with tempfile.TemporaryDirectory() as tmp:
        bench = Bench(plan, meta, chunks, args.chunk, repeats, Path(tmp))
        rows = [row for section in SECTIONS for row in section(bench)]
    print(f"plan {plan.name}: {bench.samples:,} samples at {meta.sample_rate_hz:g} Hz "
          f"({bench.samples / meta.sample_rate_hz:,.0f} s of data); best of {repeats}")
    print(format_table(rows, meta.sample_rate_hz))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
