"""Stream sources: a session file read in chunks, the simulator's stream, any iterable of column
arrays, and live sources (standard input, a file still being written, a TCP socket). Every
source yields ``(meta, chunks)``; estimators never see where data came from.

Live sources carry the session CSV (header line, then rows) without its sidecar, so their
``SessionMeta`` is passed in. Their rows are parsed and validated by the session reader
(``io.session.parse_lines``) as they arrive: a chunk is whatever whole lines one read returned,
so an estimator sees data within one read of their arrival, not when a buffer fills. The
writing side, ``write_realtime``, paces a stream at wall-clock speed for demos and tests.
"""

from __future__ import annotations

import io
import itertools
import math
import socket
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO, Protocol, cast

import numpy as np

from sysid.model.chunk import Chunk, SessionMeta, rechunk
from sysid.model.errors import SessionError

if TYPE_CHECKING:  # at run time only a caller that has one imports the simulator (scipy.signal)
    from sysid.stream.simulate import Simulator

#: Bytes asked of a live source per read (whole lines of it are parsed at once).
READ_BYTES = 1 << 20
_MAX_HEADER_BYTES = 1 << 20
STDIN = "-"
#: Seconds a socket source retries a refused connection (the server may start after it).
CONNECT_WAIT_S = 10.0
TCP_PREFIX = "tcp://"


class _Reader(Protocol):
    def read1(self, n: int) -> bytes: ...


def is_live(spec: str | Path) -> bool:
    """Whether ``spec`` names a live source (``-`` or ``tcp://HOST:PORT``) rather than a file."""
    return isinstance(spec, str) and (spec == STDIN or spec.startswith(TCP_PREFIX))


def parse_tcp(spec: str) -> tuple[str, int]:
    """``tcp://HOST:PORT`` -> (host, port); ``SessionError`` for anything else."""
    host, sep, port = spec.removeprefix(TCP_PREFIX).rpartition(":")
    if not spec.startswith(TCP_PREFIX) or not sep or not host or not port.isdigit() \
            or not 0 <= int(port) < 65536:
        raise SessionError(f"{spec}: not a socket address (expected tcp://HOST:PORT, "
                           "e.g. tcp://127.0.0.1:5555)")
    return host.strip("[]"), int(port)


def open_stream(source: str | Path | Simulator | Iterable[Chunk | Mapping[str, np.ndarray]],
                meta: SessionMeta | None = None, chunk_rows: int = 65536,
                follow: bool = False, idle_s: float = 10.0) -> tuple[SessionMeta, Iterator[Chunk]]:
    """Open a stream of chunks.

    source: a session CSV path (its sidecar gives the meta), ``-`` (standard input) or
    ``tcp://HOST:PORT`` (rows from a socket; both need ``meta``), a ``Simulator``, or an
    iterable of ``Chunk``s or of mappings from the session's column names to arrays (then
    ``meta`` is required). chunk_rows: the chunk size for files and the simulator.
    follow: read the path as a file still being written (``tail -f``): the stream ends when
    the file has not grown for ``idle_s`` seconds.
    """
    if isinstance(source, str) and is_live(source):
        if meta is None:
            raise SessionError(f"{source}: a live source carries no sidecar: give its "
                               "SessionMeta (sysid calibrate: --sidecar FILE.json)")
        return meta, open_live(source)
    if isinstance(source, str | Path):
        from sysid.io.session import iter_session, read_meta

        if follow:
            return (meta or read_meta(source)), follow_lines(source, idle_s)
        return (meta or read_meta(source)), iter_session(source, chunk_rows)
    from sysid.stream.simulate import Simulator

    if isinstance(source, Simulator):
        return source.meta, source.chunks(chunk_rows)
    if meta is None:
        raise ValueError("a stream of arrays needs its SessionMeta (meta=...)")
    return meta, _as_chunks(source)


def open_live(spec: str) -> Iterator[Chunk]:
    """The chunks of the live source ``spec`` (``-`` or ``tcp://HOST:PORT``), without a meta:
    a caller may read the sidecar once the first rows are in (``peek``), since a writer such
    as ``sysid simulate --realtime`` writes it before its first row."""
    import sys

    if spec == STDIN:
        # typeshed says BinaryIO; the object is an io.BufferedReader, which has read1
        return iter_lines(cast(io.BufferedReader, sys.stdin.buffer), "<stdin>")
    host, port = parse_tcp(spec)
    deadline = time.monotonic() + CONNECT_WAIT_S
    while True:  # the rig (or the simulator) may not be listening yet
        try:
            sock = socket.create_connection((host, port), timeout=30.0)
            break
        except ConnectionRefusedError as e:
            if time.monotonic() > deadline:
                raise SessionError(f"{spec}: cannot connect: {e.strerror or e} (waited "
                                   f"{CONNECT_WAIT_S:g} s)") from None
            time.sleep(0.2)
        except OSError as e:
            raise SessionError(f"{spec}: cannot connect: {e.strerror or e}") from None
    sock.settimeout(None)  # a rig may pause between plan steps
    return _closing(iter_lines(sock.makefile("rb"), spec), sock.close)


def follow_lines(path: str | Path, idle_s: float = 10.0) -> Iterator[Chunk]:
    """The chunks of a session CSV still being written (``tail -f``), parsed as they arrive;
    the stream ends once the file has not grown for ``idle_s`` seconds (it need not exist
    yet when reading starts)."""
    return iter_lines(_Follow(Path(path), idle_s), str(path))


def peek(chunks: Iterator[Chunk]) -> Iterator[Chunk]:
    """Wait for the first chunk of ``chunks`` (which may raise, e.g. on a bad header) and return
    an iterator over all of them."""
    first = next(chunks, None)
    return chunks if first is None else itertools.chain([first], chunks)


