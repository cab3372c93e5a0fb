"""ROS bags (sysid.io.bags): bags written with rosbags' own writers from the shipped Xsens
recording (ROS 1, ROS 2 sqlite3 and MCAP) read back to the text logs' samples and calibrate
to the same result, through ``sysid calibrate-log --bag``; stamps go through the text logs'
clock repair."""

from __future__ import annotations

import contextlib
import gzip
import io
import json
from pathlib import Path

import numpy as np
import pytest

from sysid.cli.app import main
from sysid.io.bags import load_bag, read_bag, write_bag
from sysid.io.logs import read_logs
from sysid.model.errors import SessionError

XSENS = Path(__file__).parent / "data" / "xsens-mti"


@pytest.fixture(scope="module")
def xsens(tmp_path_factory: pytest.TempPathFactory):
    """The text logs and three bags of the same samples (raw counts in the Imu fields, as the
    recording holds them; header stamps = the text time column, receive 2 ms later)."""
    tmp = tmp_path_factory.mktemp("bags")
    for name in ("xsens_acc.txt", "xsens_gyro.txt"):
        (tmp / name).write_bytes(gzip.decompress((XSENS / f"{name}.gz").read_bytes()))
    acc, gyr = read_logs(tmp / "xsens_acc.txt", tmp / "xsens_gyro.txt")
    bags = {}
    for key, ros, storage, name in (("ros1", 1, "sqlite3", "xsens.bag"),
                                    ("ros2-sqlite3", 2, "sqlite3", "xsens_sqlite"),
                                    ("ros2-mcap", 2, "mcap", "xsens_mcap")):
        bags[key] = write_bag(tmp / name, acc.t_s, acc.values, gyr.values, "/imu", ros,
                              storage, receive_delay_s=0.002)
    code, out = _quiet(["calibrate-log", "--accel", str(tmp / "xsens_acc.txt"), "--gyro",
                        str(tmp / "xsens_gyro.txt"), "--counts", "--out", str(tmp / "text.json")])
    assert code == 0, out
    return tmp, acc, gyr, bags, json.loads((tmp / "text.json").read_text())


def _quiet(argv: list[str]) -> tuple[int, str]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(argv)
    return code, buf.getvalue()


@pytest.mark.parametrize("key", ["ros1", "ros2-sqlite3", "ros2-mcap"])
def test_bag_reads_back_the_text_samples(xsens, key: str) -> None:
    _, acc, gyr, bags, _ = xsens
    bag = read_bag(bags[key], "/imu")
    assert (len(bag), bag.topic, bag.stamp, bag.frame_id) == (len(acc), "/imu", "header", "imu")
    assert np.array_equal(bag.acc, acc.values) and np.array_equal(bag.gyro, gyr.values)
    assert np.abs(bag.t_s - acc.t_s).max() < 1e-9  # stamps are integer nanoseconds
    rx = read_bag(bags[key], stamp="receive")
    assert np.abs(rx.t_s - acc.t_s - 0.002).max() < 1e-9


@pytest.mark.parametrize("key", ["ros1", "ros2-mcap"])
def test_bag_calibrates_as_the_text_logs(xsens, key: str) -> None:
    tmp, _, _, bags, text = xsens
    out = tmp / f"{key}.json"
    code, printed = _quiet(["calibrate-log", "--bag", str(bags[key]), "--topic", "/imu",
                            "--counts", "--out", str(out)])
    assert code == 0, printed
    got = json.loads(out.read_text())
    for s, k in (("accel", "scale_counts_per_mps2"), ("accel", "bias_counts"),
                 ("gyro", "scale_counts_per_radps"), ("gyro", "bias_counts")):
        assert np.allclose(got[s][k], text[s][k], rtol=1e-9, atol=0), (s, k)
    assert np.allclose(got["body"]["gyro_matrix"], text["body"]["gyro_matrix"], rtol=0,
                       atol=1e-9)
    assert got["diagnostics"]["clock"]["action"] == "as recorded"


def test_clock_check_and_topic_errors(xsens) -> None:
    tmp, acc, gyr, _, _ = xsens
    n = 200
    t = acc.t_s[:n]
    glitch = np.zeros(n)
    glitch[100] = 0.05  # message 101's header stamp 50 ms late: header stamps go back at 102
    bad = write_bag(tmp / "glitch", t + glitch, acc.values[:n], gyr.values[:n], "/imu", 2,
                    receive_delay_s=0.002 - glitch)  # the recorder's clock is regular
    with pytest.raises(SessionError, match=r"glitch: topic /imu \(header stamps\) sample "
                                           r"101: time runs backwards.*try --stamp receive"):
        load_bag(bad)
    assert np.abs(load_bag(bad, stamp="receive").t_s - t - 0.002).max() < 1e-9
    # stamps printed to 20 ms on a 100 Hz clock: rebuilt from the index, as a text log's
    coarse = write_bag(tmp / "coarse.bag", np.floor(t / 0.02) * 0.02, acc.values[:n],
                       gyr.values[:n], "/imu", 1)
    log = load_bag(coarse, accel_unit="counts", gyro_unit="counts")
    assert log.clock.action == "rebuilt" and log.clock.repeated > 50
    assert np.abs(np.diff(log.t_s) - np.median(np.diff(t))).max() < 1e-3
    with pytest.raises(SessionError, match=r"no sensor_msgs/Imu topic '/imu0'.*/imu"):
        read_bag(bad, "/imu0")
    with pytest.raises(SessionError, match="bag not found"):
        read_bag(tmp / "missing.bag")
    with pytest.raises(SessionError, match="stamp 'arrival'"):
        read_bag(bad, stamp="arrival")


def test_noise_from_bag_equals_text(xsens) -> None:
    tmp, _, _, bags, _ = xsens
    out = {}
    text = [str(tmp / "xsens_acc.txt"), "--gyro", str(tmp / "xsens_gyro.txt")]
    for name, argv in (("text", text),
                       ("bag", ["--bag", str(bags["ros2-mcap"]), "--topic", "/imu"])):
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            code = main(["noise", *argv, "--counts", "--out", str(tmp / f"{name}.json"),
                         "--png", str(tmp / f"{name}.png")])
        assert code == 0, buf.getvalue()
        out[name] = json.loads((tmp / f"{name}.json").read_text())
    for s in ("accel", "gyro"):
        assert np.allclose(out["bag"][s]["N"], out["text"][s]["N"], rtol=1e-9)
    assert main(["noise", "--bag", str(bags["ros1"]), str(tmp / "xsens_acc.txt")]) == 2
    assert main(["calibrate-log", "--counts"]) == 2  # neither text logs nor a bag
