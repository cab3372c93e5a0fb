"""The streaming estimator protocol that the batch solver, the EKF and the factor graph share.

    est = make_estimator("norm-exact", meta)
    for chunk in stream:
        est.update(chunk)            # any size, one sample up; ``move`` samples are skipped
        cal = est.estimate()         # current Calibration with sigmas; NaN where unobservable
    state = est.get_state()          # JSON-serialisable; resume with type(est).from_state(...)

Every estimator sees the stream through a ``SegmentAccumulator``: what it learns from a chunk
is the completion of segments (and the partial sums of the open one).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

from sysid.io.calibration import PARAMETER_NAMES, Calibration
from sysid.model.chunk import Chunk, SessionMeta
from sysid.stream.segments import SegmentAccumulator, SegmentStats


@runtime_checkable
class StreamingEstimator(Protocol):
    name: str
    meta: SessionMeta

    def update(self, chunk: Chunk) -> list[SegmentStats]:
        """Consume a chunk; return the segments it completed."""

    def finish(self) -> list[SegmentStats]:
        """End of stream: close the open segment."""

    def estimate(self, body: bool = True) -> Calibration:
        """The current estimate with its uncertainty; NaN (with a reason in
        ``diagnostics["unobservable"]``) for what the data seen so far cannot give.
        ``body=False`` may skip the frame unification (cheap intermediate estimates)."""

    def get_state(self) -> dict[str, Any]:
        """Everything needed to resume, JSON-serialisable."""

    @property
    def segments(self) -> list[SegmentStats]:
        """Completed segments so far."""


class SegmentStreamMixin:
    """Shared plumbing: a segment accumulator and the list of completed segments.
    Subclasses implement ``_on_segment(seg)``."""

    meta: SessionMeta
    #: the flat calibration names (``io.calibration``) the estimator states; others stay NaN
    stated_names: tuple[str, ...] = PARAMETER_NAMES

    def _init_stream(self, meta: SessionMeta, block_samples: int = 100) -> None:
        self.meta = meta
        self._acc = SegmentAccumulator(meta.sample_rate_hz, block_samples)
        self._segments: list[SegmentStats] = []
        self.samples_seen = 0
        self._solved: tuple[tuple, Calibration] | None = None

    def _solve_once(self, key: tuple, solve: Callable[[], Calibration],
                    progress: int | None = None) -> Calibration:
        """``solve()`` on the data so far, once per (``progress``: the segments completed
        unless given, ``key``): an estimator that solves on demand costs a copy, not a solve,
        when it is asked again before its data grow (a per-chunk loop stays linear in the
        chunks). Each call returns its own copy; a refusal is not kept (it is raised again)."""
        stamp = (len(self._segments) if progress is None else progress, *key)
        if self._solved is None or self._solved[0] != stamp:
            self._solved = (stamp, solve())
        return copy.deepcopy(self._solved[1])

    @property
    def segments(self) -> list[SegmentStats]:
        return self._segments

    def update(self, chunk: Chunk) -> list[SegmentStats]:
        self.samples_seen += len(chunk)
        done = self._acc.update(chunk)
        for seg in done:
            self._segments.append(seg)
            self._on_segment(seg)
        return done

    def finish(self) -> list[SegmentStats]:
        done = self._acc.finish()
        for seg in done:
            self._segments.append(seg)
            self._on_segment(seg)
        return done

    def update_segment(self, seg: SegmentStats) -> None:
        """Feed one completed segment's statistics (from a shared pass over the stream,
        ``runner.segment_pass``) instead of its samples: the update ``update()`` applies when
        the segment completes."""
        self._segments.append(seg)
        self.samples_seen += seg.n
        self._on_segment(seg)

    def _on_segment(self, seg: SegmentStats) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def _stream_state(self) -> dict[str, Any]:
        return {"accumulator": self._acc.get_state(),
                "segments": [s.to_dict() for s in self._segments],
                "samples_seen": self.samples_seen}

    def _restore_stream(self, state: dict[str, Any]) -> None:
        self._acc = SegmentAccumulator.from_state(state["accumulator"])
        self._segments = [SegmentStats.from_dict(d) for d in state["segments"]]
        self.samples_seen = int(state["samples_seen"])
        self._solved = None
