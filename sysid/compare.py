"""``sysid compare``: every method on one session, side by side.

Each method streams the session from its file (so memory stays bounded whatever its length);
its time is the estimator's own (updates and the final estimate), the file reading is timed
apart. Where the truth is known (``NAME.truth.json``) every estimate gets its error
(estimate - truth) and its normalised error (error / the method's own sigma). Outputs: a
terminal table, a markdown and a CSV table, and a PNG figure of the estimates (or errors) with
their one-sigma error bars; with ``rrd``, one rerun log with one observer per method.
"""

from __future__ import annotations

import argparse
import csv
import math
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomic import atomic_open, atomic_write_text
from .calibration import PARAMETER_NAMES, PARAMETERS, SENSOR_PARAMETERS, Calibration
from .estimators import METHODS, estimator_class, make_estimator
from .pipeline import run_estimator
from .session import iter_session, read_meta, truth_path
from .stream import Chunk

UNITS = dict(PARAMETERS)
#: exceptions a method may end in without stopping the comparison (the message is shown)
METHOD_FAILURES = (ValueError, ArithmeticError, RuntimeError)


def available_methods(methods: Sequence[str] | None = None) -> tuple[list[str], dict[str, str]]:
    """The methods to run and the ones skipped (name -> reason).

    ``None`` means every method in ``METHODS`` whose module imports (a method still being
    written is skipped with the import error as the reason); an explicitly requested method
    that does not import is an error (``ValueError``)."""
    names = list(METHODS) if methods is None else list(methods)
    ok: list[str] = []
    skipped: dict[str, str] = {}
    for name in names:
        try:
            estimator_class(name)
        except (ImportError, AttributeError) as exc:
            if methods is not None:
                raise ValueError(f"method {name!r} is not available: {exc}") from None
            skipped[name] = f"{type(exc).__name__}: {exc}"
        else:
            ok.append(name)
    return ok, skipped


def format_skipped(skipped: dict[str, str]) -> str:
    return "skipped (not importable yet): " + "; ".join(f"{k} ({v})" for k, v in skipped.items())


@dataclass
class MethodRun:
    """One method on the session. ``seconds``: estimator time (reading excluded);
    ``read_seconds``: time spent reading the file; ``error``: why it failed (then no
    calibration)."""

    method: str
    calibration: Calibration | None
    seconds: float
    read_seconds: float
    samples: int
    error: str | None = None

    @property
    def notes(self) -> str:
        if self.error:
            return f"failed: {self.error}"
        why = self.calibration.diagnostics.get("unobservable") if self.calibration else None
        return "; ".join(f"{k} unobservable: {v}" for k, v in why.items()) if why else ""

    @property
    def variant(self) -> str:
        if self.calibration is None:
            return ""
        return str(self.calibration.diagnostics.get("unification", {}).get("variant", ""))


