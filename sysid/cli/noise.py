"""``sysid noise``: Allan deviations of a rest, the fitted N, B, K, the Allan plot and the
``sysid-noise/1`` document (sysid.analysis.noise) from a text log or a ROS bag."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("noise", help="noise identification (Allan deviation) from a rest")
    p.add_argument("log", nargs="?", default=None,
                   help="accelerometer text log, t x y z per line (or use --bag)")
    p.add_argument("--gyro", default=None, help="gyro text log with the same time stamps")
    p.add_argument("--bag", default=None, help="ROS 1 .bag or ROS 2 bag folder (sqlite3 or "
                   "MCAP) with sensor_msgs/Imu messages")
    p.add_argument("--topic", default=None, help="the bag's Imu topic (default: its only one)")
    p.add_argument("--stamp", default="header", choices=["header", "receive"],
                   help="bag time: the messages' header stamps or the recorder's receive times")
    p.add_argument("--counts", action="store_true",
                   help="the samples are raw counts (text logs or bag)")
    p.add_argument("--cal", default=None, metavar="CAL.json",
                   help="apply this calibration first (noise in SI in its body frame b) and "
                   "store the figures in its diagnostics.allan_noise")
    p.add_argument("--span", default="auto", help="samples to analyse: auto (the initial "
                   "rest the static detector finds), all, or T0:T1 in s")
    p.add_argument("--out", default=None, help="noise document (default LOG.noise.json)")
    p.add_argument("--png", default=None, help="Allan plot (default LOG.allan.png)")
    p.set_defaults(entry="sysid.cli.noise:run")


def _span(text: str, t, acc, gyro):
    import numpy as np

    from sysid.analysis.noise import rest_span
    from sysid.model.errors import SessionError

    if text == "auto":
        return rest_span(t, acc, gyro)
    if text == "all":
        return slice(0, len(t))
    try:
        t0, t1 = (float(x) for x in text.split(":"))
    except ValueError:
        raise SessionError(f"--span {text!r}: expected auto, all or T0:T1 (seconds)") from None
    idx = np.flatnonzero((t > t0) & (t <= t1))
    if len(idx) == 0:
        raise SessionError(f"--span {text!r}: no samples in ({t0:g}, {t1:g}] s (the log spans "
                           f"{t[0]:g} .. {t[-1]:g} s)")
    return slice(int(idx[0]), int(idx[-1]) + 1)


def read_imu(args: argparse.Namespace):
    """(t_s, acc, gyro | None, name): the samples of --bag or the text logs."""
    from sysid.model.errors import SessionError

    if args.bag:
        if args.log or args.gyro:
            raise SessionError("give either --bag or text logs, not both")
        from sysid.io.bags import read_bag

        bag = read_bag(args.bag, args.topic, args.stamp)
        return bag.t_s, bag.acc, bag.gyro, Path(args.bag)
    if not args.log:
        raise SessionError("no input: give an accelerometer LOG (with --gyro) or --bag")
    from sysid.io.logs import read_logs

    acc, gyr = read_logs(args.log, args.gyro)
    return acc.t_s, acc.values, None if gyr is None else gyr.values, acc.path


def run(args: argparse.Namespace) -> int:
    import json

    import numpy as np

    from sysid.analysis.noise import identify_noise, plot_allan
    from sysid.io.atomic import atomic_write_text
    from sysid.io.exports import RawModel
    from sysid.model.errors import CalibrationFormatError

    t, acc, gyr, src = read_imu(args)
    sel = _span(args.span, t, acc, gyr)
    si = not args.counts or args.cal is not None
    units = ("m/s^2", "rad/s") if si else ("counts", "counts")
    caldoc = None
    if args.cal:
        cp = Path(args.cal)
        try:
            caldoc = json.loads(cp.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise CalibrationFormatError(f"{cp}: no such file") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise CalibrationFormatError(f"{cp}: not a JSON document: {exc}") from None
        model = RawModel.from_document(caldoc, "counts" if args.counts else "si", str(cp))
        f_b, w_b = model.compensate(acc, np.zeros_like(acc) + model.g0 if gyr is None else gyr)
        acc, gyr = f_b, None if gyr is None else w_b
    ts = t[sel]
    dt = np.diff(ts)
    rate = 1.0 / float(np.median(dt))
    report = identify_noise(acc[sel], None if gyr is None else gyr[sel], rate, units, si,
                            (float(ts[0]), float(ts[-1])), str(src))
    if np.max(np.abs(dt * rate - 1.0)) > 0.1:
        report.notes.append(f"irregular sampling: intervals {dt.min() * 1e3:.3g} .. "
                            f"{dt.max() * 1e3:.3g} ms; analysed as uniform at {rate:.4g} Hz")
    base = src.with_suffix("") if src.suffix in (".txt", ".csv", ".bag") else src
    out = Path(args.out) if args.out else Path(f"{base}.noise.json")
    png = Path(args.png) if args.png else Path(f"{base}.allan.png")
    atomic_write_text(out, json.dumps(report.document(), indent=2, allow_nan=False) + "\n")
    plot_allan(report, png)
    wrote = [str(out), str(png)]
    if caldoc is not None:
        caldoc.setdefault("diagnostics", {})["allan_noise"] = report.document(curves=False)
        atomic_write_text(args.cal, json.dumps(caldoc, indent=2, allow_nan=False) + "\n")
        wrote.append(f"{args.cal} (diagnostics.allan_noise)")
    print(report.summary())
    print("wrote " + ", ".join(wrote))
    return 0
