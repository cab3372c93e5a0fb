"""The built wheel, used from outside the source tree: it holds the plans and the package runs
from it (an editable install or the checkout would hide a missing package-data entry)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel built from a clean copy of what it is made of (in the checkout, the build/ and
    egg-info folders of an earlier install would supply a package pyproject leaves out)."""
    src, out = tmp_path_factory.mktemp("src"), tmp_path_factory.mktemp("wheel")
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, src / name)
    for name in ("sysid", "plans"):
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(out),
                    str(src)], check=True, capture_output=True)
    (path,) = out.glob("sysid-*.whl")
    return path


def _from_wheel(wheel: Path, tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    """Python with only the wheel on the path for sysid (a wheel is a zip: importable as is),
    run from a folder outside the tree."""
    env = {**os.environ, "PYTHONPATH": str(wheel)}
    return subprocess.run([sys.executable, *args], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=120)


def test_the_wheel_ships_every_plan_and_no_tests(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    shipped = sorted(n for n in names if n.startswith("sysid/plans/") and n.endswith(".toml"))
    assert shipped == sorted(f"sysid/plans/{p.name}" for p in (ROOT / "plans").glob("*.toml"))
    assert "sysid/py.typed" in names
    assert not [n for n in names if n.startswith(("tests/", "examples/"))]
    # every package of the tree (pyproject lists them by hand), e.g. sysid/estimators/graph/
    packages = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "sysid").rglob("__init__.py"))
    assert packages and [p for p in packages if p not in names] == []


def test_plans_load_from_the_wheel_outside_the_tree(wheel, tmp_path):
    run = _from_wheel(wheel, tmp_path, "-c", "import sysid; print(sysid.__file__); "
                      "p = sysid.load_plan('paper2018'); print(p.name, len(p.steps))")
    assert run.returncode == 0, run.stderr
    where, plan = run.stdout.splitlines()
    assert where.startswith(str(wheel)), where
    assert plan == "paper2018 30"


def test_the_cli_lists_and_shows_plans_from_the_wheel(wheel, tmp_path):
    listed = _from_wheel(wheel, tmp_path, "-m", "sysid", "plan", "list")
    assert listed.returncode == 0, listed.stderr
    names = [line.split()[0] for line in listed.stdout.splitlines()]
    assert names == sorted(p.stem for p in (ROOT / "plans").glob("*.toml"))
    shown = _from_wheel(wheel, tmp_path, "-m", "sysid", "plan", "show", "paper2018")
    assert shown.returncode == 0 and shown.stdout.startswith("plan paper2018: 30 steps")


def test_building_the_cli_imports_no_heavy_library():
    """`sysid --help` and every command's parser: no numpy, gtsam, rerun, dask or pyarrow."""
    code = ("import sys; from sysid.cli.app import build_parser; build_parser(); "
            "print(sorted(m for m in ('numpy', 'scipy', 'gtsam', 'rerun', 'dask', 'pyarrow') "
            "if m in sys.modules))")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert run.stdout.strip() == "[]"
