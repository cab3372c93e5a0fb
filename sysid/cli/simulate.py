"""``sysid simulate``: write a simulated turntable session (NAME.csv, NAME.json,
NAME.truth.json)."""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sysid.stream.noise import NoiseSpec


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="simulate a turntable session (NAME.csv, NAME.json, "
                       "NAME.truth.json)")
    p.add_argument("--plan", default=None, help="plan name in plans/ or a TOML path "
                   "(default: the preset's, paper2018 or psins19)")
    p.add_argument("--preset", default="paper2018", choices=["paper2018", "psins19"],
                   help="truth, turntable and sensor settings: paper2018 (section 4 of the "
                   "paper) or psins19 (PSINS's 19-position demo: its imuclbt default errors, lat "
                   "34 N, ARW 0.001 deg/sqrt(h), VRW 10 ug/sqrt(Hz), ideal table, no quantising)")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--angle-error-arcsec", type=float, default=None,
                   help="half-width of the uniform angular-position error, arcsec (default: 60 "
                   "for paper2018, 0 for psins19)")
    p.add_argument("--accel-noise-g", type=float, default=None,
                   help="accelerometer white noise (velocity random walk) as the sigma of a "
                   "10 s position mean, g (paper2018's default 1e-5)")
    p.add_argument("--gyro-noise-dph", type=float, default=None,
                   help="gyro white noise (angle random walk) as the sigma of a 36 s rate-run "
                   "mean, deg/h (paper2018's default 0.01)")
    p.add_argument("--accel-vrw-ug-per-sqrt-hz", type=float, default=None,
                   help="accelerometer white noise as a density, ug/sqrt(Hz) (psins19's default "
                   "10); overrides --accel-noise-g")
    p.add_argument("--gyro-arw-deg-per-sqrt-h", type=float, default=None,
                   help="gyro white noise as a density (angle random walk), deg/sqrt(h) "
                   "(psins19's default 0.001); overrides --gyro-noise-dph")
    x = p.add_argument_group("accelerometer extras (all zero by default; PSINS's imuclbt values "
                             "are 10,20,30 ug/g^2, 1,2,3,4,5,6 cm and 5 ms)")
    x.add_argument("--accel-quadratic-ug-per-g2", type=_floats(3), default=None, metavar="X,Y,Z",
                   help="quadratic scale factor ka2 of each accelerometer, ug/g^2")
    x.add_argument("--accel-lever-arms-cm", type=_floats(6), default=None,
                   metavar="XX,XY,XZ,YX,YY,YZ", help="positions of the x and the y "
                   "accelerometers in b, cm, relative to the z accelerometer (the reference)")
    x.add_argument("--accel-time-offset-ms", type=float, default=0.0, metavar="T",
                   help="the accelerometer samples lag the gyros' by T, ms")
    _add_noise_options(p)
    p.add_argument("--no-quantise", action="store_true", help="keep fractional pulses "
                   "(psins19 always does)")
    p.add_argument("--lever-arm-m", type=float, nargs=3, default=(0.0, 0.0, 0.0),
                   metavar=("X", "Y", "Z"), help="IMU offset from the turntable centre in k, m")
    p.add_argument("--repeat", type=int, default=1, help="run the plan N times in a row")
    p.add_argument("--sample-rate-hz", type=float, default=100.0, help="IMU output rate, Hz")
    p.add_argument("--out", default=None, help="output NAME.csv (default PRESET.csv); "
                   "with --realtime also - (standard output) or tcp://HOST:PORT "
                   "(listen there, port 0 for a free one, and serve one client)")
    p.add_argument("--realtime", action="store_true",
                   help="write the rows at wall-clock pace (times --speed) as they are "
                   "simulated, for live demos and tests; the sidecar is written first")
    p.add_argument("--speed", type=float, default=1.0,
                   help="with --realtime: stream seconds per wall-clock second "
                   "(default %(default)s)")
    p.add_argument("--sidecar", default=None, metavar="FILE.json",
                   help="with --realtime: where the sidecar (and FILE.truth.json) go "
                   "(default: beside --out, or PRESET.json for - and tcp://)")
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


def _floats(n: int):
    """An argparse type: n comma-separated numbers."""
    def parse(text: str) -> list[float]:
        try:
            values = [float(v) for v in text.split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got "
                                             f"{text!r}") from None
        if len(values) != n:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got "
                                             f"{len(values)}")
        return values
    return parse


#: Per preset: the white noise as position sigmas (accel g over 10 s, gyro deg/h over 36 s) or
#: as densities (accel ug/sqrt(Hz), gyro deg/sqrt(h)), and the angular-position error, arcsec.
PRESET_DEFAULTS = {"paper2018": {"accel_noise_g": 1e-5, "gyro_noise_dph": 0.01,
                                 "angle_error_arcsec": 60.0},
                   "psins19": {"accel_vrw_ug_per_sqrt_hz": 10.0,
                               "gyro_arw_deg_per_sqrt_h": 0.001, "angle_error_arcsec": 0.0}}


