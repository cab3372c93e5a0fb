"""Seeded Monte Carlo trials and sweeps, run through Dask (or serially).

A *scenario* is one sweep point: the paper2018 simulator (section 4) with a plan, a
half-width of the uniform angular-position error, noise levels and dwell/revolution settings.
Trial ``i`` of sweep point ``p`` draws everything from ``numpy.random.default_rng([seed, p,
i])``, so any trial can be re-run from ``(seed, p, i)`` alone and the result does not depend on
where or in which order the trials ran. A trial simulates one session and runs every method on
one pass over its stream (``runner.segment_pass``: the guard and the segment statistics,
computed once and fed to each method by ``runner.run_on_segments``), recording per method and
flat parameter the estimate, its sigma, the truth, the error (estimate - truth), the normalised
error, the NEES of the 18 sensor parameters, the estimator's time and the shared pass's time.

Results: one row per (point, trial, method, parameter), written to one Parquet file (atomic);
``summarise`` gives per (point, method, parameter) the RMS error, the bias (mean error), the
Cramer-Rao bound (``bounds.simulator_bounds``, averaged over geometry draws), the efficiency
``(CRB / RMS)^2`` and ``RMS / CRB``, and per (point, method) the mean NEES with its 95%
chi-square interval.

Dask: ``dask_client()`` starts a ``distributed.LocalCluster`` (processes, one thread each) or
connects to an existing scheduler; trials go out in batches (one task runs several trials) and
come back as they complete (``distributed.as_completed``), with a counter on stderr.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import asdict, dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import chi2

from sysid.analysis.compare import available_methods, format_skipped
from sysid.estimators import NORM_METHODS, make_estimator, needs_samples
from sysid.estimators.runner import run_on_segments, segment_pass
from sysid.io.atomic import atomic_open, atomic_write_text
from sysid.io.calibration import (
    DISPLAY_UNITS,
    PARAMETER_NAMES,
    PARAMETERS,
    SENSOR_PARAMETERS,
    Calibration,
)
from sysid.model.errors import ConfigError, InputError, SysidError
from sysid.model.plans import Plan, load_plan
from sysid.model.units import ARCSEC, DEG
from sysid.stream.simulate import NoiseSpec, Simulator, paper2018_simulator

#: sweepable scenario settings (``--sweep NAME=V1,V2,...``)
SWEEPS = ("angle_error_arcsec", "accel_noise_g", "gyro_noise_dph", "dwell_s", "revolutions")
#: reference dwell / run over which the noise levels are stated (the paper's reading: the sigma
#: of a position's mean); the density stays fixed, so a longer dwell averages more
NOISE_DWELL_S, NOISE_RUN_S = 10.0, 36.0
FORMAT = "sysid-montecarlo/1"
#: how a trial's ``status`` begins when its method refused (a ``SysidError``)
REFUSED = "refused: "
UNITS = dict(PARAMETERS)
NEES_DOF = len(SENSOR_PARAMETERS)

Columns = dict[str, np.ndarray]


@dataclass(frozen=True)
class Scenario:
    """One sweep point. ``plan``: a plan name or a ``Plan``; ``angle_error_arcsec``: half-width
    of the uniform angular-position error; noise as the sigma of a 10 s dwell's mean (g) and of a
    36 s rate run's mean (deg/h), fixed densities; ``dwell_s`` / ``revolutions``: override the
    plan's static dwells / rate-run revolutions (None: the plan's own)."""

    plan: str | Plan = "paper2018"
    angle_error_arcsec: float = 60.0
    accel_noise_g: float = 1e-5
    gyro_noise_dph: float = 0.01
    dwell_s: float | None = None
    revolutions: int | None = None

    @property
    def plan_name(self) -> str:
        return self.plan if isinstance(self.plan, str) else self.plan.name

    def resolved_plan(self) -> Plan:
        return self._resolved_plan

    @cached_property
    def _resolved_plan(self) -> Plan:  # read once: every trial of the point simulates it
        plan = load_plan(self.plan) if isinstance(self.plan, str) else self.plan
        if self.dwell_s is None and self.revolutions is None:
            return plan
        return plan.scaled(dwell_s=self.dwell_s, revolutions=self.revolutions)

    def simulator(self, rng: np.random.Generator) -> Simulator:
        from sysid.model.earth import normal_gravity_mps2

        noise = NoiseSpec.position_sigma(self.accel_noise_g, NOISE_DWELL_S, self.gyro_noise_dph,
                                         NOISE_RUN_S, normal_gravity_mps2(45 * DEG))
        return paper2018_simulator(rng, angle_error_rad=self.angle_error_arcsec * ARCSEC,
                                   plan=self.resolved_plan(), noise=noise)

    def with_setting(self, name: str, value: float) -> Scenario:
        if name not in SWEEPS:
            raise ConfigError(f"cannot sweep {name!r}; choose from {', '.join(SWEEPS)}")
        # the field is named at run time, so its value type is checked here, not by mypy
        change: dict[str, Any] = {name: int(value) if name == "revolutions" else float(value)}
        return replace(self, **change)

    def to_dict(self) -> dict[str, Any]:
        plan = self.plan if isinstance(self.plan, str) else self.plan.to_dict()
        return {**asdict(replace(self, plan="")), "plan": plan}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Scenario:
        plan = d["plan"] if isinstance(d["plan"], str) else Plan.from_dict(d["plan"])
        return cls(**{**d, "plan": plan})


def parse_sweep(text: str) -> tuple[str, list[float]]:
    """``"NAME=V1,V2,..."`` -> (NAME, [V1, V2, ...]); the message names what is wrong."""
    name, sep, values = text.partition("=")
    name = name.strip()
    if not sep or name not in SWEEPS:
        raise ConfigError(f"--sweep must be NAME=V1,V2,... with NAME one of {', '.join(SWEEPS)}; "
                         f"got {text!r}")
    try:
        vals = [float(v) for v in values.split(",") if v.strip()]
    except ValueError:
        raise ConfigError(f"--sweep {name}: values must be numbers, got {values!r}") from None
    if not vals:
        raise ConfigError(f"--sweep {name}: no values")
    return name, vals


def sweep_points(base: Scenario, name: str | None, values: Sequence[float]) -> list[Scenario]:
    """The scenarios of a one-dimensional sweep (``name=None``: the base alone)."""
    return [base] if name is None else [base.with_setting(name, v) for v in values]


@dataclass(frozen=True)
class TrialSpec:
    """Everything a trial needs: its seed triple and the scenario."""

    seed: int
    point: int
    trial: int
    scenario: Scenario
    methods: tuple[str, ...]

    def rng(self) -> np.random.Generator:
        return np.random.default_rng([self.seed, self.point, self.trial])


def nees(cal: Calibration, truth: Calibration) -> float:
    """Normalised estimation error squared of the 18 sensor parameters: ``e^T P^-1 e`` with
    each triad's 9x9 covariance (SI) when the method gives one, else its one-sigmas."""
    total = 0.0
    for sensor in ("accel", "gyro"):
        e = getattr(cal, sensor).to_vector() - getattr(truth, sensor).to_vector()
        P = cal.covariance.get(sensor)
        if P is None:
            names = [n for n in SENSOR_PARAMETERS if n.startswith(sensor + ".")]
            v, t, s = cal.values(), truth.values(), cal.sigmas()
            e = np.array([v[n] - t[n] for n in names])
            P = np.diag([s[n] ** 2 for n in names])
        if not (np.all(np.isfinite(e)) and np.all(np.isfinite(P))):
            return math.nan
        try:
            total += float(e @ np.linalg.solve(P, e))
        except np.linalg.LinAlgError:
            return math.nan
    return total


