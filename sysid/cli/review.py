"""``sysid review``: argparse and printing over the API."""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("review", help="open a rerun log, or summarise it without a display")
    p.add_argument("rrd", help="rerun log (.rrd) written by calibrate, compare or demo")
    p.add_argument("--summary", action="store_true", help="print the summary, never open a viewer")
    p.set_defaults(entry="sysid.cli.review:run")


def _has_display() -> bool:
    # macOS and Windows viewers need no X or Wayland server
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) \
        or sys.platform in ("darwin", "win32")


def run(args: argparse.Namespace) -> int:
    """``sysid review LOG.rrd [--summary]``: open the viewer when there is a display, else say
    so and print the summary. A missing or unreadable file raises (the CLI exits 2)."""
    from sysid.viz.logger import format_summary, summarize_rrd

    summary = summarize_rrd(args.rrd)
    if args.summary:
        print(format_summary(summary))
        return 0
    if not _has_display():
        print(f"no display (DISPLAY and WAYLAND_DISPLAY are unset): cannot open the viewer; "
              f"summary of {args.rrd}:")
        print(format_summary(summary))
        return 0
    exe = shutil.which("rerun")
    cmd = [exe] if exe else [sys.executable, "-m", "rerun"]
    return subprocess.run([*cmd, str(args.rrd)], check=False).returncode
