"""Factor-graph timings: the batch graph's solve on a paper2018 session, and the incremental
(iSAM2) graph's per-segment update time at the start and at the end of a 10x-long stream
(``load_plan("paper2018").repeated(10)``), with their ratio (bounded cost: it must stay below 2).

    python examples/benchmark_graph.py            # 10x stream, 20 batch solves
    python examples/benchmark_graph.py --quick    # 10x stream, 5 batch solves

A per-segment update is ``est.update(chunk)`` on a chunk that completes exactly one segment
(the stream cut at segment starts), so it includes the segment accumulator's work on that
segment's samples. "Start" and "end" are the means over the first and the last pass of the
plan (30 segments each: the same mix of dwells and rate runs). ``measure`` returns the rows;
``main`` prints them.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Iterator

import numpy as np

from sysid.estimators.graph import IncrementalGraphEstimator, calibrate_graph
from sysid.plans import load_plan
from sysid.segments import segment_stats
from sysid.simulate import paper2018_simulator
from sysid.stream import Chunk, concat_chunks


def segment_chunks(chunks: list[Chunk]) -> Iterator[Chunk]:
    """The stream re-cut so that each chunk starts where a segment starts (moves stay with the
    segment before them): feeding chunk k completes segment k - 1."""
    whole = concat_chunks(chunks)
    seg = whole.segment
    starts = np.flatnonzero((seg >= 0) & (np.diff(seg, prepend=-2) != 0))
    edges = [0, *starts[1:].tolist(), len(whole)]
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        yield whole[a:b]


def batch_seconds(seed: int, repeats: int) -> tuple[float, int]:
    """Median wall time of ``calibrate_graph`` (triads and unification) on one paper2018
    session, and its segment count."""
    sim = paper2018_simulator(np.random.default_rng(seed))
    segs = segment_stats(sim.chunks(), sim.meta.sample_rate_hz)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        calibrate_graph(segs, sim.meta)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), len(segs)


def update_seconds(seed: int, times: int = 10) -> tuple[list[float], int]:
    """Per-segment ``update`` wall times of the incremental graph on a ``times``-long stream,
    and the plan's length (segments per pass)."""
    plan = load_plan("paper2018").repeated(times)
    sim = paper2018_simulator(np.random.default_rng(seed), plan=plan)
    est = IncrementalGraphEstimator(sim.meta)
    out = []
    for chunk in segment_chunks(list(sim.chunks())):
        t0 = time.perf_counter()
        done = est.update(chunk)
        dt = time.perf_counter() - t0
        if done:
            out.append(dt)
    t0 = time.perf_counter()
    est.finish()
    out.append(time.perf_counter() - t0)
    return out, len(plan.steps) // times


def measure(quick: bool = False, seed: int = 0) -> list[tuple[str, str]]:
    """Rows (label, figure) of the graph benchmarks, all measured in this call."""
    t_batch, n_segs = batch_seconds(seed, 5 if quick else 20)
    upd, per_pass = update_seconds(seed)
    start, end = statistics.mean(upd[:per_pass]), statistics.mean(upd[-per_pass:])
    return [
        (f"graph batch solve, paper2018 session ({n_segs} segments)", f"{t_batch * 1e3:.1f} ms"),
        (f"graph-incremental update per segment, first {per_pass} of {len(upd)}",
         f"{start * 1e3:.2f} ms"),
        (f"graph-incremental update per segment, last {per_pass} of {len(upd)}",
         f"{end * 1e3:.2f} ms"),
        ("graph-incremental end / start ratio (must stay below 2)", f"{end / start:.2f}"),
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer batch repeats")
    ap.add_argument("--seed", type=int, default=0, help="simulation seed")
    args = ap.parse_args(argv)
    rows = measure(args.quick, args.seed)
    width = max(len(label) for label, _ in rows)
    for label, figure in rows:
        print(f"{label:<{width}}  {figure}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
