"""``sysid montecarlo``: argparse and printing over the API."""

from __future__ import annotations

import argparse
import sys

#: What ``--sweep`` can vary (``sysid.analysis.montecarlo.Scenario`` fields; a test checks the
#: two lists agree, so that the help costs no import of numpy or dask).
SWEEPS = ("angle_error_arcsec", "accel_noise_g", "gyro_noise_dph", "dwell_s", "revolutions")


def add_parser(sub: argparse._SubParsersAction) -> None:
    from sysid.estimators import METHODS, NORM_METHODS

    p = sub.add_parser("montecarlo", help="seeded Monte Carlo trials and sweeps on dask")
    p.add_argument("--runs", type=int, default=50, help="seeded trials per sweep point")
    p.add_argument("--sweep", default=None, help="NAME=V1,V2,... with NAME one of "
                   + ", ".join(SWEEPS) + " (default: no sweep, one point at the plan's "
                   "settings: angular-position error 60 arcsec)")
    p.add_argument("--methods", nargs="+", default=None, choices=list(METHODS), metavar="METHOD",
                   help="methods to run: " + ", ".join(METHODS)
                   + " (default: the norm-observation family, "
                   + ", ".join(NORM_METHODS) + ")")
    p.add_argument("--scheduler", default=None, help="address of a dask.distributed scheduler "
                   "(default: a local cluster)")
    p.add_argument("--workers", type=int, default=None, help="local cluster workers (default: 2, "
                   "or serial without the distributed extra; 0: serial in this process)")
    p.add_argument("--seed", type=int, default=0, help="trial i of sweep point p draws from "
                   "numpy.random.default_rng([seed, p, i]) (default: 0)")
    p.add_argument("--plan", default="paper2018", help="plan name (sysid plan list) or a "
                   "TOML path")
    p.add_argument("--out", default="montecarlo.parquet", help="results table (Parquet); the "
                   "summary goes beside it as .summary.md and .summary.csv")
    p.add_argument("--verbose", "-v", action="store_true",
                   help="also print every parameter's RMS error against the Cramer-Rao bound "
                   "(it is in the .summary.md)")
    p.set_defaults(entry="sysid.cli.montecarlo:run")


def add_run_arguments(parser: argparse.ArgumentParser, runs: int, quick_runs: int) -> None:
    """The options every Monte Carlo example shares: size, seed, methods, where to run, where to
    write."""
    parser.add_argument("--runs", type=int, default=None,
                        help=f"trials per point (default {runs}; {quick_runs} with --quick)")
    parser.add_argument("--quick", action="store_true", help="a small, fast version")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first trial")
    parser.add_argument("--methods", nargs="+", default=None,
                        help="default: every method that imports")
    parser.add_argument("--workers", type=int, default=2,
                        help="local Dask workers (default 2; 0: serial in this process)")
    parser.add_argument("--scheduler", default=None, help="address of a Dask scheduler")
    parser.add_argument("--out-dir", default="out", help="where tables and figures go")
    parser.set_defaults(default_runs=(runs, quick_runs))


def runs_of(args: argparse.Namespace) -> int:
    """--runs, else the script's default for the chosen size."""
    runs, quick = args.default_runs
    return args.runs if args.runs is not None else (quick if args.quick else runs)


def run(args: argparse.Namespace) -> int:
    """``sysid montecarlo --runs N [--sweep NAME=V1,...] [--methods ...] [--scheduler ADDR]
    [--workers W] [--seed S] [--plan P] [--out FILE.parquet]``; ``--workers 0``: serial."""
    from sysid.analysis.compare import available_methods, format_skipped
    from sysid.analysis.montecarlo import (
        MonteCarloInterrupted,
        Scenario,
        client_for,
        distributed_installed,
        format_summary,
        parse_sweep,
        run_montecarlo,
        summary_paths,
        sweep_points,
        write_summary,
    )
    from sysid.cli.output import Outputs
    from sysid.estimators import NORM_METHODS
    from sysid.model.errors import Interrupted
    from sysid.model.plans import load_plan

    outputs = Outputs()
    outputs.check(args.out)
    for path in summary_paths(args.out):
        outputs.check(path)
    name, values = parse_sweep(args.sweep) if args.sweep else (None, [])
    points = sweep_points(Scenario(plan=args.plan), name, values)
    load_plan(args.plan)  # a bad plan name fails here, with its message
    names, skipped = available_methods(args.methods, NORM_METHODS)
    if skipped:
        print(format_skipped(skipped), file=sys.stderr)
    workers = args.workers
    if args.scheduler is None and workers is None and not distributed_installed():
        print("montecarlo: dask is not installed (pip install 'sysid[distributed]'): running "
              "the trials serially", file=sys.stderr)
        workers = 0  # the default falls back; an explicit count still needs the extra
    try:
        with client_for(args.scheduler, workers) as client:
            result = run_montecarlo(points, args.runs, names, args.seed, client, sweep=name)
    except MonteCarloInterrupted as stop:  # keep the finished trials
        if stop.partial is None:
            raise Interrupted(f"no trial: none of {stop.total} had finished") from None
        stop.partial.skipped = skipped
        stop.partial.write(args.out)
        md, cs = write_summary(stop.partial, args.out)
        raise Interrupted(f"the {stop.finished} finished trials of {stop.total} in {args.out}, "
                          f"{md}, {cs}") from None
    result.skipped = skipped
    result.write(args.out)
    md, cs = write_summary(result, args.out)
    where = "serially" if not result.workers else f"on {result.workers} Dask worker(s)"
    print(f"{len(points) * args.runs} trials in {result.seconds:.1f} s {where}; a method is "
          "consistent when its mean NEES lies in the 95% interval")
    verbose = getattr(args, "verbose", False)  # examples call run() with their own options
    print(format_summary(result, per_parameter=verbose).strip())
    print("wrote " + outputs.said(args.out, md, cs)
          + ("" if verbose else f" (every parameter's RMS error against the Cramer-Rao "
             f"bound: {md}, or --verbose)"))
    return 0
