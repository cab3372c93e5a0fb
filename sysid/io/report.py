"""The calibration report: one self-contained, printable HTML page a lab files with the unit.

What it shows, in order: the sensor and the rig (the session's sidecar: site, sample rate,
pulse scale factors, stated noise, where the data came from and how it was labelled); the plan
and its schedule (``sysid.lab.schedule``), with the labelling's per-step report when the
session was labelled from a lab's log; every parameter with its value, sigma and the plan's
Cramer-Rao bound (``sysid.viz.live.plan_bounds``; the truth and the error in sigmas when the
session is simulated); the fit checks and what they scaled; the faults the guard found and how
they were handled; what was unobservable, implausible or refused; the figures, norm residuals
per segment and the convergence of every sigma over the segments
(``sysid.analysis.residuals``), as PNG images inside the page. No script, no external file:
the page reads the same from disk, a browser or paper (``@media print``).
"""

from __future__ import annotations

import base64
import html
import io
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sysid.analysis.residuals import Convergence, SegmentResiduals
from sysid.io.atomic import atomic_write_text
from sysid.io.calibration import PARAMETERS, SENSOR_PARAMETERS, Calibration
from sysid.model.chunk import RATE, STATIC, SessionMeta

_STYLE = """
body { font-family: "DejaVu Sans", Helvetica, Arial, sans-serif; font-size: 13px;
       color: #1b1b1b; max-width: 60em; margin: 1.5em auto; padding: 0 1em; }
h1 { font-size: 1.6em; margin-bottom: 0.1em; }
h2 { font-size: 1.2em; border-bottom: 2px solid #2b5d8a; padding-bottom: 0.15em;
     margin-top: 1.6em; color: #2b5d8a; }
.sub { color: #555; margin-top: 0; }
table { border-collapse: collapse; margin: 0.5em 0; font-variant-numeric: tabular-nums; }
th, td { border-bottom: 1px solid #ddd; padding: 0.15em 0.6em; text-align: right;
         white-space: nowrap; }
td.w { white-space: normal; text-align: left; }
th { background: #eef3f8; }
td.l, th.l { text-align: left; }
.ok { color: #1d7a2e; font-weight: bold; }
.bad { color: #b3261e; font-weight: bold; }
.summary { border: 1px solid #2b5d8a; background: #f6f9fc; padding: 0.6em 1em; }
.summary td { border: none; }
figure { margin: 0.8em 0; page-break-inside: avoid; }
figure img { max-width: 100%; }
figcaption { color: #444; font-size: 0.92em; }
.note { color: #555; font-size: 0.92em; }
@media print {
  body { max-width: none; margin: 0; font-size: 10.5px; }
  h2 { page-break-after: avoid; }
  table, figure, .summary { page-break-inside: avoid; }
}
"""


@dataclass
class ReportInput:
    """What a report is made from: the calibration (and its file), and optionally the session
    it came from: its sidecar, schedule rows (``sysid.lab.schedule.ScheduleRow``), the plan's
    bounds (document units, flat names), the truth, the residuals and the convergence."""

    calibration: Calibration
    source: str
    meta: SessionMeta | None = None
    schedule: list[Any] = field(default_factory=list)
    bounds: dict[str, float] | None = None
    truth: Calibration | None = None
    residuals: SegmentResiduals | None = None
    convergence: Convergence | None = None
    version: str = ""


def _e(x: Any) -> str:
    return html.escape(str(x))


def _num(x: Any, fmt: str = ".6g") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "&ndash;"
    return format(x, fmt) if isinstance(x, int | float) else _e(x)


def _table(head: list[str], rows: list[list[str]], left: int = 1, text_last: bool = False
           ) -> str:
    """An HTML table; the first ``left`` columns left-aligned and, with ``text_last``, the
    last column wrapped text (a reason, a warning); cells are HTML already."""
    def row(cells: list[str], tag: str) -> str:
        def cls(i: int) -> str:
            if text_last and i == len(cells) - 1:
                return " class=w" if tag == "td" else " class=l"
            return " class=l" if i < left else ""

        return "<tr>" + "".join(f"<{tag}{cls(i)}>{c}</{tag}>" for i, c in enumerate(cells)) \
            + "</tr>"

    return (f"<table><thead>{row(head, 'th')}</thead><tbody>"
            + "".join(row(r, "td") for r in rows) + "</tbody></table>")


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


# ------------------------------------------------------------------------------ sections


