"""Every command in README.md and docs/*.md runs as written (the convention is stated in
docs/development.md, "Commands in the docs"):

- a fenced block tagged ``sh`` runs with ``bash -e``, from a fresh folder ``try/`` beside the
  checkout's ``tests/`` and ``examples/`` (so ``../tests/data/...`` names the shipped files);
  the blocks of one page run in order in the same folder; a block tagged ``python`` runs there
  with ``python``; any other tag (``text``, ``bash``, ``toml``, none) is shown, not run;
  two pages run at a time, each in its own folder;
- every command of an ``sh`` block states its time in a trailing comment (``# ... 2 s``);
- nothing is written outside ``try/``: the shipped files stay as they are.

Pages added to docs/ are picked up without a change here."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```", re.M | re.S)
RUN = ("sh", "python")
#: a time in a command's comment: "1 s", "0.5 s", "2 min", "about 3 min"
TIME = re.compile(r"#.*?\b(\d+(\.\d+)?)\s?(s|min)\b")
#: commands quick enough to need no stated time
INSTANT = ("cd ", "mkdir ", "ls", "wait", "cat ", "head ", "rm ")


def blocks(page: Path) -> list[tuple[str, str]]:
    """(tag, text) of every fenced block of ``page`` that runs."""
    return [(m[1], m[2]) for m in FENCE.finditer(page.read_text()) if m[1] in RUN]


def commands(block: str) -> list[str]:
    """The block's commands, continuation lines joined, comments and blank lines dropped."""
    out, cur = [], ""
    for line in block.splitlines():
        cur += line.rstrip()
        if cur.endswith("\\"):
            cur = cur[:-1] + " "
            continue
        if cur.strip() and not cur.lstrip().startswith("#"):
            out.append(cur.strip())
        cur = ""
    return out


def test_every_page_is_linked_from_the_readme():
    readme = (ROOT / "README.md").read_text()
    missing = [p.name for p in PAGES[1:] if f"docs/{p.name}" not in readme]
    assert not missing, f"pages not linked from README.md: {missing}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_command_states_its_time(page: Path):
    bare = [c for tag, text in blocks(page) if tag == "sh" for c in commands(text)
            if not c.startswith(INSTANT) and not TIME.search(c)]
    assert not bare, f"{page.name}: commands without a stated time: {bare}"


def _tree(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*")}


def stated_s(page: Path) -> float:
    """The seconds its commands state (``2 min`` counts 120)."""
    times = [TIME.search(c) for tag, text in blocks(page) if tag == "sh" for c in commands(text)]
    return sum(float(m[1]) * (60 if m[3] == "min" else 1) for m in times if m)


def run_page(page: Path, tmp_path: Path) -> str | None:
    """Run the page's blocks in order in ``tmp_path/try``; None, or what the first failing
    block printed."""
    for name in ("tests", "examples", "notebooks", "plans"):
        (tmp_path / name).symlink_to(ROOT / name)
    work = tmp_path / "try"
    work.mkdir()
    shim = tmp_path / "bin"
    shim.mkdir()
    # `sysid` is this tree's, whatever an installed entry point points at
    (shim / "sysid").write_text(f'#!/bin/sh\nexec "{sys.executable}" -m sysid "$@"\n')
    (shim / "sysid").chmod(0o755)
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env.update(PATH=f"{shim}{os.pathsep}{os.environ['PATH']}", MPLBACKEND="Agg",
               PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")])))
    for k, (tag, text) in enumerate(blocks(page)):
        cmd = ["bash", "-e", "-o", "pipefail", "-c", text] if tag == "sh" \
            else [sys.executable, "-c", text]
        run = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True,
                             timeout=600, stdin=subprocess.DEVNULL)
        if run.returncode != 0 or "Traceback" in run.stderr:
            return (f"{page.name}, block {k + 1} ({tag}) failed (status {run.returncode}):\n"
                    f"{text}\n--- stdout\n{run.stdout[-3000:]}\n--- stderr\n"
                    f"{run.stderr[-3000:]}")
    return None


RUN_PAGES = [p for p in PAGES if blocks(p)]


@pytest.fixture(scope="module")
def page_runs(request, tmp_path_factory):
    """The selected pages, run two at a time (a page is one command after another, mostly one
    busy process: two fill the two cores), the longest by its stated times first: page name ->
    future of ``run_page``. The shipped files' state before any ran."""
    chosen = {item.callspec.params["page"] for item in request.session.items
              if getattr(item, "originalname", None) == "test_page_commands_run_as_written"}
    shipped = _tree(ROOT / "tests" / "data")
    pool = ThreadPoolExecutor(max_workers=2)
    try:
        yield shipped, {p.name: pool.submit(run_page, p, tmp_path_factory.mktemp(p.stem))
                        for p in sorted(chosen, key=stated_s, reverse=True)}
    finally:
        pool.shutdown(cancel_futures=True)  # after -x or Ctrl-C: the pages not yet started


@pytest.mark.parametrize("page", RUN_PAGES, ids=lambda p: p.name)
def test_page_commands_run_as_written(page: Path, page_runs):
    shipped, runs = page_runs
    failed = runs[page.name].result()
    assert failed is None, failed
    # the pages run beside each other: a write lands on whichever checks next
    assert _tree(ROOT / "tests" / "data") == shipped, "a command wrote into tests/data"
