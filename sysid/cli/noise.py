"""``sysid noise``: Allan deviations of a rest, the fitted N, B, K, the Allan plot and the
``sysid-noise/1`` document (sysid.analysis.noise) from a text log or a ROS bag."""

from __future__ import annotations

import argparse
from pathlib import Path

from sysid.cli.logs import add_input_arguments, read_input


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("noise", help="noise identification (Allan deviation) from a rest")
    p.add_argument("accel", nargs="?", default=None, metavar="LOG",
                   help="accelerometer text log, t x y z per line, one CSV with named "
                   "columns, or a sysid session NAME.csv (its sidecar's scale factors give SI) "
                   "(or use --bag)")
    add_input_arguments(p)
    p.add_argument("--cal", default=None, metavar="CAL.json",
                   help="apply this calibration first (noise in SI in its body frame b) and "
                   "store the figures in its diagnostics.allan_noise (default: none, the "
                   "samples as read)")
    p.add_argument("--span", default="auto", help="samples to analyse: auto (the longest "
                   "static interval the detector finds: the initial rest of a log that starts "
                   "with one), all, or T0:T1 in s from the first sample")
    p.add_argument("--out", default=None, help="noise document (default LOG.noise.json in the "
                   "working folder)")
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
    rel = t - t[0]
    idx = np.flatnonzero((rel >= t0) & (rel <= t1))
    if len(idx) == 0:
        raise SessionError(f"--span {text!r}: no samples in [{t0:g}, {t1:g}] s (the log spans "
                           f"0 .. {rel[-1]:g} s)")
    return slice(int(idx[0]), int(idx[-1]) + 1)


def run(args: argparse.Namespace) -> int:
    import json

    import numpy as np

    from sysid.analysis.noise import identify_noise, plot_allan
    from sysid.cli.output import Outputs, here
    from sysid.io.atomic import atomic_write_text
    from sysid.io.exports import RawModel, read_json

    if args.accel and not args.bag and _is_session(args.accel):
        from sysid.io.session import read_session
        from sysid.lab.label import session_log

        log = session_log(*read_session(args.accel), args.accel)
    else:
        log = read_input(args)
    src = Path(log.source[0])
    t, acc, gyr = log.t_s, log.acc, log.gyro
    sel = _span(args.span, t, acc, gyr)
    si = not log.counts or args.cal is not None
    units = ("m/s^2", "rad/s") if si else ("counts", "counts")
    caldoc = None
    if args.cal:
        caldoc = read_json(args.cal, "calibration document")
        model = RawModel.from_document(caldoc, "counts" if log.counts else "si", args.cal)
        f_b, w_b = model.compensate(acc, np.zeros_like(acc) + model.g0 if gyr is None else gyr)
        acc, gyr = f_b, None if gyr is None else w_b
    ts = t[sel]
    dt = np.diff(ts)
    rate = 1.0 / float(np.median(dt))
    report = identify_noise(acc[sel], None if gyr is None else gyr[sel], rate, units, si,
                            (float(ts[0] - t[0]), float(ts[-1] - t[0])), str(src))
    if log.clock is not None and log.clock.note:
        report.notes.append(f"clock: {log.clock.note}")
    if np.max(np.abs(dt * rate - 1.0)) > 0.1:
        report.notes.append(f"irregular sampling: intervals {dt.min() * 1e3:.3g} .. "
                            f"{dt.max() * 1e3:.3g} ms; analysed as uniform at {rate:.4g} Hz")
    outputs = Outputs()
    out = outputs.check(args.out or here(src, ".noise.json"))
    png = outputs.check(args.png or here(src, ".allan.png"))
    if caldoc is not None:
        outputs.check(args.cal)
    atomic_write_text(out, json.dumps(report.document(), indent=2, allow_nan=False) + "\n")
    plot_allan(report, png)
    wrote = [outputs.said(out, png)]
    if caldoc is not None:
        caldoc.setdefault("diagnostics", {})["allan_noise"] = report.document(curves=False)
        atomic_write_text(args.cal, json.dumps(caldoc, indent=2, allow_nan=False) + "\n")
        wrote.append(f"{args.cal} (updated in place: diagnostics.allan_noise)")
    print(report.summary())
    print("wrote " + ", ".join(wrote))
    return 0


def _is_session(path: str) -> bool:
    """Does the file begin with a session's header (``t_s,segment,mode,...``)?"""
    import gzip

    from sysid.model.chunk import COLUMNS

    try:
        with open(path, "rb") as f:
            head = f.read(4096)
        if head[:2] == b"\x1f\x8b":
            with gzip.open(path, "rb") as g:
                head = g.read(4096)
    except OSError:
        return False  # the reader says what is wrong with the file
    first = head.split(b"\n", 1)[0].decode("utf-8", "replace").lstrip("\ufeff").strip()
    return [n.strip() for n in first.split(",")][:3] == list(COLUMNS[:3])