def _summary(r: ReportInput) -> str:
    cal, diag = r.calibration, r.calibration.diagnostics
    checks = []
    for sensor in ("accel", "gyro"):
        c = cal.fit_check(sensor)
        if c is not None and c.consistent is not None:
            verdict = ("<span class=ok>consistent</span>" if c.consistent else
                       "<span class=bad>not consistent</span>")
            checks.append(f"{sensor} {verdict}")
    uni = diag.get("unification")
    fit = uni.get("fit") if isinstance(uni, dict) else None
    ok = (fit.get("consistent") if isinstance(fit, dict) else getattr(fit, "consistent", None))
    if ok is not None:
        checks.append("frame unification " + ("<span class=ok>consistent</span>" if ok else
                                              "<span class=bad>not consistent</span>"))
    faults = diag.get("faults", {}) if isinstance(diag.get("faults"), dict) else {}
    events = sum(v for v in faults.get("events", {}).values() if isinstance(v, int | float))
    segs = diag.get("segments", {})
    rows = [["method", _e(cal.method)], ["document", _e(r.source)],
            ["session", _e(diag.get("session", "not named"))],
            ["segments", _e(", ".join(f"{v} {k}" for k, v in segs.items()) if isinstance(
                segs, dict) else segs)],
            ["fit checks", ", ".join(checks) or "&ndash;"],
            ["faults", f"{int(events)} event(s)" + (
                "" if not faults.get("refused") else f", {len(faults['refused'])} segment(s) "
                "refused")],
            ["unobservable", _e(", ".join(u.what for u in cal.unobservable) or "nothing")]]
    body = "".join(f"<tr><td class=l><b>{k}</b></td><td class=l>{v}</td></tr>" for k, v in rows)
    return f"<div class=summary><table>{body}</table></div>"


def _rig(meta: SessionMeta | None) -> str:
    if meta is None:
        return "<p class=note>No session given (--session): the sidecar is not shown.</p>"
    from sysid.model.chunk import ACCEL_NOISE_KEY, GYRO_NOISE_KEY, TURNTABLE_ANGLE_SIGMA_KEY

    ex = meta.extra
    rows = [["description", _e(meta.description or "&ndash;")],
            ["latitude", f"{meta.latitude_deg:.6g} deg"],
            ["local gravity", f"{meta.gravity_mps2:.8g} m/s<sup>2</sup>"],
            ["sample rate", f"{meta.sample_rate_hz:.6g} Hz"],
            ["accelerometer pulse scale", ", ".join(f"{v:.6g}" for v in
                                                    meta.scale.accel_pps_per_g)
             + " pulses/s per g"],
            ["gyro pulse scale", ", ".join(f"{v:.6g}" for v in
                                           meta.scale.gyro_pulses_per_arcsec)
             + " pulses/arcsec"],
            ["accelerometer noise density", _num(ex.get(ACCEL_NOISE_KEY))
             + " m/s<sup>2</sup>/&radic;Hz (stated)"],
            ["gyro noise density", _num(ex.get(GYRO_NOISE_KEY)) + " rad/s/&radic;Hz (stated)"],
            ["turntable angle sigma", _num(ex.get(TURNTABLE_ANGLE_SIGMA_KEY)) + " rad"]]
    label = ex.get("label")
    if isinstance(label, dict):
        rows += [["recorded in", _e(", ".join(label.get("source", [])))],
                 ["time origin removed", f"{_num(label.get('time_origin_s'), '.6f')} s"]]
        if label.get("clock_offset_s") is not None:
            rows.append(["table clock offset", f"{label['clock_offset_s']:+.4f} s "
                         "(table minus IMU)"])
    return _table(["", ""], [[f"<b>{k}</b>", v] for k, v in rows], left=1, text_last=True)


