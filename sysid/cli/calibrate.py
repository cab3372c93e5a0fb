"""``sysid calibrate``: one method on one session (a file, a file still being written, standard
input or a socket); prints the table and writes the document. While the data flow it can write
the estimate after every segment (``--estimates``), stream to a rerun viewer
(``--rerun-connect``, ``--rerun-spawn``) and show progress on a terminal."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sysid.viz.live import Sink


def add_parser(sub: argparse._SubParsersAction) -> None:
    from sysid.estimators import METHODS

    p = sub.add_parser("calibrate", help="calibrate a session and write the document")
    p.add_argument("session", help="NAME.csv or NAME.csv.gz (with NAME.json beside it), - "
                   "(rows on standard input) or tcp://HOST:PORT (rows from a socket); the last "
                   "two need --sidecar")
    p.add_argument("--method", default="norm-exact", choices=list(METHODS), metavar="METHOD",
                   help="estimator: " + ", ".join(METHODS) + " (default %(default)s)")
    p.add_argument("--extras", default=None, metavar="NAME,...",
                   help="systematic methods: extra parameters to estimate, of quadratic (the "
                        "accelerometers' ka2), lever_arms (their inner lever arms), "
                        "time_offset (gyro-accelerometer); default none")
    p.add_argument("--unification", default="auto",
                   choices=["auto", "table2-linear", "table2-exact", "angle-free"],
                   help="frame unification (batch methods): auto takes angle-free when the rate "
                   "runs span three axes, else table2-exact")
    p.add_argument("--noise", default="auto", metavar="auto|data|stated|FILE",
                   help="noise model: stated (the sidecar's densities), data (estimated from "
                   "the segments), auto (stated if the sidecar has them, else data), or a "
                   "sysid-noise/1 FILE from sysid noise, whose densities replace the sidecar's")
    p.add_argument("--sidecar", default=None, metavar="FILE.json",
                   help="the session's sidecar (default: NAME.json beside NAME.csv; required "
                   "for - and tcp://); FILE.truth.json beside it is read when present")
    from sysid.cli.label import add_label_arguments

    add_label_arguments(p, sidecar=False)  # --plan: SESSION is a lab's log, labelled first
    p.add_argument("--follow", action="store_true",
                   help="read NAME.csv while it is being written; the stream ends when the file "
                   "has not grown for --idle-s seconds")
    p.add_argument("--idle-s", type=float, default=10.0,
                   help="with --follow: seconds without growth that end the stream "
                   "(default %(default)s)")
    p.add_argument("--out", default=None, help="calibration document (default "
                   "NAME.<method>.json in the working folder, NAME of the session or of its "
                   "sidecar)")
    p.add_argument("--estimates", default=None, metavar="FILE.jsonl",
                   help="write the estimate after every completed segment, one JSON line each, "
                   "flushed at once (- for standard output)")
    p.add_argument("--rrd", default=None, help="write a rerun log of the convergence")
    p.add_argument("--rerun-connect", default=None, metavar="URL",
                   help="stream the convergence to a running rerun viewer while the data flow, "
                   "e.g. rerun+http://127.0.0.1:9876/proxy")
    p.add_argument("--rerun-spawn", action="store_true",
                   help="start a rerun viewer and stream the convergence to it")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress line (it is shown only when standard error is a terminal)")
    p.add_argument("--chunk-rows", type=int, default=65536,
                   help="rows read per chunk from a file (bounds the memory, not the result; "
                   "default %(default)s)")
    p.set_defaults(entry="sysid.cli.calibrate:run")


def _load_truth(session: Path):
    from sysid.io.calibration import Calibration
    from sysid.io.session import truth_path

    tp = truth_path(session)
    return Calibration.load(tp) if tp.is_file() else None


def run(args: argparse.Namespace) -> int:
    from sysid.cli.output import Outputs
    from sysid.estimators import BATCH, SYSTEMATIC_METHODS, make_estimator
    from sysid.estimators.runner import run_estimator
    from sysid.io.calibration import format_table
    from sysid.io.session import (
        check_session_path,
        read_meta,
        read_sidecar,
        session_base,
        sidecar_path,
    )
    from sysid.model.errors import ConfigError, SessionError
    from sysid.stream.source import follow_lines, is_live, open_live, open_stream, peek

    live = is_live(args.session)
    labelled = None
    if args.plan is not None:  # a lab's log, labelled first as sysid label does
        from sysid.cli.label import label_input

        labelled = label_input(args, args.session)
        print(labelled.report.format())
    elif live and args.sidecar is None:
        raise SessionError(f"{args.session}: a live source carries no sidecar: give it with "
                           "--sidecar FILE.json")
    if live and args.follow:
        raise SessionError(f"--follow reads a file, not {args.session}")
    if not (live or args.follow or labelled):  # a folder, a missing file or sidecar: said first
        check_session_path(args.session)
        file_meta = read_sidecar(args.sidecar) if args.sidecar else read_meta(args.session)
    # NAME: the session's, or for a live source its sidecar's (NAME.json)
    base = session_base(args.sidecar if live else args.session)
    csv_name = base.with_name(base.name + ".csv")
    outputs = Outputs()
    out = outputs.check(args.out or f"{base.name}.{args.method}.json")
    if args.rrd:
        outputs.check(args.rrd)
    if args.estimates and args.estimates != "-":
        outputs.check(args.estimates)
    if labelled is not None:
        meta, chunks = labelled.meta, iter([labelled.chunk])
    elif live or args.follow:  # a writer puts the sidecar down before its first row
        chunks = peek(open_live(args.session) if live else
                      follow_lines(args.session, args.idle_s))
        meta = read_sidecar(args.sidecar or sidecar_path(args.session))
    else:
        meta, chunks = open_stream(args.session, meta=file_meta, chunk_rows=args.chunk_rows)
    noise = args.noise
    if noise not in ("auto", "data", "stated"):  # a noise document: its densities are stated
        from sysid.io.exports import read_noise_document
        from sysid.model.chunk import ACCEL_NOISE_KEY, GYRO_NOISE_KEY

        ndoc = read_noise_document(noise)
        meta.extra.update({k: ndoc[k] for k in (ACCEL_NOISE_KEY, GYRO_NOISE_KEY)})
        noise = "stated"
    opts: dict = {"noise": noise}
    if args.method in BATCH:
        opts["unification"] = args.unification
    if args.method in SYSTEMATIC_METHODS:
        from sysid.estimators.systematic.base import parse_extras

        opts["extras"] = parse_extras(args.extras)
    elif args.extras:
        raise ConfigError(f"--extras is for the systematic methods, not {args.method}")
    est = make_estimator(args.method, meta, **opts)
    truth = _load_truth(csv_name)
    on_segment, on_chunk, closers, obs = _watchers(args, meta, truth, est.stated_names)
    t0 = time.perf_counter()
    try:
        result = run_estimator(est, chunks, on_segment=on_segment, on_chunk=on_chunk)
    except KeyboardInterrupt:
        if args.estimates and args.estimates != "-":
            from sysid.model.errors import Interrupted

            raise Interrupted(f"the estimates so far in {args.estimates}") from None
        raise
    finally:
        for close in closers:
            close()
    cal = result.calibration
    cal.diagnostics["session"] = str(args.session)
    cal.save(out)
    if obs is not None:
        obs.finish(est, cal)
        seen = len(obs.logger.warnings)
        obs.logger.close()
        for warning in obs.logger.warnings[seen:]:
            print(f"warning: {warning}", file=sys.stderr)
    print(format_table(cal, truth))
    for note in fit_notes(cal):
        print(note)
    for flag in cal.diagnostics.get("plausibility", []):
        print(f"warning: {flag}")
    if result.faults:
        print(result.faults.format())
    variant = cal.diagnostics.get("unification", {}).get("variant")
    if variant:
        print(f"frame unification: {variant}")
    print(f"{result.samples} samples, {len(result.segments)} segments in "
          f"{time.perf_counter() - t0:.3f} s; wrote "
          + outputs.said(out, *([args.rrd] if args.rrd else [])))
    return 0


def fit_notes(cal) -> list[str]:
    """The warnings of a calibration's fit checks (triads, a joint fit, then the frame
    unification), each said the one way (``FitCheck.note``), then those of its noise (a
    noise from the data that the data hardly determine, ``noise_warnings``)."""
    from sysid.io.calibration import FitCheck

    checks = [(f"{sensor} fit", cal.fit_check(sensor)) for sensor in ("accel", "gyro")]
    checks.append(("joint fit", cal.diagnostics.get("fit")))  # the systematic family's
    checks.append(("frame unification fit", cal.diagnostics.get("unification", {}).get("fit")))
    notes = [c.note(what) for what, c in checks if isinstance(c, FitCheck)]
    noise = [f"warning: {w}" for w in cal.diagnostics.get("noise", {}).get("warnings", [])]
    return [n for n in notes if n] + noise


def _watchers(args: argparse.Namespace, meta, truth, names):
    """The run's callbacks from the options: (on_segment, on_chunk, closers, rerun observer).
    With only ``--rrd`` the observer thins its estimates on long streams; with anything live
    the estimate after every segment is computed once and goes to every sink. ``names``: the
    flat parameters the method states."""
    sinks: list[Sink] = []
    closers: list[Callable[[], None]] = []
    if args.estimates:
        from sysid.viz.live import EstimatesWriter

        f = sys.stdout if args.estimates == "-" else open(args.estimates, "w")  # noqa: SIM115
        if f is not sys.stdout:
            closers.append(f.close)
        sinks.append(EstimatesWriter(f, names))
    if not args.no_progress and sys.stderr.isatty():
        from sysid.viz.live import Progress, plan_bounds

        steps = len(meta.plan["steps"]) if isinstance(meta.plan, dict) and \
            isinstance(meta.plan.get("steps"), list) else None
        progress = Progress(sys.stderr, steps, plan_bounds(meta), names=names)
        sinks.append(progress)
        closers.append(progress.close)
    obs = None
    if args.rrd or args.rerun_connect or args.rerun_spawn:
        from sysid.viz.logger import RunLogger

        logger = RunLogger(args.rrd, meta=meta, truth=truth, connect=args.rerun_connect,
                           spawn=args.rerun_spawn)
        for warning in logger.warnings:  # a viewer that is not there: the run goes on
            print(f"warning: {warning}", file=sys.stderr)
        obs = logger.observer(args.method)
        if sinks or args.rerun_connect or args.rerun_spawn:
            sinks.append(obs.record)
    if not sinks:
        return (obs.on_segment if obs else None), (obs.on_chunk if obs else None), closers, obs
    from sysid.viz.live import SegmentTap

    return SegmentTap(sinks), (obs.on_chunk if obs else None), closers, obs
