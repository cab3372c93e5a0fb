"""``sysid label``: a lab's recording of a plan (an IMU log in any form ``calibrate-log`` reads)
turned into a sysid session, with the per-step report (sysid.lab.label). ``add_label_arguments``
and ``label_input`` serve ``sysid calibrate LOG --plan PLAN --sidecar RIG.json`` too."""

from __future__ import annotations

import argparse
from pathlib import Path

from sysid.cli.logs import add_input_arguments, read_input


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("label", help="label a lab's recording of a plan: a sysid session",
                       description="Find the dwells, rate runs and moves of an IMU log "
                       "recorded while a plan ran on a turntable, match them in order to the "
                       "plan's steps and write a sysid session (NAME.csv and NAME.json) that "
                       "every method reads; prints the per-step report (also stored in "
                       "NAME.json under 'label').")
    p.add_argument("accel", nargs="?", default=None, metavar="LOG",
                   help="the IMU log: one CSV with named columns for both sensors, the "
                   "accelerometer's t x y z file with --gyro (.gz is read directly), or a ROS "
                   "bag (a .bag file or a ROS 2 bag folder; or use --bag)")
    p.add_argument("--out", required=True, help="the session to write, NAME.csv (NAME.json "
                   "beside it)")
    add_label_arguments(p, sidecar=True)
    p.set_defaults(entry="sysid.cli.label:run")


def add_label_arguments(p: argparse.ArgumentParser, sidecar: bool) -> None:
    """The labelling options and the log readers'; ``sidecar``: also --sidecar, which ``sysid
    calibrate`` has already (with --plan it names the rig)."""
    g = p.add_argument_group("labelling a lab's recording")
    g.add_argument("--plan", required=sidecar, default=None,
                   help="the plan that ran: a name (sysid plan list) or a TOML file"
                   + ("" if sidecar else "; SESSION is then a lab's log (read as sysid label "
                      "reads it), labelled first, and --sidecar names the rig"))
    if sidecar:
        g.add_argument("--sidecar", required=True, metavar="RIG.json",
                       help="the rig: a sysid-session/1 sidecar without a plan (sample rate, "
                       "pulse scale factors, latitude, gravity, optional noise densities)")
    g.add_argument("--table-log", default=None, metavar="TABLE.csv",
                   help="the turntable controller's log (time, outer, middle, inner angle, "
                   "outer rate): it identifies the segments by its angles, and its clock "
                   "offset to the IMU's is estimated and reported")
    g.add_argument("--table-columns", default=None, metavar="ROLES",
                   help="the table log's columns in order, e.g. t,outer,middle,inner,rate "
                   "(- to skip one); default: from its header (t_s, outer_deg, middle_deg, "
                   "inner_deg, outer_rate_dps as in a session)")
    g.add_argument("--increments", action="store_true",
                   help="the log's values are increments over each sample (pulses, or m/s "
                   "and rad), not rates")
    g.add_argument("--skip", type=int, action="append", default=None, metavar="STEP",
                   help="a plan step (1-based) that did not run (repeatable): resolves an "
                   "ambiguous match")
    g.add_argument("--settle-s", type=float, default=0.5,
                   help="trimmed from the head of every dwell after the table stops, s")
    g.add_argument("--rest-dps", type=float, default=None,
                   help="gyro-norm threshold of rest, deg/s (default: 0.2, or 5 %% of the "
                   "plan's slowest rate)")
    g.add_argument("--angle-tol-deg", type=float, default=10.0,
                   help="largest attitude error of a match, deg")
    add_input_arguments(p)


def label_input(args: argparse.Namespace, log: str | None):
    """Read the ``log`` (None: ``--bag``), the rig and the plan named by ``args`` and label
    them: a ``sysid.lab.label.Labelled``."""
    from sysid.io.session import read_sidecar
    from sysid.lab.label import LabelConfig, label_log
    from sysid.lab.table import read_table_log
    from sysid.model.errors import ConfigError, SessionError
    from sysid.model.plans import load_plan

    if args.sidecar is None:
        raise SessionError("--plan: give the rig's sidecar with --sidecar RIG.json")

    for name in ("settle_s", "angle_tol_deg"):
        if not getattr(args, name) >= 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be >= 0")
    rig = read_sidecar(args.sidecar)
    plan = load_plan(args.plan)
    config = LabelConfig(rest_dps=args.rest_dps, settle_s=args.settle_s,
                         angle_tol_deg=args.angle_tol_deg, skip=tuple(args.skip or ()))
    table = read_table_log(args.table_log, args.table_columns) if args.table_log else None
    # a ROS bag given where the log goes (sysid calibrate RUN.bag --plan ...)
    bag = log is not None and not args.bag and (log.endswith(".bag") or Path(log).is_dir())
    log_args = argparse.Namespace(**{**vars(args), **({"accel": None, "bag": log} if bag
                                                      else {"accel": log})})
    return label_log(read_input(log_args), rig, plan, config, args.increments, table)


def run(args: argparse.Namespace) -> int:
    from sysid.cli.output import Outputs
    from sysid.io.session import sidecar_path, write_session

    outputs = Outputs()
    out = outputs.check(args.out)
    side = outputs.check(sidecar_path(out))
    labelled = label_input(args, args.accel)
    print(labelled.report.format())
    write_session(out, labelled.meta, [labelled.chunk])
    print(f"wrote {outputs.said(out, side)}")
    return 0
