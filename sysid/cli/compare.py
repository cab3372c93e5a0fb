"""``sysid compare``: argparse and printing over the API."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sysid.analysis.compare import CompareResult


def add_parser(sub: argparse._SubParsersAction) -> None:
    from sysid.estimators import METHODS

    p = sub.add_parser("compare", help="every method on one session, side by side")
    p.add_argument("session", help="session NAME.csv (with NAME.json beside it)")
    p.add_argument("--methods", nargs="+", default=None, choices=list(METHODS), metavar="METHOD",
                   help="methods to run: " + ", ".join(METHODS)
                   + " (default: every method that imports)")
    p.add_argument("--rrd", default=None, help="write a rerun log of every method's "
                   "convergence to this file")
    p.add_argument("--out-dir", default=None, help="where the table and figure go "
                   "(default: beside the session)")
    p.set_defaults(entry="sysid.cli.compare:run")


def run(args: argparse.Namespace) -> int:
    """``sysid compare SESSION [--methods ...] [--rrd LOG] [--out-dir DIR]``."""
    from sysid.analysis.compare import run_compare

    result = run_compare(args.session, args.methods, args.out_dir,
                         observe=rerun_factory(args.rrd) if args.rrd else None)
    print_result(result)
    if args.rrd:
        print(f"wrote {args.rrd}")
    return 0 if any(r.error is None for r in result.runs) else 1


def print_result(result: CompareResult) -> None:
    """The comparison table and the files written."""
    print(result.format())
    print("wrote " + ", ".join(str(p) for p in result.files.values()))


def rerun_factory(rrd: str):
    """The ``ObserverFactory`` of a rerun log at ``rrd`` (one observer per method)."""
    from functools import partial

    from sysid.viz.logger import RunLogger

    return partial(RunLogger, rrd)
