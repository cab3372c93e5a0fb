"""``sysid calibrate``: one method on one session; prints the table and writes the document."""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    from sysid.estimators import METHODS

    p = sub.add_parser("calibrate", help="calibrate a session and write the document")
    p.add_argument("session", help="NAME.csv or NAME.csv.gz (with NAME.json beside it)")
    p.add_argument("--method", default="norm-exact", choices=list(METHODS), metavar="METHOD",
                   help="estimator: " + ", ".join(METHODS))
    p.add_argument("--unification", default="auto",
                   choices=["auto", "table2-linear", "table2-exact", "angle-free"],
                   help="frame unification (batch methods): auto takes angle-free when the rate "
                   "runs span three axes, else table2-exact")
    p.add_argument("--noise", default="auto", metavar="auto|data|stated|FILE",
                   help="noise model: stated (the sidecar's densities), data (estimated from "
                   "the segments), auto (stated if the sidecar has them, else data), or a "
                   "sysid-noise/1 FILE from sysid noise, whose densities replace the sidecar's")
    p.add_argument("--out", default=None, help="calibration document (default NAME.<method>.json)")
    p.add_argument("--rrd", default=None, help="write a rerun log of the convergence")
    p.add_argument("--chunk-rows", type=int, default=65536,
                   help="rows read per chunk (bounds the memory, not the result)")
    p.set_defaults(entry="sysid.cli.calibrate:run")


def _load_truth(session: Path):
    from sysid.io.calibration import Calibration
    from sysid.io.session import truth_path

    tp = truth_path(session)
    return Calibration.load(tp) if tp.is_file() else None


def run(args: argparse.Namespace) -> int:
    from sysid.estimators import BATCH, make_estimator
    from sysid.estimators.runner import run_estimator
    from sysid.io.atomic import check_output
    from sysid.io.calibration import format_table
    from sysid.io.session import iter_session, read_meta, session_base

    session = Path(args.session)
    meta = read_meta(session)
    out = check_output(Path(args.out) if args.out else
                       session_base(session).with_name(f"{session_base(session).name}."
                                                       f"{args.method}.json"))
    if args.rrd:
        check_output(args.rrd)
    noise = args.noise
    if noise not in ("auto", "data", "stated"):  # a noise document: its densities are stated
        from sysid.io.exports import read_noise_document
        from sysid.model.chunk import ACCEL_NOISE_KEY, GYRO_NOISE_KEY

        ndoc = read_noise_document(noise)
        meta.extra.update({k: ndoc[k] for k in (ACCEL_NOISE_KEY, GYRO_NOISE_KEY)})
        noise = "stated"
    opts = {"unification": args.unification, "noise": noise}
    est = make_estimator(args.method, meta, **(opts if args.method in BATCH else
                                                {"noise": noise}))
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
