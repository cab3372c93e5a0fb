"""The stream guard's detectors measured: false alarms per segment on clean simulated sessions
for every noise model, and the detection rate of each injected fault.

    python examples/guard_rates.py              # 100 sessions per noise model (3,000 segments)
    python examples/guard_rates.py --quick      # 5 sessions per noise model
    python examples/guard_rates.py --tables spikes transients   # detection against size

Each session is the paper's (16 dwells of 10 s, 14 rate runs of 36 s); the noise models and
the injected faults are those of ``sysid.analysis.detectors``. A false alarm is a clean
segment on which a detector reports a fault; "max" is the largest statistic seen beside its
threshold (the spike test's follows the measured tail: its largest share of its threshold,
and the thresholds' range). With zero alarms in N segments the rate is below 3/N (95%).
Then the detection rate against size: a spike of so many counts in every segment, and a
rate run's settling transient (tau 0.5 s) of so many per-sample noise sigmas in every rate
run; "99%" is the smallest size detected at least 99% of the time (and every larger one).
Writes ``guard_rates.md`` to ``--out-dir``. About 0.6 s per session per noise model, 0.4 s
per injected fault (about 25 min in all on one core).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from sysid.analysis.detectors import (
    DETECTOR_KINDS,
    DETECTOR_STATISTIC,
    FAULTS,
    NOISE_MODELS,
    SIZED_FAULTS,
    clean_rates,
    detection_by_size,
    detection_rates,
    smallest_detected,
)
from sysid.io.atomic import atomic_write_text, output_dir
from sysid.stream.guard import GAP_FACTOR, SETTLE_SIGMA, SETTLE_SIGMA_RATE

THRESHOLDS = {("gaps", "static"): GAP_FACTOR, ("gaps", "rate"): GAP_FACTOR,
              ("saturation", "static"): 1.0, ("saturation", "rate"): 1.0,
              ("settling", "static"): SETTLE_SIGMA, ("settling", "rate"): SETTLE_SIGMA_RATE}


def false_alarm_table(sessions: int, seed: int) -> str:
    head = ["noise model", "mode", "segments",
            *(f"{d} ({DETECTOR_STATISTIC[d]}) alarms, max / threshold" for d in DETECTOR_KINDS),
            "refused"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for model in NOISE_MODELS:
        r = clean_rates(model, sessions, seed)
        for mode in ("static", "rate"):
            cells = [model, mode, str(r.segments[mode])]
            for det in DETECTOR_KINDS:
                n = r.alarms[mode][det]
                v = np.array(r.values[mode][DETECTOR_STATISTIC[det]])
                if det == "spikes":
                    thr = np.array(r.values[mode]["spike_threshold"])
                    cells.append(f"{n} ({n / r.segments[mode]:.1e}), {np.nanmax(v / thr):.2f} "
                                 f"of {np.nanmin(thr):.3g}-{np.nanmax(thr):.3g}")
                    continue
                cells.append(f"{n} ({n / r.segments[mode]:.1e}), "
                             f"{np.nanmax(v):.3g} / {THRESHOLDS[det, mode]:g}")
            cells.append(str(r.alarms[mode]["refused"]))
            lines.append("| " + " | ".join(cells) + " |")
        print(f"  {model}: done", file=sys.stderr, flush=True)
    return "\n".join(lines)


def detection_table(models: list[str], sessions: int, seed: int) -> str:
    head = ["noise model", *(f"{f} in a {m}" for f in FAULTS for m in ("dwell", "rate run"))]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for model in models:
        d = detection_rates(model, sessions, seed)
        cells = [model] + [f"{d[f][m][0]}/{d[f][m][1]}" for f in FAULTS
                           for m in ("static", "rate")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


SPIKE_COUNTS = [6, 8, 10, 12, 16, 24, 32, 48, 64, 96, 128, 256, 512, 1024]
TRANSIENT_SIGMAS = [1, 1.5, 2, 3, 4, 6, 8, 12, 16]
TABLES = ("false-alarms", "faults", "spikes", "transients")


def sized_table(fault: str, sizes: list[float], models: list[str], sessions: int,
                seed: int) -> str:
    modes = SIZED_FAULTS[fault][2]
    head = ["noise model", "mode", *(f"{s:g}" for s in sizes), "99%"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for model in models:
        d = detection_by_size(model, fault, sizes, sessions, seed)
        for mode in modes:
            cells = [model, mode, *(f"{d[s][mode][0]}/{d[s][mode][1]}" for s in sizes),
                     f"{smallest_detected(d, mode):g}"]
            lines.append("| " + " | ".join(cells) + " |")
        print(f"  {fault} {model}: done", file=sys.stderr, flush=True)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sessions", type=int, default=None,
                        help="clean sessions per noise model (default 100; 5 with --quick)")
    parser.add_argument("--faults", type=int, default=None,
                        help="sessions with injected faults per noise model (default 50; 3 "
                        "with --quick)")
    parser.add_argument("--sized", type=int, default=None,
                        help="sessions per noise model for detection against size (default 5; "
                        "1 with --quick)")
    parser.add_argument("--tables", nargs="+", choices=TABLES, default=list(TABLES),
                        help="which tables (default all: %(default)s)")
    parser.add_argument("--quick", action="store_true", help="a small, fast version")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--out-dir", default="out", help="where the table goes (default out)")
    args = parser.parse_args(argv)
    sessions = args.sessions or (5 if args.quick else 100)
    faults = args.faults or (3 if args.quick else 50)
    sized = args.sized or (1 if args.quick else 5)
    out = output_dir(args.out_dir)
    inject = "; ".join(f"{k}: {' '.join(v[0].__doc__.split())}" for k, v in FAULTS.items())
    parts = {
        "false-alarms": lambda: [
            f"## False alarms per segment ({sessions} clean sessions per noise model)",
            false_alarm_table(sessions, args.seed)],
        "faults": lambda: [
            f"## Detection (detected / injected, {faults} sessions per noise model)",
            f"Injected: {inject}",
            detection_table(["white", "noisy", "rate-rw-x10", "jitter"], faults,
                            args.seed + 1)],
        "spikes": lambda: [
            f"## Spikes by size, counts (detected / injected, {sized} sessions per noise model)",
            sized_table("spike", SPIKE_COUNTS, list(NOISE_MODELS), sized, args.seed + 2)],
        "transients": lambda: [
            "## Rate-run transients by amplitude, per-sample noise sigmas (detected / "
            f"injected, {sized} sessions per noise model)",
            sized_table("transient", TRANSIENT_SIGMAS, list(NOISE_MODELS), sized,
                        args.seed + 3)],
    }
    text = "\n\n".join(["# Stream guard: false alarms on clean data, detection of injected "
                         "faults", *(x for t in args.tables for x in parts[t]())])
    text += "\n"
    atomic_write_text(out / "guard_rates.md", text)
    print(text)
    print(f"wrote {out / 'guard_rates.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
