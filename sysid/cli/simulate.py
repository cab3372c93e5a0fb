"""``sysid simulate``: write a simulated turntable session (NAME.csv, NAME.json,
NAME.truth.json)."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sysid.stream.noise import NoiseSpec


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
                   help="accelerometer white noise (velocity random walk) as the sigma of a "
                   "10 s position mean, g (default %(default)s)")
    p.add_argument("--gyro-noise-dph", type=float, default=0.01,
                   help="gyro white noise (angle random walk) as the sigma of a 36 s rate-run "
                   "mean, deg/h (default %(default)s)")
    _add_noise_options(p)
    p.add_argument("--no-quantise", action="store_true", help="keep fractional pulses")
    p.add_argument("--lever-arm-m", type=float, nargs=3, default=(0.0, 0.0, 0.0),
                   metavar=("X", "Y", "Z"), help="IMU offset from the turntable centre in k, m")
    p.add_argument("--repeat", type=int, default=1, help="run the plan N times in a row")
    p.add_argument("--sample-rate-hz", type=float, default=100.0, help="IMU output rate, Hz")
    p.add_argument("--out", default="paper2018.csv", help="output NAME.csv (default "
                   "%(default)s); with --realtime also - (standard output) or tcp://HOST:PORT "
                   "(listen there, port 0 for a free one, and serve one client)")
    p.add_argument("--realtime", action="store_true",
                   help="write the rows at wall-clock pace (times --speed) as they are "
                   "simulated, for live demos and tests; the sidecar is written first")
    p.add_argument("--speed", type=float, default=1.0,
                   help="with --realtime: stream seconds per wall-clock second "
                   "(default %(default)s)")
    p.add_argument("--sidecar", default=None, metavar="FILE.json",
                   help="with --realtime: where the sidecar (and FILE.truth.json) go "
                   "(default: beside --out, or paper2018.json for - and tcp://)")
    p.set_defaults(entry="sysid.cli.simulate:run")


#: Noise flags beyond the white noise: (flag, NoiseSpec field, factor to SI, help).
NOISE_FLAGS = (
    ("--accel-bias-instability-g", "accel_bias_instability_mps2", "g",
     "accelerometer bias instability (flicker) B, g"),
    ("--gyro-bias-instability-dph", "gyro_bias_instability_radps", "dph",
     "gyro bias instability (flicker) B, deg/h"),
    ("--accel-bias-rw-g-per-sqrt-s", "accel_bias_rw_mps2_per_sqrt_s", "g",
     "accelerometer rate random walk (bias random walk) K, g/sqrt(s)"),
    ("--gyro-bias-rw-dph-per-sqrt-s", "gyro_bias_rw_radps_per_sqrt_s", "dph",
     "gyro rate random walk (bias random walk) K, deg/h/sqrt(s)"),
    ("--temperature-rate-k-per-h", "temperature_rate_K_per_h", "",
     "temperature ramp from the start, K/h (the biases follow by the coefficients below)"),
    ("--accel-temp-coeff-g-per-k", "accel_temp_coeff_mps2_per_K", "g",
     "accelerometer bias change per kelvin, g/K, all axes"),
    ("--gyro-temp-coeff-dph-per-k", "gyro_temp_coeff_radps_per_K", "dph",
     "gyro bias change per kelvin, deg/h/K, all axes"),
    ("--sample-jitter-s", "sample_jitter_s", "", "RMS time error of each sample boundary, s "
     "(the pulses count over the true intervals, the stamps are nominal)"),
    ("--student-t-dof", "student_t_dof", "", "heavy-tailed white noise: Student-t degrees of "
     "freedom (> 2, same RMS), 0 for Gaussian"),
)


def _add_noise_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("further noise models (all off by default; see sysid.stream.noise)")
    for flag, _, _, text in NOISE_FLAGS:
        g.add_argument(flag, type=float, default=0.0, help=f"{text} (default %(default)s)")
    g.add_argument("--bias-instability-band-s", type=float, nargs=2, default=(1.0, 1000.0),
                   metavar=("SHORTEST", "LONGEST"), help="correlation times over which the bias "
                   "instability is flicker, s (default 1 1000)")


def _noise(args: argparse.Namespace, gravity_mps2: float) -> NoiseSpec:
    from sysid.model.units import DEG_PER_H
    from sysid.stream.noise import NoiseSpec

    factor = {"g": gravity_mps2, "dph": DEG_PER_H, "": 1.0}
    others = {field: getattr(args, flag[2:].replace("-", "_")) * factor[unit]
              for flag, field, unit, _ in NOISE_FLAGS}
    return NoiseSpec.position_sigma(args.accel_noise_g, 10.0, args.gyro_noise_dph, 36.0,
                                    gravity_mps2, **others,
                                    bias_instability_band_s=tuple(args.bias_instability_band_s))


def _size(path: Path) -> str:
    n = path.stat().st_size
    return f"{n / 1e6:.1f} MB" if n > 1e5 else f"{n / 1e3:.1f} kB"


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from sysid.io.calibration import Calibration
    from sysid.io.session import truth_path, write_session
    from sysid.model.earth import normal_gravity_mps2
    from sysid.model.errors import ConfigError
    from sysid.model.plans import load_plan
    from sysid.model.units import ARCSEC, DEG
    from sysid.stream.simulate import paper2018_simulator

    if args.repeat < 1:
        raise ConfigError(f"--repeat must be >= 1, got {args.repeat}")
    if not args.speed > 0:
        raise ConfigError(f"--speed must be > 0, got {args.speed}")
    plan = load_plan(args.plan or "paper2018")
    if args.repeat > 1:
        plan = plan.repeated(args.repeat)
    noise = _noise(args, normal_gravity_mps2(45 * DEG))
    sim = paper2018_simulator(np.random.default_rng(args.seed),
                              angle_error_rad=args.angle_error_arcsec * ARCSEC, plan=plan,
                              noise=noise, quantise=not args.no_quantise,
                              lever_arm_k_m=tuple(args.lever_arm_m),
                              sample_rate_hz=args.sample_rate_hz)
    t0 = time.perf_counter()
    e = sim.turntable.errors
    truth = Calibration.from_truth(sim.truth, sim.meta.gravity_mps2, (e.tilt_x0, e.tilt_y0),
                                   seed=args.seed, plan=plan.name)
    if args.realtime:
        return _realtime(args, sim, truth)
    out = Path(args.out)
    write_session(out, sim.meta, sim.chunks(), truth=truth.to_document())
    dt = time.perf_counter() - t0
    print(f"wrote {out} ({_size(out)}), {out.with_suffix('.json')}, {truth_path(out)} "
          f"in {dt:.2f} s")
    return 0


def _realtime(args: argparse.Namespace, sim, truth) -> int:
    """``--realtime``: the sidecar and truth first, then the rows paced to the wall clock into
    a file (appended and flushed as they go), standard output or one socket client.
    Messages go to standard error, so that standard output carries the rows only."""
    import sys

    from sysid.io.atomic import atomic_write_text
    from sysid.io.session import meta_to_dict, sidecar_path, truth_path
    from sysid.model.errors import SessionError
    from sysid.stream.source import STDIN, is_live, parse_tcp, serve_once, write_realtime

    live = is_live(args.out)
    side = Path(args.sidecar) if args.sidecar else (
        Path("paper2018.json") if live else sidecar_path(args.out))
    truth.save(truth_path(side.with_suffix(".csv")))
    atomic_write_text(side, json.dumps(meta_to_dict(sim.meta), indent=2) + "\n")
    t0 = time.perf_counter()
    if args.out == STDIN:
        out = sys.stdout.buffer

        def write(data: bytes) -> None:
            out.write(data)
            out.flush()

        try:
            rows = write_realtime(sim.chunks(), write, args.speed)
        except BrokenPipeError:  # the reader stopped: say so once, not with a traceback
            sys.stdout = None  # else the interpreter flushes the broken pipe again at exit
            raise SessionError("standard output: the reader closed the stream") from None
    elif live:
        conn, send = serve_once(*parse_tcp(args.out), on_listening=lambda url: print(
            f"listening on {url}", file=sys.stderr, flush=True))
        with conn:
            rows = write_realtime(sim.chunks(), send, args.speed)
    else:
        with open(args.out, "wb") as f:
            def write(data: bytes) -> None:
                f.write(data)
                f.flush()

            rows = write_realtime(sim.chunks(), write, args.speed)
    print(f"streamed {rows} rows to {args.out} in {time.perf_counter() - t0:.1f} s "
          f"(sidecar {side})", file=sys.stderr)
    return 0