def _plan(r: ReportInput) -> str:
    meta = r.meta
    if meta is None or not isinstance(meta.plan, dict):
        return "<p class=note>The session's sidecar carries no plan table.</p>"
    out = [f"<p><b>{_e(meta.plan.get('name', ''))}</b> {_e(meta.plan.get('description', ''))}"
           "</p>"]
    if r.schedule:
        rows = [[str(s.step), s.mode, s.role, f"{s.start_s:.2f}", f"{s.duration_s:.2f}",
                 f"{s.outer_deg:.4f}", f"{s.middle_deg:.4f}", f"{s.inner_deg:.4f}",
                 f"{s.rate_dps:g}", str(s.revolutions), f"{s.slew_s:.2f}"] for s in r.schedule]
        out.append("<p class=note>The schedule a controller runs for it (start and duration "
                   "of each dwell or run, target angles in deg, rate in deg/s, the motion "
                   "before it in s):</p>")
        out.append(_table(["step", "mode", "role", "start s", "dur s", "outer", "middle",
                           "inner", "rate", "revs", "slew s"], rows, left=3))
    label = meta.extra.get("label")
    if isinstance(label, dict):
        rows = []
        for e in label.get("entries", []):
            status = e["status"]
            cls = "ok" if status == "matched" else "bad" if status in (
                "missing", "cut short") else ""
            span = (None if e.get("t_start_s") is None else e["t_end_s"] - e["t_start_s"])
            rows.append([_num(e.get("step"), "d"), _e(e["mode"]),
                         f"<span class={cls}>{_e(status)}</span>" if cls else _e(status),
                         _num(e.get("t_start_s"), ".2f"), _num(e.get("t_end_s"), ".2f"),
                         _num(span, ".2f"), _num(e.get("planned_s"), ".4g"),
                         _num(e.get("error_deg"), ".2f"), _num(e.get("score"), ".2f"),
                         _e(e.get("note", ""))])
        out.append(f"<p class=note>Labelled from the lab's recording with plan "
                   f"{_e(label.get('plan'))} (<code>sysid label</code>): each step's matched "
                   "time span (s from the first sample), attitude error and match score.</p>")
        out.append(_table(["step", "mode", "status", "start s", "end s", "dur s", "plan s",
                           "err deg", "score", "note"], rows, left=0, text_last=True))
        out += [f"<p class=note>{_e(n)}</p>" for n in label.get("notes", [])]
    return "".join(out)


def _parameters(r: ReportInput) -> str:
    cal = r.calibration
    values, sigmas = cal.values(), cal.sigmas()
    truth = r.truth.values() if r.truth is not None else None
    head = ["parameter", "unit", "value", "sigma", "bound", "sigma / bound"]
    if truth is not None:
        head += ["truth", "error / sigma"]
    rows = []
    for name, unit in PARAMETERS:
        v, s = values.get(name, math.nan), sigmas.get(name, math.nan)
        b = (r.bounds or {}).get(name, math.nan) if name in SENSOR_PARAMETERS else math.nan
        ratio = s / b if math.isfinite(s) and math.isfinite(b) and b > 0 else math.nan
        row = [f"<code>{_e(name)}</code>", _e(unit), _num(v, ".7g"), _num(s, ".3g"),
               _num(b, ".3g"), _num(ratio, ".2f")]
        if truth is not None:
            t = truth.get(name, math.nan)
            z = (v - t) / s if math.isfinite(t) and math.isfinite(s) and s > 0 else math.nan
            cls = "bad" if math.isfinite(z) and abs(z) > 3 else ""
            row += [_num(t, ".7g"), f"<span class={cls}>{_num(z, '+.2f')}</span>" if cls
                    else _num(z, "+.2f")]
        rows.append(row)
    note = ("<p class=note>sigma: the estimator's one-sigma, after the fit checks' scaling; "
            "bound: the Cramer-Rao bound of the plan's steps at the stated white noise "
            "(sample-time jitter, drifts and dwells longer than planned are not in it) "
            + ("(not available: the sidecar lacks the plan table or the noise densities)"
               if not r.bounds else "(sensor parameters)") + ".</p>")
    return note + _table(head, rows, left=2)


def _fits(cal: Calibration) -> str:
    diag = cal.diagnostics
    rows = []
    for label, key in (("accelerometer norm fit", "accel"), ("gyro norm fit", "gyro")):
        c = cal.fit_check(key)
        if c is not None:
            rows.append(_fit_row(label, vars(c)))
    uni = diag.get("unification")
    if isinstance(uni, dict) and uni.get("fit") is not None:
        f = uni["fit"]
        rows.append(_fit_row(f"frame unification ({uni.get('variant', '')})",
                             f if isinstance(f, dict) else vars(f)))
    noise = diag.get("noise", {})
    text = ""
    if isinstance(noise, dict):
        dof = noise.get("dof")
        known = (f"; degrees of freedom: accelerometer {dof.get('accel')}, gyro "
                 f"{dof.get('gyro')} (0: stated)") if isinstance(dof, dict) else ""
        text = (f"<p class=note>Noise: {_e(noise.get('source', '?'))}; weights: "
                f"{_e(noise.get('weights', '?'))}{_e(known)}.</p>"
                + "".join(f"<p class=bad>{_e(w)}</p>" for w in noise.get("warnings", [])))
    return text + _table(["fit", "chi2", "dof", "p-value", "consistent", "sigmas scaled by",
                          "warning"], rows, left=1, text_last=True)