@dataclass
class CompareResult:
    """Every method's run on one session, with the truth when known and the files written."""

    session: Path
    duration_s: float
    truth: Calibration | None
    runs: list[MethodRun]
    skipped: dict[str, str] = field(default_factory=dict)
    files: dict[str, Path] = field(default_factory=dict)

    def rows(self) -> list[dict[str, object]]:
        """Long-format rows: method, parameter, unit, value, sigma, truth, error, normalised,
        seconds (document units)."""
        t = self.truth.values() if self.truth is not None else None
        out = []
        for run in self.runs:
            v = run.calibration.values() if run.calibration else {}
            s = run.calibration.sigmas() if run.calibration else {}
            for name in PARAMETER_NAMES:
                value, sigma = v.get(name, math.nan), s.get(name, math.nan)
                truth = t[name] if t is not None else math.nan
                err = value - truth
                out.append({"method": run.method, "parameter": name, "unit": UNITS[name],
                            "value": value, "sigma": sigma, "truth": truth, "error": err,
                            "normalised": err / sigma if sigma > 0 else math.nan,
                            "seconds": run.seconds})
        return out

    def _cell(self, row: dict[str, object]) -> str:
        if self.truth is not None:
            err, z = row["error"], row["normalised"]
            if not math.isfinite(err):
                return "-"
            if not math.isfinite(z):
                return f"{err:+.1e}"
            return f"{err:+.1e} ({z:+.1f})" if abs(z) < 99.95 else f"{err:+.1e} ({z:+.0f})"
        value, sigma = row["value"], row["sigma"]
        if not math.isfinite(value):
            return "-"
        return f"{value:.6g}" + (f" ± {sigma:.1e}" if math.isfinite(sigma) else "")

    def _by_parameter(self) -> dict[str, dict[str, dict[str, object]]]:
        table: dict[str, dict[str, dict[str, object]]] = {n: {} for n in PARAMETER_NAMES}
        for row in self.rows():
            table[row["parameter"]][row["method"]] = row
        return table

    def _method_lines(self) -> list[tuple[str, str, str, str, str]]:
        """Per method: time, multiple of real time, RMS and max |error/sigma| over the 18
        sensor parameters (with a truth), unification variant, notes."""
        out = []
        rows = self.rows()
        for run in self.runs:
            speed = (f"{run.seconds:.3f} s ({self.duration_s / run.seconds:,.0f}x real time)"
                     if run.seconds > 0 else "-")
            z = np.array([r["normalised"] for r in rows if r["method"] == run.method
                          and r["parameter"] in SENSOR_PARAMETERS], float)
            z = z[np.isfinite(z)]
            zs = (f"RMS {np.sqrt(np.mean(z**2)):.2f}, max {np.max(np.abs(z)):.2f}"
                  if self.truth is not None and len(z) else "-")
            out.append((run.method, speed, zs, run.variant or "-", run.notes))
        return out

    def format(self) -> str:
        """The comparison as a terminal table (rows: parameters; columns: methods)."""
        width = 18 if self.truth is not None else 24
        methods = [r.method for r in self.runs]
        lines = [f"session {self.session}: {self.duration_s:.0f} s of data, "
                 f"{len(methods)} methods"]
        if self.truth is not None:
            lines.append("cells: error = estimate - truth (document units), and (error / sigma)")
        else:
            lines.append("cells: estimate ± one-sigma (no truth file beside the session)")
        lines.append(f"{'parameter':<17}{'unit':>6} " + "".join(f"{m:>{width}}" for m in methods))
        for name, cells in self._by_parameter().items():
            lines.append(f"{name:<17}{UNITS[name]:>6} " + "".join(
                f"{self._cell(cells[m]):>{width}}" for m in methods))
        lines.append("")
        for method, speed, zs, variant, notes in self._method_lines():
            lines.append(f"{method}: {speed}; error/sigma over the 18 sensor parameters: {zs}; "
                         f"unification: {variant}" + (f"; {notes}" if notes else ""))
        if self.runs:
            lines.append(f"reading the file: {self.runs[0].read_seconds:.3f} s per pass")
        if self.skipped:
            lines.append(format_skipped(self.skipped))
        return "\n".join(lines)

    def markdown(self) -> str:
        """Markdown: one wide table (value, sigma, error, error/sigma per method) and a summary
        table of the methods."""
        methods = [r.method for r in self.runs]
        cols = ["value", "sigma"] + (["error", "err/σ"] if self.truth is not None else [])
        head = ["parameter", "unit"] + (["truth"] if self.truth is not None else [])
        head += [f"{m} {c}" for m in methods for c in cols]
        lines = [f"# Comparison on `{self.session.name}`", "",
                 "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        t = self.truth.values() if self.truth is not None else None
        for name, cells in self._by_parameter().items():
            row = [f"`{name}`", UNITS[name]] + ([_g(t[name])] if t is not None else [])
            for m in methods:
                c = cells[m]
                row += [_g(c["value"]), _g(c["sigma"], 2)]
                if t is not None:
                    row += [_g(c["error"], 2), _f(c["normalised"])]
            lines.append("| " + " | ".join(row) + " |")
        lines += ["", "| method | time | error/sigma (18 sensor parameters) | unification | "
                  "notes |", "|---|---|---|---|---|"]
        lines += ["| " + " | ".join(x or "" for x in ml) + " |" for ml in self._method_lines()]
        if self.skipped:
            lines += ["", format_skipped(self.skipped)]
        return "\n".join(lines) + "\n"

    def write_csv(self, path: Path) -> None:
        rows = self.rows()
        with atomic_open(path, "w") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["method"])
            w.writeheader()
            for r in rows:
                w.writerow({k: (f"{v:.17g}" if isinstance(v, float) else v) for k, v in r.items()})

    def plot(self, path: Path) -> None:
        """One panel per parameter: each method's estimate (error, with a truth) and its
        one-sigma bar."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        table = self._by_parameter()
        methods = [r.method for r in self.runs]
        ncol = 8
        nrow = math.ceil(len(table) / ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(2.4 * ncol, 2.1 * nrow), squeeze=False)
        colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
        key = "error" if self.truth is not None else "value"
        for ax, (name, cells) in zip(axes.flat, table.items(), strict=False):
            for i, m in enumerate(methods):
                y, s = cells[m][key], cells[m]["sigma"]
                if math.isfinite(y):
                    ax.errorbar([i], [y], yerr=[s] if math.isfinite(s) else None, fmt="o",
                                color=colors[i % len(colors)], capsize=3, ms=4)
            if self.truth is not None:
                ax.axhline(0.0, color="0.6", lw=0.8)
            ax.set_title(f"{name} [{UNITS[name]}]", fontsize=8)
            ax.set_xticks(range(len(methods)))
            ax.set_xticklabels([])
            ax.set_xlim(-0.5, len(methods) - 0.5)
            ax.tick_params(labelsize=6)
            ax.yaxis.get_offset_text().set_fontsize(6)
        for ax in list(axes.flat)[len(table):]:
            ax.set_visible(False)
        handles = [plt.Line2D([], [], marker="o", ls="", color=colors[i % len(colors)])
                   for i in range(len(methods))]
        fig.legend(handles, methods, loc="lower center", ncol=len(methods), fontsize=9)
        what = "error (estimate - truth)" if self.truth is not None else "estimate"
        fig.suptitle(f"{self.session.name}: {what} with one-sigma bars", fontsize=10)
        fig.tight_layout(rect=(0, 0.04, 1, 0.97))
        with atomic_open(path, "wb") as f:
            fig.savefig(f, format="png", dpi=90)
        plt.close(fig)


def _g(x: float, digits: int = 6) -> str:
    return f"{x:.{digits}g}" if math.isfinite(x) else "-"


def _f(x: float) -> str:
    return f"{x:+.2f}" if math.isfinite(x) else "-"


class _TimedChunks:
    """Iterates ``chunks`` and adds the time spent producing them to ``seconds``."""

    def __init__(self, chunks: Iterable[Chunk]) -> None:
        self._it = iter(chunks)
        self.seconds = 0.0

    def __iter__(self) -> Iterator[Chunk]:
        while True:
            t0 = time.perf_counter()
            try:
                chunk = next(self._it)
            except StopIteration:
                self.seconds += time.perf_counter() - t0
                return
            self.seconds += time.perf_counter() - t0
            yield chunk


def run_compare(session_csv: str | Path, methods: Sequence[str] | None = None,
                rrd: str | Path | None = None, out_dir: str | Path | None = None,
                echo: bool = True) -> CompareResult:
    """Run every method (default: every importable method) on the session ``session_csv``,
    print the table (``echo``), and write ``NAME.compare.md``, ``.csv`` and ``.png`` to
    ``out_dir`` (default: beside the session) and, with ``rrd``, a rerun log."""
    session = Path(session_csv)
    meta = read_meta(session)
    names, skipped = available_methods(methods)
    tp = truth_path(session)
    truth = Calibration.load(tp) if tp.is_file() else None
    logger = None
    if rrd is not None:
        from .viz import RunLogger

        logger = RunLogger(rrd, meta=meta, truth=truth)
    runs = []
    try:
        for method in names:
            runs.append(_run_one(method, session, meta, logger))
    finally:
        if logger is not None:
            logger.close()
    duration = runs[0].samples / meta.sample_rate_hz if runs else 0.0
    result = CompareResult(session, duration, truth, runs, skipped)
    out = Path(out_dir) if out_dir is not None else session.parent
    out.mkdir(parents=True, exist_ok=True)
    stem = session.stem
    result.files = {"markdown": out / f"{stem}.compare.md", "csv": out / f"{stem}.compare.csv",
                    "figure": out / f"{stem}.compare.png"}
    atomic_write_text(result.files["markdown"], result.markdown())
    result.write_csv(result.files["csv"])
    result.plot(result.files["figure"])
    if rrd is not None:
        result.files["rrd"] = Path(rrd)
    if echo:
        print(result.format())
        print("wrote " + ", ".join(str(p) for p in result.files.values()))
    return result


def _run_one(method: str, session: Path, meta, logger) -> MethodRun:
    obs = logger.observer(method) if logger is not None else None
    chunks = _TimedChunks(iter_session(session))
    est = make_estimator(method, meta)
    t0 = time.perf_counter()
    try:
        res = run_estimator(est, chunks, on_segment=obs.on_segment if obs else None,
                            on_chunk=obs.on_chunk if obs else None, final=False)
    except METHOD_FAILURES as exc:
        total = time.perf_counter() - t0
        return MethodRun(method, None, total - chunks.seconds, chunks.seconds,
                         getattr(est, "samples_seen", 0), f"{type(exc).__name__}: {exc}")
    if obs is not None:
        obs.finish(est, res.calibration)
    return MethodRun(method, res.calibration, res.seconds - chunks.seconds, chunks.seconds,
                     res.samples)


def cli_compare(args: argparse.Namespace) -> int:
    """``sysid compare SESSION [--methods ...] [--rrd LOG] [--out-dir DIR]``."""
    result = run_compare(args.session, args.methods, args.rrd, args.out_dir)
    return 0 if any(r.error is None for r in result.runs) else 1
