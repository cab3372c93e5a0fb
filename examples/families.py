"""Both families of estimators on each other's sequences, at equal test time.

paper2018 (the paper's dwells and rate runs), PSINS's 19-position rotation sequence (psins19)
and the icosahedron's 12 dwells and rate runs (icosahedron12), their dwells stretched so that
every plan takes the same test time (psins19's), each calibrated by norm-exact and by the three
systematic methods over seeded sessions: per group (scale factor, misalignment, bias of each
triad) the RMS error over the runs against the Cramer-Rao bound of that method's family
(``sysid.analysis.bounds``), and the RMS error / sigma (1: the sigmas mean what they say).
The noise is PSINS's (ARW 0.001 deg/sqrt(h), VRW 10 ug/sqrt(Hz)), 100 Hz, latitude 34 deg,
PSINS's sensor errors, an ideal table, fractional pulses.

    python examples/families.py --runs 50 --workers 2      # about 20 min on 2 idle cores
    python examples/families.py --quick --runs 1           # a smoke run, about 1 min
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from sysid.analysis.bounds import BOUND_GROUPS, simulator_bounds, systematic_bounds
from sysid.estimators import SYSTEMATIC_METHODS, make_estimator
from sysid.estimators.runner import run_estimator
from sysid.io.atomic import atomic_write_text, output_dir
from sysid.io.calibration import Calibration
from sysid.model.errors import ConfigError, SysidError
from sysid.model.plans import Plan, load_plan
from sysid.stream.simulate import psins19_simulator

PLANS = ("paper2018", "psins19", "icosahedron12")
METHODS = ("norm-exact", "systematic-batch", "systematic-ekf", "systematic-graph")
NAMES = [n for _, _, names in BOUND_GROUPS for n in names]


def stretched(name: str, test_s: float) -> Plan:
    """The plan with its dwells (and a rotation sequence's rests) stretched to ``test_s`` of
    dwells, runs and turns in all."""
    plan = load_plan(name)
    fixed = sum(s.duration_s for s in plan.steps if s.mode == "rate")
    turns = sum(abs(s.angle_deg) / s.rate_dps for s in plan.steps if s.mode == "turn")
    dwells = [s for s in plan.steps if s.mode != "rate"]
    if test_s <= fixed + turns:
        raise ConfigError(f"{name}: its rate runs and turns alone take {fixed + turns:.0f} s, "
                          f"more than the test time {test_s:.0f} s")
    return plan.scaled(dwell_s=(test_s - fixed - turns) / len(dwells))


def trial(args: tuple[str, Plan, tuple[str, ...], int]) -> list[dict]:
    """One seeded session of ``plan``, each of ``methods``: a row per (method, parameter)."""
    name, plan, methods, seed = args
    sim = psins19_simulator(np.random.default_rng(seed), plan=plan)
    truth = Calibration.from_truth(sim.truth, sim.meta.gravity_mps2).values()
    rows = []
    for method in methods:
        t0 = time.perf_counter()
        try:
            cal = run_estimator(make_estimator(method, sim.meta), sim.chunks()).calibration
        except SysidError as exc:  # a method that cannot calibrate this plan: said per row
            rows += [{"plan": name, "seed": seed, "method": method, "parameter": n,
                      "error": np.nan, "sigma": np.nan, "seconds": time.perf_counter() - t0,
                      "status": f"refused: {str(exc)[:120]}"} for n in NAMES]
            continue
        v, s = cal.values(), cal.sigmas()
        rows += [{"plan": name, "seed": seed, "method": method, "parameter": n,
                  "error": v[n] - truth[n], "sigma": s[n], "seconds": time.perf_counter() - t0,
                  "status": "ok"} for n in NAMES]
    return rows


def bounds_of(plan: Plan) -> dict[str, dict[str, float]]:
    sim = psins19_simulator(np.random.default_rng(0), plan=plan)
    sysb = systematic_bounds(sim)
    return {"norm": simulator_bounds(sim), "systematic": sysb}


def table(rows: list[dict], bounds: dict[str, dict[str, dict[str, float]]],
          test_s: float, runs: int, methods: list[str]) -> str:
    out = [f"# Both families at equal test time ({test_s:.0f} s of dwells, runs and turns), "
           f"{runs} seeded runs each", "",
           "Per group: the RMS error over the group's three parameters and the runs (in the "
           "group's unit), then in brackets that RMS over the Cramer-Rao bound of the method's "
           "family and the RMS of error / sigma (1: the sigmas mean what they say); '-': the "
           "method refuses the plan (its family cannot see a group).", ""]
    for plan in bounds:
        out += [f"## {plan}", "", "| group | " + " | ".join(methods) + " |",
                "|---|" + "---|" * len(methods)]
        for label, unit, names in BOUND_GROUPS:
            cells = []
            for method in methods:
                fam = "systematic" if method in SYSTEMATIC_METHODS else "norm"
                sel = [r for r in rows if r["plan"] == plan and r["method"] == method
                       and r["parameter"] in names and r["status"] == "ok"]
                if not sel:
                    cells.append("-")
                    continue
                err = np.array([r["error"] for r in sel])
                sig = np.array([r["sigma"] for r in sel])
                crb = np.array([bounds[plan][fam][r["parameter"]] for r in sel])
                rms = np.sqrt(np.mean(err**2)) * unit
                ratio = np.sqrt(np.mean((err / crb) ** 2))
                z = np.sqrt(np.mean((err / sig) ** 2))
                cells.append(f"{rms:.3g} ({ratio:.2f}, {z:.2f})")
            out.append(f"| {label} | " + " | ".join(cells) + " |")
        secs = {m: np.mean([r["seconds"] for r in rows if r["plan"] == plan and r["method"] == m])
                for m in methods}
        out += ["", "seconds a run: " + ", ".join(f"{m} {s:.2f}" for m, s in secs.items()), ""]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=50, help="seeded runs per plan (default 50)")
    ap.add_argument("--workers", type=int, default=2,
                    help="worker processes (0: serial in this process; default 2)")
    ap.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    ap.add_argument("--quick", action="store_true",
                    help="every plan at 600 s of test time instead of psins19's")
    ap.add_argument("--plans", nargs="+", default=list(PLANS), choices=PLANS,
                    help="plans to run (default all)")
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS,
                    help="methods to run (default all)")
    ap.add_argument("--out-dir", default="families", help="where families.md and .csv go")
    args = ap.parse_args(argv)
    out = output_dir(args.out_dir)
    test_s = 600.0 if args.quick else sum(s.duration_s for s in load_plan("psins19").steps)
    plans = {name: stretched(name, test_s) for name in args.plans}
    jobs = [(name, plan, tuple(args.methods), args.seed + k) for name, plan in plans.items()
            for k in range(args.runs)]
    t0 = time.perf_counter()
    rows: list[dict] = []
    if args.workers:
        with ProcessPoolExecutor(args.workers) as pool:
            for k, part in enumerate(pool.map(trial, jobs), start=1):
                rows += part
                print(f"\r{k}/{len(jobs)} runs, {time.perf_counter() - t0:.0f} s", end="",
                      file=sys.stderr, flush=True)
        print(file=sys.stderr)
    else:
        for job in jobs:
            rows += trial(job)
    bounds = {name: bounds_of(plan) for name, plan in plans.items()}
    text = table(rows, bounds, test_s, args.runs, args.methods)
    atomic_write_text(out / "families.md", text + "\n")
    with open(out / "families.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(text)
    print(f"wrote {out / 'families.md'} and {out / 'families.csv'} "
          f"({len(jobs)} runs in {time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
