"""``sysid simulate``: write a simulated turntable session (NAME.csv, NAME.json,
NAME.truth.json)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="simulate a turntable session (NAME.csv, NAME.json, "
                       "NAME.truth.json)")
    p.add_argument("--plan", default=None, help="plan name in plans/ or a TOML path "
                   "(default: the preset's, paper2018)")
    p.add_argument("--preset", default="paper2018", choices=["paper2018"],
                   help="truth, turntable and sensor settings (section 4 of the paper)")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--angle-error-arcsec", type=float, default=60.0,
                   help="half-width of the uniform angular-position error, arcsec")
    p.add_argument("--accel-noise-g", type=float, default=1e-5,
                   help="accelerometer noise as the sigma of a 10 s position mean, g")
    p.add_argument("--gyro-noise-dph", type=float, default=0.01,
                   help="gyro noise as the sigma of a 36 s rate-run mean, deg/h")
    p.add_argument("--no-quantise", action="store_true", help="keep fractional pulses")
    p.add_argument("--lever-arm-m", type=float, nargs=3, default=(0.0, 0.0, 0.0),
                   metavar=("X", "Y", "Z"), help="IMU offset from the turntable centre in k, m")
    p.add_argument("--repeat", type=int, default=1, help="run the plan N times in a row")
    p.add_argument("--sample-rate-hz", type=float, default=100.0, help="IMU output rate, Hz")
    p.add_argument("--out", default="paper2018.csv", help="output NAME.csv")
    p.set_defaults(entry="sysid.cli.simulate:run")


def _size(path: Path) -> str:
    n = path.stat().st_size
    return f"{n / 1e6:.1f} MB" if n > 1e5 else f"{n / 1e3:.1f} kB"


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from sysid.io.calibration import Calibration
    from sysid.io.session import truth_path, write_session
    from sysid.model.earth import normal_gravity_mps2
    from sysid.model.plans import load_plan
    from sysid.model.units import ARCSEC, DEG
    from sysid.stream.simulate import NoiseSpec, paper2018_simulator

    if args.repeat < 1:
        raise ValueError(f"--repeat must be >= 1, got {args.repeat}")
    plan = load_plan(args.plan or "paper2018")
    if args.repeat > 1:
        plan = plan.repeated(args.repeat)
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