def _noise(args: argparse.Namespace, gravity_mps2: float) -> NoiseSpec:
    """The noise of the flags: each sensor's white noise from the flag given (a density before
    a position sigma), else from the preset's default."""
    from sysid.model.units import DEG, DEG_PER_H, HOUR, MICRO_G_FRACTION
    from sysid.stream.noise import NoiseSpec

    factor = {"g": gravity_mps2, "dph": DEG_PER_H, "": 1.0}
    others = {field: getattr(args, flag[2:].replace("-", "_")) * factor[unit]
              for flag, field, unit, _ in NOISE_FLAGS}
    preset = PRESET_DEFAULTS[args.preset]

    def pick(density: str, sigma: str) -> tuple[bool, float]:
        """(is a density, value) of the first flag given, or the preset's."""
        for source in (vars(args), preset):
            for is_density, key in ((True, density), (False, sigma)):
                if source.get(key) is not None:
                    return is_density, float(source[key])
        raise AssertionError(f"preset {args.preset} states no {density}")

    acc_is_density, acc = pick("accel_vrw_ug_per_sqrt_hz", "accel_noise_g")
    gyr_is_density, gyr = pick("gyro_arw_deg_per_sqrt_h", "gyro_noise_dph")
    sigma = NoiseSpec.position_sigma(0.0 if acc_is_density else acc, 10.0,
                                     0.0 if gyr_is_density else gyr, 36.0, gravity_mps2)
    acc = acc * MICRO_G_FRACTION * gravity_mps2 if acc_is_density else sigma.accel_density
    gyr = gyr * DEG / math.sqrt(HOUR) if gyr_is_density else sigma.gyro_density
    return NoiseSpec(acc, gyr, **others,
                     bias_instability_band_s=tuple(args.bias_instability_band_s))


def _extras(args: argparse.Namespace, gravity_mps2: float):
    """The accelerometer extras of the flags (None when all are zero)."""
    import numpy as np

    from sysid.model.sensors import AccelExtras
    from sysid.model.units import MICRO_G_FRACTION

    ka2 = np.asarray(args.accel_quadratic_ug_per_g2 or np.zeros(3)) * MICRO_G_FRACTION \
        / gravity_mps2
    levers = np.zeros((3, 3))
    if args.accel_lever_arms_cm is not None:
        levers[:2] = np.reshape(args.accel_lever_arms_cm, (2, 3)) / 100.0
    extras = AccelExtras(ka2, levers, args.accel_time_offset_ms / 1000.0)
    return None if extras.is_zero else extras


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
    from sysid.stream.simulate import (
        paper2018_simulator,
        paper2018_truth,
        psins19_config,
        psins19_simulator,
        psins19_truth,
    )

    if args.repeat < 1:
        raise ConfigError(f"--repeat must be >= 1, got {args.repeat}")
    if not args.speed > 0:
        raise ConfigError(f"--speed must be > 0, got {args.speed}")
    plan = load_plan(args.plan or args.preset)
    if args.repeat > 1:
        plan = plan.repeated(args.repeat)
    if args.out is None:
        args.out = f"{args.preset}.csv"
    angle_error = (args.angle_error_arcsec if args.angle_error_arcsec is not None
                   else PRESET_DEFAULTS[args.preset]["angle_error_arcsec"]) * ARCSEC
    settings = {"plan": plan, "angle_error_rad": angle_error,
                "lever_arm_k_m": tuple(args.lever_arm_m), "sample_rate_hz": args.sample_rate_hz}
    rng = np.random.default_rng(args.seed)
    if args.preset == "psins19":
        g = psins19_config().gravity
        sim = psins19_simulator(rng, truth=psins19_truth(g, _extras(args, g)),
                                noise=_noise(args, g), **settings)
    else:
        g = normal_gravity_mps2(45 * DEG)
        extras = _extras(args, g)
        model = paper2018_truth() if extras is None else \
            paper2018_truth().replace(accel_extras=extras)
        sim = paper2018_simulator(rng, truth=model, noise=_noise(args, g),
                                  quantise=not args.no_quantise, **settings)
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
        Path(f"{args.preset}.json") if live else sidecar_path(args.out))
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

            try:
                rows = write_realtime(sim.chunks(), write, args.speed)
            except KeyboardInterrupt:
                from sysid.model.errors import Interrupted

                raise Interrupted(f"the rows streamed so far in {args.out} (sidecar "
                                  f"{side})") from None
    print(f"streamed {rows} rows to {args.out} in {time.perf_counter() - t0:.1f} s "
          f"(sidecar {side})", file=sys.stderr)
    return 0
