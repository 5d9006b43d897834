"""MCAP bag writing and reading with rosbags (ROS 2 Jazzy message definitions).

    with BagWriter("episode_000") as bag:
        bag.cloud(cloud_buffer)                       # t3dp_core CloudBuffer, realsense layout
        bag.joint_state(positions, stamp_ns=t)         # JOINT_NAMES order, [rad] + gripper [m]
        bag.command(targets, stamp_ns=t)
        bag.string(INSTRUCTION, "Pick up ...", stamp_ns=t)
    print(bag_info("episode_000"))
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from t3dp_core.bags.topics import CLOUD, JOINT_COMMANDS, JOINT_STATES, REWARD, TOPICS
from t3dp_core.pointcloud import CloudBuffer
from t3dp_core.robot import JOINT_NAMES

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
_T = TYPESTORE.types


class BagError(ValueError):
    """A bag is missing, unreadable, or lacks a topic the operation needs."""


def _stamp(ns: int):
    return _T["builtin_interfaces/msg/Time"](sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def _header(ns: int, frame_id: str = ""):
    return _T["std_msgs/msg/Header"](stamp=_stamp(ns), frame_id=frame_id)


def offered_qos(topic: str) -> list[Any]:
    """The QoS a bag records as offered for ``topic`` (the graph's publisher QoS; none for topics anyone may publish
    with any QoS): ``ros2 bag play`` republishes with it, so a latched ``/t3dp/instruction`` replays latched."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    from t3dp_core import graph

    entry = graph.BY_NAME.get(topic)
    if entry is None or entry.publish is None:
        return []
    q = entry.publish
    default = QosTime(sec=0, nsec=0)  # rosbag2's "unspecified"
    return [Qos(history=QosHistory.KEEP_LAST, depth=q.depth,
                reliability=QosReliability.RELIABLE if q.reliability == "reliable" else QosReliability.BEST_EFFORT,
                durability=QosDurability.TRANSIENT_LOCAL if q.durability == "transient_local" else QosDurability.VOLATILE,
                deadline=default, lifespan=default, liveliness=QosLiveliness.AUTOMATIC,
                liveliness_lease_duration=default, avoid_ros_namespace_conventions=False)]


class BagWriter:
    """Writes the graph's topics into a new MCAP bag folder (the folder must not exist)."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"{self.path} exists; bags are never overwritten")
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._conns: dict[str, Any] = {}

    def _conn(self, topic: str, msgtype: str | None = None):
        if topic not in self._conns:
            self._conns[topic] = self._writer.add_connection(topic, msgtype or TOPICS[topic], typestore=TYPESTORE,
                                                             offered_qos_profiles=offered_qos(topic))
        return self._conns[topic]

    def write(self, topic: str, msg: Any, *, stamp_ns: int) -> None:
        conn = self._conn(topic, msg.__msgtype__)
        self._writer.write(conn, int(stamp_ns), TYPESTORE.serialize_cdr(msg, msg.__msgtype__))

    def cloud(self, cloud: CloudBuffer, *, topic: str = CLOUD) -> None:
        fields = [_T["sensor_msgs/msg/PointField"](name=f.name, offset=f.offset, datatype=f.datatype, count=f.count) for f in cloud.fields]
        msg = _T["sensor_msgs/msg/PointCloud2"](
            header=_header(cloud.stamp_ns, cloud.frame_id), height=cloud.height, width=cloud.width, fields=fields,
            is_bigendian=cloud.is_bigendian, point_step=cloud.point_step, row_step=cloud.row_step,
            data=np.frombuffer(bytes(cloud.data), np.uint8), is_dense=True,
        )
        self.write(topic, msg, stamp_ns=cloud.stamp_ns)

    def _joint_state(self, topic: str, positions: np.ndarray, stamp_ns: int) -> None:
        q = np.asarray(positions, np.float64).reshape(-1)
        if q.size != len(JOINT_NAMES) or not np.all(np.isfinite(q)):
            raise BagError(f"{topic}: need {len(JOINT_NAMES)} finite positions, got {q}")
        msg = _T["sensor_msgs/msg/JointState"](header=_header(stamp_ns), name=list(JOINT_NAMES), position=q,
                                               velocity=np.zeros(0), effort=np.zeros(0))
        self.write(topic, msg, stamp_ns=stamp_ns)

    def joint_state(self, positions: np.ndarray, *, stamp_ns: int) -> None:
        self._joint_state(JOINT_STATES, positions, stamp_ns)

    def command(self, targets: np.ndarray, *, stamp_ns: int) -> None:
        self._joint_state(JOINT_COMMANDS, targets, stamp_ns)

    def string(self, topic: str, text: str, *, stamp_ns: int) -> None:
        self.write(topic, _T["std_msgs/msg/String"](data=text), stamp_ns=stamp_ns)

    def reward(self, value: float, *, stamp_ns: int) -> None:
        self.write(REWARD, _T["std_msgs/msg/Float32"](data=float(value)), stamp_ns=stamp_ns)

    def close(self) -> None:
        self._writer.close()

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _open(path: str | os.PathLike) -> AnyReader:
    path = Path(path)
    if not path.exists():
        raise BagError(f"bag not found: {path}")
    try:
        reader = AnyReader([path], default_typestore=TYPESTORE)
        reader.open()
    except Exception as exc:  # rosbags raises several types for unreadable input
        raise BagError(f"{path}: not a readable ROS 2 bag ({exc})") from None
    return reader


def read_messages(path: str | os.PathLike, *, topics: tuple[str, ...] | None = None) -> Iterator[tuple[str, int, Any]]:
    """(topic, log time [ns], deserialised message) in log-time order."""
    reader = _open(path)
    try:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        for conn, t, raw in reader.messages(connections=conns):
            yield conn.topic, int(t), reader.deserialize(raw, conn.msgtype)
    finally:
        reader.close()


def bag_info(path: str | os.PathLike) -> dict[str, Any]:
    """Topics with type and count, start/end time and duration of a bag."""
    reader = _open(path)
    try:
        topics = {c.topic: {"type": c.msgtype, "count": int(c.msgcount)} for c in reader.connections}
        start, end = int(reader.start_time), int(reader.end_time)
    finally:
        reader.close()
    return {"path": str(path), "topics": topics, "start_ns": start, "end_ns": end, "duration_s": round((end - start) / 1e9, 3)}


__all__ = ["BagError", "BagWriter", "bag_info", "read_messages", "JOINT_STATES", "JOINT_COMMANDS"]