def _fit_row(label: str, f: Mapping[str, Any]) -> list[str]:
    ok = f.get("consistent")
    verdict = ("&ndash;" if ok is None else "<span class=ok>yes</span>" if ok else
               "<span class=bad>no</span>")
    return [_e(label), _num(f.get("chi2"), ".4g"), _num(f.get("dof"), "d"),
            _num(f.get("p_value"), ".3g"), verdict, _num(f.get("scale"), ".3g"),
            _e(f.get("warning") or "")]


def _faults(cal: Calibration) -> str:
    f = cal.diagnostics.get("faults")
    if not isinstance(f, dict):
        return "<p class=note>No fault report in the document.</p>"
    events, samples = f.get("events", {}), f.get("samples", {})
    rows = [[_e(k), _num(v, "d"), _num(samples.get(k), "d")] for k, v in events.items()]
    out = [_table(["fault", "events", "samples"], rows)]
    handled = []
    for key, what in (("refused", "refused (relabelled move, not used)"),
                      ("trimmed", "head trimmed"), ("rejected", "samples rejected")):
        for seg, why in (f.get(key) or {}).items():
            handled.append([_e(seg), _e(what), _e(why)])
    for item in f.get("faults", [])[:50]:
        handled.append([_e(item.get("segment", "")) if isinstance(item, dict) else "",
                        _e(item.get("kind", "")) if isinstance(item, dict) else "",
                        _e(item.get("message", item)) if isinstance(item, dict) else _e(item)])
    out.append(_table(["segment", "handled", "why"], handled, left=2, text_last=True)
               if handled else
               "<p class=note>No segment was refused, trimmed or had samples rejected.</p>")
    return "".join(out)


def _refused(cal: Calibration) -> str:
    diag = cal.diagnostics
    rows = [[_e(u.what), "unobservable", _e(u.reason)] for u in cal.unobservable]
    rows += [["", "implausible", _e(p)] for p in diag.get("plausibility", []) or []]
    fixed = diag.get("fixed") or diag.get("fixes")
    if isinstance(fixed, dict):
        rows += [[_e(k), "held fixed", _num(v)] for k, v in fixed.items()]
    if not rows:
        return ("<p class=note>Nothing was held fixed, found implausible or left "
                "unobservable.</p>")
    return _table(["what", "", "why"], rows, left=2, text_last=True)


def _figures(r: ReportInput) -> str:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    out = []
    res = r.residuals
    if res is not None and len(res.segment):
        fig = Figure(figsize=(9, 3.2), layout="constrained")
        axes = fig.subplots(1, 2)
        for ax, mode, unit, name in (
                (axes[0], STATIC, "\u00b5g", "dwells: |f| - 1 g"),
                (axes[1], RATE, "deg/h", "rate runs: |w| - |w_T + w_e sin L|")):
            sel = res.mode == mode
            x = np.flatnonzero(sel) + 1
            ax.errorbar(res.segment[sel] + 1, res.residual[sel], yerr=res.sigma[sel], fmt="o",
                        ms=4, color="#2b5d8a", ecolor="#9bb7d0", capsize=2)
            ax.axhline(0.0, color="#777", lw=0.8)
            ax.set_title(name, fontsize=10)
            ax.set_xlabel("segment")
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.set_ylabel(unit)
            ax.grid(alpha=0.3)
            if not len(x):
                ax.text(0.5, 0.5, "none", transform=ax.transAxes, ha="center")
        out.append(f"<figure><img alt='norm residuals per segment' src='{_png(fig)}'>"
                   "<figcaption>Norm residual of every segment under the calibration, with "
                   "its one-sigma from the noise model (a consistent fit scatters about "
                   "zero within the bars).</figcaption></figure>")
    conv = r.convergence
    if conv is not None and len(conv.segment):
        fig = Figure(figsize=(9, 3.4), layout="constrained")
        axes = fig.subplots(1, 2, sharey=True)
        for ax, sensor in zip(axes, ("accel", "gyro"), strict=True):
            for name in SENSOR_PARAMETERS:
                if not name.startswith(sensor):
                    continue
                s = conv.sigmas[name]
                final = s[np.isfinite(s)][-1] if np.isfinite(s).any() else math.nan
                if math.isfinite(final) and final > 0:
                    ax.semilogy(np.arange(1, len(s) + 1), s / final, lw=1.2,
                                label=name.split(".")[1])
            ax.axhline(1.0, color="#777", lw=0.8)
            ax.set_xlim(0.5, len(conv.segment) + 0.5)
            ax.set_title(f"{sensor}: sigma over its final value", fontsize=10)
            ax.set_xlabel("completed segments")
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.grid(alpha=0.3, which="both")
            ax.legend(fontsize=7, ncol=3)
        out.append(f"<figure><img alt='convergence of the sigmas' src='{_png(fig)}'>"
                   f"<figcaption>Convergence: {_e(r.calibration.method)} run again on the "
                   "session, every sensor parameter's sigma after each completed segment over "
                   f"its final sigma; {_first_estimate(conv)}.</figcaption></figure>")
    if not out:
        return ("<p class=note>No session given (--session): the residual and convergence "
                "figures need its segments.</p>")
    return "".join(out)