def _closing(chunks: Iterator[Chunk], close: Callable[[], None]) -> Iterator[Chunk]:
    try:
        yield from chunks
    finally:
        close()


def iter_lines(f: _Reader, label: str) -> Iterator[Chunk]:
    """Chunks of the session CSV read from ``f`` (anything with ``read1``: a pipe, a socket's
    file, ``_Follow``) as it arrives: the header first, then each read's whole lines, parsed
    and validated by ``io.session.parse_lines`` (messages name ``label`` and the line). A
    stream ending inside a line is a cut-short stream (``SessionError``)."""
    from sysid.io.session import header_names, parse_lines

    buf = b""
    while b"\n" not in buf:
        data = f.read1(READ_BYTES)
        if not data:
            raise SessionError(f"{label}: the stream ended before its header line"
                               + (" (truncated?)" if buf else ""))
        buf += data
        if len(buf) > _MAX_HEADER_BYTES and b"\n" not in buf:
            raise SessionError(f"{label}:1: line longer than {_MAX_HEADER_BYTES} bytes")
    cut = buf.index(b"\n") + 1
    names = header_names(label, buf[:cut])
    tail, line, prev_t = buf[cut:], 2, -math.inf
    while True:
        cut = tail.rfind(b"\n") + 1
        if cut:
            for chunk in parse_lines(label, tail[:cut], names, line, prev_t):
                line += len(chunk)
                prev_t = float(chunk.t_s[-1])
                yield chunk
            tail = tail[cut:]
        data = f.read1(READ_BYTES)
        if not data:
            if tail:
                raise SessionError(f"{label}:{line}: no line break at the end of the stream "
                                   "(truncated?)")
            return
        tail += data


class _Follow:
    """A growing file read like a pipe: ``read1`` waits (polling every ``poll_s``) until new
    bytes arrive, and returns b"" (the end) once the file has not grown for ``idle_s``. The
    file need not exist yet when reading starts: its first bytes are awaited for at least
    ``CONNECT_WAIT_S`` (the writer may still be starting, as a socket's server may)."""

    def __init__(self, path: Path, idle_s: float, poll_s: float = 0.05) -> None:
        if not idle_s > 0:
            raise ValueError(f"idle_s must be > 0, got {idle_s}")
        self.path, self.idle_s, self.poll_s = path, idle_s, poll_s
        self._f: BinaryIO | None = None
        self._started = False

    def read1(self, n: int) -> bytes:
        last = time.monotonic()
        wait = self.idle_s if self._started else max(self.idle_s, CONNECT_WAIT_S)
        while True:
            if self._f is None and self.path.exists():
                self._f = open(self.path, "rb")  # noqa: SIM115 (closed at the end below)
            data = self._f.read(n) if self._f is not None else b""
            if data:
                self._started = True
                return data
            if time.monotonic() - last > wait:
                if self._f is not None:
                    self._f.close()
                return b""
            time.sleep(self.poll_s)


def write_realtime(chunks: Iterable[Chunk], write: Callable[[bytes], object],
                   speed: float = 1.0, step_s: float = 0.1,
                   clock: Callable[[], float] = time.monotonic,
                   sleep: Callable[[float], None] = time.sleep) -> int:
    """Write ``chunks`` as session CSV (header first) through ``write`` at wall-clock pace
    times ``speed``: the rows of each ``step_s`` of stream time go out together once that much
    time (over ``speed``) has passed since the first row. Returns the rows written."""
    from sysid.io.session import csv_lines

    if not speed > 0:
        raise ValueError(f"speed must be > 0, got {speed}")
    start, t0 = 0.0, None  # both set at the first row
    rows = 0
    for chunk in chunks:
        if not len(chunk):
            continue
        if t0 is None:
            t0, start = float(chunk.t_s[0]), clock()
        lines = csv_lines(chunk).splitlines(keepends=True)  # one line a row; formatted at once
        bins = np.floor((chunk.t_s - t0) / step_s).astype(np.int64)
        cuts = np.flatnonzero(np.diff(bins)) + 1
        for a, b in zip([0, *cuts], [*cuts, len(chunk)], strict=True):
            due = start + (float(chunk.t_s[a]) - t0) / speed
            wait = due - clock()
            if wait > 0:
                sleep(wait)
            write((csv_lines(chunk[:0], header=True) if rows == 0 else b"")
                  + b"".join(lines[a:b]))
            rows += b - a
    return rows


def serve_once(host: str, port: int, on_listening: Callable[[str], None] | None = None,
               timeout_s: float = 60.0) -> tuple[socket.socket, Callable[[bytes], None]]:
    """Listen on ``host:port`` (port 0: a free one), report ``tcp://HOST:PORT`` through
    ``on_listening``, accept one client and return its socket and a ``write`` for
    ``write_realtime``. ``SessionError`` when nobody connects within ``timeout_s``."""
    srv = socket.create_server((host, port))
    try:
        srv.settimeout(timeout_s)
        h, p = srv.getsockname()[:2]
        if on_listening is not None:
            on_listening(f"{TCP_PREFIX}{h}:{p}")
        try:
            conn, _ = srv.accept()
        except TimeoutError:
            raise SessionError(f"{TCP_PREFIX}{h}:{p}: no client connected within "
                               f"{timeout_s:g} s") from None
    finally:
        srv.close()
    conn.settimeout(None)
    return conn, conn.sendall


def _as_chunks(items: Iterable[Chunk | Mapping[str, np.ndarray]]) -> Iterator[Chunk]:
    for item in items:
        yield item if isinstance(item, Chunk) else Chunk.from_columns(dict(item))


__all__ = ["open_stream", "open_live", "follow_lines", "peek", "rechunk", "iter_lines",
           "write_realtime", "serve_once", "is_live", "parse_tcp"]
