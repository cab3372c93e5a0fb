"""``sysid compare``: argparse and printing over the API."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sysid.analysis.compare import CompareResult
    from sysid.cli.output import Outputs


def add_parser(sub: argparse._SubParsersAction) -> None:
    from sysid.estimators import METHODS

    p = sub.add_parser("compare", help="every method on one session, side by side")
    p.add_argument("session", help="session NAME.csv (with NAME.json beside it)")
    p.add_argument("--methods", nargs="+", default=None, choices=list(METHODS), metavar="METHOD",
                   help="methods to run: " + ", ".join(METHODS)
                   + " (default: every method that imports)")
    p.add_argument("--rrd", default=None, help="write a rerun log of every method's "
                   "convergence to this file")
    p.add_argument("--out-dir", default=".", help="where NAME.compare.md, .csv and .png go "
                   "(default: the working folder)")
    p.add_argument("--verbose", "-v", action="store_true",
                   help="also print the table of every parameter (it is in NAME.compare.md)")
    p.set_defaults(entry="sysid.cli.compare:run")


def run(args: argparse.Namespace) -> int:
    """``sysid compare SESSION [--methods ...] [--rrd LOG] [--out-dir DIR] [--verbose]``."""
    from sysid.analysis.compare import run_compare
    from sysid.cli.output import Outputs, here
    from sysid.io.atomic import output_dir

    outputs = Outputs()
    out_dir = output_dir(args.out_dir)
    for suffix in (".compare.md", ".compare.csv", ".compare.png"):
        outputs.check(out_dir / here(args.session, suffix))
    if args.rrd:
        outputs.check(args.rrd)
    result = run_compare(args.session, args.methods,
                         observe=rerun_factory(args.rrd) if args.rrd else None)
    result.write(out_dir)
    print_result(result, outputs, args.verbose, args.rrd)
    return 0 if any(r.error is None for r in result.runs) else 1


def print_result(result: CompareResult, outputs: Outputs, verbose: bool,
                 rrd: str | None = None) -> None:
    """The answer first (one line per method), then the files; the table of every parameter
    with ``verbose``."""
    against = "against the truth" if result.truth is not None else "no truth: estimates only"
    print(f"{result.session}: {result.duration_s:.0f} s of data, {len(result.runs)} methods; "
          f"{against}")
    print(result.summary())
    if verbose:
        print()
        print(result.format())
    files = list(result.files.values()) + ([rrd] if rrd else [])
    print("wrote " + outputs.said(*files)
          + ("" if verbose else f" (the table of every parameter: {result.files['markdown']}, "
             "or --verbose)"))


def rerun_factory(rrd: str):
    """The ``ObserverFactory`` of a rerun log at ``rrd`` (one observer per method)."""
    from functools import partial

    from sysid.viz.logger import RunLogger

    return partial(RunLogger, rrd)