def run_trial(spec: TrialSpec) -> Columns:
    """Simulate the trial's session and run every method on it. One row per (method,
    parameter); a method that refuses (``SysidError``) leaves NaN and ``"refused: "`` with the
    refusal's class and message in ``status``. Any other exception is a bug and propagates."""
    sim = spec.scenario.simulator(spec.rng())
    meta = sim.meta
    # one pass (guard and segment statistics) serves every method: the same data for all
    shared = segment_pass(meta, sim.chunks(),
                          keep_chunks=any(map(needs_samples, spec.methods)))
    truth = sim.truth_calibration()
    tv = truth.values()
    n = len(PARAMETER_NAMES)
    parts: list[Columns] = []
    for method in spec.methods:
        t0 = time.perf_counter()
        try:
            res = run_on_segments(make_estimator(method, meta), shared, final=False)
        except SysidError as exc:  # a refused trial is a result: counted, by name
            cal, seconds = None, time.perf_counter() - t0
            status, variant = f"{REFUSED}{type(exc).__name__}: {exc}", ""
        else:
            cal, seconds = res.calibration, res.seconds
            why = cal.unobservable
            status = ("unobservable: " + "; ".join(map(str, why))
                      if why else "ok")
            variant = str(cal.diagnostics.get("unification", {}).get("variant", ""))
        v = cal.values() if cal is not None else {}
        s = cal.sigmas() if cal is not None else {}
        estimate = np.array([v.get(p, math.nan) for p in PARAMETER_NAMES])
        sigma = np.array([s.get(p, math.nan) for p in PARAMETER_NAMES])
        true = np.array([tv[p] for p in PARAMETER_NAMES])
        err = estimate - true
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(sigma > 0, err / sigma, math.nan)
        parts.append({
            "method": np.full(n, method, object), "parameter": np.array(PARAMETER_NAMES, object),
            "estimate": estimate, "sigma": sigma, "truth": true, "error": err, "normalised": z,
            "nees": np.full(n, nees(cal, truth) if cal is not None else math.nan),
            "time_s": np.full(n, seconds), "pass_s": np.full(n, shared.seconds),
            "status": np.full(n, status, object),
            "variant": np.full(n, variant, object)})
    out = concat_columns(parts)
    rows = len(out["method"])
    sc = spec.scenario
    out.update({
        "point": np.full(rows, spec.point, np.int32), "trial": np.full(rows, spec.trial, np.int32),
        "seed": np.full(rows, spec.seed, np.int64), "plan": np.full(rows, sc.plan_name, object),
        "angle_error_arcsec": np.full(rows, sc.angle_error_arcsec),
        "accel_noise_g": np.full(rows, sc.accel_noise_g),
        "gyro_noise_dph": np.full(rows, sc.gyro_noise_dph),
        "dwell_s": np.full(rows, math.nan if sc.dwell_s is None else sc.dwell_s),
        "revolutions": np.full(rows, math.nan if sc.revolutions is None else sc.revolutions)})
    return out


