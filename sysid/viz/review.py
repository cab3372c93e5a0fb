"""Reading a calibration log back (``sysid review``): what it holds, each estimator's final
table and events, and the convergence drawn with matplotlib for machines without a display.

The log is read with ``rerun.chunk.RrdReader`` and pyarrow only (``rerun.dataframe`` does not
exist in rerun-sdk 0.41). Entities as ``viz.logger`` writes them.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from rerun.chunk import RrdReader

from sysid.io.atomic import atomic_open, output_dir
from sysid.io.calibration import DISPLAY_UNITS, PARAMETER_NAMES
from sysid.model.errors import InputError
from sysid.model.frames import Array
from sysid.viz.blueprint import BASELINE, GROUPS, UNITS, kind_rows

SIGMA_BAND = 3.0  # the band the logger writes: [estimate, -3 sigma, +3 sigma(, truth)]


def _list_rows(col: pa.Array) -> list[Array]:
    """Rows of a list<float64> column as numpy arrays."""
    flat = col.flatten().to_numpy(zero_copy_only=False)
    offsets = col.offsets.to_numpy()
    return [flat[offsets[i]:offsets[i + 1]] for i in range(len(col))]


def _open_rrd(path: str | os.PathLike[str]) -> tuple[list[Any], bool]:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file" if not p.exists() else f"{p}: not a file")
    try:
        reader = RrdReader(p)
        return list(reader.stream().to_chunks()), len(reader.blueprints()) > 0
    except (RuntimeError, ValueError) as exc:
        msg = " ".join(str(exc).split())
        raise InputError(f"{p}: not a readable rerun log ({msg})") from None


def _seconds(col: pa.Array) -> Array:
    """A timeline column in s (durations are stored in ns)."""
    vals = col.cast(pa.int64()).to_numpy(zero_copy_only=False).astype(float)
    return vals / 1e9 if pa.types.is_duration(col.type) else vals


@dataclass
class Series:
    """One estimator's parameter over the run: times (s) and rows [estimate, lo, hi(, truth)]
    sorted by time."""

    t_s: Array
    rows: Array

    @property
    def value(self) -> Array:
        return self.rows[:, 0]

    @property
    def sigma(self) -> Array:
        return (self.rows[:, 2] - self.rows[:, 1]) / (2 * SIGMA_BAND)

    @property
    def truth(self) -> float:
        return float(self.rows[-1, 3]) if self.rows.shape[1] > 3 else math.nan


@dataclass
class LogContents:
    """What ``read_log`` found: row counts per entity, timeline ranges, the parameter series
    per estimator and flat name, the events per estimator as (t_s, level, text)."""

    path: Path
    entities: dict[str, int] = field(default_factory=dict)
    timelines: dict[str, tuple[float, float]] = field(default_factory=dict)
    series: dict[str, dict[str, Series]] = field(default_factory=dict)
    events: dict[str, list[tuple[float, str, str]]] = field(default_factory=dict)
    blueprint: bool = False


def read_log(path: str | os.PathLike[str]) -> LogContents:
    """Read a calibration log. Raises InputError for a missing file and for one rerun cannot
    read."""
    chunks, has_blueprint = _open_rrd(path)
    out = LogContents(Path(path), blueprint=has_blueprint)
    parts_of: dict[str, list[tuple[Array, list[Array]]]] = {}
    ranges: dict[str, list[float]] = {}
    for ch in chunks:
        ep = ch.entity_path
        if ep.startswith("/__"):
            continue
        out.entities[ep] = out.entities.get(ep, 0) + ch.num_rows
        if ch.is_static or ch.num_rows == 0:
            continue
        rb = ch.to_record_batch()
        for tl in ch.timeline_names:
            vals = _seconds(rb.column(tl))
            lo, hi = ranges.get(tl, [math.inf, -math.inf])
            ranges[tl] = [min(lo, float(vals.min())), max(hi, float(vals.max()))]
        if "t" not in rb.schema.names:
            continue
        parts = ep.strip("/").split("/")
        if len(parts) == 4 and parts[0] == "estimators" and f"{parts[2]}.{parts[3]}" in UNITS \
                and "Scalars:scalars" in rb.schema.names:
            parts_of.setdefault(ep, []).append((_seconds(rb.column("t")),
                                                _list_rows(rb.column("Scalars:scalars"))))
        elif len(parts) == 3 and parts[0] == "estimators" and parts[2] == "events":
            levels = rb.column("TextLog:level").to_pylist() if "TextLog:level" in \
                rb.schema.names else [["INFO"]] * rb.num_rows
            out.events.setdefault(parts[1], []).extend(
                (float(t), (lv or ["INFO"])[0], txt[0]) for t, lv, txt in zip(
                    _seconds(rb.column("t")), levels, rb.column("TextLog:text").to_pylist(),
                    strict=True))
    out.timelines = {k: (v[0], v[1]) for k, v in sorted(ranges.items())}
    order = {n: i for i, n in enumerate(PARAMETER_NAMES)}
    for ep, pieces in sorted(parts_of.items(), key=lambda kv: order[".".join(
            kv[0].strip("/").split("/")[2:])]):
        _, name, group, param = ep.strip("/").split("/")
        t = np.concatenate([p[0] for p in pieces])
        rows = [r for p in pieces for r in p[1]]
        width = max(len(r) for r in rows)
        R = np.array([np.pad(r, (0, width - len(r)), constant_values=np.nan) for r in rows])
        i = np.argsort(t, kind="stable")
        t, R = t[i], R[i]
        last = np.append(np.diff(t) != 0, True)  # a row sent again at its time replaces it
        out.series.setdefault(name, {})[f"{group}.{param}"] = Series(t[last], R[last])
    for ev in out.events.values():
        ev.sort(key=lambda e: e[0])
    return out


def summarize_rrd(path: str | os.PathLike[str]) -> dict[str, Any]:
    """What a log holds: entity paths (with row counts), the range of each timeline (``t`` in
    s), each estimator's final logged estimate per flat parameter (value, sigma, truth, t_s)
    and its events.

    Raises InputError for a missing file and for one rerun cannot read."""
    log = read_log(path)
    estimators: dict[str, dict[str, dict[str, float]]] = {}  # name -> flat -> entry
    for name, params in log.series.items():
        estimators[name] = {}
        for flat, s in params.items():
            entry = {"value": float(s.value[-1]), "sigma": float(s.sigma[-1]),
                     "t_s": float(s.t_s[-1])}
            if math.isfinite(s.truth):
                entry["truth"] = s.truth
            estimators[name][flat] = entry
    return {"path": str(path), "entities": dict(sorted(log.entities.items())),
            "timelines": log.timelines, "estimators": estimators, "events": log.events,
            "blueprint": log.blueprint}


def format_summary(summary: dict[str, Any], detail: bool = True) -> str:
    """The summary as text: the time ranges, then per estimator its final table (value, sigma,
    truth, error / sigma) and its events; without ``detail``, one line per estimator (how many
    parameters lie within 3 sigma of the truth, the largest |error / sigma|, the events)."""
    if not detail:
        return _brief(summary)
    lines = [f"rerun log {summary['path']}" + ("" if summary["blueprint"] else
                                                " (no blueprint)")
             + f": {len(summary['entities'])} entities"]
    for tl, (lo, hi) in summary["timelines"].items():
        lines.append(f"  {tl}: {lo:.6g} .. {hi:.6g} s" if tl == "t"
                     else f"  {tl}: {int(lo)} .. {int(hi)}")
    for name, params in summary["estimators"].items():
        t_end = max(p["t_s"] for p in params.values())
        lines.append(f"\n{name}: final estimates (t = {t_end:.6g} s)")
        lines.append(f"  {'parameter':<18}{'unit':>6}{'value':>14}{'sigma':>11}{'truth':>14}"
                     f"{'err/sigma':>11}")
        for flat, p in params.items():
            truth = p.get("truth", math.nan)
            z = (p["value"] - truth) / p["sigma"] if p["sigma"] > 0 else math.nan
            mark = "" if not math.isfinite(z) else "  ok" if abs(z) <= SIGMA_BAND else "  OUT"
            unit, k = DISPLAY_UNITS[flat]
            lines.append(f"  {flat:<18}{unit:>6}{_num(k * p['value'], 14)}"
                         f"{_num(k * p['sigma'], 11, '.3g')}{_num(k * truth, 14)}"
                         f"{_num(z, 11, '+.2f')}{mark}")
        events = summary["events"].get(name, [])
        lines.append(f"  events ({len(events)}):" if events else "  events: none")
        lines += [f"    t = {t:8.2f} s  {level:<5} {text}" for t, level, text in events]
    if not summary["estimators"]:
        lines.append("no estimator series in this log")
    return "\n".join(lines)


def _brief(summary: dict[str, Any]) -> str:
    lines = [f"rerun log {summary['path']}: {len(summary['estimators'])} estimator(s)"]
    for name, params in summary["estimators"].items():
        z = [(p["value"] - p["truth"]) / p["sigma"] for p in params.values()
             if p["sigma"] > 0 and math.isfinite(p.get("truth", math.nan))]
        z = [v for v in z if math.isfinite(v)]
        events = summary["events"].get(name, [])
        fit = (f"{sum(abs(v) <= SIGMA_BAND for v in z)} of {len(z)} within {SIGMA_BAND:g} sigma "
               f"of the truth (largest |error/sigma| {max(map(abs, z)):.2f})" if z else
               f"{len(params)} parameters (no truth)")
        lines.append(f"  {name}: {fit}; events: {len(events) or 'none'}")
    if not summary["estimators"]:
        lines.append("no estimator series in this log")
    return "\n".join(lines)


def _num(x: float, width: int, fmt: str = ".6g") -> str:
    return format(x, fmt).rjust(width) if math.isfinite(x) else "-".rjust(width)


def render_pngs(path: str | os.PathLike[str], out_dir: str | os.PathLike[str]) -> list[Path]:
    """Convergence figures of a log with matplotlib (no display needed), one PNG per parameter
    group (``accel``, ``gyro``, ``body``: per parameter the error from truth, or the estimate,
    with its +-3 sigma band, over the whole session; the baseline in a figure of its own) and
    ``summary.png`` (final error / sigma per parameter and estimator, +-3 guides). Returns the
    files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log = read_log(path)
    if not log.series:
        raise InputError(f"{path}: no estimator series in this log (was it written by sysid?)")
    out = output_dir(out_dir)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    shared = [n for n in log.series if n != BASELINE]
    colour = {n: colours[i % len(colours)] for i, n in enumerate(shared)}
    colour[BASELINE] = "0.45"
    t_end = log.timelines.get("t", (0.0, 1.0))[1]
    files = []
    figures = [(g, g, shared) for g in GROUPS if shared]
    if BASELINE in log.series:
        figures.append((BASELINE, "all", [BASELINE]))
    for stem, group, names in figures:
        flats = [f for g in (GROUPS if group == "all" else (group,)) for _, fl in kind_rows(g)
                 for f in fl if any(f in log.series[n] for n in names)]
        if not flats:
            continue
        ncol = 3 if group != "all" else 6
        nrow = math.ceil(len(flats) / ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(5.0 * ncol, 2.6 * nrow), squeeze=False,
                                 sharex=True)
        for ax, flat in zip(axes.flat, flats, strict=False):
            truth_known, span = False, 0.0
            for k, n in enumerate(names):
                s = log.series[n].get(flat)
                if s is None:
                    continue
                ref = s.truth if math.isfinite(s.truth) else 0.0
                truth_known |= math.isfinite(s.truth)
                y = s.value - ref
                lo, hi = y - SIGMA_BAND * s.sigma, y + SIGMA_BAND * s.sigma
                if k == 0:  # the estimator in focus gets a filled band, the others its edges
                    ax.fill_between(s.t_s, lo, hi, color=colour[n], alpha=0.2, lw=0,
                                    step="post")
                else:
                    for edge in (lo, hi):
                        ax.plot(s.t_s, edge, drawstyle="steps-post", color=colour[n], lw=0.6,
                                alpha=0.6)
                ax.plot(s.t_s, y, drawstyle="steps-post", color=colour[n], lw=1.3, label=n)
                span = max(span, abs(y[-1]) + SIGMA_BAND * s.sigma[-1])
            if truth_known:
                ax.axhline(0.0, color="k", lw=0.8)
            if span > 0 and truth_known:  # the end of the run's scale: early bands run off it
                ax.set_ylim(-2.5 * span, 2.5 * span)
            unit = f" [{UNITS[flat]}]" if UNITS[flat] != "1" else ""
            ax.set_title(f"{flat}{unit}: " + ("error ±3σ" if truth_known else "estimate ±3σ"),
                         fontsize=9)
            ax.set_xlim(0.0, t_end)
            ax.tick_params(labelsize=7)
            ax.yaxis.get_offset_text().set_fontsize(7)
            ax.grid(alpha=0.3)
        for ax in list(axes.flat)[len(flats):]:
            ax.set_visible(False)
        for ax in axes[-1]:
            ax.set_xlabel("stream time t [s]", fontsize=8)
        handles = [plt.Line2D([], [], color=colour[n], lw=2) for n in names]
        top = 1 - 0.75 / fig.get_figheight()
        fig.legend(handles, names, loc="lower center", bbox_to_anchor=(0.5, top + 0.1 /
                   fig.get_figheight()), ncol=len(names), fontsize=9, frameon=False)
        fig.suptitle(f"{log.path.name}: {stem} convergence ({names[0]} with its ±3σ band, the "
                     "others their band edges)", fontsize=11, y=0.998)
        # fixed margins: tight_layout costs seconds per figure of this many axes
        fig.subplots_adjust(left=0.05, right=0.99, bottom=0.45 / fig.get_figheight(),
                            top=top, hspace=0.5, wspace=0.22)
        files.append(_save(fig, out / f"{stem}.png"))
        plt.close(fig)
    files.append(_summary_figure(log, out / "summary.png", colour))
    return files


