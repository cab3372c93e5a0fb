"""The default layout (rerun blueprint) of a calibration log, and the entity paths it shows.

Made to be read at 1920x1080 without touching it: every time series spans the whole session
(``t``), no legend sits over the data (series are told apart by the view's name and colour),
one estimator is in focus (the others are in every view, hidden: one click on the eye in the
blueprint panel shows them), and the traditional baseline, whose errors are orders of
magnitude larger, has a tab of its own so that it does not set the other views' scale.

Tabs: ``accel``, ``gyro``, ``body`` (one view per parameter, rows by kind: the error from truth
with +-3 sigma and a zero line, or the estimate with +-3 sigma when there is no truth);
``error / sigma`` (one view per kind, with +-3 guides); the baseline's tab; ``residuals``
(segment residuals over sigma with +-3 guides, the baseline's left out, and the events);
``summary`` (a table of every parameter and estimator); ``turntable`` (the gimbals, the sphere
of directions, the commanded angles wrapped to +-180 deg).

What a log holds decides what it shows: a parameter no estimator states (a systematic run has
no table angles) or none has estimated has no views; a sensor without segment residuals has
no residual view; an estimator with a joint fit (the systematic family) has its chi2 / dof
after each estimate in ``residuals``, and a log of a systematic run lists the rests and
motions in the events. In a log of both families the first estimator of each is in focus.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping, Sequence
from itertools import groupby
from typing import Any

import rerun.blueprint as rrb

from sysid.io.calibration import PARAMETER_NAMES, PARAMETERS, Calibration

GROUPS = ("accel", "gyro", "body")
#: The estimator kept out of the shared views (its errors would set their scale).
BASELINE = "traditional"
UNITS = dict(PARAMETERS)
SUMMARY_PATH = "/summary"
GUIDES_PATH = "/stream/three_sigma"
ZERO_PATH = "/stream/zero"
ANGLES_PATH = "/stream/angles_deg"
SEQUENCE_PATH = "/stream/sequence"
SIGMA_BAND = 3.0


def param_path(name: str, flat: str) -> str:
    """Entity of an estimator's parameter series, e.g. ``/estimators/ekf/accel/dKx``:
    [estimate, -3 sigma, +3 sigma(, truth)]."""
    group, param = flat.split(".", 1)
    return f"/estimators/{name}/{group}/{param}"


def error_path(name: str, flat: str) -> str:
    """[error, error - 3 sigma, error + 3 sigma] from truth, e.g. ``/estimators/ekf/error/...``."""
    group, param = flat.split(".", 1)
    return f"/estimators/{name}/error/{group}/{param}"


def zscore_path(name: str, flat: str) -> str:
    """(estimate - truth) / sigma."""
    group, param = flat.split(".", 1)
    return f"/estimators/{name}/error_sigma/{group}/{param}"


def kind(flat: str) -> str:
    """Parameter kind for grouping views: scale factor, misalignment, bias, or a body part."""
    group, p = flat.split(".", 1)
    if group == "body":
        return "gyro matrix M_g" if p.startswith("m") else p.split("_")[0]
    return "scale factor" if p.startswith("dK") else "bias" if p.startswith("b") else \
        "misalignment"


def kind_rows(group: str, shown: Collection[str] = PARAMETER_NAMES) -> list[tuple[str, list[str]]]:
    """(kind, names) rows of a group in display order, at most three names a row; only the
    names in ``shown``."""
    names = [n for n in PARAMETER_NAMES if n.startswith(group + ".") and n in shown]
    rows = []
    for k, it in groupby(names, kind):
        members = list(it)
        rows += [(k, members[i:i + 3]) for i in range(0, len(members), 3)]
    return rows


def focus_of(names: Sequence[str]) -> str | None:
    """The estimator in focus: the first that is not the baseline (else the first)."""
    return next((n for n in names if n != BASELINE), names[0] if names else None)


_WHOLE = rrb.TimeRangeBoundary.infinite()


def _series_view(name: str, contents: list[str], hidden: Sequence[str] = (),
                 legend: bool = False,
                 y_range: tuple[float, float] | None = None) -> rrb.TimeSeriesView:
    """A time series over the whole session, without a legend unless ``legend`` (then in the
    top left corner); ``hidden`` entities are in the view but switched off; ``y_range``: the
    y axis (None: automatic)."""
    return rrb.TimeSeriesView(
        axis_y=None if y_range is None else rrb.ScalarAxis(range=y_range),
        name=name, origin="/", contents=contents,
        overrides={p: rrb.EntityBehavior(visible=False) for p in hidden},
        plot_legend=rrb.PlotLegend("LeftTop", visible=True) if legend else
        rrb.PlotLegend(visible=False),
        time_ranges=rrb.VisibleTimeRange("t", start=_WHOLE, end=_WHOLE),
        axis_x=rrb.TimeAxis(view_range=rrb.TimeRange(start=_WHOLE, end=_WHOLE)))


#: The y range of a parameter view: this many times the final |error| + 3 sigma (of the
#: estimators in focus), so the converged end of the run reads; the first, wide bands of an
#: estimator that has just become observable run off the view instead of flattening it.
Y_SPAN = 2.5


def _y_range(flat: str, finals: Sequence[Calibration],
             truth: Mapping[str, float] | None) -> tuple[float, float] | None:
    """The y range of ``flat``'s view from the final estimates, each one's range covered
    (None: rerun's automatic, when none has a finite value and sigma)."""
    spans = []
    for final in finals:
        v, s = final.values()[flat], final.sigmas()[flat]
        t = truth.get(flat, math.nan) if truth is not None else 0.0
        if not (math.isfinite(v) and math.isfinite(s) and math.isfinite(t) and s > 0):
            continue
        centre, half = (0.0, abs(v - t) + SIGMA_BAND * s) if truth is not None else \
            (v, SIGMA_BAND * s)
        spans.append((centre - Y_SPAN * half, centre + Y_SPAN * half))
    if not spans:
        return None
    return min(a for a, _ in spans), max(b for _, b in spans)


def _parameter_view(flat: str, names: Sequence[str], focused: Sequence[str],
                    truth: Mapping[str, float] | None, finals: Sequence[Calibration],
                    title: str) -> rrb.TimeSeriesView:
    path = error_path if truth is not None else param_path
    what = "error ±3σ" if truth is not None else "±3σ"
    contents = [path(n, flat) for n in names] + ([ZERO_PATH] if truth is not None else [])
    unit = f" [{UNITS[flat]}]" if UNITS[flat] != "1" else ""
    return _series_view(f"{flat}{unit} {what}" + (f" · {title}" if title else ""), contents,
                        [path(n, flat) for n in names if n not in focused],
                        y_range=_y_range(flat, finals, truth))


def _z_limit(flats: Sequence[str], finals: Sequence[Calibration],
             truth: Mapping[str, float] | None) -> float | None:
    """The +- y limit of an error / sigma view: the +-3 guides and the final values in view."""
    if not finals or truth is None:
        return None
    z = []
    for final in finals:
        v, s = final.values(), final.sigmas()
        z += [abs(v[f] - truth[f]) / s[f] for f in flats if s[f] > 0 and math.isfinite(v[f])]
    return max([SIGMA_BAND + 1.0, *[1.25 * x for x in z if math.isfinite(x)]])


def default_blueprint(names: Sequence[str], truth: Mapping[str, float] | None,
                      finals: Mapping[str, Calibration] | None = None,
                      stated: Mapping[str, Sequence[str]] | None = None,
                      residuals: Collection[str] | None = None, fits: Sequence[str] = (),
                      sequence: bool = False,
                      logged: Mapping[str, Collection[str]] | None = None) -> rrb.Blueprint:
    """The layout of a log holding the estimators ``names``, with the true values (flat names,
    document units) or None; with ``finals`` (each estimator's final calibration) every
    parameter view is scaled to the end of the run. ``stated``: the flat names each estimator
    states (one not in it: every name); ``residuals``: the sensors with segment residuals
    (None: both); ``fits``: the estimators with a joint fit check; ``sequence``: the rests and
    motions are logged; ``logged``: the parameters each estimator has an estimate of in the
    log (one not in it: not known yet, every one it states). See the module notes."""
    finals, stated, logged = finals or {}, stated or {}, logged or {}

    def has(n: str) -> set[str]:  # the parameters estimator n brings to the views
        own = set(stated.get(n, PARAMETER_NAMES))
        return own & set(logged[n]) if n in logged else own

    shared = [n for n in names if n != BASELINE]
    focus = focus_of(shared) if shared else None
    # a second family (it states other parameters) gets its first estimator in focus too
    other = next((n for n in shared if focus is not None and
                  tuple(stated.get(n, PARAMETER_NAMES)) !=
                  tuple(stated.get(focus, PARAMETER_NAMES))), None)
    focused = [n for n in (focus, other) if n is not None]
    focus_finals = [finals[n] for n in focused if n in finals]
    shown = set().union(*[has(n) for n in shared])
    title = ", ".join(focused)
    tabs: list[Any] = []

    for group in GROUPS if shared else ():
        rows = kind_rows(group, shown)
        if rows:
            tabs.append(rrb.Vertical(*[rrb.Horizontal(*[
                _parameter_view(f, shared, focused, truth, focus_finals, title)
                for f in flats], name=k) for k, flats in rows], name=group))
    if truth is not None and shared:
        views = []
        for g in GROUPS:
            for k, of_kind in groupby((f for _, fl in kind_rows(g, shown) for f in fl), kind):
                flats = list(of_kind)
                paths = [zscore_path(n, f) for f in flats for n in shared]
                lim = _z_limit(flats, focus_finals, truth)
                views.append(_series_view(
                    f"{g} {k}: error / σ · {title}", [GUIDES_PATH, *paths],
                    [zscore_path(n, f) for f in flats for n in shared if n not in focused],
                    y_range=None if lim is None else (-lim, lim)))
        tabs.append(rrb.Grid(*views, name="error / sigma", grid_columns=3))
    if BASELINE in names:
        views = [_parameter_view(f, [BASELINE], [BASELINE], truth,
                                 [finals[BASELINE]] if BASELINE in finals else [], "")
                 for f in PARAMETER_NAMES if f in has(BASELINE)]
        tabs.append(rrb.Grid(*views, name=f"{BASELINE} (baseline)", grid_columns=6))
    checks = [_series_view(f"{s} segment residual / σ (final calibration; ±3 guides)",
                           [GUIDES_PATH, *[f"/estimators/{n}/residuals/{s}" for n in shared],
                            *[f"/estimators/{n}/innovations/{s}" for n in shared]],
                           [f"/estimators/{n}/{what}/{s}" for n in shared if n not in focused
                            for what in ("residuals", "innovations")])
              for s in ("accel", "gyro") if residuals is None or s in residuals]
    if fits:
        checks.append(_series_view(
            "fit check: chi2 / dof of the joint fit after each rest (expected 1)",
            [f"/estimators/{n}/fit" for n in fits],
            [f"/estimators/{n}/fit" for n in fits if n not in focused]))
    tabs.append(rrb.Vertical(
        *checks,
        rrb.TextLogView(name="events", origin="/", contents=[
            "/stream/segments", *([SEQUENCE_PATH] if sequence else []),
            *[f"/estimators/{n}/events" for n in names]]),
        name="residuals"))
    tabs.append(rrb.Vertical(rrb.TextDocumentView(name="final estimates of every estimator",
                                                  origin=SUMMARY_PATH), name="summary"))
    tabs.append(rrb.Vertical(
        rrb.Horizontal(rrb.Spatial3DView(name="turntable (ideal gimbals)", origin="/rig"),
                       rrb.Spatial3DView(name="directions in b (unit sphere)",
                                         origin="/sphere")),
        _series_view("commanded angles, wrapped to ±180 deg", [ANGLES_PATH], legend=True),
        row_shares=[3, 1], name="turntable"))
    # the blueprint panel stays open (its eyes switch estimators); selection and streams are
    # folded away to leave the plots the screen
    return rrb.Blueprint(rrb.Tabs(*tabs), rrb.BlueprintPanel(state="expanded"),
                         rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(timeline="t", play_state="following", state="collapsed"))