def run_batch(specs: Sequence[TrialSpec]) -> Columns:
    """Several trials in one task (keeps the scheduler overhead small)."""
    return concat_columns([run_trial(s) for s in specs])


def concat_columns(parts: Sequence[Columns]) -> Columns:
    if not parts:
        return {}
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def point_bounds(scenario: Scenario, draws: int = 8) -> dict[str, float]:
    """One-sigma CRB of the 18 sensor parameters at ``scenario``: the root of the mean CRB
    variance over ``draws`` geometry draws (the angular-position errors move the positions,
    which changes the information). Up to 10' one draw is used: the positions move by less
    than 3e-3 rad and the bound by far less than the Monte Carlo can resolve."""
    from sysid.analysis.bounds import simulator_bounds

    sim = scenario.simulator(np.random.default_rng(0))
    n = draws if scenario.angle_error_arcsec > 600.0 else 1
    var = [simulator_bounds(sim, seed=k) for k in range(n)]
    return {n: float(np.sqrt(np.mean([b[n] ** 2 for b in var]))) for n in SENSOR_PARAMETERS}


# -- execution ------------------------------------------------------------------------------

class Progress:
    """A trial counter on stderr: rewritten in place on a terminal, every 10% otherwise."""

    def __init__(self, total: int, label: str = "montecarlo", enabled: bool = True) -> None:
        self.total, self.label, self.enabled = total, label, enabled
        self.done, self.t0, self._shown = 0, time.perf_counter(), -1
        self.tty = sys.stderr.isatty()

    def update(self, n: int) -> None:
        self.done += n
        if not self.enabled:
            return
        pct = int(100 * self.done / max(self.total, 1))
        if not self.tty and pct // 10 == self._shown and self.done < self.total:
            return
        self._shown = pct // 10
        dt = time.perf_counter() - self.t0
        eta = dt / self.done * (self.total - self.done) if self.done else math.nan
        msg = (f"{self.label}: {self.done}/{self.total} trials ({pct:3d}%) "
               f"{dt:6.1f} s, eta {eta:5.0f} s")
        sys.stderr.write(("\r" + msg) if self.tty else (msg + "\n"))
        if self.tty and self.done >= self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