def _summary_figure(log: LogContents, path: Path, colour: dict[str, str]) -> Path:
    """Final error / sigma (or the final sigma, without a truth) per parameter and estimator."""
    import matplotlib.pyplot as plt

    names = list(log.series)
    flats = [f for f in PARAMETER_NAMES if any(f in log.series[n] for n in names)]
    has_truth = any(math.isfinite(s.truth) for p in log.series.values() for s in p.values())
    fig, ax = plt.subplots(figsize=(16, 6))
    width = 0.8 / len(names)
    for i, n in enumerate(names):
        x, y = [], []
        for j, f in enumerate(flats):
            s = log.series[n].get(f)
            if s is None or not s.sigma[-1] > 0:
                continue
            x.append(j + (i - (len(names) - 1) / 2) * width)
            y.append((s.value[-1] - s.truth) / s.sigma[-1] if has_truth else s.value[-1])
        ax.scatter(x, np.clip(y, -10, 10) if has_truth else y, color=colour[n], s=22, label=n,
                   zorder=3)
    if has_truth:
        for g in (-SIGMA_BAND, SIGMA_BAND):
            ax.axhline(g, color="tab:red", lw=1, ls="--")
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_ylim(-10.5, 10.5)
        ax.set_ylabel("final (estimate - truth) / σ  (clipped to ±10)")
    else:
        ax.set_ylabel("final estimate")
    for j in range(len(flats)):
        ax.axvline(j + 0.5, color="0.9", lw=0.5, zorder=0)
    ax.set_xticks(range(len(flats)))
    ax.set_xticklabels(flats, rotation=60, ha="right", fontsize=8)
    ax.set_xlim(-0.5, len(flats) - 0.5)
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=9, frameon=False)
    ax.set_title(f"{log.path.name}: final estimates" + (", ±3σ guides" if has_truth else ""))
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return path


