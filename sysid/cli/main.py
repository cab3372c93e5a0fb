"""The ``sysid`` command line. Bad input ends in a one-line message and exit status 2."""

from __future__ import annotations

import argparse
import sys
import time
from importlib import import_module
from pathlib import Path

import numpy as np

from sysid.model.units import ARCSEC

EXIT_BAD_INPUT = 2


def _add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="simulate a turntable session (NAME.csv, NAME.json, "
                       "NAME.truth.json)")
    p.add_argument("--plan", default=None, help="plan name in plans/ or a TOML path "
                   "(default: the preset's, paper2018)")
    p.add_argument("--preset", default="paper2018", choices=["paper2018"],
                   help="truth, turntable and sensor settings (section 4 of the paper)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--angle-error-arcsec", type=float, default=60.0,
                   help="half-width of the uniform angular-position error (default 60)")
    p.add_argument("--accel-noise-g", type=float, default=1e-5,
                   help="accelerometer noise as the sigma of a 10 s position mean, g")
    p.add_argument("--gyro-noise-dph", type=float, default=0.01,
                   help="gyro noise as the sigma of a 36 s rate-run mean, deg/h")
    p.add_argument("--no-quantise", action="store_true", help="keep fractional pulses")
    p.add_argument("--lever-arm-m", type=float, nargs=3, default=(0.0, 0.0, 0.0),
                   metavar=("X", "Y", "Z"), help="IMU offset from the turntable centre in k, m")
    p.add_argument("--repeat", type=int, default=1, help="run the plan N times in a row")
    p.add_argument("--sample-rate-hz", type=float, default=100.0)
    p.add_argument("--out", default="paper2018.csv", help="output NAME.csv (default %(default)s)")


def _add_plan(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plan", help="list plans or show a plan's geometry and information")
    ps = p.add_subparsers(dest="plan_cmd", required=True)
    show = ps.add_parser("show", help="directions, distance to the icosahedron, information")
    show.add_argument("plan")
    ps.add_parser("list", help="the plans shipped in plans/")


def _add_calibrate(sub: argparse._SubParsersAction) -> None:
    from sysid.estimators import METHODS

    p = sub.add_parser("calibrate", help="calibrate a session and write the document")
    p.add_argument("session", help="NAME.csv (with NAME.json beside it)")
    p.add_argument("--method", default="norm-exact", choices=list(METHODS))
    p.add_argument("--unification", default="auto",
                   choices=["auto", "table2-linear", "table2-exact", "angle-free"])
    p.add_argument("--noise", default="auto", choices=["auto", "data", "stated"],
                   help="noise model: stated in the sidecar, or estimated from the data")
    p.add_argument("--out", default=None, help="calibration document (default NAME.<method>.json)")
    p.add_argument("--rrd", default=None, help="write a rerun log of the convergence")
    p.add_argument("--chunk-rows", type=int, default=65536)


def _add_delegated(sub: argparse._SubParsersAction) -> None:
    from sysid.estimators import METHODS

    p = sub.add_parser("compare", help="every method on one session, side by side")
    p.add_argument("session")
    p.add_argument("--methods", nargs="+", default=None, choices=list(METHODS))
    p.add_argument("--rrd", default=None)
    p.add_argument("--out-dir", default=None, help="where the table and figure go "
                   "(default: beside the session)")
    p.set_defaults(entry="sysid.cli.compare:cli_compare")

    p = sub.add_parser("montecarlo", help="seeded Monte Carlo trials and sweeps on dask")
    p.add_argument("--runs", type=int, default=50)
    p.add_argument("--sweep", default=None, help="NAME=V1,V2,... (angle_error_arcsec, "
                   "accel_noise_g, gyro_noise_dph, dwell_s)")
    p.add_argument("--methods", nargs="+", default=None, choices=list(METHODS))
    p.add_argument("--scheduler", default=None, help="address of a dask.distributed scheduler "
                   "(default: a local cluster)")
    p.add_argument("--workers", type=int, default=None, help="local cluster workers")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--plan", default="paper2018")
    p.add_argument("--out", default="montecarlo.parquet")
    p.set_defaults(entry="sysid.cli.montecarlo:cli_montecarlo")

    p = sub.add_parser("review", help="open a rerun log, or summarise it without a display")
    p.add_argument("rrd")
    p.add_argument("--summary", action="store_true", help="print the summary, never open a viewer")
    p.set_defaults(entry="sysid.cli.review:cli_review")

    p = sub.add_parser("calibrate-log", help="calibrate from an unlabelled IMU log")
    p.add_argument("--accel", required=True, help="accelerometer log: time and x y z per line")
    p.add_argument("--gyro", default=None, help="gyro log with the same time stamps")
    p.add_argument("--counts", action="store_true", help="the logs hold raw counts")
    p.add_argument("--gravity", type=float, default=None, help="local gravity, m/s^2 "
                   "(default: WGS-84 normal gravity at --latitude)")
    p.add_argument("--latitude", type=float, default=45.0, help="deg, for the default gravity")
    p.add_argument("--out", default=None)
    p.add_argument("--rrd", default=None)
    p.set_defaults(entry="sysid.cli.logs:cli_calibrate_log")


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="simulate the paper's session, calibrate it every way, "
                       "print the comparison, write a rerun log")
    p.add_argument("--out-dir", default="demo", help="where the files go (default %(default)s)")
    p.add_argument("--seed", type=int, default=0)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sysid", description="Norm-observation calibration "
                                     "of strapdown IMUs on a three-axis turntable.")
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_add_simulate, _add_plan, _add_calibrate, _add_delegated, _add_demo):
        add(sub)
    return parser


