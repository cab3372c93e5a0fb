"""Table 4 of Dong et al. 2018 (calibration error vs the turntable's angular-position error,
1", 1', 10', 1 deg, 10 deg), extended to every parameter and every method, through the Monte
Carlo engine (a sweep over ``angle_error_arcsec``), with the figure and the accuracy checks.

    python examples/table4.py                 # 200 runs per point on 2 local Dask workers
    python examples/table4.py --quick         # 3 runs per point

Writes ``table4.md``, ``table4.png``, ``table4.parquet`` and ``table4.summary.md/.csv`` to
``--out-dir``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from sysid.analysis.compare import (
    GYRO_MATRIX,
    PAPER_TABLE3,
    PAPER_TABLE4,
    PAPER_TABLE4_ANGLES_ARCSEC,
    Check,
    available_methods,
    check_crb,
    check_gyro_matrix,
    check_table3,
    crb_factor,
    format_skipped,
)
from sysid.analysis.montecarlo import (
    MonteCarloResult,
    Scenario,
    Summary,
    client_for,
    run_montecarlo,
    sweep_points,
    write_summary,
)
from sysid.cli.montecarlo import add_run_arguments, runs_of
from sysid.estimators import NORM_METHODS
from sysid.io.atomic import atomic_open, atomic_write_text, output_dir
from sysid.io.calibration import PARAMETERS, SENSOR_PARAMETERS

PARAMS = (*SENSOR_PARAMETERS, *GYRO_MATRIX)
UNITS = dict(PARAMETERS)
LABELS = {1.0: '1"', 60.0: "1'", 600.0: "10'", 3600.0: "1°", 36000.0: "10°"}
PAPER_NAMES = {"accel.dKx": "ΔK_x^a", "gyro.by": "b_y^g (deg/h)"}


def _label(arcsec: float) -> str:
    return LABELS.get(arcsec, f'{arcsec:g}"')


def _trial0_true_minus_estimate(res: MonteCarloResult, point: int, method: str,
                                name: str) -> float:
    t = res.table
    k = ((t["point"] == point) & (t["trial"] == 0) & (t["method"] == method)
         & (t["parameter"] == name))
    return float(-t["error"][k][0])


def paper_layout(res: MonteCarloResult, s: Summary) -> str:
    """The paper's rows (dK_x^a, b_y^g; its printed one-run errors) with ours: trial 0's
    error in the paper's sign (true - estimate) and the RMS over all runs."""
    angles = [sc.angle_error_arcsec for sc in res.points]
    head = ["parameter", "method", *[_label(a) for a in angles]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, label in PAPER_NAMES.items():
        for paper_method, values in PAPER_TABLE4[name].items():
            by_angle = dict(zip(PAPER_TABLE4_ANGLES_ARCSEC, values, strict=True))
            lines.append(f"| {label} | paper: {paper_method} | " + " | ".join(
                f"{by_angle[a]:.4g}" if a in by_angle else "-" for a in angles) + " |")
        for m in res.methods:
            lines.append(f"| {label} | {m}: one run (true - estimate) | " + " | ".join(
                f"{_trial0_true_minus_estimate(res, p, m, name):.4g}"
                for p in range(len(angles))) + " |")
            lines.append(f"| {label} | {m}: RMS over {res.runs} runs | " + " | ".join(
                f"{s.get(p, m, name)['rms']:.4g}" for p in range(len(angles))) + " |")
    return "\n".join(lines)


def method_table(res: MonteCarloResult, s: Summary, method: str) -> str:
    """Every parameter: RMS error (and RMS / CRB) at each angular-position error."""
    angles = [sc.angle_error_arcsec for sc in res.points]
    head = ["parameter", "unit", *[_label(a) for a in angles]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for n in PARAMS:
        cells = []
        for p in range(len(angles)):
            r = s.get(p, method, n)
            c = f"{r['rms']:.2e}" if math.isfinite(r["rms"]) else "-"
            if math.isfinite(r["rms_over_crb"]):
                c += f" ({r['rms_over_crb']:.2f})"
            cells.append(c)
        lines.append(f"| `{n}` | {UNITS[n]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def crb_table(res: MonteCarloResult) -> str:
    angles = [sc.angle_error_arcsec for sc in res.points]
    lines = ["| parameter | unit | " + " | ".join(_label(a) for a in angles) + " |",
             "|---|---|" + "---|" * len(angles)]
    for n in SENSOR_PARAMETERS:
        lines.append(f"| `{n}` | {UNITS[n]} | "
                     + " | ".join(f"{b[n]:.2e}" for b in res.bounds) + " |")
    return "\n".join(lines)


def plot(res: MonteCarloResult, s: Summary, path: Path) -> None:
    """RMS error vs angular-position error, one panel per parameter, a line per method, the
    CRB dashed; the paper's printed |errors| for dK_x^a and b_y^g as markers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    angles = np.array([sc.angle_error_arcsec for sc in res.points])
    ncol = 6
    nrow = math.ceil(len(PARAMS) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.0 * ncol, 2.5 * nrow), squeeze=False)
    for ax, n in zip(axes.flat, PARAMS, strict=False):
        for m in res.methods:
            ax.plot(angles, [s.get(p, m, n)["rms"] for p in range(len(angles))], "o-", ms=3,
                    label=m)
        if n in SENSOR_PARAMETERS:
            ax.plot(angles, [b[n] for b in res.bounds], "k--", lw=1, label="CRB")
        for (pm, vals), mk in zip(PAPER_TABLE4.get(n, {}).items(), ("x", "+"), strict=False):
            ax.plot(PAPER_TABLE4_ANGLES_ARCSEC, np.abs(vals), mk, color="k", ms=7,
                    label=f"paper: {pm}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.minorticks_off()  # unreadable at this size, and most of the drawing time
        ax.set_title(f"{n} [{UNITS[n]}]", fontsize=9)
        ax.tick_params(labelsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("angular-position error (arcsec)", fontsize=8)
    axes.flat[0].legend(fontsize=6)
    fig.suptitle(f"Table 4 extended: RMS error over {res.runs} runs vs angular-position error")
    fig.tight_layout()
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_arguments(parser, runs=200, quick_runs=3)
    parser.add_argument("--angles-arcsec", type=float, nargs="+",
                        default=list(PAPER_TABLE4_ANGLES_ARCSEC),
                        help="angular-position errors to sweep (default: the paper's)")
    args = parser.parse_args(argv)
    runs = runs_of(args)
    out = output_dir(args.out_dir)
    methods, skipped = available_methods(args.methods, NORM_METHODS)
    points = sweep_points(Scenario(), "angle_error_arcsec", args.angles_arcsec)
    with client_for(args.scheduler, args.workers) as client:
        res = run_montecarlo(points, runs, methods, args.seed, client,
                             sweep="angle_error_arcsec")
    res.skipped = skipped
    res.write(out / "table4.parquet")
    write_summary(res, out / "table4.parquet")
    s = res.summary()
    # tolerances a check can meet at this many runs (wide in --quick, the targets at 200)
    factor = crb_factor(runs)
    checks = [check_crb(s, p, f"{_label(a)}, {runs} runs", factor=factor)
              for p, a in enumerate(args.angles_arcsec) if a <= 36000.0]
    checks.append(Check(f"RMS within {factor:.3g}x CRB at every angular-position error up to "
                        "10 deg",
                        all(c.passed for c in checks),
                        f"{sum(c.passed for c in checks)}/{len(checks)} points pass"))
    if 60.0 in args.angles_arcsec:
        p = args.angles_arcsec.index(60.0)
        checks += [check_gyro_matrix(s, p, res.table, f"1', {runs} runs"),
                   check_table3(s, p, f"1', {runs} runs", res.table,
                                factor=crb_factor(runs, len(PAPER_TABLE3), floor=1.0))]
    parts = ["# Table 4: calibration error vs angular-position error (paper2018 scenario)",
             "## The paper's layout (dK_x^a and b_y^g)",
             "The paper prints one run's error (true - estimate); ours: trial 0 in the same sign "
             "and the RMS over all runs.", paper_layout(res, s),
             "## Every parameter, every method: RMS error (RMS / CRB)"]
    for m in res.methods:
        parts += [f"### {m}", method_table(res, s, m)]
    parts += ["## Cramer-Rao bound (one sigma) at each point", crb_table(res),
              "## Checks (each fails the run when it fails)", "\n".join(c.line() for c in checks)]
    if skipped:
        parts.append(format_skipped(skipped))
    parts.append(f"{len(points) * runs} trials x {len(methods)} methods in {res.seconds:.1f} s "
                 + (f"on {res.workers} Dask workers" if res.workers else "serially"))
    text = "\n\n".join(parts) + "\n"
    atomic_write_text(out / "table4.md", text)
    plot(res, s, out / "table4.png")
    print(text)
    failed = [c for c in checks if not c.passed]
    print(f"wrote {out / 'table4.md'}, {out / 'table4.png'}, {out / 'table4.parquet'}")
    if failed:
        print(f"{len(failed)} check(s) failed: {'; '.join(c.name for c in failed)}",
              file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