def _save(fig: Any, path: Path) -> Path:
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=80)
    return path


def read_blueprint(path: str | os.PathLike[str]) -> dict[str, dict[str, Any]]:
    """The views of a log's default blueprint by display name: ``kind`` (``TimeSeries``,
    ``TextDocument``, ...), ``contents`` (entity queries), ``hidden`` (entities switched off),
    ``legend`` (PlotLegend visible, None when unset), ``time_ranges`` and ``x_range`` (None
    bounds: the whole timeline), ``y_range`` ([[lo, hi]], None: automatic). For checking a
    layout without a viewer."""
    reader = RrdReader(Path(path))
    stores = reader.blueprints()
    if not stores:
        raise InputError(f"{path}: no blueprint in this log (was it written by sysid?)")
    comps: dict[str, dict[str, Any]] = {}
    for ch in reader.stream(store=stores[-1]).to_chunks():
        rb = ch.to_record_batch()
        row = comps.setdefault(ch.entity_path, {})
        for n in rb.schema.names:
            if ":" in n:
                vals = [v for v in rb.column(n).to_pylist() if v is not None]
                if vals:
                    row[n] = vals[-1]
    views: dict[str, dict[str, Any]] = {}
    for ep, row in comps.items():
        if not (ep.startswith("/view/") and "ViewBlueprint:display_name" in row):
            continue
        sub = {p[len(ep):]: c for p, c in comps.items() if p.startswith(ep + "/")}
        legend = sub.get("/PlotLegend", {}).get("PlotLegend:visible")
        views[row["ViewBlueprint:display_name"][0]] = {
            "kind": row["ViewBlueprint:class_identifier"][0],
            "contents": sub.get("/ViewContents", {}).get("ViewContents:query", []),
            "hidden": sorted(p.removeprefix("/ViewContents/overrides").removesuffix(
                "/visualizers") for p, c in sub.items()
                if c.get("EntityBehavior:visible") == [False]),
            "legend": None if legend is None else bool(legend[0]),
            "time_ranges": sub.get("/VisibleTimeRanges", {}).get("VisibleTimeRanges:ranges"),
            "x_range": sub.get("/TimeAxis", {}).get("TimeAxis:view_range"),
            "y_range": sub.get("/ScalarAxis", {}).get("ScalarAxis:range")}
    return views