def _size(path: Path) -> str:
    n = path.stat().st_size
    return f"{n / 1e6:.1f} MB" if n > 1e5 else f"{n / 1e3:.1f} kB"


def cmd_simulate(args: argparse.Namespace) -> int:
    from sysid.io.calibration import Calibration
    from sysid.io.session import truth_path, write_session
    from sysid.model.plans import load_plan
    from sysid.stream.simulate import NoiseSpec, paper2018_simulator

    if args.repeat < 1:
        raise ValueError(f"--repeat must be >= 1, got {args.repeat}")
    plan = load_plan(args.plan or "paper2018")
    if args.repeat > 1:
        plan = plan.repeated(args.repeat)
    from sysid.model.earth import normal_gravity_mps2
    from sysid.model.units import DEG

    noise = NoiseSpec.position_sigma(args.accel_noise_g, 10.0, args.gyro_noise_dph, 36.0,
                                     normal_gravity_mps2(45 * DEG))
    sim = paper2018_simulator(np.random.default_rng(args.seed),
                              angle_error_rad=args.angle_error_arcsec * ARCSEC, plan=plan,
                              noise=noise, quantise=not args.no_quantise,
                              lever_arm_k_m=tuple(args.lever_arm_m),
                              sample_rate_hz=args.sample_rate_hz)
    out = Path(args.out)
    t0 = time.perf_counter()
    e = sim.turntable.errors
    truth = Calibration.from_truth(sim.truth, sim.meta.gravity_mps2, (e.tilt_x0, e.tilt_y0),
                                   seed=args.seed, plan=plan.name)
    write_session(out, sim.meta, sim.chunks(), truth=truth.to_document())
    dt = time.perf_counter() - t0
    print(f"wrote {out} ({_size(out)}), {out.with_suffix('.json')}, {truth_path(out)} "
          f"in {dt:.2f} s")
    return 0


def cmd_plan(args: argparse.Namespace) -> int:
    from sysid.model.plans import available_plans, check_plan, load_plan

    if args.plan_cmd == "list":
        for name in available_plans():
            p = load_plan(name)
            print(f"{name:16} {len(p.steps):3d} steps  {p.description}")
        return 0
    print(check_plan(load_plan(args.plan)).format())
    return 0


def _load_truth(session: Path):
    from sysid.io.calibration import Calibration
    from sysid.io.session import truth_path

    tp = truth_path(session)
    return Calibration.load(tp) if tp.is_file() else None


def cmd_calibrate(args: argparse.Namespace) -> int:
    from sysid.estimators import BATCH, make_estimator
    from sysid.estimators.runner import run_estimator
    from sysid.io.calibration import format_table
    from sysid.io.session import iter_session, read_meta

    session = Path(args.session)
    meta = read_meta(session)
    opts = {"unification": args.unification, "noise": args.noise}
    est = make_estimator(args.method, meta, **(opts if args.method in BATCH else
                                                {"noise": args.noise}))
    truth = _load_truth(session)
    logger = obs = None
    if args.rrd:
        from sysid.viz.logger import RunLogger

        logger = RunLogger(args.rrd, meta=meta, truth=truth)
        obs = logger.observer(args.method)
    t0 = time.perf_counter()
    result = run_estimator(est, iter_session(session, args.chunk_rows),
                           on_segment=obs.on_segment if obs else None,
                           on_chunk=obs.on_chunk if obs else None)
    cal = result.calibration
    cal.diagnostics["session"] = str(session)
    out = Path(args.out) if args.out else session.with_suffix(f".{args.method}.json")
    cal.save(out)
    if logger:
        obs.finish(est, cal)
        logger.close()
    print(format_table(cal, truth))
    for key in ("accel_fit", "gyro_fit"):
        warn = cal.diagnostics.get(key, {}).get("warning")
        if warn:
            print(f"warning: {key.replace('_fit', '')}: {warn}")
    for flag in cal.diagnostics.get("plausibility", []):
        print(f"warning: {flag}")
    if result.faults:
        print(result.faults.format())
    variant = cal.diagnostics.get("unification", {}).get("variant")
    if variant:
        print(f"frame unification: {variant}")
    print(f"{result.samples} samples, {len(result.segments)} segments in "
          f"{time.perf_counter() - t0:.3f} s; wrote {out}"
          + (f" and {args.rrd}" if args.rrd else ""))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from sysid.cli.demo import run_demo

    return run_demo(Path(args.out_dir), args.seed)


def _known_errors() -> tuple[type[BaseException], ...]:
    from sysid.model.errors import CalibrationError, CalibrationFormatError, PlanError, SessionError

    return (SessionError, PlanError, CalibrationError, CalibrationFormatError, ValueError,
            FileNotFoundError, IsADirectoryError, PermissionError)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    commands = {"simulate": cmd_simulate, "plan": cmd_plan, "calibrate": cmd_calibrate,
                "demo": cmd_demo}
    try:
        if args.command in commands:
            return commands[args.command](args)
        module, func = args.entry.split(":")
        return getattr(import_module(module), func)(args)
    except _known_errors() as exc:
        msg = " ".join(str(exc).split()) or type(exc).__name__
        print(f"sysid {args.command}: error: {msg}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"sysid {args.command}: interrupted", file=sys.stderr)
        return 130
