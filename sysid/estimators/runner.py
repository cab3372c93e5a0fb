"""Run an estimator over a stream: the one loop behind the CLI, the comparisons and the Monte
Carlo. Observers (a rerun logger, a progress bar) see each chunk and each completed segment
through callbacks; estimators know nothing of them."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sysid.estimators import make_estimator
from sysid.estimators.shared.plausibility import check_calibration, check_segments, enforce
from sysid.io.calibration import Calibration
from sysid.model.chunk import MOVE, Chunk, SessionMeta
from sysid.model.errors import CalibrationError, ConfigError
from sysid.stream.faults import FaultReport
from sysid.stream.guard import StreamGuard
from sysid.stream.segments import SegmentAccumulator, SegmentStats

SegmentCallback = Callable[[Any, SegmentStats], None]
ChunkCallback = Callable[[Any, Chunk], None]


@dataclass
class RunResult:
    calibration: Calibration
    estimator: Any
    seconds: float
    samples: int
    segments: list[SegmentStats] = field(default_factory=list)
    faults: FaultReport | None = None


def run_estimator(est: Any, chunks: Iterable[Chunk], on_segment: SegmentCallback | None = None,
                  on_chunk: ChunkCallback | None = None, final: bool = True,
                  guard: StreamGuard | bool = True) -> RunResult:
    """Feed ``chunks`` to ``est``, finish the stream, and return its estimate. With
    ``on_segment`` the chunks are cut at segment changes, so the callback sees the estimator
    just after that segment completed (the estimate does not depend on the chunking).

    With ``final=True`` an estimate that leaves something unobservable is refused with
    ``CalibrationError`` (the reason is the estimator's own), and so is an implausible one
    (``plausibility.check_segments``, ``plausibility.check_calibration``; flags go to
    ``diagnostics["plausibility"]``). ``guard``: the ``guard.StreamGuard`` between the chunks
    and the estimator (True: one with default settings; False: none); its report is
    ``RunResult.faults`` and ``diagnostics["faults"]``."""
    t0 = time.perf_counter()
    g = StreamGuard(est.meta) if guard is True else (guard or None)
    if g is not None:
        chunks = g.filter(chunks)
    _feed(est, chunks, on_segment, on_chunk, g)
    return _conclude(est, g.report() if g is not None else None, final, t0)


def _feed(est: Any, chunks: Iterable[Chunk], on_segment: SegmentCallback | None,
          on_chunk: ChunkCallback | None, g: StreamGuard | None) -> None:
    """The chunks into ``est`` (cut at segment changes for ``on_segment``), then the end."""
    prev_key = None
    for chunk in chunks:
        if on_segment is None:
            pieces = [chunk]
        else:
            pieces, prev_key = _segment_pieces(chunk, prev_key)
        for piece in pieces:
            done = est.update(piece)
            if g is not None:
                for seg in done:
                    seg.rejected_samples = g.rejected_samples(seg.segment)
            if on_chunk is not None:
                on_chunk(est, piece)
            if on_segment is not None:
                for seg in done:
                    on_segment(est, seg)
    for seg in est.finish():
        if g is not None:
            seg.rejected_samples = g.rejected_samples(seg.segment)
        if on_segment is not None:
            on_segment(est, seg)


def _conclude(est: Any, report: FaultReport | None, final: bool, t0: float) -> RunResult:
    """The estimate at the end of the stream, refused or flagged as ``run_estimator`` says."""
    note = report.note() if report is not None else ""
    if not est.segments:
        raise CalibrationError(f"the stream holds no static dwell or rate run{note}")
    try:
        if final:
            enforce(check_segments(est.segments, est.meta))
        cal = est.estimate()
    except CalibrationError as exc:  # a refusal gets what the guard found; anything else is a bug
        raise CalibrationError(f"{exc}{note}") from None
    seconds = time.perf_counter() - t0
    why = cal.unobservable
    if final and why:
        raise CalibrationError("; ".join(map(str, why)) + note)
    if final:
        rates = [abs(s.rate_dps) for s in est.segments if s.rate_dps]
        flags = enforce(check_calibration(cal, est.meta, max_rate_dps=max(rates, default=None)),
                        note)
        if flags:
            cal.diagnostics["plausibility"] = [str(p) for p in flags]
    if report is not None:
        cal.diagnostics["faults"] = report.to_dict(max_faults=20)
    cal.diagnostics.setdefault("timing", {})["estimate_s"] = seconds
    return RunResult(cal, est, seconds, est.samples_seen, list(est.segments), report)


@dataclass
class SessionPass:
    """One pass over a session's stream, shared by every method run on it: the completed
    segments' statistics (rejected samples counted), the guard's report (None without a
    guard), the number of samples and the time the pass took (s)."""

    segments: list[SegmentStats]
    faults: FaultReport | None
    samples: int
    seconds: float
    #: the chunks that passed the guard, kept when a method needs the samples
    #: (``needs_samples``: the systematic family)
    chunks: list[Chunk] | None = None


def segment_pass(meta: SessionMeta, chunks: Iterable[Chunk], guard: StreamGuard | bool = True,
                 on_chunk: Callable[[Chunk], None] | None = None,
                 block_samples: int = 100, keep_chunks: bool = False) -> SessionPass:
    """The guard and the segment statistics of a stream, computed once (what
    ``run_estimator`` computes per estimator); ``on_chunk`` sees every chunk that passed."""
    t0 = time.perf_counter()
    g = StreamGuard(meta) if guard is True else (guard or None)
    if g is not None:
        chunks = g.filter(chunks)
    acc = SegmentAccumulator(meta.sample_rate_hz, block_samples)
    segments: list[SegmentStats] = []
    kept: list[Chunk] | None = [] if keep_chunks else None
    samples = 0
    for chunk in chunks:
        samples += len(chunk)
        segments += acc.update(chunk)
        if kept is not None:
            kept.append(chunk)
        if on_chunk is not None:
            on_chunk(chunk)
    segments += acc.finish()
    if g is not None:
        for seg in segments:
            seg.rejected_samples = g.rejected_samples(seg.segment)
    return SessionPass(segments, g.report() if g is not None else None, samples,
                       time.perf_counter() - t0, kept)


def run_on_segments(est: Any, shared: SessionPass, on_segment: SegmentCallback | None = None,
                    final: bool = True) -> RunResult:
    """``run_estimator`` on a shared pass: the segments go to ``est.update_segment`` one by one
    (``on_segment`` sees the estimator after each), then the same final estimate and checks.
    Same result as streaming the samples through ``est``; the time excludes the pass. An
    estimator that ``needs_samples`` gets the pass's guarded chunks instead (the pass must
    have kept them)."""
    t0 = time.perf_counter()
    if getattr(est, "needs_samples", False):
        if shared.chunks is None:
            raise ConfigError(f"{est.name} needs the samples: the shared pass did not keep them "
                              "(segment_pass(..., keep_chunks=True))")
        _feed(est, shared.chunks, on_segment, None, None)
    else:
        for seg in shared.segments:
            est.update_segment(seg)
            if on_segment is not None:
                on_segment(est, seg)
    res = _conclude(est, shared.faults, final, t0)
    res.samples = shared.samples
    return res


def _segment_pieces(chunk: Chunk, prev_key: int | None) -> tuple[list[Chunk], int | None]:
    """Cut ``chunk`` just after the first sample of each new segment (a move counts as one),
    so the estimator completes at most one segment per piece and ``on_segment`` sees the
    estimate of that moment whatever the chunk size. Returns the pieces and the last key."""
    if not len(chunk):
        return [], prev_key
    key = np.where(chunk.mode == MOVE, -1, chunk.segment)
    first = key[0] if prev_key is None else prev_key
    cuts = np.flatnonzero(np.diff(key, prepend=first)) + 1
    bounds = [0, *cuts[cuts < len(chunk)].tolist(), len(chunk)]
    return [chunk[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True)], int(key[-1])


def calibrate_stream(method: str, meta: SessionMeta, chunks: Iterable[Chunk],
                     **options: Any) -> RunResult:
    """Build the estimator for ``method`` and run it over ``chunks``."""
    return run_estimator(make_estimator(method, meta, **options), chunks)
