"""Stream sources: a session file read in chunks, the simulator's stream, or any iterable of
column arrays. Every source yields ``(meta, chunks)``; estimators never see where data came from.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path

import numpy as np

from sysid.model.chunk import Chunk, SessionMeta, rechunk
from sysid.stream.simulate import Simulator


def open_stream(source: str | Path | Simulator | Iterable[Chunk | Mapping[str, np.ndarray]],
                meta: SessionMeta | None = None,
                chunk_rows: int = 65536) -> tuple[SessionMeta, Iterator[Chunk]]:
    """Open a stream of chunks.

    source: a session CSV path (its sidecar gives the meta), a ``Simulator``, or an iterable of
    ``Chunk``s or of mappings from the session's column names to arrays (then ``meta`` is
    required). chunk_rows: the chunk size for files and the simulator.
    """
    if isinstance(source, str | Path):
        from sysid.io.session import iter_session, read_meta

        return read_meta(source), iter_session(source, chunk_rows)
    if isinstance(source, Simulator):
        return source.meta, source.chunks(chunk_rows)
    if meta is None:
        raise ValueError("a stream of arrays needs its SessionMeta (meta=...)")
    return meta, _as_chunks(source)


def _as_chunks(items: Iterable[Chunk | Mapping[str, np.ndarray]]) -> Iterator[Chunk]:
    for item in items:
        yield item if isinstance(item, Chunk) else Chunk.from_columns(dict(item))


__all__ = ["open_stream", "rechunk"]
