"""``sysid calibrate-log``: argparse and printing over the API."""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate-log", help="calibrate from an unlabelled IMU log")
    p.add_argument("--accel", required=True, help="accelerometer log: time and x y z per line")
    p.add_argument("--gyro", default=None, help="gyro log with the same time stamps")
    p.add_argument("--counts", action="store_true", help="the logs hold raw counts")
    p.add_argument("--gravity", type=float, default=None, help="local gravity, m/s^2 "
                   "(default: WGS-84 normal gravity at --latitude)")
    p.add_argument("--latitude", type=float, default=45.0, help="deg, for the default gravity")
    p.add_argument("--out", default=None, help="calibration document (default: beside the "
                   "accelerometer log, NAME.cal.json)")
    p.add_argument("--rrd", default=None, help="write a rerun log of the static intervals")
    p.set_defaults(entry="sysid.cli.logs:run")


def run(args: argparse.Namespace) -> int:
    """``sysid calibrate-log``: read, detect, calibrate, print, write the document (and with
    ``--rrd`` the static-interval log, through ``sysid.viz.log_static_intervals``)."""
    from sysid.fieldlogs.logs import calibrate_log, format_intervals, read_logs

    t0 = time.perf_counter()
    acc, gyr = read_logs(args.accel, args.gyro)
    result = calibrate_log(acc.t_s, acc.values, None if gyr is None else gyr.values,
                           counts=args.counts, gravity_mps2=args.gravity,
                           latitude_deg=args.latitude)
    print(format_intervals(result.intervals))
    print(result.summary())
    out = Path(args.out) if args.out else acc.path.with_suffix(".cal.json")
    result.save(out)
    wrote = [str(out)]
    if args.rrd:
        from sysid.viz import logger as viz

        log = getattr(viz, "log_static_intervals", None)
        if log is None:
            print(f"note: no rerun log of the static intervals yet (sysid.viz has no "
                  f"log_static_intervals); {args.rrd} not written")
        else:
            log(args.rrd, result.t_s, result.flags,
                [(iv.t_start_s, iv.t_end_s) for iv in result.intervals])
            wrote.append(str(args.rrd))
    print(f"{len(acc)} samples, {len(result.intervals)} static intervals; calibrated in "
          f"{result.seconds:.2f} s ({time.perf_counter() - t0:.2f} s with reading); wrote "
          + " and ".join(wrote))
    return 0
