"""``sysid calibrate-log``: argparse and printing over the API."""

from __future__ import annotations

import argparse
import time

UNITS_HELP = ("Units: SI unless stated (accelerometer m/s^2, gyro rad/s); --accel-unit and "
              "--gyro-unit or --counts say otherwise (g is 9.80665 m/s^2).")


def add_parser(sub: argparse._SubParsersAction) -> None:
    from sysid.fieldlogs.methods import METHODS, POSE

    p = sub.add_parser("calibrate-log", help="calibrate from an unlabelled IMU log",
                       description="Calibrate an accelerometer and a gyro from an unlabelled "
                       "log: hand-placed static poses, Ferraris turns, or turntable runs. "
                       + UNITS_HELP)
    p.add_argument("--accel", default=None, help="accelerometer log (t x y z per line), or "
                   "one CSV with named columns for both sensors; .gz is read directly (default: "
                   "none, then --bag is needed)")
    add_input_arguments(p)
    p.add_argument("--method", default=POSE, choices=list(METHODS),
                   help="calibration method (default %(default)s): pose fits the accelerometer "
                   "to the norms of the static poses and both sensors to the motions between "
                   "them, in one least squares; the systematic ones (a rotation sequence in SI "
                   "units) fit the strapdown solution through every motion between the rests: "
                   "a batch Gauss-Newton, an error-state EKF, a GTSAM graph (LM or iSAM2)")
    p.add_argument("--extras", default=None, metavar="NAME,...",
                   help="systematic methods: extra parameters to estimate too, of quadratic "
                   "(accelerometer ka2), lever_arms (accelerometers' inner lever arms), "
                   "time_offset (gyro-accelerometer) (default: none)")
    p.add_argument("--noise", default=None, metavar="FILE", help="sysid-noise/1 document "
                   "(sysid noise): its Allan figures go into the calibration's "
                   "diagnostics.allan_noise, where sysid export finds them (default: none)")
    p.add_argument("--gravity", type=float, default=None, help="local gravity, m/s^2 "
                   "(default: WGS-84 normal gravity at --latitude)")
    p.add_argument("--latitude", type=float, default=45.0, help="site latitude, deg: sets the "
                   "default gravity and the Earth rate in the gyro model (default: 45)")
    p.add_argument("--rest-s", type=float, default=None, help="noise reference: the first "
                   "REST_S seconds, which must be at rest (default: the quietest windows)")
    p.add_argument("--window-s", type=float, default=None, help="detector window, s "
                   "(default: 0.5 s, at least 10 samples)")
    p.add_argument("--min-static-s", type=float, default=None, help="shortest static pose "
                   "kept, s (default: 1 s)")
    p.add_argument("--threshold", type=float, default=None, help="detector: allowed moving "
                   "variance over the reference's (default: per sensor, from the gap between "
                   "the quiet and the moving windows, 4 to 20)")
    p.add_argument("--fix", action="append", default=None, metavar="NAME=VALUE",
                   help="hold a parameter (repeatable), e.g. accel.misalignment=0, "
                   "gyro.misalignment=0, gyro.g_sensitivity=0, accel.bias.x=0.01 (default: "
                   "nothing fixed)")
    p.add_argument("--out", default=None, help="calibration document (default: "
                   "NAME.cal.json in the working folder, NAME of the accelerometer log)")
    p.add_argument("--rrd", default=None, help="write a rerun log of the static intervals "
                   "(default: none)")
    p.add_argument("--verbose", "-v", action="store_true",
                   help="also print the static intervals and the motions between them (they "
                   "are in the document's diagnostics)")
    p.set_defaults(entry="sysid.cli.logs:run")


def add_input_arguments(p: argparse.ArgumentParser) -> None:
    """The reader options calibrate-log and noise share: the gyro log, one-file columns,
    rate, units, and a ROS bag instead of text logs."""
    p.add_argument("--gyro", default=None, help="gyro log (t x y z) with the same time stamps "
                   "(default: none, accelerometer only)")
    p.add_argument("--columns", default=None, help="the one-file log's columns in order, "
                   "e.g. index,gx,gy,gz,ax,ay,az (names: t index ax ay az gx gy gz, - to "
                   "skip); default: recognised from the header")
    p.add_argument("--rate-hz", type=float, default=None, help="sample rate, Hz, for a log "
                   "with no time column (overrides the fitted rate of a rebuilt clock; default: "
                   "from the stamps)")
    p.add_argument("--accel-unit", default="m/s^2", choices=("m/s^2", "g", "counts"),
                   help="unit of the accelerometer values")
    p.add_argument("--gyro-unit", default="rad/s", choices=("rad/s", "deg/s", "counts"),
                   help="unit of the gyro values")
    p.add_argument("--counts", action="store_true", help="both logs hold raw counts (same as "
                   "--accel-unit counts --gyro-unit counts)")
    p.add_argument("--bag", default=None, help="ROS 1 .bag or ROS 2 bag folder (sqlite3 or "
                   "MCAP) with sensor_msgs/Imu messages, instead of text logs (default: none)")
    p.add_argument("--topic", default=None, help="the bag's Imu topic (default: its only one)")
    p.add_argument("--stamp", default="header", choices=("header", "receive"),
                   help="bag time: the messages' header stamps or the recorder's receive "
                   "times; either goes through the text logs' clock repair")


