"""``sysid report``: the calibration report, one self-contained printable HTML page
(sysid.io.report)."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="the calibration report: one printable HTML page",
                       description="One self-contained page a lab files with the unit: the "
                       "sensor and rig, plan and schedule, every parameter with its sigma "
                       "and bound, the fit checks, faults and how they were handled, what was "
                       "fixed or refused, and the residual and convergence figures.")
    p.add_argument("calibration", metavar="CAL.json", help="sysid-calibration/1 document")
    p.add_argument("--session", default=None, metavar="NAME.csv",
                   help="the session it was calibrated from (default: the one the document "
                   "names, diagnostics.session, when that file is there): the rig, plan, "
                   "residuals and convergence come from it")
    p.add_argument("--out", default=None, help="the page (default: CAL.html in the working "
                   "folder)")
    p.set_defaults(entry="sysid.cli.report:run")


def run(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    from sysid.cli.output import Outputs, here
    from sysid.io.exports import read_json
    from sysid.io.report import collect, write_report

    src = Path(args.calibration)
    outputs = Outputs()
    out = outputs.check(args.out or here(src, ".html"))
    session = args.session
    if session is None:
        named = read_json(src, "calibration document").get("diagnostics", {}).get("session")
        if isinstance(named, str) and Path(named).is_file():
            session = named
    t0 = time.perf_counter()
    r = collect(src, session)
    write_report(out, r)
    print(f"report of {src}" + (f" and {session}" if session else " (no session: without "
                                "the rig, plan and figures)")
          + f" in {time.perf_counter() - t0:.2f} s; wrote {outputs.said(out)}")
    return 0