#: Seconds to wait for a Dask scheduler that does not answer.
CONNECT_TIMEOUT_S = 5.0


@contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None) -> Iterator[Any]:
    """A ``distributed.Client``: connected to ``scheduler`` when an address is given (within
    ``CONNECT_TIMEOUT_S``, else ``ConfigError``), else on a new ``LocalCluster`` of ``workers``
    (default 2) processes with one thread each, which ignore Ctrl-C: an interrupt stops this
    process, which closes them, with Dask's shutdown logs silenced."""
    import logging

    try:
        from distributed import Client, LocalCluster
    except ImportError:  # the extra is not installed
        raise ConfigError("Monte Carlo on Dask needs the distributed extra: pip install "
                         "'sysid[distributed]' (or run serially with --workers 0)") from None

    if scheduler:
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as exc:
            raise ConfigError(f"Dask scheduler {scheduler}: cannot connect ("
                              f"{' '.join(str(exc).split())[:200]}); is one running there "
                              "(`dask scheduler`)?") from None
        with _quiet_on_interrupt(client):
            try:
                yield client
            finally:
                client.close()
        return
    n = 2 if workers is None else workers
    if n < 1:
        raise ConfigError(f"a local cluster needs >= 1 worker, got {n}")
    with _sigint_ignored():  # the worker processes inherit the disposition
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               dashboard_address=":0", silence_logs=logging.ERROR)
    with cluster, Client(cluster) as client, _quiet_on_interrupt(client):
        yield client


@contextmanager
def _sigint_ignored() -> Iterator[None]:
    """Ignore SIGINT while processes are started (from the main thread only)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def _silence_dask_logs() -> None:
    """Raise the level of Dask's loggers above CRITICAL (in this process)."""
    import logging

    for name in ("distributed", "tornado", "asyncio"):
        logging.getLogger(name).setLevel(logging.CRITICAL + 1)


@contextmanager
def _quiet_on_interrupt(client: Any) -> Iterator[None]:
    """On Ctrl-C, silence Dask's loggers here and in the workers and their nannies before the
    client and cluster close, so the user sees the interruption, not the tracebacks of
    cancelled tasks and closing comms."""
    try:
        yield
    except KeyboardInterrupt:
        _silence_dask_logs()
        for nanny in (False, True):
            with suppress(Exception):  # best effort: a worker may be gone already
                client.run(_silence_dask_logs, nanny=nanny)
        raise


def distributed_installed() -> bool:
    """Whether the ``sysid[distributed]`` extra (dask.distributed) can be imported."""
    import importlib.util

    return importlib.util.find_spec("distributed") is not None


