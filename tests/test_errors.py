"""Errors a user meets on the command line: one line and exit 2 for a refusal or bad input
(``SysidError``), "interrupted" and 130 for Ctrl-C, a traceback and 1 for a bug."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sysid.cli.app import main
from sysid.model.errors import ConfigError, SysidError


def test_sysid_error_is_not_a_value_error_but_a_bad_setting_is_both():
    assert not issubclass(SysidError, ValueError)
    assert issubclass(ConfigError, SysidError) and issubclass(ConfigError, ValueError)


def test_a_bug_is_a_traceback_not_a_message(monkeypatch):
    def broken(args):
        raise ValueError("zip() argument 2 is shorter than argument 1")

    monkeypatch.setattr("sysid.cli.plan.run", broken)
    with pytest.raises(ValueError, match="zip"):
        main(["plan", "list"])


def test_a_scheduler_that_does_not_answer_is_one_line(tmp_path: Path, monkeypatch, capsys):
    monkeypatch.setattr("sysid.analysis.montecarlo.CONNECT_TIMEOUT_S", 1.0)
    assert main(["montecarlo", "--scheduler", "tcp://127.0.0.1:1", "--runs", "1",
                 "--out", str(tmp_path / "m.parquet")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sysid montecarlo: error: Dask scheduler tcp://127.0.0.1:1: cannot "
                          "connect (Timed out trying to connect") and err.count("\n") == 1
    assert "after 1 s)" in err  # the timeout given, not dask's default


def test_montecarlo_output_folder_is_checked_first(tmp_path: Path, capsys):
    assert main(["montecarlo", "--runs", "1", "--workers", "0",
                 "--out", str(tmp_path / "no" / "m.parquet")]) == 2
    assert capsys.readouterr().err == (f"sysid montecarlo: error: {tmp_path}/no/m.parquet: "
                                       f"folder {tmp_path}/no does not exist (create it first)\n")


@pytest.mark.parametrize("command", [["demo", "--out-dir"], ["compare", "SESSION", "--out-dir"]])
def test_an_output_folder_that_is_a_file_is_refused_first(tmp_path: Path, capsys, command):
    """demo and compare make their output folder before the work; a file in the way is one
    line (demo's was a FileExistsError traceback; compare's came after every method ran)."""
    blocker = tmp_path / "taken"
    blocker.write_text("x")
    session = tmp_path / "missing.csv"
    args = [str(session) if a == "SESSION" else a for a in command] + [str(blocker)]
    if command[0] == "compare":  # a readable sidecar, so that the folder is what fails
        import numpy as np

        from sysid.io.session import write_session
        from sysid.stream.simulate import paper2018_simulator

        sim = paper2018_simulator(np.random.default_rng(0), plan="table2")
        write_session(session, sim.meta, sim.chunks())
    assert main(args) == 2
    assert capsys.readouterr().err == (f"sysid {command[0]}: error: {blocker}: exists and is "
                                       "not a folder; give a folder name\n")
    assert not list(tmp_path.glob("*.compare.*"))


def test_a_reader_that_closes_the_pipe_ends_the_command_quietly():
    """``sysid plan show paper2018 | head -3`` with the reader gone before the first line: no
    traceback, status 141 (128 + SIGPIPE) as a shell reports it."""
    read_end, write_end = os.pipe()
    os.close(read_end)  # every write then fails (EPIPE), whatever the pipe's buffer
    try:
        p = subprocess.run([sys.executable, "-m", "sysid", "plan", "show", "paper2018"],
                           stdout=write_end, stderr=subprocess.PIPE, text=True, timeout=60)
    finally:
        os.close(write_end)
    assert (p.returncode, p.stderr) == (141, "")


def _children(pid: int) -> list[int]:
    out = []
    for d in filter(str.isdigit, os.listdir("/proc")):
        try:
            stat = Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(stat[1]) == pid:
            out.append(int(d))
    return out


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds the workers through /proc")
def test_ctrl_c_in_montecarlo_is_one_clean_line(tmp_path: Path):
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) while a local Dask
    cluster runs trials: "interrupted", no traceback of Dask or of its workers."""
    p = subprocess.Popen([sys.executable, "-m", "sysid", "montecarlo", "--runs", "400",
                          "--workers", "1", "--out", str(tmp_path / "m.parquet")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    try:
        t0 = time.time()
        while len(_children(p.pid)) < 2 and time.time() - t0 < 120:  # the worker is up
            time.sleep(0.2)
        time.sleep(3.0)
        os.killpg(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, err
    assert re.fullmatch(r"sysid montecarlo: interrupted; kept (the \d+ finished trials of 400 in "
                        r".*m\.parquet, .*|no trial: none of 400 had finished)",
                        err.splitlines()[-1]), err
    assert "Traceback" not in err and "Error" not in err, err


# -- no hangs: a viewer that is not there, Ctrl-C kept to what was done -------------------------

SYSID = [sys.executable, "-m", "sysid"]


@pytest.fixture(scope="module")
def small_session(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("session") / "s.csv"
    subprocess.run([*SYSID, "simulate", "--sample-rate-hz", "20", "--out", str(path)],
                   check=True, capture_output=True, timeout=120)
    return path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("viewer", ["connect", "spawn"])
def test_a_viewer_that_is_not_there_is_one_warning_and_the_run_goes_on(small_session, viewer):
    """--rerun-connect with nothing at the URL, --rerun-spawn without a display: rerun would
    retry without end and its flush wait for it (Ctrl-C ignored); the run ends with one
    warning, the table and the document (a hang fails on the subprocess timeout)."""
    url = f"rerun+http://127.0.0.1:{_free_port()}/proxy"
    opts = ["--rerun-connect", url] if viewer == "connect" else ["--rerun-spawn"]
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    out = small_session.with_name(f"{viewer}.json")
    p = subprocess.run([*SYSID, "calibrate", str(small_session), "--out", str(out), *opts],
                       capture_output=True, text=True, timeout=120, env=env)
    assert p.returncode == 0, p.stderr
    warning = (f"warning: no rerun viewer at {url} (Connection refused): the run goes on "
               "without the live view" if viewer == "connect" else
               "warning: cannot start a rerun viewer: no display (DISPLAY and WAYLAND_DISPLAY "
               "are not set): the run goes on without the live view")
    assert p.stderr.splitlines() == [warning], p.stderr
    assert "segments in" in p.stdout and json.loads(out.read_text())["method"] == "norm-exact"


def _interrupt_when(p: subprocess.Popen, ready) -> str:
    """SIGINT to the process group once ``ready(stderr so far)``; the rest of stderr."""
    lines: list[str] = []
    try:
        for line in p.stderr:
            lines.append(line)
            if ready("".join(lines)):
                break
        os.killpg(p.pid, signal.SIGINT)
        _, rest = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    return "".join(lines) + rest


def test_ctrl_c_in_serial_montecarlo_writes_the_finished_trials(tmp_path: Path):
    out = tmp_path / "m.parquet"
    p = subprocess.Popen([*SYSID, "montecarlo", "--runs", "400", "--workers", "0",
                          "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True)
    err = _interrupt_when(p, lambda e: re.search(r"montecarlo: \d+/400 trials", e))
    assert p.returncode == 130, err
    m = re.fullmatch(rf"sysid montecarlo: interrupted; kept the (\d+) finished trials of 400 in "
                     rf"{re.escape(str(out))}, .*\.md, .*\.csv", err.splitlines()[-1])
    assert m, err
    import pyarrow.parquet as pq

    table = pq.read_table(out).to_pydict()
    assert len(set(table["trial"])) == int(m.group(1)) >= 1
    assert "Traceback" not in err


def test_ctrl_c_on_a_live_stream_is_interrupted_and_says_what_was_kept(small_session, tmp_path):
    """A live source that sends a few rows and then nothing (a read that blocks): Ctrl-C."""
    rows = small_session.read_bytes().splitlines(keepends=True)
    sidecar = small_session.with_suffix(".json")
    for extra, kept in (([], "no output written"),
                        (["--estimates", str(tmp_path / "e.jsonl")],
                         f"kept the estimates so far in {tmp_path / 'e.jsonl'}")):
        p = subprocess.Popen([*SYSID, "calibrate", "-", "--sidecar", str(sidecar), *extra],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=False, start_new_session=True)
        p.stdin.write(b"".join(rows[:2000]))
        p.stdin.flush()
        time.sleep(3.0)  # imports, and the rows read: the reader now waits for more
        try:
            os.killpg(p.pid, signal.SIGINT)
            _, err = p.communicate(timeout=120)
        finally:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
        assert p.returncode == 130, err
        assert err.decode().splitlines()[-1] == f"sysid calibrate: interrupted; {kept}", err
