"""Test plans compared at equal test time: the paper's icosahedron-12 (Table 1) against the
cube-octahedron 14 and the dodecahedron 20 (``plans/``), error per parameter with the Cramer-Rao
bound of each, through the Monte Carlo engine.

Equal test time: every plan gets the same total static dwell (split evenly over its static
positions) and the same total number of outer-axis revolutions at the same rate (split as evenly
as whole revolutions allow), so the noise density, the total averaging time and the rate are
the same; only the geometry differs.

    python examples/plans.py                  # 50 runs per plan on 2 local Dask workers
    python examples/plans.py --quick

Writes ``plans.md``, ``plans.png``, ``plans.parquet`` and ``plans.summary.md/.csv``.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from sysid.analysis.compare import GYRO_MATRIX, available_methods, format_skipped
from sysid.analysis.montecarlo import (
    MonteCarloResult,
    Scenario,
    Summary,
    client_for,
    format_summary,
    run_montecarlo,
    write_summary,
)
from sysid.cli.montecarlo import add_run_arguments, runs_of
from sysid.estimators import NORM_METHODS
from sysid.io.atomic import atomic_open, atomic_write_text, output_dir
from sysid.io.calibration import PARAMETERS, SENSOR_PARAMETERS
from sysid.model.plans import Plan, load_plan

PLANS = ("icosahedron12", "cube-octa14", "dodecahedron20")
PARAMS = (*SENSOR_PARAMETERS, *GYRO_MATRIX)
UNITS = dict(PARAMETERS)


def equal_time_plan(name: str, static_total_s: float, revolutions_total: int) -> Plan:
    """Plan ``name`` with ``static_total_s`` of static dwell split evenly over its positions and
    ``revolutions_total`` outer-axis revolutions over its rate runs (the first runs get one more
    when they do not divide evenly)."""
    plan = load_plan(name)
    n_static, n_rate = len(plan.static_steps), len(plan.rate_steps)
    base, extra = divmod(revolutions_total, n_rate)
    if base < 1:
        raise ValueError(f"plan {name}: {revolutions_total} revolutions for {n_rate} rate runs")
    steps, i = [], 0
    for s in plan.steps:
        if s.mode == "static":
            steps.append(replace(s, dwell_s=static_total_s / n_static))
        else:
            steps.append(replace(s, revolutions=base + (i < extra)))
            i += 1
    return Plan(plan.name, tuple(steps), plan.description, plan.source)


def durations(plan: Plan) -> tuple[float, float]:
    """(static dwell, rate-run time) in s."""
    return (sum(s.duration_s for s in plan.static_steps),
            sum(s.duration_s for s in plan.rate_steps))


def main_table(res: MonteCarloResult, s: Summary, method: str) -> str:
    """Per parameter and plan: the CRB and ``method``'s RMS error."""
    names = [p.plan_name for p in res.points]
    head = ["parameter", "unit", *[f"{n} CRB" for n in names], *[f"{n} RMS" for n in names]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for par in PARAMS:
        crb = [b.get(par, math.nan) for b in res.bounds]
        rms = [s.get(p, method, par)["rms"] for p in range(len(names))]
        lines.append(f"| `{par}` | {UNITS[par]} | "
                     + " | ".join(f"{x:.2e}" if math.isfinite(x) else "-" for x in crb + rms)
                     + " |")
    ratios = [_geomean([b[n] / res.bounds[0][n] for n in SENSOR_PARAMETERS]) for b in res.bounds]
    lines.append("| CRB geometric mean over the 18 sensor parameters, relative to "
                 f"{names[0]} | | " + " | ".join(f"{r:.3f}" for r in ratios)
                 + " |" * len(names))
    return "\n".join(lines)


def _geomean(x: list[float]) -> float:
    return float(np.exp(np.mean(np.log(x))))


def plot(res: MonteCarloResult, s: Summary, method: str, path: Path) -> None:
    """RMS error (bars) and CRB (markers) per parameter, relative to the first plan's CRB."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [p.plan_name for p in res.points]
    params = list(SENSOR_PARAMETERS)
    x = np.arange(len(params))
    width = 0.8 / len(names)
    fig, ax = plt.subplots(figsize=(15, 4.8))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    ref = res.bounds[0]
    for j, n in enumerate(names):
        off = x + (j - len(names) / 2 + 0.5) * width
        rms = [s.get(j, method, par)["rms"] / ref[par] for par in params]
        crb = [res.bounds[j][par] / ref[par] for par in params]
        ax.bar(off, rms, width, color=colors[j], alpha=0.6, label=f"{n}: {method} RMS")
        ax.plot(off, crb, "_", color=colors[j], ms=14, mew=2.5, label=f"{n}: CRB")
    ax.axhline(1.0, color="0.5", lw=0.8)
    ax.set_xticks(x)
    ax.set_xticklabels(params, rotation=60, fontsize=8)
    ax.set_ylabel(f"relative to the {names[0]} CRB")
    ax.legend(fontsize=8, ncol=len(names))
    st, rt = durations(res.points[0].plan)
    fig.suptitle(f"Plans at equal test time ({st:.0f} s static, {rt:.0f} s rate runs): "
                 f"RMS over {res.runs} runs and the CRB")
    fig.tight_layout()
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_arguments(parser, runs=50, quick_runs=3)
    parser.add_argument("--plans", nargs="+", default=list(PLANS))
    parser.add_argument("--static-total-s", type=float, default=None,
                        help="total static dwell per plan (default 120 s; 60 with --quick)")
    parser.add_argument("--revolutions-total", type=int, default=None,
                        help="total revolutions per plan (default 60; 20 with --quick)")
    parser.add_argument("--angle-error-arcsec", type=float, default=60.0)
    args = parser.parse_args(argv)
    runs = runs_of(args)
    static_total = args.static_total_s or (60.0 if args.quick else 120.0)
    revs = args.revolutions_total or (20 if args.quick else 60)
    out = output_dir(args.out_dir)
    methods, skipped = available_methods(args.methods, NORM_METHODS)
    main_method = "norm-exact" if "norm-exact" in methods else methods[0]
    points = [Scenario(plan=equal_time_plan(n, static_total, revs),
                       angle_error_arcsec=args.angle_error_arcsec) for n in args.plans]
    with client_for(args.scheduler, args.workers) as client:
        res = run_montecarlo(points, runs, methods, args.seed, client)
    res.skipped = skipped
    res.write(out / "plans.parquet")
    write_summary(res, out / "plans.parquet")
    s = res.summary()
    times = "\n".join(f"- {p.plan_name}: {len(p.plan.static_steps)} static positions of "
                      f"{p.plan.static_steps[0].dwell_s:.2f} s, {len(p.plan.rate_steps)} rate runs "
                      f"({sorted({r.revolutions for r in p.plan.rate_steps})} revolutions); "
                      "static {:.0f} s, rate {:.0f} s".format(*durations(p.plan)) for p in points)
    parts = [f"# Plans at equal test time ({runs} runs per plan, angular-position error "
             f"{args.angle_error_arcsec:g}\")", times,
             f"## CRB and {main_method} RMS error per parameter", main_table(res, s, main_method),
             "## Every method", format_summary(res, PARAMS)]
    if skipped:
        parts.append(format_skipped(skipped))
    parts.append(f"{len(points) * runs} trials x {len(methods)} methods in {res.seconds:.1f} s "
                 + (f"on {res.workers} Dask workers" if res.workers else "serially"))
    text = "\n\n".join(parts) + "\n"
    atomic_write_text(out / "plans.md", text)
    plot(res, s, main_method, out / "plans.png")
    print(text)
    print(f"wrote {out / 'plans.md'}, {out / 'plans.png'}, {out / 'plans.parquet'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
