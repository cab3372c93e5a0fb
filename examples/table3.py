"""Table 3 of Dong et al. 2018 (SIMU calibration simulation results) with our numbers beside
the paper's: one run, then a Monte Carlo (default 200 runs) through the Monte Carlo engine,
every method side by side with the Cramer-Rao bound, the efficiencies and the accuracy checks.

    python examples/table3.py                 # 200 runs on 2 local Dask workers, tables in out/
    python examples/table3.py --quick         # 4 runs
    python examples/table3.py --speedup       # also: the same trials on 1 and on 2 workers

Writes ``table3.md`` (all tables and the checks), ``table3.png``, ``table3.parquet``
(every trial) and ``table3.summary.md/.csv`` (every parameter) to ``--out-dir``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from sysid.analysis.compare import (
    PAPER_TABLE3,
    available_methods,
    check_crb,
    check_gyro_matrix,
    check_table3,
    crb_factor,
    format_skipped,
    paper_error,
)
from sysid.analysis.montecarlo import (
    MonteCarloResult,
    Scenario,
    Summary,
    client_for,
    measure_speedup,
    run_montecarlo,
    write_summary,
)
from sysid.cli.montecarlo import add_run_arguments, runs_of
from sysid.estimators import NORM_METHODS
from sysid.io.atomic import atomic_open, atomic_write_text, output_dir
from sysid.io.calibration import SENSOR_PARAMETERS


def _decimals(printed: str) -> int:
    """The paper printed two more digits than the truth; ours get two more again."""
    return (len(printed.split(".")[1]) if "." in printed else 0) + 2


def one_run_table(res: MonteCarloResult) -> str:
    """Table 3's layout for trial 0: real value, the paper's two columns, ours per method."""
    t = res.table
    sel = (t["point"] == 0) & (t["trial"] == 0)
    head = ["parameter", "real value", "paper: norm observation", "paper: previous method",
            *res.methods]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, label, real, norm, prev in PAPER_TABLE3:
        d = _decimals(norm)
        cells = [label, real, norm, prev]
        for m in res.methods:
            k = sel & (t["method"] == m) & (t["parameter"] == name)
            v = float(t["estimate"][k][0])
            cells.append(f"{v:.{d}f}" if math.isfinite(v) else "-")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _rms_cell(r: dict) -> str:
    c = f"{r['rms']:.2e}" if math.isfinite(r["rms"]) else "-"
    return c + (f" ({r['rms_over_crb']:.2f})" if math.isfinite(r["rms_over_crb"]) else "")


def monte_carlo_table(res: MonteCarloResult, s: Summary, point: int = 0) -> str:
    """Per Table 3 row: the paper's errors (one run), the CRB, our RMS error per method."""
    head = ["parameter", "paper: norm observation abs. error", "paper: previous method abs. error",
            "CRB", *[f"{m} RMS (/CRB)" for m in res.methods]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, label, real, norm, prev in PAPER_TABLE3:
        crb = res.bounds[point].get(name, math.nan)
        cells = [label, f"{paper_error(norm, real):.2e}", f"{paper_error(prev, real):.2e}",
                 f"{crb:.2e}" if math.isfinite(crb) else "-"]
        cells += [_rms_cell(s.get(point, m, name)) for m in res.methods]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def efficiency_table(res: MonteCarloResult, s: Summary, point: int = 0) -> str:
    """Efficiency (CRB / RMS)^2 of every method for the 18 sensor parameters, and the NEES."""
    lines = ["| parameter | CRB | " + " | ".join(res.methods) + " |",
             "|---|---|" + "---|" * len(res.methods)]
    for n in SENSOR_PARAMETERS:
        effs = [s.get(point, m, n)["efficiency"] for m in res.methods]
        lines.append(f"| `{n}` | {res.bounds[point][n]:.2e} | "
                     + " | ".join(f"{e:.3f}" if math.isfinite(e) else "-" for e in effs) + " |")
    nees = [s.get_nees(point, m) for m in res.methods]
    lines.append("| mean NEES (18 dof; 95% interval "
                 f"[{nees[0]['lo']:.1f}, {nees[0]['hi']:.1f}]) | | "
                 + " | ".join(f"{r['mean']:.3g}" for r in nees) + " |")
    return "\n".join(lines)


def plot(res: MonteCarloResult, s: Summary, path: Path, point: int = 0) -> None:
    """Grouped bars (log scale) per Table 3 row: the paper's two errors, the CRB, our RMS."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = {"scale factor errors (1)": ("dK",), "gyro bias (deg/h)": ("gyro.b",),
              "accelerometer bias (g)": ("accel.b",), "misalignments (rad)": ("body.m", ".yx",
                                                                            ".zx", ".zy")}
    fig, axes = plt.subplots(1, len(groups), figsize=(19, 4.8),
                             gridspec_kw={"width_ratios": [6, 3, 3, 9]})
    series = ["paper: norm observation", "paper: previous method", "CRB", *res.methods]
    width = 0.8 / len(series)
    for ax, (title, keys) in zip(axes, groups.items(), strict=True):
        rows = [r for r in PAPER_TABLE3 if any(k in r[0] for k in keys)]
        x = np.arange(len(rows))
        for j, name in enumerate(series):
            vals = []
            for pname, _, real, norm, prev in rows:
                if j == 0:
                    vals.append(paper_error(norm, real))
                elif j == 1:
                    vals.append(paper_error(prev, real))
                elif j == 2:
                    vals.append(res.bounds[point].get(pname, np.nan))
                else:
                    vals.append(s.get(point, name, pname)["rms"])
            ax.bar(x + (j - len(series) / 2 + 0.5) * width, vals, width, label=name)
        ax.set_yscale("log")
        ax.set_xticks(x)
        ax.set_xticklabels([r[1].split(" ")[0] for r in rows], fontsize=8)
        ax.set_title(title, fontsize=10)
    axes[0].set_ylabel("error (paper: one run; ours: RMS)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(series), fontsize=8)
    fig.suptitle(f"Table 3: the paper's errors vs ours over {res.runs} runs "
                 f"(angular-position error {res.points[point].angle_error_arcsec:g}\")")
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=100)
    plt.close(fig)


def speedup_text(times: dict[int, list[float]]) -> str:
    """The 1-vs-2-worker timings; the ratio of the fastest runs (the least disturbed by other
    load on the machine) and of the totals."""
    def fmt(w: int) -> str:
        return ", ".join(f"{t:.1f}" for t in times[w])

    best = min(times[1]) / min(times[2])
    total = sum(times[1]) / sum(times[2])
    return ("## Dask scaling (the same trials, identical results every run)\n\n"
            f"1 worker: {fmt(1)} s; 2 workers: {fmt(2)} s (runs in the order 1, 2, 2, 1, ...; "
            f"cluster start-up excluded)\n\nspeedup with 2 workers: {best:.2f}x (fastest runs), "
            f"{total:.2f}x (totals); target >= 1.6x")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_arguments(parser, runs=200, quick_runs=4)
    parser.add_argument("--angle-error-arcsec", type=float, default=60.0,
                        help="half-width of the angular-position error (the paper: 1')")
    parser.add_argument("--speedup", action="store_true",
                        help="also run the same trials on 1 and on 2 local workers and report "
                        "the ratio")
    parser.add_argument("--speedup-repeats", type=int, default=2,
                        help="timed runs per cluster size, in alternating order (default 2)")
    args = parser.parse_args(argv)
    runs = runs_of(args)
    out = output_dir(args.out_dir)
    methods, skipped = available_methods(args.methods, NORM_METHODS)
    point = Scenario(angle_error_arcsec=args.angle_error_arcsec)
    with client_for(args.scheduler, args.workers) as client:
        res = run_montecarlo([point], runs, methods, args.seed, client)
    res.skipped = skipped
    res.write(out / "table3.parquet")
    write_summary(res, out / "table3.parquet")
    s = res.summary()
    label = f"{args.angle_error_arcsec:g}\" angular-position error, {runs} runs"
    # tolerances a check can meet at this many runs (wide in --quick, the targets at 200)
    checks = [check_crb(s, 0, label, factor=crb_factor(runs)),
              check_gyro_matrix(s, 0, res.table, label),
              check_table3(s, 0, label, res.table,
                           factor=crb_factor(runs, len(PAPER_TABLE3), floor=1.0))]
    parts = [f"# Table 3: SIMU calibration simulation results (paper2018 scenario, "
             f"{args.angle_error_arcsec:g}\" angular-position error)",
             "## One run (trial 0 of the Monte Carlo, seed "
             f"{args.seed}): estimates", one_run_table(res),
             f"## Monte Carlo, {runs} runs: RMS error (ours) beside the paper's one-run errors",
             "The CRB is the one-sigma Cramer-Rao bound of the norm observation for this plan "
             "and noise; (/CRB) is RMS / CRB.", monte_carlo_table(res, s),
             "## Efficiency (CRB / RMS)^2 of each method", efficiency_table(res, s),
             "## Checks (each fails the run when it fails)", "\n".join(c.line() for c in checks)]
    if skipped:
        parts.append(format_skipped(skipped))
    parts.append(f"{runs} trials x {len(methods)} methods in {res.seconds:.1f} s "
                 + (f"on {res.workers} Dask workers" if res.workers else "serially"))
    if args.speedup:
        parts.append(speedup_text(measure_speedup([point], runs, methods, args.seed, (1, 2),
                                                  args.speedup_repeats)))
    text = "\n\n".join(parts) + "\n"
    atomic_write_text(out / "table3.md", text)
    plot(res, s, out / "table3.png")
    print(text)
    failed = [c for c in checks if not c.passed]
    print(f"wrote {out / 'table3.md'}, {out / 'table3.png'}, {out / 'table3.parquet'}")
    if failed:
        print(f"{len(failed)} check(s) failed: {'; '.join(c.name for c in failed)}",
              file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
