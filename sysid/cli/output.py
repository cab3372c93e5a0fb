"""Where a command's files go and how it says so. A default output lands in the working folder,
named after the input (never beside the input, which may be a shipped or read-only folder);
``--out`` puts it anywhere. A file that was there before is replaced atomically and the
command says so: ``wrote s.norm-exact.json (replaced)``."""

from __future__ import annotations

import os
from pathlib import Path


def here(source: str | os.PathLike[str], suffix: str) -> Path:
    """The default output for ``source`` in the working folder: ``source``'s file name without
    its data suffixes (``.csv``, ``.txt``, ``.gz``, ``.json``, ``.bag``) plus ``suffix``."""
    name = Path(source).name
    for ext in (".gz", ".csv", ".txt", ".json", ".bag"):
        name = name.removesuffix(ext)
    return Path(name + suffix)


class Outputs:
    """The files one command writes: ``check`` each before the work starts (it raises the
    one-line ``OutputError`` when the file cannot be written and remembers whether it exists),
    ``said`` them after."""

    def __init__(self) -> None:
        self._existed: dict[Path, bool] = {}

    def check(self, path: str | os.PathLike[str]) -> Path:
        from sysid.io.atomic import check_output

        p = check_output(path)
        self._existed[p] = p.exists()
        return p

    def said(self, *paths: str | os.PathLike[str]) -> str:
        """``a, b (replaced)``: the paths, each one that existed before ``check`` marked."""
        return ", ".join(f"{p} (replaced)" if self._existed.get(Path(p)) else str(p)
                         for p in paths)
