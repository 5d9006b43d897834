"""Bags: the real robot's topics written with rosbags, read back, and turned into the same dataset."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from t3dp.cli import main as cli
from t3dp_core.bags import BagError, BagWriter, bag_info
from t3dp_core.bags.io import TYPESTORE, read_messages
from t3dp_core.bags.to_dataset import bags_to_dataset
from t3dp_core.bags.topics import CLOUD, EPISODE, INSTRUCTION, JOINT_COMMANDS, JOINT_STATES
from t3dp_core.calibration.defaults import twin_calibration
from t3dp_core.data import EpisodeMeta
from t3dp_core.pointcloud import CloudPreprocessor
from t3dp_core.pointcloud.synthetic import DEFAULT_OBJECTS, Cylinder, scene_cloud
from t3dp_core.robot import JOINT_NAMES
from t3dp_core.tasks import get_task

PERIOD_NS = 100_000_000
TASK = get_task("move_pill_bottle")
SPEC = (0.30, 0.05)


#: A pose within the PiPer's limits [rad x6, m].
POSE = np.array([0.0, 1.0, -1.0, 0.0, 0.5, 0.0, 0.03])


def write_episode_bag(path, *, frames=4, with_meta=True, with_reward=True, jitter_ns=0, bad_frame=None, renamed_frame=None,
                      empty_cloud=None):
    calib = twin_calibration()
    states = POSE + np.linspace(0, 0.03, frames)[:, None] * np.ones((1, 7))
    if bad_frame is not None:
        states[bad_frame, 0] = 2.9  # joint1 beyond its 2.618 rad limit: a reading the driver can publish
    with BagWriter(path) as bag:
        bag.string(INSTRUCTION, TASK.format_instruction(SPEC), stamp_ns=0)
        if with_meta:
            bag.string(EPISODE, json.dumps(EpisodeMeta(task=TASK.name, spec=SPEC, instruction="", split="train", source="twin").to_dict()), stamp_ns=0)
        for k in range(frames):
            t = (k + 1) * PERIOD_NS
            objs = (Cylinder(x=0.25 + 0.01 * k, y=0.08, radius=0.02, height=0.08),) + DEFAULT_OBJECTS[1:]
            if k == renamed_frame:  # a driver that names its joints otherwise: no "joint3"
                T = TYPESTORE.types
                stamp = T["builtin_interfaces/msg/Time"](sec=(t - 1_000_000) // 10**9, nanosec=(t - 1_000_000) % 10**9)
                names = [n if n != "joint3" else "elbow" for n in JOINT_NAMES]
                bag.write(JOINT_STATES, T["sensor_msgs/msg/JointState"](
                    header=T["std_msgs/msg/Header"](stamp=stamp, frame_id=""), name=names, position=states[k],
                    velocity=np.zeros(0), effort=np.zeros(0)), stamp_ns=t - 1_000_000)
            else:
                bag.joint_state(states[k], stamp_ns=t - 1_000_000)
            cloud = scene_cloud(calib, objects=objs, stamp_ns=t)
            if k == empty_cloud:  # every point at the camera: nothing left in the workspace
                cloud = dataclasses.replace(cloud, data=np.zeros_like(np.frombuffer(cloud.data, np.uint8)).tobytes())
            bag.cloud(cloud)
            bag.command(states[k] + 0.01, stamp_ns=t + jitter_ns)
            if with_reward:
                bag.reward(-0.1 * k, stamp_ns=t)
    return states


def test_bag_has_the_robot_topics_types_frames_and_units(tmp_path):
    write_episode_bag(tmp_path / "ep")
    info = bag_info(tmp_path / "ep")
    assert info["topics"][CLOUD] == {"type": "sensor_msgs/msg/PointCloud2", "count": 4}
    assert info["topics"][JOINT_STATES]["type"] == "sensor_msgs/msg/JointState"
    assert info["topics"][JOINT_COMMANDS]["count"] == 4
    for topic, _, msg in read_messages(tmp_path / "ep", topics=(CLOUD, JOINT_STATES)):
        if topic == CLOUD:
            assert msg.header.frame_id == "camera_depth_optical_frame" and msg.point_step == 20 and msg.height == 1
            assert [(f.name, f.offset) for f in msg.fields] == [("x", 0), ("y", 4), ("z", 8), ("rgb", 16)]
        else:
            assert list(msg.name) == list(JOINT_NAMES)
    assert (tmp_path / "ep" / "ep.mcap").is_file()


def test_to_dataset_rebuilds_frames_through_the_same_preprocessing(tmp_path):
    states = write_episode_bag(tmp_path / "ep")
    pre = CloudPreprocessor(calibration=twin_calibration())
    ds = bags_to_dataset([tmp_path / "ep"], tmp_path / "d.zarr", preprocessor=pre, progress=False)
    ep = ds.episode(0)
    assert len(ep) == 4 and ep.meta.task == TASK.name and ep.meta.spec == SPEC and ep.meta.instruction == TASK.format_instruction(SPEC)
    np.testing.assert_allclose(ep.state, states, atol=1e-6)
    np.testing.assert_allclose(ep.action, states + 0.01, atol=1e-6)
    np.testing.assert_allclose(ep.reward, [0, -0.1, -0.2, -0.3], atol=1e-6)
    calib = twin_calibration()
    objs = (Cylinder(x=0.27, y=0.08, radius=0.02, height=0.08),) + DEFAULT_OBJECTS[1:]
    np.testing.assert_array_equal(ep.point_cloud[2], pre(scene_cloud(calib, objects=objs), seed=2).points)
    np.testing.assert_allclose(ep.timestamp, [0, 0.1, 0.2, 0.3])


def test_to_dataset_refuses_an_impossible_joint_reading(tmp_path):
    write_episode_bag(tmp_path / "ep", bad_frame=2)
    pre = CloudPreprocessor(calibration=twin_calibration())
    with pytest.raises(BagError, match=r"ep: frame 2 .*joint1 measured at 2.900 rad, outside its limits"):
        bags_to_dataset([tmp_path / "ep"], tmp_path / "d.zarr", preprocessor=pre, progress=False)


def test_to_dataset_names_the_bag_and_the_message_of_a_bad_joint_state_or_cloud(tmp_path):
    pre = CloudPreprocessor(calibration=twin_calibration())
    write_episode_bag(tmp_path / "renamed", renamed_frame=1)
    with pytest.raises(BagError, match=rf"renamed: {JOINT_STATES} message 1 \(t=199000000 ns\): .*joint3"):
        bags_to_dataset([tmp_path / "renamed"], tmp_path / "a.zarr", preprocessor=pre, progress=False)
    write_episode_bag(tmp_path / "empty", empty_cloud=2)
    with pytest.raises(BagError, match=rf"empty: {CLOUD} frame 2 \(t=300000000 ns\): "):
        bags_to_dataset([tmp_path / "empty"], tmp_path / "b.zarr", preprocessor=pre, progress=False)
    assert not (tmp_path / "a.zarr").exists() and not (tmp_path / "b.zarr").exists()  # written atomically


def test_real_recording_without_metadata_or_reward(tmp_path):
    write_episode_bag(tmp_path / "ep", with_meta=False, with_reward=False)
    pre = CloudPreprocessor(calibration=twin_calibration())
    with pytest.raises(BagError, match="pass the task"):
        bags_to_dataset([tmp_path / "ep"], tmp_path / "a.zarr", preprocessor=pre, progress=False)
    with pytest.raises(BagError, match="tool_distance"):
        bags_to_dataset([tmp_path / "ep"], tmp_path / "b.zarr", preprocessor=pre, task=TASK.name, progress=False)
    ds = bags_to_dataset([tmp_path / "ep"], tmp_path / "c.zarr", preprocessor=pre, task=TASK.name, reward="tool_distance", progress=False)
    assert ds.episode(0).meta.spec == SPEC and np.all(ds.episode(0).reward <= 0)


@pytest.mark.slow
def test_a_30hz_camera_with_200hz_commands_becomes_frames_one_control_period_apart(tmp_path):
    """Real recordings: clouds at 30 Hz, teleoperation commands and joint states at 200 Hz. With
    control_period_s=0.1 the frames are every third cloud and each action is the last command before the next
    frame (the target in force one control period later)."""
    calib = twin_calibration()
    cloud_ns, cmd_ns, duration_ns = 33_333_333, 5_000_000, 1_000_000_000
    q = lambda t: POSE + np.full(7, 0.02 * t / 1e9)  # noqa: E731 - a slow ramp [rad], gripper [m], within the limits

    def record(path, cloud_stamps):
        with BagWriter(path) as bag:
            bag.string(INSTRUCTION, TASK.format_instruction(SPEC), stamp_ns=0)
            for t in range(cmd_ns, duration_ns, cmd_ns):
                bag.joint_state(q(t), stamp_ns=t)
                bag.command(q(t) + 0.01, stamp_ns=t)
            for t in cloud_stamps:
                bag.cloud(scene_cloud(calib, stamp_ns=t))

    # 29 clouds at 30 Hz, then 3 after the commands stopped (the camera kept recording): those are dropped
    record(tmp_path / "real", [k * cloud_ns for k in range(1, 30)] + [1_100_000_000, 1_133_333_333, 1_166_666_666])
    pre = CloudPreprocessor(calibration=calib)
    ds = bags_to_dataset([tmp_path / "real"], tmp_path / "real.zarr", preprocessor=pre, task=TASK.name,
                         reward="tool_distance", control_period_s=0.1, progress=False)
    ep = ds.episode(0)
    np.testing.assert_allclose(np.diff(ep.timestamp), 0.1, atol=1e-6)  # clouds 1, 4, 7, ... of 29
    assert len(ep) == 10
    frame_ns = [k * cloud_ns for k in range(1, 30, 3)]
    last_cmd = [min(((t + 100_000_000 if i + 1 == len(frame_ns) else frame_ns[i + 1]) - 1) // cmd_ns * cmd_ns,
                    duration_ns - cmd_ns) for i, t in enumerate(frame_ns)]  # the bag's commands end at 995 ms
    np.testing.assert_allclose(ep.action, [q(t) + 0.01 for t in last_cmd], atol=1e-6)
    np.testing.assert_allclose(ep.state, [q(t // cmd_ns * cmd_ns) for t in frame_ns], atol=1e-6)
    # without the period every cloud is a frame: 29 frames 33 ms apart
    every = bags_to_dataset([tmp_path / "real"], tmp_path / "every.zarr", preprocessor=pre, task=TASK.name,
                            reward="tool_distance", progress=False)
    assert len(every.episode(0)) == 29
    # a 15 Hz camera cannot give frames 0.1 s apart: refused with the reason
    record(tmp_path / "slow", [k * 2 * cloud_ns for k in range(1, 14)])
    with pytest.raises(BagError, match="multiple of the control rate"):
        bags_to_dataset([tmp_path / "slow"], tmp_path / "slow.zarr", preprocessor=pre, task=TASK.name,
                        reward="tool_distance", control_period_s=0.1, progress=False)
    with pytest.raises(BagError, match="control_period_s"):
        bags_to_dataset([tmp_path / "real"], tmp_path / "bad.zarr", preprocessor=pre, task=TASK.name,
                        reward="tool_distance", control_period_s=0.0, progress=False)


def test_bag_cli_info_and_errors(tmp_path, capsys):
    write_episode_bag(tmp_path / "ep")
    assert cli(["bag", "info", str(tmp_path / "ep"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["topics"][CLOUD]["count"] == 4
    assert cli(["bag", "info", str(tmp_path / "missing")]) == 1
    assert "bag not found" in capsys.readouterr().err
    with pytest.raises(BagError, match="exists"):
        BagWriter(tmp_path / "ep")


def test_bags_record_the_offered_qos_so_ros2_bag_play_replays_latched_topics_latched(tmp_path):
    """rosbag2's player republishes with the offered QoS a bag records; without it a replayed instruction was
    volatile and a latched-only subscriber never got it."""
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import QosDurability, QosReliability

    write_episode_bag(tmp_path / "b", frames=1)
    with AnyReader([tmp_path / "b"]) as reader:
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
    (instr,) = qos["/t3dp/instruction"]
    assert instr.durability == QosDurability.TRANSIENT_LOCAL and instr.reliability == QosReliability.RELIABLE
    (cloud,) = qos["/camera/camera/depth/color/points"]
    assert cloud.durability == QosDurability.VOLATILE and cloud.depth == 1
