"""Batch (norm-exact) against the streaming estimators (the EKF, the factor graph and its
incremental variant) on one simulated paper2018 session and over a small Monte Carlo:
estimates, sigmas, agreement in the batch's sigma units, time.

    python examples/batch_vs_filter.py            # one session + 20 runs on 2 Dask workers
    python examples/batch_vs_filter.py --quick

Writes ``batch_vs_filter.md`` and ``.png``, the session (``batch_vs_filter.csv`` with its
sidecar and truth), its comparison (``batch_vs_filter.compare.md/.csv/.png``) and the trials
(``batch_vs_filter.parquet``) to ``--out-dir``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from sysid.analysis.compare import GYRO_MATRIX, CompareResult, available_methods, run_compare
from sysid.analysis.montecarlo import (
    Columns,
    MonteCarloResult,
    Scenario,
    client_for,
    run_montecarlo,
)
from sysid.cli.montecarlo import add_run_arguments, runs_of
from sysid.estimators import NORM_METHODS
from sysid.io.atomic import atomic_open, atomic_write_text, output_dir
from sysid.io.calibration import PARAMETERS, SENSOR_PARAMETERS, Calibration
from sysid.io.session import write_session

BATCH = "norm-exact"
FILTERS = ("ekf", "graph", "graph-incremental")
PARAMS = (*SENSOR_PARAMETERS, *GYRO_MATRIX)
UNITS = dict(PARAMETERS)


def simulate_session(path: Path, seed: int) -> None:
    sim = Scenario().simulator(np.random.default_rng(seed))
    e = sim.turntable.errors
    truth = Calibration.from_truth(sim.truth, sim.meta.gravity_mps2, (e.tilt_x0, e.tilt_y0),
                                   seed=seed, plan=sim.plan.name)
    write_session(path, sim.meta, sim.chunks(), truth=truth.to_document())


def session_table(cmp: CompareResult, filters: list[str]) -> str:
    """One session: the batch estimate and sigma; per filter (estimate - batch) / batch sigma
    and the ratio of the sigmas."""
    rows = {(r["method"], r["parameter"]): r for r in cmp.rows()}
    head = ["parameter", "unit", f"{BATCH} value", f"{BATCH} sigma"]
    for f in filters:
        head += [f"{f} - {BATCH} (sigma)", f"{f} sigma / {BATCH} sigma"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for n in PARAMS:
        b = rows[(BATCH, n)]
        cells = [f"`{n}`", UNITS[n], f"{b['value']:.7g}", _e(b["sigma"])]
        for f in filters:
            r = rows[(f, n)]
            cells += [_f((r["value"] - b["value"]) / b["sigma"]), _r(r["sigma"] / b["sigma"])]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "| method | time (estimator) | multiple of real time | notes |",
              "|---|---|---|---|"]
    for run in cmp.runs:
        lines.append(f"| {run.method} | {run.seconds:.3f} s | "
                     f"{cmp.duration_s / run.seconds:,.0f}x | {run.notes or '-'} |")
    return "\n".join(lines)


def _e(x: float) -> str:
    return f"{x:.2e}" if math.isfinite(x) else "-"


def _f(x: float) -> str:
    return f"{x:+.1e}" if math.isfinite(x) else "-"


def _r(x: float) -> str:
    return f"{x:.4f}" if math.isfinite(x) else "-"


def agreement(table: Columns, method: str) -> dict[str, tuple[float, float]]:
    """Per parameter over the trials: RMS and max |(method - batch) / batch sigma|."""
    out = {}
    for n in PARAMS:
        sel_b = (table["method"] == BATCH) & (table["parameter"] == n)
        sel_f = (table["method"] == method) & (table["parameter"] == n)
        d = (table["estimate"][sel_f] - table["estimate"][sel_b]) / table["sigma"][sel_b]
        d = d[np.isfinite(d)]
        out[n] = ((float(np.sqrt(np.mean(d**2))), float(np.max(np.abs(d)))) if len(d)
                  else (math.nan, math.nan))
    return out


def monte_carlo_table(res: MonteCarloResult, filters: list[str]) -> str:
    s = res.summary()
    head = ["parameter", "CRB", *[f"{m} RMS (/CRB)" for m in res.methods]]
    head += [f"{f} - {BATCH}: RMS, max (sigma)" for f in filters]
    agree = {f: agreement(res.table, f) for f in filters}
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for n in PARAMS:
        crb = res.bounds[0].get(n, math.nan)
        cells = [f"`{n}`", _e(crb)]
        for m in res.methods:
            r = s.get(0, m, n)
            cells.append(_e(r["rms"]) + (f" ({r['rms_over_crb']:.2f})"
                                         if math.isfinite(r["rms_over_crb"]) else ""))
        cells += [f"{agree[f][n][0]:.1e}, {agree[f][n][1]:.1e}" for f in filters]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "| method | mean NEES (95% interval) | error / own sigma, RMS over the 18 "
              "sensor parameters | time per trial |", "|---|---|---|---|"]
    for m in res.methods:
        ne = s.get_nees(0, m)
        z = [s.get(0, m, n)["z_rms"] for n in SENSOR_PARAMETERS]
        t = s.get(0, m, PARAMS[0])["time_s"]
        lines.append(f"| {m} | {ne['mean']:.3g} ([{ne['lo']:.3g}, {ne['hi']:.3g}]) | "
                     f"{np.sqrt(np.nanmean(np.square(z))):.3f} | {t * 1e3:.1f} ms |")
    return "\n".join(lines)


def plot(cmp: CompareResult, res: MonteCarloResult, filters: list[str], path: Path) -> None:
    """Per parameter: each filter's difference from the batch in batch sigmas (one session,
    markers) and its RMS over the Monte Carlo (bars)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = {(r["method"], r["parameter"]): r for r in cmp.rows()}
    x = np.arange(len(PARAMS))
    width = 0.8 / max(len(filters), 1)
    fig, ax = plt.subplots(figsize=(15, 4.5))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, f in enumerate(filters):
        off = x + (j - len(filters) / 2 + 0.5) * width
        agree = agreement(res.table, f)
        ax.bar(off, [agree[n][0] for n in PARAMS], width, color=colors[j], alpha=0.5,
               label=f"{f}: RMS over {res.runs} runs")
        one = [(rows[(f, n)]["value"] - rows[(BATCH, n)]["value"]) / rows[(BATCH, n)]["sigma"]
               for n in PARAMS]
        ax.plot(off, np.abs(one), "o", color=colors[j], ms=4, label=f"{f}: one session")
    ax.set_yscale("log")
    ax.set_xticks(x)
    ax.set_xticklabels(PARAMS, rotation=60, fontsize=8)
    ax.set_ylabel(f"|estimate - {BATCH}| / {BATCH} sigma")
    if filters:
        ax.legend(fontsize=8, ncol=2)
    fig.suptitle(f"Streaming estimators against the batch solution ({BATCH})")
    fig.tight_layout()
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_arguments(parser, runs=20, quick_runs=2)
    args = parser.parse_args(argv)
    runs = runs_of(args)
    out = output_dir(args.out_dir)
    if args.methods is None:
        wanted, skipped = available_methods(None, NORM_METHODS)
        methods = [m for m in (BATCH, *FILTERS) if m in wanted]
        skipped = {k: v for k, v in skipped.items() if k in FILTERS}
    else:
        methods, skipped = available_methods(args.methods, NORM_METHODS)
    if BATCH not in methods:
        methods.insert(0, BATCH)
    filters = [m for m in methods if m != BATCH]
    session = out / "batch_vs_filter.csv"
    simulate_session(session, args.seed)
    cmp = run_compare(session, methods, out_dir=out)
    with client_for(args.scheduler, args.workers) as client:
        res = run_montecarlo([Scenario()], runs, methods, args.seed, client)
    res.write(out / "batch_vs_filter.parquet")
    parts = ["# Batch vs streaming estimators (paper2018 scenario, 1' angular-position error)",
             f"## One session (seed {args.seed})",
             "Differences are in units of the batch's one-sigma; a sigma ratio of 1 means the "
             "streaming estimator reports the batch's uncertainty.", session_table(cmp, filters),
             f"## Monte Carlo, {runs} runs", monte_carlo_table(res, filters)]
    if skipped:
        parts.append("skipped (not importable yet): " + ", ".join(skipped))
    text = "\n\n".join(parts) + "\n"
    atomic_write_text(out / "batch_vs_filter.md", text)
    plot(cmp, res, filters, out / "batch_vs_filter.png")
    print(text)
    print(f"wrote {out / 'batch_vs_filter.md'}, {out / 'batch_vs_filter.png'}, "
          f"{cmp.files['markdown']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