def read_input(args: argparse.Namespace):
    """The ``ImuLog`` of ``--bag`` or of the text logs (``args.accel``, ``args.gyro``)."""
    from sysid.model.errors import SessionError

    au, gu = ("counts", "counts") if args.counts else (args.accel_unit, args.gyro_unit)
    if args.bag:
        if args.accel or args.gyro or args.columns:
            raise SessionError("give either --bag or text logs, not both")
        from sysid.io.bags import load_bag

        return load_bag(args.bag, args.topic, args.stamp, rate_hz=args.rate_hz,
                        accel_unit=au, gyro_unit=gu)
    if not args.accel:
        raise SessionError("no input: give an accelerometer log (with --gyro) or --bag")
    from sysid.io.logs import load_log

    return load_log(args.accel, args.gyro, columns=args.columns, rate_hz=args.rate_hz,
                    accel_unit=au, gyro_unit=gu)


def run(args: argparse.Namespace) -> int:
    """``sysid calibrate-log``: read, detect, calibrate, print, write the document (and with
    ``--rrd`` the static-interval log, through ``sysid.viz.log_static_intervals``)."""
    from sysid.cli.calibrate import fit_notes
    from sysid.cli.output import Outputs, here
    from sysid.estimators.systematic.base import parse_extras
    from sysid.fieldlogs.calibrate import calibrate_imu_log
    from sysid.fieldlogs.detect import StaticConfig, format_intervals
    from sysid.fieldlogs.params import parse_fixes

    t0 = time.perf_counter()
    au, gu = ("counts", "counts") if args.counts else (args.accel_unit, args.gyro_unit)
    extras = parse_extras(args.extras)
    log = read_input(args)
    noise = None
    if args.noise:
        from sysid.io.exports import read_noise_document

        noise = read_noise_document(args.noise)
    fixes = parse_fixes(args.fix)
    config = StaticConfig(rest_s=args.rest_s, window_s=args.window_s,
                          min_static_s=args.min_static_s, threshold=args.threshold)
    result = calibrate_imu_log(log, gravity_mps2=args.gravity, latitude_deg=args.latitude,
                               config=config, fixes=fixes, method=args.method,
                               extras=extras)
    diag = result.calibration.diagnostics
    print(f"read {', '.join(log.source)}: {len(log)} samples; units accel {au}, gyro {gu}"
          + ("" if (log.accel_unit, log.gyro_unit) == (au, gu) else
             f" (converted to {log.accel_unit}, {log.gyro_unit})"))
    if log.clock is not None:
        print(f"clock: {log.clock.action}, {log.clock.rate_hz:.6g} Hz"
              + (f"; {log.clock.note}" if log.clock.note else ""))
    d = diag["detector"]
    th = ", ".join(f"{k} {v:.3g}" for k, v in d["thresholds"].items())
    print(f"detector: window {d['window_s']:g} s ({d['window_samples']} samples), thresholds "
          f"{th}, margin {d['margin_s']:g} s, poses of {d['min_static_s']:g} s "
          f"or more; noise from the {d['noise_reference']}")
    if args.verbose:
        print(format_intervals([type(iv)(iv.start, iv.stop, iv.t_start_s - diag["t0_s"],
                                         iv.t_end_s - diag["t0_s"]) for iv in result.intervals]))
        if result.gyro is not None:
            print(_motions_table(result.gyro.stats["per_motion"]))
    if fixes:
        print("fixed: " + ", ".join(f"{k}={v:g}" for k, v in fixes.items()))
    print(result.summary())
    for note in fit_notes(result.calibration):
        print(note)
    if noise is not None:
        result.calibration.diagnostics["allan_noise"] = noise
        print(f"noise: {args.noise} (accel {noise['accel_noise_density_mps2_sqrt_s']:.3g} "
              f"m/s^2/sqrt(Hz), gyro {noise['gyro_noise_density_radps_sqrt_s']:.3g} "
              "rad/s/sqrt(Hz)) stored as diagnostics.allan_noise")
    outputs = Outputs()
    out = outputs.check(args.out or here(log.source[0], ".cal.json"))
    if args.rrd:
        outputs.check(args.rrd)
    result.save(out)
    wrote = [out]
    if args.rrd:
        from sysid.viz import logger as viz

        viz.log_static_intervals(args.rrd, result.t_s, result.flags,
                                 [(iv.t_start_s, iv.t_end_s) for iv in result.intervals])
        wrote.append(args.rrd)
    print(f"{len(log)} samples, {len(result.intervals)} static intervals; calibrated in "
          f"{result.seconds:.2f} s ({time.perf_counter() - t0:.2f} s with reading); wrote "
          + outputs.said(*wrote))
    return 0


def _motions_table(motions: list[dict]) -> str:
    lines = [f"{len(motions)} motions (tilt: the gravity direction's turn in the sensor frame; "
             "vert: the turn about the vertical; miss: the gravity direction the gyro carries "
             "to the next pose against the one measured there; turn res: a whole turn's "
             "angle against the nearest whole number of turns):",
             f"{'#':>4}{'start s':>10}{'end s':>10}{'kind':>11}"
             f"{'tilt deg':>10}{'vert deg':>10}{'miss deg':>10}{'turn res deg':>14}"]
    for k, m in enumerate(motions):
        miss = "-" if m["direction_miss_deg"] is None else f"{m['direction_miss_deg']:.3f}"
        turn = "-" if m["turn_residual_deg"] is None else f"{m['turn_residual_deg']:.3f}"
        lines.append(f"{k:>4}{m['t_start_s']:>10.2f}{m['t_end_s']:>10.2f}{m['kind']:>11}"
                     f"{m['tilt_deg']:>10.1f}{m['vertical_turn_deg']:>10.1f}{miss:>10}"
                     f"{turn:>14}")
    return "\n".join(lines)
