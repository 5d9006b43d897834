"""ROS message adapters: a PointCloud2 from the wire feeds the same core preprocessing; joints match by name."""

from __future__ import annotations

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState, PointCloud2
from sensor_msgs.msg import PointField as PointFieldMsg

from t3dp_core.calibration.defaults import twin_calibration
from t3dp_core.pointcloud import CloudPreprocessor, MissingFieldError, decode_xyz
from t3dp_core.pointcloud.synthetic import scene_cloud
from t3dp_core.robot import JOINT_NAMES
from t3dp_nodes.conversions import (
    JointStateError,
    cloud_from_msg,
    joint_positions_from_msg,
    joint_state_msg,
    points_to_msg,
)


def realsense_msg(buf) -> PointCloud2:
    msg = PointCloud2()
    msg.header.frame_id = buf.frame_id
    msg.header.stamp.sec, msg.header.stamp.nanosec = 12, 345
    msg.height, msg.width = buf.height, buf.width
    msg.fields = [PointFieldMsg(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count) for f in buf.fields]
    msg.is_bigendian, msg.point_step, msg.row_step, msg.is_dense = False, buf.point_step, buf.row_step, True
    msg.data = bytes(buf.data)
    return msg


def test_pointcloud2_through_serialisation_gives_the_same_observation():
    calib = twin_calibration()
    buf = scene_cloud(calib)
    wire = deserialize_message(serialize_message(realsense_msg(buf)), PointCloud2)
    got = cloud_from_msg(wire)
    assert got.stamp_ns == 12 * 10**9 + 345 and got.frame_id == "camera_depth_optical_frame"
    pre = CloudPreprocessor(calibration=calib)
    np.testing.assert_array_equal(pre(got, seed=1).points, pre(buf, seed=1).points)


def test_cloud_without_xyz_fields_is_reported():
    msg = realsense_msg(scene_cloud())
    msg.fields = [f for f in msg.fields if f.name != "z"]
    with pytest.raises(MissingFieldError, match="no z field"):
        decode_xyz(cloud_from_msg(msg))


def test_points_to_msg_round_trip():
    pts = np.random.default_rng(0).normal(size=(512, 3)).astype(np.float32)
    msg = points_to_msg(pts, stamp_ns=5)
    assert msg.header.frame_id == "base_link" and msg.width == 512
    np.testing.assert_array_equal(decode_xyz(cloud_from_msg(msg)), pts)


def test_joint_positions_matched_by_name_not_index():
    js = JointState()
    js.name = ["gripper", "joint6", "joint5", "joint4", "joint3", "joint2", "joint1", "joint7"]
    js.position = [0.05, 6.0, 5.0, 4.0, 3.0, 2.0, 1.0, 99.0]
    np.testing.assert_array_equal(joint_positions_from_msg(js), [1, 2, 3, 4, 5, 6, 0.05])


def test_joint_state_missing_a_joint_or_nan():
    js = joint_state_msg(np.zeros(7), stamp_ns=0)
    js.name = list(JOINT_NAMES[:-1])
    js.position = [0.0] * 6
    with pytest.raises(JointStateError, match="lacks gripper"):
        joint_positions_from_msg(js)
    js = joint_state_msg(np.zeros(7), stamp_ns=0)
    js.position[2] = float("nan")
    with pytest.raises(JointStateError, match="non-finite positions for joint3"):
        joint_positions_from_msg(js)
    with pytest.raises(ValueError, match="NaN"):
        joint_state_msg(np.full(7, np.nan), stamp_ns=0)
