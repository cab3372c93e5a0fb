"""``sysid review``: argparse and printing over ``sysid.viz.review``."""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("review", help="open a rerun log, summarise it, or draw it as PNGs "
                       "without a display")
    p.add_argument("rrd", help="rerun log (.rrd) written by calibrate, compare or demo")
    p.add_argument("--summary", action="store_true",
                   help="print one line per estimator (within 3 sigma of the truth or not, "
                   "events), never open a viewer")
    p.add_argument("--verbose", "-v", action="store_true",
                   help="with --summary (or without a display): each estimator's final table "
                   "and every event")
    p.add_argument("--png", metavar="DIR", default=None,
                   help="draw the convergence (one PNG per parameter group, and summary.png) "
                   "into DIR with matplotlib, never open a viewer")
    p.set_defaults(entry="sysid.cli.review:run")


def _has_display() -> bool:
    # macOS and Windows viewers need no X or Wayland server
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) \
        or sys.platform in ("darwin", "win32")


def run(args: argparse.Namespace) -> int:
    """``sysid review LOG.rrd [--summary] [--png DIR]``: open the viewer when there is a
    display and neither option is given, else say so and print the summary. A missing or
    unreadable file raises (the CLI exits 2)."""
    from sysid.viz.review import format_summary, render_pngs, summarize_rrd

    summary = summarize_rrd(args.rrd)
    png = getattr(args, "png", None)
    if png:
        files = render_pngs(args.rrd, png)
        print(f"wrote {len(files)} figures to {png}: " + ", ".join(f.name for f in files))
    verbose = getattr(args, "verbose", False)
    if args.summary:
        print(format_summary(summary, detail=verbose))
    if png or args.summary:
        return 0
    if not _has_display():
        print(f"no display (DISPLAY and WAYLAND_DISPLAY are unset): cannot open the viewer; "
              f"summary of {args.rrd}:")
        print(format_summary(summary, detail=verbose))
        return 0
    exe = shutil.which("rerun")
    cmd = [exe] if exe else [sys.executable, "-m", "rerun"]
    return subprocess.run([*cmd, str(args.rrd)], check=False).returncode
