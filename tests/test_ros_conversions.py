"""ROS message codecs (t3dp_nodes.codecs): a PointCloud2 from the wire feeds the same core preprocessing; joints match
by name; every codec round-trips through serialisation and refuses what a message cannot hold."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from builtin_interfaces.msg import Duration, Time
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState, PointCloud2
from sensor_msgs.msg import PointField as PointFieldMsg
from std_msgs.msg import Float32MultiArray

from t3dp_core.calibration.defaults import twin_calibration
from t3dp_core.observation import Observation
from t3dp_core.pointcloud import CloudLayoutError, CloudPreprocessor, MissingFieldError, decode_xyz, encode_realsense_cloud
from t3dp_core.pointcloud.synthetic import scene_cloud
from t3dp_core.robot import DRIVER_JOINT_NAMES, JOINT_NAMES
from t3dp_nodes.codecs import (
    MAX_TIME_NS,
    ChunkRejectedError,
    JointStateError,
    ObservationMessageError,
    StampError,
    cdr_stamp_ns,
    chunk_from_msg,
    chunk_to_msg,
    clock_msg,
    cloud_from_msg,
    cloud_to_msg,
    duration_to_ns,
    duration_to_s,
    header_msg,
    joint_positions_from_msg,
    joint_state_msg,
    ns_to_duration,
    ns_to_stamp,
    observation_from_msg,
    observation_to_msg,
    points_to_msg,
    rejection_from_msg,
    rejection_to_msg,
    restamp_cdr,
    stamp_to_ns,
)


def wire(msg):
    """``msg`` after a trip over the wire (CDR serialisation and back)."""
    return deserialize_message(serialize_message(msg), type(msg))


def realsense_msg(buf) -> PointCloud2:
    """The reference: a PointCloud2 laid out by hand as realsense-ros does (stamp 12 s + 345 ns)."""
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


# ------------------------------------------------------------------------------------------------ stamps
@pytest.mark.parametrize("ns, sec, nanosec", [
    (0, 0, 0),
    (1, 0, 1),
    (999_999_999, 0, 999_999_999),
    (1_000_000_000, 1, 0),
    (1_999_999_999, 1, 999_999_999),
    (1_700_000_000_123_456_789, 1_700_000_000, 123_456_789),
    (MAX_TIME_NS, 2**31 - 1, 999_999_999),
])
def test_stamps_and_durations_round_trip_at_the_ns_edges(ns, sec, nanosec):
    for msg in (ns_to_stamp(ns), ns_to_duration(ns)):
        back = wire(msg)
        assert (back.sec, back.nanosec) == (sec, nanosec)
    assert stamp_to_ns(wire(ns_to_stamp(ns))) == ns and duration_to_ns(wire(ns_to_duration(ns))) == ns
    assert stamp_to_ns(wire(header_msg(stamp_ns=ns, frame_id="base_link")).stamp) == ns
    assert stamp_to_ns(wire(clock_msg(stamp_ns=ns)).clock) == ns
    assert ns_to_stamp(np.int64(ns)) == ns_to_stamp(ns)  # numpy integers are integers


def test_duration_in_seconds_is_the_bridges_reading():
    assert duration_to_s(Duration(sec=1, nanosec=999_999_999)) == 1 + 999_999_999 * 1e-9
    assert duration_to_s(ns_to_duration(100_000_000)) == pytest.approx(0.1, abs=1e-15)


@pytest.mark.parametrize("bad, match", [
    (-1, ">= 0 ns, got -1"),
    (-1_000_000_000, ">= 0 ns"),
    (MAX_TIME_NS + 1, "beyond the int32 seconds"),
    (1.5e9, "integer number of ns, got 1500000000.0 \\(float\\)"),
    (float("nan"), "integer number of ns"),
    ("1", "integer number of ns, got '1' \\(str\\)"),
    (None, "integer number of ns"),
    (True, "integer number of ns, got True \\(bool\\)"),
])
def test_times_a_message_cannot_hold_are_refused(bad, match):
    with pytest.raises(StampError, match=match):
        ns_to_stamp(bad)
    with pytest.raises(StampError, match=match):
        ns_to_duration(bad)
    with pytest.raises(StampError):
        header_msg(stamp_ns=bad)
    with pytest.raises(StampError):
        clock_msg(stamp_ns=bad)
    with pytest.raises(StampError):
        joint_state_msg(np.zeros(7), stamp_ns=bad)
    with pytest.raises(StampError):
        points_to_msg(np.zeros((2, 3)), stamp_ns=bad)


def test_stamp_decoding_reads_like_rclpy():
    """A non-normalised nanosec (the field is uint32) is added, as rclpy's Time.from_msg does; negative sec too."""
    assert stamp_to_ns(Time(sec=1, nanosec=1_500_000_000)) == 2_500_000_000
    assert stamp_to_ns(Time(sec=-1, nanosec=999_999_999)) == -1


