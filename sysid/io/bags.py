"""IMU recordings in ROS bags: ROS 1 ``.bag`` files and ROS 2 bag folders (sqlite3 or MCAP
storage) with ``sensor_msgs/Imu`` messages, read with the pure-Python ``rosbags`` library (no
ROS install). Returns plain arrays: times t_s (s), specific force acc (m/s^2) and rate gyro
(rad/s), each (n, 3) in the message's frame, as ``sensor_msgs/Imu`` defines them (REP 145).

Stamps: ``header`` (the driver's ``header.stamp``, the sample's time) or ``receive`` (the time
the recorder logged the message). ``load_bag`` passes either through the text logs' clock
repair (``sysid.io.logs.repair_clock``: coarse repeated stamps rebuilt, gaps reported, a clock
that runs backwards refused) and returns the ``ImuLog`` every reader gives the calibration.
``write_bag`` writes such a bag with rosbags' own writers (tests, and converting text logs).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, cast

import numpy as np
from numpy.typing import ArrayLike

from sysid.io.logs import ImuLog, repair_clock, to_si_accel, to_si_gyro
from sysid.model.errors import SessionError
from sysid.model.frames import Array

if TYPE_CHECKING:
    from rosbags import rosbag1, rosbag2
    from rosbags.typesys.stores.ros2_humble import sensor_msgs__msg__Imu

IMU_TYPES = ("sensor_msgs/msg/Imu", "sensor_msgs/Imu")
STAMPS = ("header", "receive")
#: ROS 2 storage plugins ``write_bag`` can use.
STORAGES = ("sqlite3", "mcap")


@dataclass
class BagImu:
    """IMU samples of one topic of a bag: t_s (n,) s; acc (n, 3) m/s^2; gyro (n, 3) rad/s;
    ``stamp``: which stamp t_s holds; ``frame_id`` of the first message."""

    path: Path
    topic: str
    t_s: Array
    acc: Array
    gyro: Array
    stamp: str
    frame_id: str

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def read_bag(path: str | Path, topic: str | None = None, stamp: str = "header") -> BagImu:
    """Read the ``sensor_msgs/Imu`` messages of ``topic`` (default: the bag's only IMU topic),
    in the order the bag stores them (receive time); the stamps as recorded (unchecked)."""
    from rosbags.highlevel import AnyReader
    from rosbags.highlevel.anyreader import AnyReaderError

    p = Path(path)
    if stamp not in STAMPS:
        raise SessionError(f"stamp {stamp!r}: expected one of {', '.join(STAMPS)}")
    if not p.exists():
        raise SessionError(f"{p}: bag not found")
    try:
        with AnyReader([p], default_typestore=_typestore()) as reader:
            imu = [c for c in reader.connections if c.msgtype in IMU_TYPES]
            topics = sorted({c.topic for c in imu})
            if topic is None:
                if len(topics) != 1:
                    raise SessionError(f"{p}: {len(topics)} sensor_msgs/Imu topics "
                                       f"({', '.join(topics) or 'none'}): choose one with "
                                       "--topic")
                topic = topics[0]
            conns = [c for c in imu if c.topic == topic]
            if not conns:
                others = sorted({f"{c.topic} ({c.msgtype})" for c in reader.connections})
                raise SessionError(f"{p}: no sensor_msgs/Imu topic {topic!r}; the bag has "
                                   f"{', '.join(others) or 'no topics'}")
            rows: list[tuple[int, float, float, float, float, float, float]] = []
            frame = ""
            for conn, t_ns, raw in reader.messages(connections=conns):
                # a ROS 1 bag's classes come from its own message definitions, so no
                # isinstance: every sensor_msgs/Imu has the fields of the Humble one
                m = cast("sensor_msgs__msg__Imu", reader.deserialize(raw, conn.msgtype))
                if not rows:
                    frame = m.header.frame_id
                msg_ns = t_ns if stamp == "receive" else \
                    m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
                a, w = m.linear_acceleration, m.angular_velocity
                rows.append((msg_ns, a.x, a.y, a.z, w.x, w.y, w.z))
    except AnyReaderError as exc:
        raise SessionError(f"{p}: cannot read the bag: {exc}") from None
    if not rows:
        raise SessionError(f"{p}: topic {topic}: no messages")
    ns = np.array([r[0] for r in rows], np.int64)
    v = np.array([r[1:] for r in rows], float)
    t = ns.astype(np.float64) * 1e-9
    if not np.all(np.isfinite(v)):
        i = int(np.flatnonzero(~np.isfinite(v).all(axis=1))[0])
        raise SessionError(f"{p}: topic {topic}: message {i + 1}: a value is not finite")
    return BagImu(p, topic, t, v[:, :3].copy(), v[:, 3:].copy(), stamp, frame)


def load_bag(path: str | Path, topic: str | None = None, stamp: str = "header", *,
             rate_hz: float | None = None, accel_unit: str = "m/s^2",
             gyro_unit: str = "rad/s", g_mps2: float = 9.80665) -> ImuLog:
    """A bag's IMU topic as the ``ImuLog`` of ``sysid.io.logs.load_log``: the stamps through
    ``repair_clock`` (``rate_hz`` as there), units as stated (``sensor_msgs/Imu`` means SI;
    ``counts`` for a bag that carries raw counts in those fields)."""
    bag = read_bag(path, topic, stamp)
    where = f"{bag.path}: topic {bag.topic} ({stamp} stamps)"
    try:
        t, clock = repair_clock(bag.t_s, len(bag), rate_hz, where)
    except SessionError as exc:
        other = STAMPS[1 - STAMPS.index(stamp)]
        raise SessionError(f"{exc} (try --stamp {other})") from None
    if (accel_unit == "counts") != (gyro_unit == "counts"):
        raise SessionError("--accel-unit and --gyro-unit: both raw counts or neither "
                           f"(got {accel_unit} and {gyro_unit})")
    acc, au = to_si_accel(bag.acc, accel_unit, g_mps2)
    gyr, gu = to_si_gyro(bag.gyro, gyro_unit)
    return ImuLog(t, acc, gyr, au, gu, clock, [str(bag.path)], (accel_unit, gyro_unit))


def write_bag(path: str | Path, t_s: ArrayLike, acc: ArrayLike, gyro: ArrayLike,
              topic: str = "/imu", ros: int = 2, storage: str = "sqlite3",
              frame_id: str = "imu", receive_delay_s: ArrayLike = 0.0) -> Path:
    """Write samples as ``sensor_msgs/Imu`` messages: a ROS 1 ``.bag`` (``ros=1``) or a ROS 2
    bag folder (``ros=2``, ``storage`` sqlite3 or mcap). Header stamps are t_s; receive
    stamps t_s + receive_delay_s (scalar or per message; readers order messages by them).
    Orientation is marked unknown (covariance[0] = -1)."""
    from rosbags.typesys.stores.ros2_humble import (
        builtin_interfaces__msg__Time as Time,
    )
    from rosbags.typesys.stores.ros2_humble import (
        geometry_msgs__msg__Quaternion as Quaternion,
    )
    from rosbags.typesys.stores.ros2_humble import (
        geometry_msgs__msg__Vector3 as Vector3,
    )
    from rosbags.typesys.stores.ros2_humble import (
        sensor_msgs__msg__Imu as Imu,
    )
    from rosbags.typesys.stores.ros2_humble import (
        std_msgs__msg__Header as Header,
    )

    p = Path(path)
    t = np.asarray(t_s, float)
    a, w = np.asarray(acc, float), np.asarray(gyro, float)
    ns = np.rint(t * 1e9).astype(np.int64)
    rx = np.rint((t + np.asarray(receive_delay_s, float)) * 1e9).astype(np.int64)
    ts = _typestore()
    msgtype = "sensor_msgs/msg/Imu"
    unknown = np.zeros(9)
    unknown[0] = -1.0
    writer: rosbag1.Writer | rosbag2.Writer
    if ros == 1:
        from rosbags.rosbag1 import Writer as Writer1

        writer, serialize = Writer1(p), ts.serialize_ros1
    elif ros == 2:
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2

        if storage not in STORAGES:
            raise ValueError(f"storage {storage!r}: expected one of {STORAGES}")
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer, serialize = Writer2(p, version=9, storage_plugin=plugin), ts.serialize_cdr
    else:
        raise ValueError(f"ros {ros!r}: expected 1 or 2")
    with writer:
        conn = writer.add_connection(topic, msgtype, typestore=ts)
        for k in range(len(t)):
            sec, nsec = divmod(int(ns[k]), 1_000_000_000)
            msg = Imu(Header(Time(sec, nsec), frame_id), Quaternion(0.0, 0.0, 0.0, 1.0),
                      unknown, Vector3(*w[k]), np.zeros(9), Vector3(*a[k]), np.zeros(9))
            writer.write(conn, int(rx[k]), serialize(msg, msgtype))
    return p


__all__ = ["BagImu", "IMU_TYPES", "STAMPS", "STORAGES", "load_bag", "read_bag", "write_bag"]
