"""ROS 2 messages <-> t3dp_core types. The only place that knows both.

    from sensor_msgs.msg import PointCloud2
    buf = cloud_from_msg(msg)                     # -> t3dp_core CloudBuffer (no copy of the data)
    q = joint_positions_from_msg(js)              # -> (7,) in JOINT_NAMES order, matched by name
"""

from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from sensor_msgs.msg import JointState, PointCloud2
from sensor_msgs.msg import PointField as PointFieldMsg
from std_msgs.msg import Header

from t3dp_core.pointcloud import CloudBuffer, cloud_from_message
from t3dp_core.robot import BASE_FRAME, JOINT_NAMES, JointStateError, joint_vector


def stamp_to_ns(stamp: Time) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def cloud_from_msg(msg: PointCloud2) -> CloudBuffer:
    """A :class:`CloudBuffer` over ``msg.data`` (decoding and validation happen in t3dp_core)."""
    return cloud_from_message(msg)


def points_to_msg(points: np.ndarray, *, stamp_ns: int, frame_id: str = BASE_FRAME) -> PointCloud2:
    """(N, 3) float32 points [m] as an unorganised PointCloud2 (x, y, z float32 at 0, 4, 8; point_step 12)."""
    pts = np.ascontiguousarray(points, dtype="<f4")
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {pts.shape}")
    msg = PointCloud2()
    msg.header = Header(stamp=ns_to_stamp(stamp_ns), frame_id=frame_id)
    msg.height, msg.width = 1, int(pts.shape[0])
    msg.fields = [PointFieldMsg(name=n, offset=4 * i, datatype=PointFieldMsg.FLOAT32, count=1) for i, n in enumerate("xyz")]
    msg.is_bigendian = False
    msg.point_step, msg.row_step = 12, 12 * int(pts.shape[0])
    msg.is_dense = True
    msg.data = pts.tobytes()
    return msg


def joint_positions_from_msg(msg: JointState, names: tuple[str, ...] = JOINT_NAMES) -> np.ndarray:
    """Positions of ``names`` from ``msg``, matched by name (never by index): (len(names),) float64."""
    return joint_vector(msg.name, msg.position, wanted=names)


def joint_state_msg(positions: np.ndarray, *, stamp_ns: int, names: tuple[str, ...] = JOINT_NAMES) -> JointState:
    """A JointState with ``names`` and ``positions`` (refuses non-finite values)."""
    q = np.asarray(positions, dtype=np.float64).reshape(-1)
    if q.size != len(names):
        raise ValueError(f"expected {len(names)} positions, got {q.size}")
    if not np.all(np.isfinite(q)):
        raise ValueError("refusing to build a JointState with NaN/inf positions")
    msg = JointState()
    msg.header = Header(stamp=ns_to_stamp(stamp_ns))
    msg.name = list(names)
    msg.position = [float(v) for v in q]
    return msg


__all__ = ["JointStateError", "cloud_from_msg", "joint_positions_from_msg", "joint_state_msg", "ns_to_stamp", "points_to_msg",
           "stamp_to_ns"]
