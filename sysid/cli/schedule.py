"""``sysid plan schedule``: the step table a turntable controller runs for a plan
(sysid.lab.schedule)."""

from __future__ import annotations

import argparse


def add_parser(plan_sub: argparse._SubParsersAction) -> None:
    """The ``schedule`` subcommand of ``sysid plan``."""
    p = plan_sub.add_parser("schedule", help="the step table a turntable controller runs",
                            description="Start time, duration, target angles, rate, "
                            "revolutions and the motion before every step of a plan, as "
                            "sysid simulate moves the table, so that a run matches its plan "
                            "(sysid label).")
    p.add_argument("plan", help="plan name (sysid plan list) or a TOML path")
    p.add_argument("--slew-dps", type=float, default=30.0,
                   help="slew rate of every axis, deg/s")
    p.add_argument("--accel-dps2", type=float, default=30.0,
                   help="acceleration of slews and spins, deg/s^2")
    p.add_argument("--settle-s", type=float, default=0.5, help="rest after every slew, s")
    p.add_argument("--out", default=None, help="write the schedule as CSV here (default: "
                   "print it only)")


def run(args: argparse.Namespace) -> int:
    from sysid.cli.output import Outputs
    from sysid.io.atomic import atomic_write_text
    from sysid.lab.schedule import format_schedule, schedule, schedule_csv
    from sysid.model.plans import load_plan

    outputs = Outputs()
    out = outputs.check(args.out) if args.out else None
    rows = schedule(load_plan(args.plan), args.slew_dps, args.accel_dps2, args.settle_s)
    print(format_schedule(rows))
    if out is not None:
        atomic_write_text(out, schedule_csv(rows))
        print(f"wrote {outputs.said(out)}")
    return 0