@contextmanager
def client_for(scheduler: str | None, workers: int | None) -> Iterator[Any]:
    """``None`` (serial) when there is no scheduler and ``workers == 0``, else ``dask_client``."""
    if scheduler is None and workers == 0:
        yield None
        return
    with dask_client(scheduler, workers) as client:
        yield client


def _warm_up(methods: Sequence[str]) -> int:
    """Import what a trial needs (run on every worker before timing)."""
    from sysid.estimators import estimator_class

    for m in methods:
        estimator_class(m)
    return 0


def worker_count(client: Any) -> int:
    return max(1, sum(client.nthreads().values()))


@dataclass
class MonteCarloResult:
    """All trials of a run: ``table`` (columns, one row per point, trial, method, parameter),
    the scenarios, the CRB per point, the methods run and those skipped, the wall time."""

    table: Columns
    points: list[Scenario]
    bounds: list[dict[str, float]]
    methods: list[str]
    runs: int
    seed: int
    skipped: dict[str, str] = field(default_factory=dict)
    sweep: str | None = None
    seconds: float = math.nan
    workers: int = 0

    def summary(self) -> Summary:
        return summarise(self.table, self.bounds)

    def metadata(self) -> dict[str, Any]:
        return {"format": FORMAT, "runs": self.runs, "seed": self.seed, "methods": self.methods,
                "skipped": self.skipped, "sweep": self.sweep,
                "points": [p.to_dict() for p in self.points], "bounds": self.bounds,
                "seconds": self.seconds, "workers": self.workers}

    def write(self, path: str | Path) -> None:
        """The per-trial table as Parquet (atomically), the run's settings in its metadata."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        cols = {k: pa.array(v.tolist() if v.dtype == object else v) for k, v in
                self.table.items()}
        tab = pa.table(cols).replace_schema_metadata({"sysid": json.dumps(self.metadata())})
        with atomic_open(path, "wb") as f:
            pq.write_table(tab, f)


def load_results(path: str | Path) -> MonteCarloResult:
    """Read a Parquet file written by ``MonteCarloResult.write``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    tab = pq.read_table(path)
    meta = json.loads(tab.schema.metadata[b"sysid"])
    if meta.get("format") != FORMAT:
        raise InputError(f"{path}: not a {FORMAT} file")
    table = {n: (np.array(c.to_pylist(), object) if pa.types.is_string(c.type) else
                 c.to_numpy()) for n, c in zip(tab.column_names, tab.columns, strict=True)}
    return MonteCarloResult(table, [Scenario.from_dict(p) for p in meta["points"]],
                            meta["bounds"], meta["methods"], meta["runs"], meta["seed"],
                            meta["skipped"], meta["sweep"], meta["seconds"], meta["workers"])


