"""Live runs: rows from standard input, a file still being written and a loopback socket give
estimates while the data flow and the same calibration as the file; a live rerun stream to a
local gRPC server carries the file's entities; the review PNGs; the progress line.

A short session: the paper2018 plan sampled at 20 Hz (16,800 rows), so every test takes
seconds. Sockets listen on 127.0.0.1 with port 0 (a free port)."""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from sysid.cli import main
from sysid.io.calibration import PARAMETER_NAMES, Calibration
from sysid.io.session import iter_session, read_meta, sidecar_path, write_session
from sysid.model.errors import SessionError
from sysid.stream import source
from sysid.stream.simulate import paper2018_simulator
from sysid.stream.source import iter_lines, serve_once, write_realtime
from sysid.viz.live import Progress, estimate_record
from sysid.viz.review import read_log

RATE_HZ = 20.0
SYSID = [sys.executable, "-m", "sysid"]


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    sim = paper2018_simulator(np.random.default_rng(5), sample_rate_hz=RATE_HZ)
    e = sim.turntable.errors
    truth = Calibration.from_truth(sim.truth, sim.meta.gravity_mps2, (e.tilt_x0, e.tilt_y0))
    path = tmp_path_factory.mktemp("live") / "s.csv"
    write_session(path, sim.meta, sim.chunks(), truth=truth.to_document())
    return path


@pytest.fixture(scope="module")
def reference(session: Path) -> dict[str, float]:
    """The calibration of the whole file (the chunking must not change it)."""
    out = session.with_name("ref.json")
    assert main(["calibrate", str(session), "--out", str(out)]) == 0
    return Calibration.load(out).values()


def _same(values: dict[str, float], ref: dict[str, float]) -> None:
    for n in PARAMETER_NAMES:
        assert values[n] == pytest.approx(ref[n], rel=1e-9, abs=1e-15), n


def _copy_sidecar(session: Path, where: Path) -> Path:
    side = where / "live.json"
    side.write_bytes(sidecar_path(session).read_bytes())
    return side


def _lines(session: Path) -> tuple[bytes, list[bytes]]:
    header, *rows = session.read_bytes().splitlines(keepends=True)
    return header, rows


def _reader(stream, q: queue.Queue) -> threading.Thread:
    th = threading.Thread(target=lambda: [q.put(line) for line in iter(stream.readline, b"")],
                          daemon=True)
    th.start()
    return th