@pytest.mark.parametrize("ns", [0, 1, 1_999_999_999, 1_700_000_000_123_456_789, MAX_TIME_NS])
def test_cdr_stamp_read_and_patched_in_the_serialised_bytes(ns):
    msg = joint_state_msg(np.arange(7.0) / 100, stamp_ns=3_000_000_005)
    raw = serialize_message(msg)
    assert cdr_stamp_ns(raw) == 3_000_000_005 and cdr_stamp_ns(memoryview(raw)) == 3_000_000_005
    patched = restamp_cdr(raw, ns)
    assert len(patched) == len(raw) and patched[12:] == raw[12:] and patched[:4] == raw[:4]
    assert cdr_stamp_ns(patched) == ns
    back = deserialize_message(patched, JointState)
    assert stamp_to_ns(back.header.stamp) == ns and list(back.name) == list(JOINT_NAMES)
    np.testing.assert_array_equal(back.position, msg.position)


def test_cdr_stamp_refuses_short_bytes_and_bad_stamps():
    raw = serialize_message(joint_state_msg(np.zeros(7), stamp_ns=1))
    for short in (b"", b"\x00\x01", raw[:11]):
        with pytest.raises(StampError, match="too short to hold a header stamp"):
            cdr_stamp_ns(short)
        with pytest.raises(StampError, match="too short to hold a header stamp"):
            restamp_cdr(short, 5)
    with pytest.raises(StampError, match=">= 0 ns"):
        restamp_cdr(raw, -1)
    with pytest.raises(StampError, match="beyond the int32 seconds"):
        restamp_cdr(raw, MAX_TIME_NS + 1)


# ------------------------------------------------------------------------------------------------ PointCloud2
def test_twin_cloud_to_msg_matches_the_realsense_wire_layout_and_round_trips():
    """The twin's cloud (realsense layout, rgb at 16, point_step 20): the same message as the hand-laid reference,
    and back to the same CloudBuffer after a trip over the wire."""
    rng = np.random.default_rng(3)
    xyz = rng.normal(size=(640, 3)).astype(np.float32)
    buf = encode_realsense_cloud(xyz, rgb=rng.integers(0, 256, size=(640, 3)), stamp_ns=12 * 10**9 + 345)
    msg = cloud_to_msg(buf)
    assert msg == realsense_msg(buf)
    assert (msg.header.frame_id, msg.point_step, msg.row_step, msg.is_dense) == ("camera_depth_optical_frame", 20, 20 * 640, True)
    back = cloud_from_msg(wire(msg))
    assert back == dataclasses.replace(buf, data=bytes(buf.data))
    np.testing.assert_array_equal(decode_xyz(back), xyz)
    empty = cloud_from_msg(wire(cloud_to_msg(encode_realsense_cloud(np.zeros((0, 3), np.float32), stamp_ns=1))))
    assert (empty.width, empty.stamp_ns, bytes(empty.data)) == (0, 1, b"")


def test_cloud_to_msg_refuses_a_layout_its_data_does_not_fill():
    buf = encode_realsense_cloud(np.ones((4, 3), np.float32), stamp_ns=1)
    with pytest.raises(CloudLayoutError, match="data holds 79 B"):
        cloud_to_msg(dataclasses.replace(buf, data=bytes(buf.data)[:-1]))
    with pytest.raises(CloudLayoutError, match="row_step 60 < width 4"):
        cloud_to_msg(dataclasses.replace(buf, row_step=60))
    with pytest.raises(CloudLayoutError, match="negative cloud layout"):
        cloud_to_msg(dataclasses.replace(buf, width=-4))
    with pytest.raises(StampError, match=">= 0 ns"):
        cloud_to_msg(dataclasses.replace(buf, stamp_ns=-1))


def test_points_to_msg_is_the_xyz_layout():
    pts = np.random.default_rng(1).normal(size=(3, 3))
    msg = points_to_msg(pts, stamp_ns=1_999_999_999, frame_id="base_link")
    ref = PointCloud2()
    ref.header.stamp.sec, ref.header.stamp.nanosec, ref.header.frame_id = 1, 999_999_999, "base_link"
    ref.height, ref.width = 1, 3
    ref.fields = [PointFieldMsg(name=n, offset=4 * i, datatype=PointFieldMsg.FLOAT32, count=1) for i, n in enumerate("xyz")]
    ref.is_bigendian, ref.point_step, ref.row_step, ref.is_dense = False, 12, 36, True
    ref.data = pts.astype("<f4").tobytes()
    assert msg == ref
    with pytest.raises(ValueError, match="points must be \\(N, 3\\)"):
        points_to_msg(np.zeros((4, 2)), stamp_ns=0)