def run_montecarlo(points: Sequence[Scenario], runs: int, methods: Sequence[str] | None = None,
                   seed: int = 0, client: Any = None, batch_size: int | None = None,
                   progress: bool = True, bound_draws: int = 8,
                   sweep: str | None = None) -> MonteCarloResult:
    """``runs`` trials at every scenario of ``points`` for ``methods`` (default: the
    norm-observation family, ``NORM_METHODS``; the systematic family reads every sample and
    costs 10-100x more a trial: ask for it by name). ``client``: a ``distributed.Client``
    (None: serial, in this process).
    The table's row order is (point, trial, method, parameter) whatever the execution order."""
    if runs < 1:
        raise ConfigError(f"runs must be >= 1, got {runs}")
    names, skipped = available_methods(methods, NORM_METHODS)
    if not names:
        raise ConfigError("no method to run")
    specs = [TrialSpec(seed, p, i, sc, tuple(names)) for p, sc in enumerate(points)
             for i in range(runs)]
    workers = worker_count(client) if client is not None else 0
    size = batch_size or max(1, min(8, math.ceil(len(specs) / (4 * max(workers, 1)))))
    batches = [specs[i:i + size] for i in range(0, len(specs), size)]
    bar = Progress(len(specs), enabled=progress)
    t0 = time.perf_counter()
    done: dict[int, Columns] = {}
    bounds: list[dict[str, float]] = []
    bound_futs: list[Any] = []
    try:
        if client is None:
            bounds = [point_bounds(sc, bound_draws) for sc in points]
            for i, b in enumerate(batches):
                done[i] = run_batch(b)
                bar.update(len(b))
        else:
            from distributed import as_completed

            bound_futs = client.map(point_bounds, list(points), draws=bound_draws, pure=False)
            futs = client.map(run_batch, batches, pure=False)
            index = {f.key: i for i, f in enumerate(futs)}
            for fut in as_completed(futs):
                i = index[fut.key]
                done[i] = fut.result()
                bar.update(len(batches[i]))
            bounds = client.gather(bound_futs)
    except KeyboardInterrupt:
        if bound_futs and all(f.done() for f in bound_futs):
            bounds = client.gather(bound_futs)
        finished = sum(len(batches[i]) for i in done)
        partial = None if not done else MonteCarloResult(
            {}, list(points), bounds or [{} for _ in points], names, runs, seed, skipped,
            sweep, time.perf_counter() - t0, workers)
        if partial is not None:
            partial.table = concat_columns([done[i] for i in sorted(done)])
            partial.table["crb"] = _crb_column(partial.table, partial.bounds)
        raise MonteCarloInterrupted(partial, finished, len(specs)) from None
    seconds = time.perf_counter() - t0
    table = concat_columns([done[i] for i in range(len(batches))])
    table["crb"] = _crb_column(table, bounds)
    return MonteCarloResult(table, list(points), bounds, names, runs, seed, skipped, sweep,
                            seconds, workers)


class MonteCarloInterrupted(KeyboardInterrupt):
    """Ctrl-C during ``run_montecarlo``: ``partial`` holds the ``finished`` trials of ``total``
    (whole batches, in the table's order; the CRB where it was computed, else NaN), None when
    none had finished."""

    def __init__(self, partial: MonteCarloResult | None, finished: int, total: int) -> None:
        super().__init__(f"{finished} of {total} trials finished")
        self.partial, self.finished, self.total = partial, finished, total


def _crb_column(table: Columns, bounds: Sequence[dict[str, float]]) -> np.ndarray:
    return np.array([bounds[p].get(n, math.nan) for p, n in
                     zip(table["point"], table["parameter"], strict=True)], float)


def measure_speedup(points: Sequence[Scenario], runs: int, methods: Sequence[str] | None = None,
                    seed: int = 0, workers: Sequence[int] = (1, 2),
                    repeats: int = 1) -> dict[int, list[float]]:
    """Wall times of the same trials on local clusters of each size in ``workers`` (cluster
    start-up and worker imports excluded), ``repeats`` times in alternating order (1, 2, 2, 1,
    ...) so that a change in the machine's other load hits both sizes alike; checks that every
    run's results are identical."""
    names, _ = available_methods(methods, NORM_METHODS)
    times: dict[int, list[float]] = {w: [] for w in workers}
    reference = None
    for r in range(repeats):
        for w in (workers if r % 2 == 0 else workers[::-1]):
            with dask_client(workers=w) as client:
                client.run(_warm_up, names)
                res = run_montecarlo(points, runs, names, seed, client)
            times[w].append(res.seconds)
            if reference is None:
                reference = res.table
            elif not tables_equal(reference, res.table):
                raise AssertionError(f"results on {w} workers differ from the first run's")
    return times


TIMING_COLUMNS = ("time_s", "pass_s")


def tables_equal(a: Columns, b: Columns, ignore: Sequence[str] = TIMING_COLUMNS) -> bool:
    """Every column but the timings identical (floats bit for bit, NaN equal to NaN)."""
    if set(a) != set(b):
        return False
    for k in a:
        if k in ignore:
            continue
        x, y = a[k], b[k]
        if x.shape != y.shape:
            return False
        same = (np.array_equal(x, y, equal_nan=True) if x.dtype.kind == "f"
                else np.array_equal(x, y))
        if not same:
            return False
    return True


