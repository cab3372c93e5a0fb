"""Atomic file writes: data goes to a temporary file beside the target, which is renamed over
the target only once it is complete, so a reader never sees a half-written file and an
interrupted run leaves the previous version (or nothing) in place.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import IO, Any

from sysid.model.errors import OutputError

_MODES = ("w", "wt", "wb")


@contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "w",
                encoding: str | None = "utf-8") -> Iterator[IO[Any]]:
    """Open ``path`` for writing; the file appears at ``path`` only when the block exits cleanly.

    mode: "w" / "wt" (text, ``encoding``, "\\n" line ends on every platform) or "wb" (binary).
    On an exception inside the block the temporary file is removed and ``path`` is untouched.
    The data is fsynced before the rename, so a crash cannot leave a renamed but empty file.
    """
    if mode not in _MODES:
        raise ValueError(f"atomic_open: mode must be one of {_MODES}, got {mode!r}")
    path = Path(path)
    # Same directory, so os.replace is a rename within one file system (atomic on POSIX and
    # Windows); a leading dot keeps the temporary out of globs such as *.csv.
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:12]}.tmp")
    check_output(path)
    # os.open with 0o666 honours the umask, unlike tempfile.mkstemp's 0o600.
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    except OSError as e:  # named by the target, not by the temporary file
        raise OutputError(f"{path}: cannot write: {e.strerror}") from None
    try:
        if mode == "wb":
            f: IO[Any] = os.fdopen(fd, "wb")
        else:
            f = os.fdopen(fd, "w", encoding=encoding, newline="\n")
        with f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def check_output(path: str | os.PathLike[str]) -> Path:
    """``path`` if a file can be written there, else ``OutputError`` saying why (its folder
    is missing or not writable, or it is a folder): call it before long work."""
    path = Path(path)
    folder = path.parent
    if path.is_dir():
        raise OutputError(f"{path}: is a folder; give a file name")
    if not folder.is_dir():
        raise OutputError(f"{path}: folder {folder} does not exist (create it first)")
    if not os.access(folder, os.W_OK):
        raise OutputError(f"{path}: folder {folder} is not writable")
    if path.exists() and not os.access(path, os.W_OK):
        raise OutputError(f"{path}: exists and is not writable")
    return path


def output_dir(path: str | os.PathLike[str]) -> Path:
    """The folder ``path``, made (with its parents) if missing, else ``OutputError`` saying
    why not (a file is in the way, no permission): call it before long work."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{path}: exists and is not a folder; give a folder name")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{path}: cannot make the folder ({exc.strerror})") from None
    if not os.access(path, os.W_OK):
        raise OutputError(f"{path}: folder is not writable")
    return path


def atomic_write_text(path: str | os.PathLike[str], text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically (see ``atomic_open``)."""
    with atomic_open(path, "w", encoding=encoding) as f:
        f.write(text)


def _fsync_dir(directory: Path) -> None:
    """Make the rename itself durable; best effort, as some platforms cannot open directories."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
