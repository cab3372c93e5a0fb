"""``sysid compare``: every method on one session, side by side.

The session is streamed from its file once (so memory stays bounded whatever its length): one
pass computes the guard and the segment statistics, which every method then consumes
(``runner.segment_pass``, ``runner.run_on_segments``); a method's time is the estimator's own
(its segment updates and the final estimate), the file reading is timed apart. Where the truth
is known (``NAME.truth.json``) every estimate gets its error (estimate - truth) and its
normalised error (error / the method's own sigma). Outputs: a terminal table, a markdown and a
CSV table, and a PNG figure (error / sigma per method with +-3 guides, with a truth; else the
estimates with one-sigma bars); with an ``ObserverFactory`` (the CLI passes a rerun logger's),
one observer per method.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, TypedDict

import numpy as np

from sysid.estimators import METHODS, estimator_class, make_estimator, needs_samples
from sysid.estimators.runner import SessionPass, run_on_segments, segment_pass
from sysid.io.atomic import atomic_open, atomic_write_text, output_dir
from sysid.io.calibration import (
    DISPLAY_UNITS,
    PARAMETER_NAMES,
    PARAMETERS,
    SENSOR_PARAMETERS,
    Calibration,
)
from sysid.io.session import iter_session, read_meta, truth_path
from sysid.model.chunk import Chunk, SessionMeta
from sysid.model.errors import ConfigError, SysidError
from sysid.stream.segments import SegmentStats

if TYPE_CHECKING:
    from sysid.stream.simulate import Simulator

UNITS = dict(PARAMETERS)
#: The baseline method, whose errors do not set the figure's scale.
BASELINE = "traditional"
SIGMA_GUIDE = 3.0


class ResultRow(TypedDict):
    """One long-format row of ``CompareResult.rows`` (document units; nan where unknown)."""

    method: str
    parameter: str
    unit: str
    value: float
    sigma: float
    truth: float
    error: float
    normalised: float
    seconds: float


def available_methods(methods: Sequence[str] | None = None,
                      default: Sequence[str] | None = None) -> tuple[list[str], dict[str, str]]:
    """The methods to run and the ones skipped (name -> reason).

    ``None`` means every method of ``default`` (None: every method in ``METHODS``; the Monte Carlo
    runs take ``NORM_METHODS``, as the systematic family costs 10-100x more a trial) whose
    module imports (a method still being written is skipped with the import error as the
    reason); an explicitly requested method that does not import is an error."""
    names = list(methods if methods is not None else default if default is not None
                 else METHODS)
    ok: list[str] = []
    skipped: dict[str, str] = {}
    for name in names:
        try:
            estimator_class(name)
        except (ImportError, AttributeError) as exc:
            if methods is not None:
                raise ConfigError(f"method {name!r} is not available: {exc}") from None
            skipped[name] = f"{type(exc).__name__}: {exc}"
        else:
            ok.append(name)
    return ok, skipped


def format_skipped(skipped: dict[str, str]) -> str:
    return "skipped (not importable yet): " + "; ".join(f"{k} ({v})" for k, v in skipped.items())


def format_refused(refused: dict[str, str], methods: int) -> str:
    """One line: how many of ``methods`` refused, and each with its refusal."""
    return (f"refused: {len(refused)} of {methods} methods: "
            + "; ".join(f"{k} ({v})" for k, v in refused.items()))


@dataclass
class MethodRun:
    """One method on the session. ``seconds``: estimator time (reading excluded);
    ``read_seconds``: time spent reading the file; ``error``: the refusal that ended it, the
    ``SysidError``'s class and message (then no calibration). Any other exception is a bug and
    propagates."""

    method: str
    calibration: Calibration | None
    seconds: float
    read_seconds: float
    samples: int
    error: str | None = None

    @property
    def notes(self) -> str:
        if self.error:
            return f"refused: {self.error}"
        why = self.calibration.unobservable if self.calibration else []
        return "; ".join(f"{u.what} unobservable: {u.reason}" for u in why)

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

    @property
    def refused(self) -> dict[str, str]:
        """The methods that refused the session: method -> the refusal."""
        return {r.method: r.error for r in self.runs if r.error is not None}

    def rows(self) -> list[ResultRow]:
        """Long-format rows: method, parameter, unit, value, sigma, truth, error, normalised,
        seconds (document units)."""
        t = self.truth.values() if self.truth is not None else None
        out: list[ResultRow] = []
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

    def _cell(self, row: ResultRow, k: float) -> str:
        """A terminal cell, values scaled by ``k`` (to the display unit)."""
        if self.truth is not None:
            err, z = k * row["error"], row["normalised"]
            if not math.isfinite(err):
                return "-"
            if not math.isfinite(z):
                return f"{err:+.1e}"
            return f"{err:+.1e} ({z:+.1f})" if abs(z) < 99.95 else f"{err:+.1e} ({z:+.0f})"
        value, sigma = k * row["value"], k * row["sigma"]
        if not math.isfinite(value):
            return "-"
        return f"{value:.6g}" + (f" ± {sigma:.1e}" if math.isfinite(sigma) else "")

    def _by_parameter(self) -> dict[str, dict[str, ResultRow]]:
        table: dict[str, dict[str, ResultRow]] = {n: {} for n in PARAMETER_NAMES}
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

    def format(self, columns: int | None = None) -> str:
        """The comparison as a terminal table (rows: parameters; columns: methods), split into
        blocks of methods that fit ``columns`` characters (default: the terminal's width)."""
        import shutil

        width = 18 if self.truth is not None else 24
        columns = columns or shutil.get_terminal_size((120, 40)).columns
        methods = [r.method for r in self.runs]
        lines = [f"session {self.session}: {self.duration_s:.0f} s of data, "
                 f"{len(methods)} methods"]
        if self.truth is not None:
            lines.append("cells: error = estimate - truth (in the row's unit), and (error / sigma)")
        else:
            lines.append("cells: estimate ± one-sigma (no truth file beside the session)")
        per_block = max(1, (columns - 24) // width)
        n_blocks = math.ceil(len(methods) / per_block) if methods else 1
        size = math.ceil(len(methods) / n_blocks) if methods else 0
        table = self._by_parameter()
        for b in range(n_blocks):
            block = methods[b * size:(b + 1) * size]
            if b:
                lines.append("")
            # every cell after a space: a cell that fills its width must not touch the next
            lines.append(f"{'parameter':<17}{'unit':>6} " + "".join(f" {m:>{width - 1}}"
                                                                  for m in block))
            for name, cells in table.items():
                unit, k = DISPLAY_UNITS[name]
                lines.append(f"{name:<17}{unit:>6} " + "".join(
                    f" {self._cell(cells[m], k):>{width - 1}}" for m in block))
        return "\n".join([*lines, "", self.summary()])

    def summary(self) -> str:
        """The answer, one line per method: its time, error/sigma over the 18 sensor
        parameters (with a truth), the frame unification and any notes."""
        lines = [f"{method}: {speed}; error/sigma over the 18 sensor parameters: {zs}; "
                 f"unification: {variant}" + (f"; {notes}" if notes else "")
                 for method, speed, zs, variant, notes in self._method_lines()]
        if self.runs:
            lines.append(f"reading the file: {self.runs[0].read_seconds:.3f} s per pass")
        if self.refused:
            lines.append(format_refused(self.refused, len(self.runs)))
        if self.skipped:
            lines.append(format_skipped(self.skipped))
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.format()

    def _repr_markdown_(self) -> str:  # Jupyter renders the comparison as its tables
        return self.markdown()

    def to_dataframe(self) -> Any:
        """The long-format rows (``rows()``) as a pandas DataFrame (pandas must be installed:
        ``pip install 'sysid[notebook]'``)."""
        import pandas as pd

        return pd.DataFrame(self.rows())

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
            unit, k = DISPLAY_UNITS[name]
            row = [f"`{name}`", unit] + ([_g(k * t[name])] if t is not None else [])
            for m in methods:
                c = cells[m]
                row += [_g(k * c["value"]), _g(k * c["sigma"], 2)]
                if t is not None:
                    row += [_g(k * c["error"], 2), _f(c["normalised"])]
            lines.append("| " + " | ".join(row) + " |")
        lines += ["", "| method | time | error/sigma (18 sensor parameters) | unification | "
                  "notes |", "|---|---|---|---|---|"]
        lines += ["| " + " | ".join(x or "" for x in ml) + " |" for ml in self._method_lines()]
        if self.refused:
            lines += ["", format_refused(self.refused, len(self.runs))]
        if self.skipped:
            lines += ["", format_skipped(self.skipped)]
        return "\n".join(lines) + "\n"

    def write(self, out_dir: str | Path) -> dict[str, Path]:
        """Write ``NAME.compare.md``, ``.csv`` and ``.png`` into ``out_dir`` (made if missing);
        returns them (also kept in ``files``)."""
        out, stem = output_dir(out_dir), self.session.stem
        self.files = {"markdown": out / f"{stem}.compare.md",
                      "csv": out / f"{stem}.compare.csv", "figure": out / f"{stem}.compare.png"}
        atomic_write_text(self.files["markdown"], self.markdown())
        self.write_csv(self.files["csv"])
        self.plot(self.files["figure"])
        return self.files

    def write_csv(self, path: Path) -> None:
        rows = self.rows()
        with atomic_open(path, "w") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["method"])
            w.writeheader()
            for r in rows:
                w.writerow({k: (f"{v:.17g}" if isinstance(v, float) else v) for k, v in r.items()})

    def plot(self, path: Path) -> None:
        """One panel per parameter. With a truth: each method's error / its own sigma, with
        +-3 guides, on a scale set by the methods other than the baseline (``traditional``,
        whose errors are many sigma): a point beyond the scale sits on the edge as a triangle
        with its value written beside it. Without a truth: the estimates with one-sigma bars."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        table = self._by_parameter()
        methods = [r.method for r in self.runs]
        ncol = 8
        nrow = math.ceil(len(table) / ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(2.4 * ncol, 2.1 * nrow), squeeze=False)
        colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
        truth = self.truth is not None
        for ax, (name, cells) in zip(axes.flat, table.items(), strict=False):
            unit, k = DISPLAY_UNITS[name]  # the estimates in the tables' units
            if truth:
                z = {m: cells[m]["normalised"] for m in methods}
                core = [abs(v) for m, v in z.items() if m != BASELINE and math.isfinite(v)]
                lim = 1.15 * max([SIGMA_GUIDE + 1.0, *core])
                for g in (-SIGMA_GUIDE, SIGMA_GUIDE):
                    ax.axhline(g, color="tab:red", lw=0.8, ls="--")
                ax.axhline(0.0, color="0.6", lw=0.8)
                for i, m in enumerate(methods):
                    if not math.isfinite(z[m]):
                        continue
                    c = colors[i % len(colors)]
                    if abs(z[m]) <= lim:
                        ax.plot([i], [z[m]], "o", color=c, ms=4)
                    else:
                        edge = math.copysign(0.93 * lim, z[m])
                        ax.plot([i], [edge], "^" if z[m] > 0 else "v", color=c, ms=6)
                        ax.annotate(f"{z[m]:+.0f}", (i, edge), xytext=(4, 0),
                                    textcoords="offset points", fontsize=6, va="center")
                ax.set_ylim(-lim, lim)
            else:
                for i, m in enumerate(methods):
                    y, s = k * cells[m]["value"], k * cells[m]["sigma"]
                    if math.isfinite(y):
                        ax.errorbar([i], [y], yerr=[s] if math.isfinite(s) else None, fmt="o",
                                    color=colors[i % len(colors)], capsize=3, ms=4)
            ax.set_title(f"{name} [{unit}]", fontsize=8)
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
        what = ("error / sigma (each method's own sigma), ±3 guides; a triangle: beyond the "
                "scale, value beside it" if truth else "estimate with one-sigma bars")
        fig.suptitle(f"{self.session.name}: {what}", fontsize=10)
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


class RunObserver(Protocol):
    """Watches one method's run (``runner.run_estimator`` callbacks, then the final estimate)."""

    def on_chunk(self, est: Any, chunk: Chunk) -> None: ...
    def on_segment(self, est: Any, seg: SegmentStats) -> None: ...
    def finish(self, est: Any, cal: Calibration) -> None: ...


class RunRecorder(Protocol):
    """What an ``ObserverFactory`` returns: one observer per method, closed at the end (a rerun
    ``viz.logger.RunLogger`` is one)."""

    def observer(self, name: str) -> RunObserver: ...
    def close(self) -> None: ...


#: Builds the recorder of a comparison from the session's meta and truth (None when unknown),
#: e.g. ``functools.partial(RunLogger, "log.rrd")``: the caller (CLI, demo) picks it, so this
#: module never imports the layers above it.
ObserverFactory = Callable[[SessionMeta, Calibration | None], RunRecorder]


def run_compare(source: str | Path | Simulator, methods: Sequence[str] | None = None,
                out_dir: str | Path | None = None,
                observe: ObserverFactory | None = None) -> CompareResult:
    """Run every method (default: every importable method) on ``source``: a session CSV
    (its truth ``NAME.truth.json`` when present) or a ``Simulator`` (its truth known). With
    ``out_dir``, write ``NAME.compare.md``, ``.csv`` and ``.png`` there
    (``CompareResult.write``); with ``observe``, every method's run is watched by an observer
    of the recorder it builds (closed at the end, also on failure)."""
    if isinstance(source, str | Path):
        session = Path(source)
        meta = read_meta(session)
        tp = truth_path(session)
        truth = Calibration.load(tp) if tp.is_file() else None
        stream: Iterable[Chunk] = iter_session(session)
    else:
        session, meta, truth = Path(source.plan.name), source.meta, source.truth_calibration()
        stream = source.chunks()
    out = output_dir(out_dir) if out_dir is not None else None  # before the work
    names, skipped = available_methods(methods)
    logger = observe(meta, truth) if observe is not None else None
    runs = []
    try:
        observers = {m: logger.observer(m) for m in names} if logger is not None else {}
        chunks = _TimedChunks(stream)
        t0 = time.perf_counter()

        def on_chunk(chunk: Chunk) -> None:  # the observers' rig view (no estimator needed)
            for obs in observers.values():
                obs.on_chunk(None, chunk)

        try:  # one pass (reading, guard, segment statistics) serves every method
            shared = segment_pass(meta, chunks, on_chunk=on_chunk if observers else None,
                                  keep_chunks=any(map(needs_samples, names)))
        except SysidError as exc:  # the session refused: every method with it
            refused = f"{type(exc).__name__}: {exc}"
            runs = [MethodRun(m, None, time.perf_counter() - t0, chunks.seconds, 0, refused)
                    for m in names]
        else:
            runs = [_run_one(m, shared, meta, observers.get(m), chunks.seconds) for m in names]
    finally:
        if logger is not None:
            logger.close()
    duration = runs[0].samples / meta.sample_rate_hz if runs else 0.0
    result = CompareResult(session, duration, truth, runs, skipped)
    if out is not None:
        result.write(out)
    return result


def _run_one(method: str, shared: SessionPass, meta, obs, read_seconds: float) -> MethodRun:
    """``method`` on the shared pass; its time is the estimator's own (the pass is shared). A
    refusal (``SysidError``) is this method's result; anything else propagates."""
    t0 = time.perf_counter()
    try:
        est = make_estimator(method, meta)
        res = run_on_segments(est, shared, on_segment=obs.on_segment if obs else None,
                              final=False)
    except SysidError as exc:
        return MethodRun(method, None, time.perf_counter() - t0, read_seconds,
                         shared.samples, f"{type(exc).__name__}: {exc}")
    if obs is not None:
        obs.finish(est, res.calibration)
    return MethodRun(method, res.calibration, res.seconds, read_seconds, res.samples)


# -- the paper's printed results and the accuracy targets ----------------------------------------

#: Table 3 of Dong et al. 2018: (our flat name, the paper's label, real value, norm-observation
#: result, previous-method result), as printed (the strings keep the printed precision).
PAPER_TABLE3: tuple[tuple[str, str, str, str, str], ...] = (
    ("gyro.dKx", "ΔK_x^g", "0.002", "0.00200", "0.00195"),
    ("gyro.dKy", "ΔK_y^g", "-0.0015", "-0.001494", "-0.001463"),
    ("gyro.dKz", "ΔK_z^g", "-0.0015", "-0.001492", "-0.001484"),
    ("gyro.bx", "b_x^g (deg/h)", "-0.34", "-0.3363", "-0.2912"),
    ("gyro.by", "b_y^g (deg/h)", "0.17", "0.1664", "0.2527"),
    ("gyro.bz", "b_z^g (deg/h)", "-0.02", "-0.0509", "0.0770"),
    ("body.m12", "m_12^g (rad)", "0.0001", "0.000094", "-0.001320"),
    ("body.m13", "m_13^g (rad)", "0.0001", "0.000082", "-0.000414"),
    ("body.m21", "m_21^g (rad)", "0.0002", "0.000211", "0.001626"),
    ("body.m23", "m_23^g (rad)", "0.0001", "0.000003", "-0.003502"),
    ("body.m31", "m_31^g (rad)", "-0.0006", "-0.000585", "-0.000017"),
    ("body.m32", "m_32^g (rad)", "0.0005", "0.000597", "0.004044"),
    ("accel.dKx", "ΔK_x^a", "0.002", "0.00194", "0.00192"),
    ("accel.dKy", "ΔK_y^a", "0.008", "0.00802", "0.00805"),
    ("accel.dKz", "ΔK_z^a", "0.006", "0.00601", "0.00600"),
    ("accel.bx", "b_x^a (g)", "0.0008", "0.000795", "0.000797"),
    ("accel.by", "b_y^a (g)", "-0.001", "-0.00101", "-0.00093"),
    ("accel.bz", "b_z^a (g)", "-0.0032", "-0.003182", "-0.003275"),
    ("accel.yx", "Δθ_yx (rad)", "0.0001", "0.000099", "0.001538"),
    ("accel.zx", "Δθ_zx (rad)", "0.0001", "0.000062", "0.000670"),
    ("accel.zy", "Δθ_zy (rad)", "0.0001", "0.000161", "0.003689"),
)
#: Table 4: the angular-position errors (arcsec) and, per parameter and method, the printed
#: calibration error (true minus estimate, one run).
PAPER_TABLE4_ANGLES_ARCSEC = (1.0, 60.0, 600.0, 3600.0, 36000.0)
PAPER_TABLE4: dict[str, dict[str, tuple[float, ...]]] = {
    "accel.dKx": {"norm observation": (5.72e-5, 5.72e-5, 5.72e-5, 5.72e-5, 5.53e-5),
                  "previous method": (2.86e-5, 8.27e-5, 5.736e-4, 3.4293e-3, 0.0478571)},
    "gyro.by": {"norm observation": (3.5948e-3, 3.5805e-3, 3.4497e-3, 3.7272e-3, -4.2393e-3),
                "previous method": (-0.0392233, -0.0827004, -0.0932480, -3.5974274, -1.8023093)},
}
GYRO_MATRIX = ("body.m12", "body.m13", "body.m21", "body.m23", "body.m31", "body.m32")


def paper_error(printed: str, real: str) -> float:
    """|printed - real| of a Table 3 entry; where that is zero at the printed precision, half a
    unit in the last printed place (the most the rounding can hide)."""
    err = abs(float(printed) - float(real))
    if err > 0:
        return err
    decimals = len(printed.split(".")[1]) if "." in printed else 0
    return 0.5 * 10.0 ** -decimals


@dataclass
class Check:
    """A target measured on a Monte Carlo summary: PASS/FAIL with what was measured."""

    name: str
    passed: bool
    detail: str

    def line(self) -> str:
        return f"{'PASS' if self.passed else 'FAIL'} {self.name}: {self.detail}"


def crb_factor(runs: int, parameters: int = 18, alpha: float = 1e-3,
               floor: float = 1.15) -> float:
    """The measured RMS / true RMS that an unbiased estimator exceeds on any of
    ``parameters`` parameters with probability at most ``alpha`` over ``runs`` runs
    (RMS^2 / true RMS^2 is chi-square with ``runs`` degrees of freedom over ``runs``;
    Bonferroni over the parameters), and at least ``floor`` (1.15: the efficiency target).
    With the floor: 2.7 at 3 runs, 1.19 at 200."""
    from scipy.stats import chi2

    return max(floor, math.sqrt(float(chi2.ppf(1.0 - alpha / parameters, runs)) / runs))


def check_crb(summary, point: int, label: str, method: str = "norm-exact",
              factor: float = 1.15, p_low: float = 1e-3) -> Check:
    """``method``'s RMS error within the CRB's band for all 18 sensor parameters: at most
    ``factor`` x the CRB, and no lower than an efficient estimator's RMS over n runs goes but
    with probability ``p_low`` (``sqrt(chi2_n(p_low) / n)`` x the CRB): an RMS below the bound
    means a wrong bound or a wrong error. Fails when any trial of ``method`` refused."""
    from scipy.stats import chi2

    rows = {n: summary.get(point, method, n) for n in SENSOR_PARAMETERS}
    ratios = {n: r["rms_over_crb"] for n, r in rows.items()}
    refused = max(r.get("refused", 0) for r in rows.values())
    runs = min(r["n"] for r in rows.values())
    low = float(np.sqrt(chi2.ppf(p_low, runs) / runs)) if runs else math.inf
    worst = max(ratios, key=lambda n: ratios[n] if math.isfinite(ratios[n]) else math.inf)
    bad = [n for n, r in ratios.items() if not low <= r <= factor]
    detail = (f"{method} RMS/CRB in [{low:.3f}, {factor}] for the 18 sensor parameters at "
              f"{label}: worst {worst} {ratios[worst]:.3f}, lowest "
              f"{min(ratios.values()):.3f}" + (f"; outside: {', '.join(bad)}" if bad else "")
              + (f"; {refused} trial(s) refused" if refused else ""))
    return Check(f"RMS within [{low:.2f}, {factor}] x CRB ({label})", not bad and not refused,
                 detail)


def check_gyro_matrix(summary, point: int, table: dict[str, np.ndarray], label: str,
                      method: str = "norm-exact", limit: float = 2e-5) -> Check:
    """Body-frame gyro misalignments m12..m32: RMS below ``limit`` rad, with the angle-free
    unification on every trial."""
    rms = {n: summary.get(point, method, n)["rms"] for n in GYRO_MATRIX}
    sel = (table["point"] == point) & (table["method"] == method)
    variants = sorted(set(table["variant"][sel].tolist()))
    worst = max(rms, key=lambda n: rms[n] if math.isfinite(rms[n]) else math.inf)
    ok = all(r < limit for r in rms.values()) and variants == ["angle-free"]
    return Check(f"gyro matrix m12..m32 RMS < {limit:g} rad ({label})", ok,
                 f"{method} worst {worst} {rms[worst]:.3g} rad, unification "
                 f"{', '.join(variants) or '-'} (the paper's procedure: about 1.5e-4)")


def check_table3(summary, point: int, label: str, table: dict[str, np.ndarray],
                 method: str = "norm-exact", factor: float = 1.0) -> Check:
    """``method``'s RMS error below ``factor`` x the paper's Table 3 (norm observation) error
    for every row whose paper error is above the CRB (below it, no unbiased estimator's RMS
    can reach the paper's one run: such rows are listed, not checked). A row that fails says
    how often one run's |error| was below the paper's."""
    worse, unreachable = [], []
    for name, _, real, norm, _ in PAPER_TABLE3:
        row = summary.get(point, method, name)
        rms, paper = row["rms"], paper_error(norm, real)
        if row["crb"] > paper:
            unreachable.append(name)
            continue
        if not rms < factor * paper:
            sel = (table["point"] == point) & (table["method"] == method) & (
                table["parameter"] == name)
            below = float(np.mean(np.abs(table["error"][sel]) < paper))
            worse.append(f"{name} {rms:.2g} vs {paper:.2g} (one run below it in "
                         f"{below:.0%} of runs)")
    checked = len(PAPER_TABLE3) - len(unreachable)
    times = f"{factor:.2g} x " if factor != 1.0 else ""
    detail = (f"{method} RMS below {times}the paper's Table 3 error on "
              f"{checked - len(worse)}/{checked} rows at {label}")
    if worse:
        detail += "; not below: " + ", ".join(worse)
    if unreachable:
        detail += (f"; not checked (the paper's one-run error is under the CRB): "
                   f"{', '.join(unreachable)}")
    return Check(f"below {times}the paper's Table 3 errors ({label})", not worse, detail)