def _first_estimate(conv: Convergence) -> str:
    """When the method first gave every sensor parameter, for the caption."""
    have = np.all([np.isfinite(conv.values[n]) for n in SENSOR_PARAMETERS], axis=0)
    if not have.any():
        return "the method gave no estimate of every sensor parameter before the end"
    k = int(np.argmax(have))
    return ("it estimated every sensor parameter from the first segment" if k == 0 else
            f"it gave its first estimate of them all after {k + 1} of {len(have)} segments "
            "(before, it leaves every parameter unestimated)")


def render(r: ReportInput) -> str:
    """The report page (module docstring), HTML text."""
    cal = r.calibration
    name = (r.meta.description if r.meta is not None and r.meta.description else r.source)
    parts = [
        "<!DOCTYPE html><html lang=en><head><meta charset=utf-8>",
        f"<title>Calibration report: {_e(name)}</title><style>{_STYLE}</style></head><body>",
        f"<h1>IMU calibration report</h1><p class=sub>{_e(name)} &middot; method "
        f"<b>{_e(cal.method)}</b> &middot; sysid {_e(r.version)}</p>",
        _summary(r),
        "<h2 id=rig>Sensor and rig</h2>", _rig(r.meta),
        "<h2 id=plan>Plan and schedule</h2>", _plan(r),
        "<h2 id=parameters>Parameters</h2>", _parameters(r),
        "<h2 id=fits>Fit checks</h2>", _fits(cal),
        "<h2 id=faults>Faults and how they were handled</h2>", _faults(cal),
        "<h2 id=refused>Fixed, implausible or refused</h2>", _refused(cal),
        "<h2 id=figures>Residuals and convergence</h2>", _figures(r),
        "</body></html>\n"]
    return "\n".join(parts)


def collect(cal_path: str | Path, session: str | Path | None = None) -> ReportInput:
    """Read the calibration document and, given its session (``NAME.csv``), the sidecar, the
    truth beside it, the segments' residuals, the convergence (the document's method run again
    with its frame unification and noise settings) and the plan's schedule and bounds."""
    from sysid import __version__

    cal = Calibration.load(cal_path)
    r = ReportInput(cal, str(cal_path), version=__version__)
    if session is None:
        return r
    from sysid.analysis.residuals import convergence, segment_residuals, session_segments
    from sysid.io.session import read_session, truth_path
    from sysid.lab.schedule import schedule
    from sysid.model.plans import Plan
    from sysid.viz.live import plan_bounds

    meta, chunk = read_session(session)
    r.meta = meta
    tp = truth_path(session)
    r.truth = Calibration.load(tp) if tp.is_file() else None
    r.residuals = segment_residuals(cal, session_segments([chunk], meta), meta)
    options: dict[str, Any] = {"noise": "auto"}
    variant = cal.diagnostics.get("unification", {}).get("variant") if isinstance(
        cal.diagnostics.get("unification"), dict) else None
    from sysid.estimators import BATCH

    if cal.method in BATCH:
        options["unification"] = variant or "auto"
    r.convergence = convergence(cal.method, meta, [chunk], **options)
    if isinstance(meta.plan, dict) and meta.plan.get("steps"):
        r.schedule = schedule(Plan.from_dict(meta.plan, str(session)))
    r.bounds = plan_bounds(meta)
    return r


def write_report(path: str | Path, r: ReportInput) -> None:
    """Write the page atomically."""
    atomic_write_text(path, render(r))


__all__ = ["ReportInput", "collect", "render", "write_report"]
