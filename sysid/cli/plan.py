"""``sysid plan list|show``: the shipped plans and a plan's geometry and information."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plan", help="list plans or show a plan's geometry and information")
    ps = p.add_subparsers(dest="plan_cmd", required=True)
    show = ps.add_parser("show", help="directions, distance to the icosahedron, information")
    show.add_argument("plan", help="plan name (sysid plan list) or a TOML path")
    show.add_argument("--arw-deg-per-sqrt-h", type=float, default=0.001,
                      help="gyro white noise for the bounds (default %(default)s)")
    show.add_argument("--vrw-ug-per-sqrt-hz", type=float, default=10.0,
                      help="accelerometer white noise for the bounds (default %(default)s)")
    show.add_argument("--latitude", type=float, default=45.0,
                      help="site latitude for the bounds, deg (default %(default)s)")
    ps.add_parser("list", help="the plans shipped in plans/")
    from sysid.cli import schedule

    schedule.add_parser(ps)
    p.set_defaults(entry="sysid.cli.plan:run")


def run(args: argparse.Namespace) -> int:
    from sysid.model.plans import available_plans, check_plan, load_plan

    if args.plan_cmd == "schedule":
        from sysid.cli import schedule

        return schedule.run(args)
    if args.plan_cmd == "list":
        for name in available_plans():
            p = load_plan(name)
            print(f"{name:16} {len(p.steps):3d} steps  {p.description}")
        return 0
    from sysid.analysis.bounds import plan_bounds_table

    plan = load_plan(args.plan)
    print(check_plan(plan).format())
    print(plan_bounds_table(plan, args.arw_deg_per_sqrt_h, args.vrw_ug_per_sqrt_hz,
                            args.latitude))
    return 0
