"""``sysid compare``: argparse and printing over the API."""

from __future__ import annotations

import argparse

from sysid.analysis.compare import run_compare


def cli_compare(args: argparse.Namespace) -> int:
    """``sysid compare SESSION [--methods ...] [--rrd LOG] [--out-dir DIR]``."""
    result = run_compare(args.session, args.methods, args.rrd, args.out_dir)
    return 0 if any(r.error is None for r in result.runs) else 1
