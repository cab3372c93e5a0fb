"""Every script in examples/ at a tiny size (serial, no Dask cluster): it runs, returns 0 and
writes its tables and figures; the Table 3/4 scripts return 1 when one of their checks fails
(tolerances that a check can meet at that size: ``compare.crb_factor``), so a failed check
fails the suite."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"

#: script -> (tiny-size arguments, files it must write)
CASES = {
    "table3": (["--runs", "2", "--speedup", "--speedup-repeats", "1"],
               ["table3.md", "table3.png", "table3.parquet", "table3.summary.md"]),
    "table4": (["--runs", "1"], ["table4.md", "table4.png", "table4.parquet"]),
    "plans": (["--runs", "1"], ["plans.md", "plans.png", "plans.parquet"]),
    "families": (["--runs", "1", "--plans", "psins19", "--methods", "norm-exact",
                  "systematic-batch"], ["families.md", "families.csv"]),
    "batch_vs_filter": (["--runs", "1"], ["batch_vs_filter.md", "batch_vs_filter.png",
                                          "batch_vs_filter.compare.md",
                                          "batch_vs_filter.parquet"]),
}
#: benchmark script -> what its --quick table must show
BENCHMARKS = {"benchmark": ("filterpy per-sample path", "fast path", "norm-exact", "peak memory")}


def load(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(f"examples_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses in a script look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("name", list(CASES))
def test_example_runs_and_writes(name: str, tmp_path: Path, capsys):
    args, files = CASES[name]
    assert load(name).main([*args, "--quick", "--workers", "0", "--out-dir", str(tmp_path)]) == 0
    for f in files:
        assert (tmp_path / f).stat().st_size > 0, f
    out = capsys.readouterr().out
    assert "wrote" in out
    if name in ("table3", "table4"):  # main() returned 0: every check passed at this size
        assert "PASS " in out and "FAIL " not in out


@pytest.mark.parametrize("name", BENCHMARKS)
def test_benchmark_runs(name: str, tmp_path: Path, capsys):
    source = (EXAMPLES / f"{name}.py").read_text()
    args = ["--quick"] + (["--out-dir", str(tmp_path)] if "--out-dir" in source else [])
    assert load(name).main(args) in (0, None)
    out = capsys.readouterr().out
    missing = [text for text in BENCHMARKS[name] if text not in out]
    assert out.strip() and not missing, missing
    if "--out-dir" in source:
        written = [p for p in tmp_path.iterdir() if p.is_file()]
        assert written and all(p.stat().st_size > 0 for p in written)