# -- summary ----------------------------------------------------------------------------------

@dataclass
class Summary:
    """``rows``: per (point, method, parameter): n, failed (NaN errors: refused or
    unobservable), refused (trials whose method refused: they fail every check), rms, bias,
    std, sigma_rms (RMS of the reported sigmas), z_rms (RMS of error / sigma), crb,
    rms_over_crb, efficiency, time_s (mean per trial). ``nees``: per (point, method): n, mean,
    lo, hi (95% interval of the mean of n chi-square(18) draws), consistent."""

    rows: list[dict[str, Any]]
    nees: list[dict[str, Any]]

    def get(self, point: int, method: str, parameter: str) -> dict[str, Any]:
        for r in self.rows:
            if (r["point"], r["method"], r["parameter"]) == (point, method, parameter):
                return r
        raise KeyError((point, method, parameter))

    def get_nees(self, point: int, method: str) -> dict[str, Any]:
        for r in self.nees:
            if (r["point"], r["method"]) == (point, method):
                return r
        raise KeyError((point, method))


def summarise(table: Columns, bounds: Sequence[dict[str, float]] | None = None) -> Summary:
    """Statistics of a trial table (see ``Summary``). Errors that are NaN (a failed trial or an
    unobservable parameter) are left out of the statistics and counted in ``failed``; trials
    that refused are also counted in ``refused``, so that a check can refuse them."""
    rows, nees_rows = [], []
    points = np.unique(table["point"])
    methods = list(dict.fromkeys(table["method"].tolist()))
    params = list(dict.fromkeys(table["parameter"].tolist()))
    for p in points:
        for m in methods:
            sel = (table["point"] == p) & (table["method"] == m)
            if not np.any(sel):
                continue
            par = table["parameter"][sel]
            for name in params:
                k = par == name
                err = table["error"][sel][k]
                sig = table["sigma"][sel][k]
                z = table["normalised"][sel][k]
                ok = np.isfinite(err)
                e = err[ok]
                n = int(ok.sum())
                rms = float(np.sqrt(np.mean(e**2))) if n else math.nan
                crb = (bounds[int(p)].get(name, math.nan) if bounds is not None
                       else math.nan)
                zf = z[np.isfinite(z)]
                sf = sig[np.isfinite(sig)]
                rows.append({
                    "point": int(p), "method": m, "parameter": name, "unit": UNITS.get(name, ""),
                    "n": n, "failed": int((~ok).sum()),
                    "refused": int(np.sum(np.char.startswith(
                        table["status"][sel][k].astype(str), REFUSED))), "rms": rms,
                    "bias": float(np.mean(e)) if n else math.nan,
                    "std": float(np.std(e, ddof=1)) if n > 1 else math.nan,
                    "sigma_rms": float(np.sqrt(np.mean(sf**2))) if len(sf) else math.nan,
                    "z_rms": float(np.sqrt(np.mean(zf**2))) if len(zf) else math.nan,
                    "crb": crb, "rms_over_crb": rms / crb if crb > 0 else math.nan,
                    "efficiency": (crb / rms) ** 2 if crb > 0 and rms > 0 else math.nan,
                    "time_s": float(np.mean(table["time_s"][sel][k]))})
            first = par == params[0]
            v = table["nees"][sel][first]
            v = v[np.isfinite(v)]
            n = len(v)
            lo, hi = ((float(chi2.ppf(0.025, NEES_DOF * n) / n),
                       float(chi2.ppf(0.975, NEES_DOF * n) / n)) if n else (math.nan, math.nan))
            mean = float(np.mean(v)) if n else math.nan
            nees_rows.append({"point": int(p), "method": m, "n": n, "mean": mean, "lo": lo,
                              "hi": hi, "consistent": bool(lo <= mean <= hi) if n else False})
    return Summary(rows, nees_rows)


