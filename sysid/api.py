"""One call per job, for scripts and notebooks: ``sysid.calibrate``, ``sysid.compare`` and
``sysid.show``. Each is the loop the CLI runs, without its printing and without files unless
asked (``out=``, ``out_dir=``, ``rrd=``).

    import numpy as np, sysid
    sim = sysid.paper2018_simulator(np.random.default_rng(0))
    cal = sysid.calibrate(sim, method="ekf")     # a sysid.Calibration; cal.to_dataframe()
    cmp = sysid.compare(sim)                     # renders as its table in Jupyter
    sysid.show(sysid.compare(sim, rrd="c.rrd"))  # rerun's viewer inline
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

    from sysid.analysis.compare import CompareResult
    from sysid.io.calibration import Calibration
    from sysid.model.chunk import Chunk, SessionMeta
    from sysid.stream.simulate import Simulator


def calibrate(source: str | os.PathLike[str] | Simulator
              | Iterable[Chunk | Mapping[str, np.ndarray]], method: str = "norm-exact", *,
              meta: SessionMeta | None = None, out: str | os.PathLike[str] | None = None,
              **options: Any) -> Calibration:
    """Calibrate ``source`` with ``method`` (``norm-exact``, ``norm-linear``, ``traditional``,
    ``ekf``, ``graph``, ``graph-incremental``) and return the ``Calibration``.

    source: a session CSV (its sidecar beside it), a ``Simulator``, or chunks / column arrays
    with their ``meta``. options: the estimator's own (e.g. ``noise="data"``,
    ``unification="angle-free"`` for the batch methods). out: also save the document there.
    Refusals raise a ``SysidError`` subclass, as in the CLI."""
    from sysid.estimators import make_estimator
    from sysid.estimators.runner import run_estimator
    from sysid.stream.source import open_stream

    stream_meta, chunks = open_stream(source if not isinstance(source, os.PathLike)
                                      else Path(source), meta=meta)
    cal = run_estimator(make_estimator(method, stream_meta, **options), chunks).calibration
    if out is not None:
        cal.save(Path(out))
    return cal


def compare(source: str | os.PathLike[str] | Simulator, methods: Sequence[str] | None = None,
            *, out_dir: str | os.PathLike[str] | None = None,
            rrd: str | os.PathLike[str] | None = None) -> CompareResult:
    """Every method (default: every one that imports) on one session file or ``Simulator``,
    side by side. The result prints (and in Jupyter renders) as its table;
    ``to_dataframe()`` gives the rows. out_dir: also write ``NAME.compare.md``, ``.csv`` and
    ``.png`` there; rrd: a rerun log of every method's convergence (``show`` it)."""
    from functools import partial

    from sysid.analysis.compare import run_compare

    observe = None
    if rrd is not None:
        from sysid.viz.logger import RunLogger

        observe = partial(RunLogger, Path(rrd))
    result = run_compare(Path(source) if isinstance(source, os.PathLike) else source, methods,
                         out_dir=None if out_dir is None else Path(out_dir), observe=observe)
    if rrd is not None:
        result.files["rrd"] = Path(rrd)
    return result


def show(log: str | os.PathLike[str] | CompareResult, width: int | str = "auto",
         height: int | str = "auto") -> Any:
    """Rerun's viewer inside a Jupyter notebook, on a ``.rrd`` log (or on the log a
    ``compare(..., rrd=...)`` wrote). Needs ``pip install 'sysid[notebook]'``. Returns the
    widget: the last expression of a cell displays it."""
    import rerun as rr
    from rerun.notebook import Viewer

    from sysid.model.errors import OutputError

    if isinstance(log, str | os.PathLike):
        path = Path(log)
    elif "rrd" in log.files:
        path = log.files["rrd"]
    else:
        raise OutputError("this comparison wrote no rerun log: run compare(..., rrd=FILE)")
    if not path.is_file():
        raise OutputError(f"{path}: no such rerun log")
    rec = rr.RecordingStream("sysid")
    viewer = Viewer(width=width, height=height, recording=rec)  # type: ignore[arg-type]
    rec.log_file_from_path(path)
    return viewer
