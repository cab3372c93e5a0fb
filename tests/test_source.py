"""Stream sources: a followed file that appears late, and what reading a session file
imports (the file path must not pay for the simulator, scipy.signal, scipy.stats or pandas)."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from sysid.io.session import csv_lines, write_session
from sysid.model.chunk import concat_chunks
from sysid.stream.simulate import paper2018_simulator
from sysid.stream.source import CONNECT_WAIT_S, follow_lines


def test_follow_waits_for_a_file_that_appears_after_idle_s(tmp_path: Path):
    sim = paper2018_simulator(np.random.default_rng(0))
    whole = concat_chunks(sim.chunks())[:500]
    target = tmp_path / "late.csv"

    def write_late() -> None:
        time.sleep(1.0)  # longer than idle_s, well within CONNECT_WAIT_S
        target.write_bytes(csv_lines(whole, header=True))

    assert CONNECT_WAIT_S > 1.0
    writer = threading.Thread(target=write_late)
    writer.start()
    got = concat_chunks(list(follow_lines(target, idle_s=0.3)))
    writer.join()
    np.testing.assert_array_equal(got.t_s, whole.t_s)
    np.testing.assert_array_equal(got.acc, whole.acc)


def test_calibrate_file_imports_no_simulator_scipy_or_pandas(tmp_path: Path):
    sim = paper2018_simulator(np.random.default_rng(0))
    session = tmp_path / "s.csv"
    write_session(session, sim.meta, sim.chunks())
    code = ("import sys\nfrom sysid.cli import main\n"
            f"assert main(['calibrate', {str(session)!r}, '--out', "
            f"{str(tmp_path / 'c.json')!r}]) == 0\n"
            "heavy = ('sysid.stream.simulate', 'sysid.stream.noise', 'scipy', "
            "'pyarrow.compute', 'pandas')\n"
            "print(sorted(m for m in heavy if m in sys.modules))\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300, cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip().splitlines()[-1] == "[]"