def test_stdin_half_fed_gives_estimates_before_the_input_ends(session, reference, tmp_path):
    side = _copy_sidecar(session, tmp_path)
    out = tmp_path / "stdin.json"
    header, rows = _lines(session)
    proc = subprocess.Popen([*SYSID, "calibrate", "-", "--sidecar", str(side), "--estimates", "-",
                             "--out", str(out)], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    q: queue.Queue = queue.Queue()
    _reader(proc.stdout, q)
    half = len(rows) // 2
    proc.stdin.write(header + b"".join(rows[:half]))
    proc.stdin.flush()
    first = json.loads(q.get(timeout=60))  # arrives while stdin is still open
    assert proc.poll() is None
    assert first["segment"] == 0 and first["mode"] == "static" and first["samples"] < half
    assert first["observable"] == [] and set(first["unobservable"]) == set(PARAMETER_NAMES)
    proc.stdin.write(b"".join(rows[half:]))
    proc.stdin.close()
    assert proc.wait(timeout=120) == 0
    lines = [first]
    while not q.empty():
        item = q.get()
        if item.startswith(b"{"):
            lines.append(json.loads(item))
    assert [r["segment"] for r in lines] == list(range(30))
    assert [r["t_s"] for r in lines] == sorted(r["t_s"] for r in lines)
    last, final = lines[-1], Calibration.load(out)
    _same(final.values(), reference)
    # every sample but the moves after the last segment (the guard holds them back)
    assert last["observable"] == list(PARAMETER_NAMES)
    assert len(rows) - 10 <= last["samples"] < len(rows)
    for n in PARAMETER_NAMES:  # the last line is the final estimate
        assert last["estimates"][n]["value"] == pytest.approx(final.values()[n], rel=1e-12)
        assert last["estimates"][n]["sigma"] == pytest.approx(final.sigmas()[n], rel=1e-12)


def test_follow_reads_a_file_being_written(session, reference, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the document lands in the working folder
    target = tmp_path / "grow.csv"
    sidecar_path(target).write_bytes(sidecar_path(session).read_bytes())
    est = tmp_path / "grow.jsonl"
    header, rows = _lines(session)
    third = len(rows) // 3
    target.write_bytes(header + b"".join(rows[:third]) + rows[third][:7])  # mid-line
    proc = subprocess.Popen([*SYSID, "calibrate", str(target), "--follow", "--idle-s", "1.5",
                             "--estimates", str(est)], stdout=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while not (est.is_file() and est.read_text().count("\n") >= 3):
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.05)
    with open(target, "ab") as f:
        f.write(rows[third][7:])
        for k in range(third + 1, len(rows), 2000):  # the writer keeps appending
            f.write(b"".join(rows[k:k + 2000]))
            f.flush()
            time.sleep(0.05)
    assert proc.wait(timeout=120) == 0
    assert est.read_text().count("\n") == 30
    _same(Calibration.load(target.with_suffix(".norm-exact.json")).values(), reference)


def test_follow_reports_a_stream_cut_inside_a_line(session, tmp_path):
    target = tmp_path / "cut.csv"
    header, rows = _lines(session)
    target.write_bytes(header + rows[0] + rows[1][:10])
    from sysid.stream.source import _Follow

    with pytest.raises(SessionError, match=r"cut.csv:3: no line break at the end of the "
                       r"stream \(truncated\?\)"):
        list(iter_lines(_Follow(target, idle_s=0.2), str(target)))


def test_loopback_socket_from_simulate_realtime(session, reference, tmp_path, capsys,
                                                monkeypatch):
    """``sysid simulate --realtime`` serves on 127.0.0.1 (port 0); ``sysid calibrate tcp://``
    gets the same calibration as from the file of the same seed and rate."""
    monkeypatch.chdir(tmp_path)  # the document lands in the working folder
    side = tmp_path / "sock.json"
    proc = subprocess.Popen([*SYSID, "simulate", "--realtime", "--speed", "2000", "--seed", "0",
                             "--sample-rate-hz", str(RATE_HZ), "--out", "tcp://127.0.0.1:0",
                             "--sidecar", str(side)], stderr=subprocess.PIPE)
    line = proc.stderr.readline().decode()
    assert line.startswith("listening on tcp://127.0.0.1:")
    url = line.split()[-1]
    assert main(["calibrate", url, "--sidecar", str(side), "--out", str(tmp_path / "s.json")]) == 0
    assert proc.wait(timeout=60) == 0
    assert "83990" not in capsys.readouterr().out  # 20 Hz, not the default 100 Hz
    file_csv = tmp_path / "file.csv"
    assert main(["simulate", "--seed", "0", "--sample-rate-hz", str(RATE_HZ),
                 "--out", str(file_csv)]) == 0
    assert main(["calibrate", str(file_csv)]) == 0
    _same(Calibration.load(tmp_path / "s.json").values(),
          Calibration.load(file_csv.with_suffix(".norm-exact.json")).values())
    assert Calibration.load(tmp_path / "sock.truth.json").values() == \
        Calibration.load(file_csv.with_name("file.truth.json")).values()


def test_socket_source_chunks_equal_the_file(session):
    """write_realtime -> serve_once -> iter_lines over a socket: the rows arrive unchanged."""
    urls: queue.Queue = queue.Queue()

    def serve() -> None:
        conn, write = serve_once("127.0.0.1", 0, on_listening=urls.put)
        with conn:
            write_realtime(iter_session(session, 5000), write, speed=1e6)

    threading.Thread(target=serve, daemon=True).start()
    host, port = urls.get(timeout=10).removeprefix("tcp://").rsplit(":", 1)
    with socket.create_connection((host, int(port))) as sock:
        got = list(iter_lines(sock.makefile("rb"), "sock"))
    t = np.concatenate([c.t_s for c in got])
    acc = np.concatenate([c.acc for c in got])
    ref = list(iter_session(session))
    np.testing.assert_array_equal(t, np.concatenate([c.t_s for c in ref]))
    np.testing.assert_array_equal(acc, np.concatenate([c.acc for c in ref]))


def test_live_sources_refuse_bad_input(session, tmp_path, capsys, monkeypatch):
    assert main(["calibrate", "-"]) == 2
    assert capsys.readouterr().err == ("sysid calibrate: error: -: a live source carries no "
                                       "sidecar: give it with --sidecar FILE.json\n")
    assert main(["calibrate", "tcp://nohost", "--sidecar", str(sidecar_path(session))]) == 2
    assert "tcp://nohost: not a socket address (expected tcp://HOST:PORT" in \
        capsys.readouterr().err
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setattr(source, "CONNECT_WAIT_S", 0.3)
    attempts = []
    create_connection = socket.create_connection

    def connect(*args, **kwargs):
        attempts.append(args)
        return create_connection(*args, **kwargs)

    monkeypatch.setattr(source.socket, "create_connection", connect)
    assert main(["calibrate", f"tcp://127.0.0.1:{port}", "--sidecar",
                 str(sidecar_path(session))]) == 2
    assert len(attempts) >= 2  # retried (0.2 s apart), then gave up: counted, not timed
    err = capsys.readouterr().err
    assert f"tcp://127.0.0.1:{port}: cannot connect: " in err and "(waited 0.3 s)" in err
    with pytest.raises(SessionError, match=r"<stdin>:1: missing column\(s\) t_s"):
        list(iter_lines(_Bytes(b"time,segment\n1,2\n"), "<stdin>"))
    with pytest.raises(SessionError, match="<stdin>: the stream ended before its header line"):
        list(iter_lines(_Bytes(b""), "<stdin>"))


class _Bytes:
    """``read1`` over fixed bytes, a few at a time (as a pipe may deliver them)."""

    def __init__(self, data: bytes) -> None:
        self.data = data

    def read1(self, n: int) -> bytes:
        out, self.data = self.data[:3], self.data[3:]
        return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# the server's --save writes the streamed form, without the footer a saved .rrd has
@pytest.mark.filterwarnings("ignore:RRD file has no footer/manifest")
def test_rerun_connect_streams_the_file_entities_per_segment(session, tmp_path):
    """A headless rerun gRPC server on 127.0.0.1 saves what arrives; it holds the entities of
    the ``.rrd`` written beside it, the same final estimates, and the estimates arrived in one
    batch per segment (not one at the end)."""
    rerun = Path(sys.executable).with_name("rerun")
    if not rerun.is_file():
        pytest.skip("the rerun binary of rerun-sdk is not in this environment")
    port, served, log = _free_port(), tmp_path / "served.rrd", tmp_path / "server.log"
    with open(log, "wb") as f:
        server = subprocess.Popen([str(rerun), "--serve-grpc", "--bind", "127.0.0.1", "--port",
                                   str(port), "--save", str(served)], stdout=f, stderr=f,
                                  start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while b"Listening for gRPC" not in log.read_bytes():
            assert time.monotonic() < deadline and server.poll() is None, log.read_text()
            time.sleep(0.1)
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        rrd = tmp_path / "file.rrd"
        assert main(["calibrate", str(session), "--rerun-connect", url, "--rrd", str(rrd),
                     "--out", str(tmp_path / "c.json")]) == 0
        time.sleep(1.0)
    finally:
        os.killpg(server.pid, signal.SIGINT)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:  # the server, not sysid: what it saved is checked
            os.killpg(server.pid, signal.SIGTERM)
            server.wait(timeout=30)
    live, file = read_log(served), read_log(rrd)
    assert set(live.entities) == set(file.entities)
    for n in PARAMETER_NAMES:
        a, b = live.series["norm-exact"][n], file.series["norm-exact"][n]
        np.testing.assert_array_equal(a.t_s, b.t_s)
        np.testing.assert_array_equal(a.rows[-1], b.rows[-1])
    from rerun.chunk import RrdReader

    def chunks(path: Path, entity: str) -> int:
        return sum(ch.entity_path == entity and not ch.is_static
                   for ch in RrdReader(path).stream().to_chunks())

    for path, rows in (("/stream/segments", 30), ("/estimators/norm-exact/gyro/bz",
                                                  len(file.series["norm-exact"]["gyro.bz"].t_s))):
        assert chunks(rrd, path) == 1 and chunks(served, path) >= rows - 1, path


def test_review_pngs(session, tmp_path, capsys):
    rrd = tmp_path / "r.rrd"
    assert main(["compare", str(session), "--methods", "norm-exact", "traditional", "--rrd",
                 str(rrd), "--out-dir", str(tmp_path)]) == 0
    out = tmp_path / "png"
    assert main(["review", str(rrd), "--png", str(out)]) == 0
    assert capsys.readouterr().out.endswith(f"wrote 5 figures to {out}: accel.png, gyro.png, "
                                            "body.png, traditional.png, summary.png\n")
    for name in ("accel", "gyro", "body", "traditional", "summary"):
        img = imread(out / f"{name}.png")
        assert img.shape[0] > 300 and img.shape[1] > 800 and img[..., :3].std() > 0.05, name
    assert main(["review", str(tmp_path / "none.rrd"), "--png", str(out)]) == 2


def test_progress_line_and_estimate_record(session):
    from sysid.estimators import make_estimator
    from sysid.estimators.runner import run_estimator

    meta = read_meta(session)
    est = make_estimator("norm-exact", meta)
    ticks = iter(np.arange(0.0, 100.0, 0.5))
    progress = Progress(_Sink(), 30, {"accel.bx": 1e-6}, clock=lambda: next(ticks))
    lines: list[str] = []
    samples: list[int] = []
    run_estimator(est, iter_session(session), on_segment=lambda e, seg: lines.append(
        progress.line(seg, e.estimate(body=True), samples.append(e.samples_seen) or
                      e.samples_seen)))
    assert lines[0] == f"step 1/30 static | {samples[0] / 0.5:,.0f} samples/s | not yet " \
        "determined"  # the clock ticks 0.5 s a call
    assert lines[-1].startswith("step 30/30 rate   | ") and "all observable" in lines[-1]
    assert lines[-1].endswith("x bound") and "worst sigma accel.bx " in lines[-1]
    cal = est.estimate()
    rec = estimate_record(est.segments[-1], cal, est.samples_seen)
    assert rec["mode"] == "rate" and rec["estimates"]["gyro.bz"] == {
        "value": cal.values()["gyro.bz"], "sigma": cal.sigmas()["gyro.bz"]}
    assert json.loads(json.dumps(rec)) == rec


class _Sink:
    def write(self, text: str) -> None:
        pass

    def flush(self) -> None:
        pass