def _e(x: float, digits: int = 2) -> str:
    return f"{x:.{digits}e}" if math.isfinite(x) else "-"


def describe_point(sc: Scenario, sweep: str | None) -> str:
    if sweep is None:
        return (f"plan {sc.plan_name}, angular-position error {sc.angle_error_arcsec:g}\", noise "
                f"{sc.accel_noise_g:g} g / {sc.gyro_noise_dph:g} deg/h")
    return f"{sweep} = {getattr(sc, sweep):g} (plan {sc.plan_name})"


def _not_ok(table: Columns, point: int, method: str) -> str:
    """How many trials of (point, method) did not end "ok", and the first reason."""
    sel = (table["point"] == point) & (table["method"] == method) & (table["status"] != "ok")
    trials = np.unique(table["trial"][sel])
    return f"{len(trials)}" + (f" ({table['status'][sel][0]})" if len(trials) else "")


def format_summary(result: MonteCarloResult, parameters: Sequence[str] | None = None,
                   per_parameter: bool = True) -> str:
    """Markdown: per sweep point, rows = parameters, per method RMS error and RMS / CRB (not
    without ``per_parameter``); then the mean NEES with its 95% interval and the time per
    trial."""
    s = result.summary()
    names = list(parameters or PARAMETER_NAMES)
    out = [f"# Monte Carlo: {result.runs} runs per point, seed {result.seed}, "
           f"{len(result.points)} point(s), methods {', '.join(result.methods)}"]
    if result.skipped:
        out.append(format_skipped(result.skipped))
    for p, sc in enumerate(result.points):
        out += ["", f"## point {p}: {describe_point(sc, result.sweep)}"]
        if per_parameter:
            out += ["", "RMS error (and RMS / CRB); the CRB is the one-sigma Cramer-Rao bound",
                    "", "| parameter | unit | CRB | " + " | ".join(result.methods) + " |",
                    "|---|---|---|" + "---|" * len(result.methods)]
        for n in names if per_parameter else []:
            unit, k = DISPLAY_UNITS[n]
            cells = []
            for m in result.methods:
                r = s.get(p, m, n)
                c = _e(k * r["rms"])
                if math.isfinite(r["rms_over_crb"]):
                    c += f" ({r['rms_over_crb']:.2f})"
                cells.append(c)
            out.append(f"| `{n}` | {unit} | {_e(k * result.bounds[p].get(n, math.nan))} | "
                       + " | ".join(cells) + " |")
        out += ["", "| method | mean NEES (18 sensor parameters) | 95% interval | time per trial "
                "| trials not ok |", "|---|---|---|---|---|"]
        for m in result.methods:
            r = s.get_nees(p, m)
            t = s.get(p, m, names[0])["time_s"]
            out.append(f"| {m} | {r['mean']:.3g} | [{r['lo']:.3g}, {r['hi']:.3g}] | "
                       f"{t * 1e3:.1f} ms | {_not_ok(result.table, p, m)} |")
    return "\n".join(out) + "\n"


def summary_paths(out: str | Path) -> tuple[Path, Path]:
    """``OUT.summary.md`` and ``OUT.summary.csv`` beside the Parquet file ``out``."""
    base = Path(out)
    return base.with_suffix(".summary.md"), base.with_suffix(".summary.csv")


def write_summary(result: MonteCarloResult, out: str | Path) -> tuple[Path, Path]:
    """``OUT.summary.md`` and ``OUT.summary.csv`` beside the Parquet file ``out``."""
    import csv

    md, cs = summary_paths(out)
    atomic_write_text(md, format_summary(result))
    s = result.summary()
    with atomic_open(cs, "w") as f:
        w = csv.DictWriter(f, fieldnames=list(s.rows[0]))
        w.writeheader()
        w.writerows(s.rows)
    return md, cs
