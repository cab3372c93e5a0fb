"""The example notebook runs top to bottom in a fresh kernel, and each call renders as promised:
a calibration as its table (HTML), a comparison as markdown tables, rerun's viewer as a widget."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")
pytest.importorskip("pandas")

NOTEBOOK = Path(__file__).resolve().parent.parent / "notebooks" / "quickstart.ipynb"


def test_quickstart_notebook_executes_and_renders(tmp_path: Path, monkeypatch):
    nb = nbformat.read(NOTEBOOK, as_version=4)
    root = str(NOTEBOOK.parent.parent)  # the kernel imports this tree's sysid
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [root,
                                                                  os.environ.get("PYTHONPATH")])))
    nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}}).execute()
    outputs = {i: [o for o in c.get("outputs", [])
                   if o.output_type in ("execute_result", "display_data")]
               for i, c in enumerate(nb.cells) if c.cell_type == "code"}
    by_source = {nb.cells[i].source.splitlines()[-1]: outs for i, outs in outputs.items()}
    cal = by_source["cal"][0].data
    assert "text/html" in cal and "gyro.bz" in cal["text/html"] and "deg/h" in cal["text/html"]
    cmp = by_source["cmp"][0].data["text/markdown"]
    assert cmp.count("| `") == 32 and "graph-incremental" in cmp
    viewer = by_source["sysid.show(cmp)"][-1].data
    assert "application/vnd.jupyter.widget-view+json" in viewer
    assert "rerun_notebook.Viewer" in viewer["text/plain"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["compare.rrd"]  # files only when asked