# ------------------------------------------------------------------------------------------------ joint states
@pytest.mark.parametrize("profile", sorted(DRIVER_JOINT_NAMES))
def test_joint_state_round_trips_with_each_driver_profile(profile):
    names = DRIVER_JOINT_NAMES[profile]
    q = np.array([0.1, 1.2, -1.3, 0.4, -0.5, 0.6, 0.035])
    msg = wire(joint_state_msg(q, stamp_ns=1_999_999_999, names=names))
    assert stamp_to_ns(msg.header.stamp) == 1_999_999_999 and msg.header.frame_id == "" and tuple(msg.name) == names
    assert len(msg.velocity) == 0 and len(msg.effort) == 0
    np.testing.assert_array_equal(joint_positions_from_msg(msg, names=names), q)
    if names != JOINT_NAMES:
        with pytest.raises(JointStateError, match="lacks"):
            joint_positions_from_msg(msg)


# ------------------------------------------------------------------------------------------------ action chunks
def test_chunk_round_trips_through_the_wire():
    rng = np.random.default_rng(2)
    pos = rng.normal(size=(16, 7))
    msg = wire(chunk_to_msg(pos, stamp_ns=1_999_999_999, period_s=0.1))
    assert msg.header.frame_id == "base_link" and tuple(msg.joint_names) == JOINT_NAMES and len(msg.points) == 16
    assert [duration_to_ns(p.time_from_start) for p in msg.points] == [k * 100_000_000 for k in range(16)]
    chunk = chunk_from_msg(msg)
    assert chunk.names == JOINT_NAMES and chunk.stamp_ns == 1_999_999_999
    np.testing.assert_array_equal(chunk.positions, pos)
    np.testing.assert_allclose(chunk.time_from_start_s, np.arange(16) * 0.1, atol=1e-12)
    # another name order (the driver's), a period that is not a whole ns, no points
    names = DRIVER_JOINT_NAMES["piper_ros_2024"]
    odd = chunk_from_msg(wire(chunk_to_msg(pos[:3], stamp_ns=0, period_s=1 / 30, names=names, frame_id="")))
    assert odd.names == names and odd.stamp_ns == 0
    np.testing.assert_array_equal(odd.time_from_start_s, [0.0, 0.033333333, 0.066666666])
    empty = chunk_from_msg(wire(chunk_to_msg(np.zeros((0, 7)), stamp_ns=5, period_s=0.1)))
    assert empty.positions.shape == (0, 7) and empty.time_from_start_s.shape == (0,)


def test_chunk_codec_refuses_bad_input():
    with pytest.raises(ValueError, match="positions must be \\(T, 7\\)"):
        chunk_to_msg(np.zeros((16, 6)), stamp_ns=0, period_s=0.1)
    with pytest.raises(ValueError, match="NaN/inf"):
        chunk_to_msg(np.full((2, 7), np.inf), stamp_ns=0, period_s=0.1)
    for period in (0.0, -0.1, float("nan"), float("inf"), "0.1", None, True):
        with pytest.raises(ValueError, match="period_s must be a finite number of seconds > 0"):
            chunk_to_msg(np.zeros((2, 7)), stamp_ns=0, period_s=period)
    with pytest.raises(StampError, match=">= 0 ns"):
        chunk_to_msg(np.zeros((2, 7)), stamp_ns=-5, period_s=0.1)
    ragged = chunk_to_msg(np.zeros((3, 7)), stamp_ns=0, period_s=0.1)
    ragged.points[2].positions = [0.0] * 6
    with pytest.raises(ChunkRejectedError, match="point 2 has 6 positions for 7 joint names"):
        chunk_from_msg(ragged)


# ------------------------------------------------------------------------------------------------ observation / embedding
def test_observation_round_trips_through_the_wire_and_names_bad_labels():
    rng = np.random.default_rng(4)
    obs = Observation(points=rng.normal(size=(8, 3)), state=np.arange(7.0) / 10, stamp_ns=1_999_999_999, state_stamp_ns=0)
    back = observation_from_msg(wire(observation_to_msg(obs)))
    np.testing.assert_array_equal(back.points, obs.points)
    np.testing.assert_array_equal(back.state, obs.state)
    assert (back.stamp_ns, back.state_stamp_ns, back.frame_id) == (1_999_999_999, 0, "base_link")
    with pytest.raises(ObservationMessageError, match="first layout dimension must be labelled 'observation'"):
        observation_from_msg(Float32MultiArray())
    msg = observation_to_msg(obs)
    msg.layout.dim[1].label = "points=8x4"
    with pytest.raises(ObservationMessageError, match="'<N>x3'"):
        observation_from_msg(msg)
    msg = observation_to_msg(obs)
    msg.layout.dim[4].label = "stamp_ns=soon"
    with pytest.raises(ObservationMessageError, match="malformed points/stamp labels"):
        observation_from_msg(msg)


def test_rejection_round_trips_and_is_not_an_embedding():
    msg = wire(rejection_to_msg("outside  the\nfeasible range", instruction="x 90 cm"))
    assert rejection_from_msg(msg) == "outside the feasible range" and len(msg.data) == 0
    assert rejection_from_msg(Float32MultiArray()) is None


def test_clock_is_the_sim_time():
    assert isinstance(clock_msg(stamp_ns=5), Clock) and wire(clock_msg(stamp_ns=5)).clock == ns_to_stamp(5)
