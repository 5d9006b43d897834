"""The three lifecycle nodes on a real in-process ROS graph (rclpy, Fast DDS, localhost, random domain).

One rclpy context per module; every test builds its nodes, spins a SingleThreadedExecutor with timeouts and
destroys them again. Bad inputs each get their own test: a status line arrives, nothing derived from the bad
input is published, and the node still handles the next good input.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
# Large clouds over shared memory (must be set before the first participant is created).
os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(REPO / "config" / "fastdds_shm.xml"))

import rclpy  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.lifecycle import TransitionCallbackReturn  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile  # noqa: E402
from sensor_msgs.msg import JointState, PointCloud2  # noqa: E402
from std_msgs.msg import Bool, Float32MultiArray, String  # noqa: E402
from std_srvs.srv import SetBool  # noqa: E402
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint  # noqa: E402

from t3dp_core.calibration.defaults import TWIN_CALIBRATION_FILE, twin_calibration  # noqa: E402
from t3dp_core.deploy.bridge import BridgeConfig  # noqa: E402
from t3dp_core.pointcloud import CloudBuffer, decode_xyz, encode_realsense_cloud  # noqa: E402
from t3dp_core.pointcloud.synthetic import scene_cloud  # noqa: E402
from t3dp_core.robot import JOINT_NAMES, POSITION_LOWER, POSITION_UPPER  # noqa: E402
from t3dp_core.tasks import get_task  # noqa: E402
from t3dp_nodes import qos  # noqa: E402
from t3dp_nodes.bridge_node import BridgeNode  # noqa: E402
from t3dp_nodes.codecs import (  # noqa: E402
    cloud_from_msg,
    cloud_to_msg,
    embedding_from_msg,
    joint_positions_from_msg,
    joint_state_msg,
    ns_to_duration,
    ns_to_stamp,
    observation_from_msg,
    stamp_to_ns,
)
from t3dp_nodes.language_node import Embedder, LanguageNode, build_embedder  # noqa: E402
from t3dp_nodes.perception_node import PerceptionNode  # noqa: E402
from t3dp_nodes.status import Level, parse_status  # noqa: E402

pytestmark = pytest.mark.timeout(60)

SUCCESS = TransitionCallbackReturn.SUCCESS
CLOUD_TOPIC = "/camera/camera/depth/color/points"
HOME = np.array([0.0, 1.0, -1.0, 0.0, 0.5, 0.0, 0.03])
T_CLOUD = 1_000 * 10**9 + 123_456  # an arbitrary sensor stamp [ns]


class Harness:
    """A plain test node plus an executor spinning it and the node(s) under test."""

    def __init__(self, ctx, *nodes: Node) -> None:
        self.ctx = ctx
        self.node = rclpy.create_node(f"harness_{os.getpid()}_{time.monotonic_ns()}", context=ctx)
        self.executor = SingleThreadedExecutor(context=ctx)
        self.nodes = list(nodes)
        for n in (self.node, *nodes):
            self.executor.add_node(n)
        self.received: dict[str, list] = {}
        self.status: list[str] = []
        self.subscribe(String, "/t3dp/status", qos.STATUS, into=self.status)

    def subscribe(self, msg_type, topic: str, profile, *, into: list | None = None) -> list:
        box = [] if into is None else into
        self.node.create_subscription(msg_type, topic, box.append, profile)
        self.received[topic] = box
        return box

    def publisher(self, msg_type, topic: str, profile, *, wait: bool = True):
        pub = self.node.create_publisher(msg_type, topic, profile)
        if wait:
            self.spin_until(lambda: pub.get_subscription_count() > 0, timeout=5.0, what=f"a subscriber on {topic}")
        return pub

    def spin_until(self, pred: Callable[[], bool], *, timeout: float = 5.0, what: str = "condition") -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return
            self.executor.spin_once(timeout_sec=0.01)
        if not pred():
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)

    def status_of(self, node: str) -> list:
        return [parse_status(s.data) for s in self.status if s.data.startswith(node + ":")]

    def wait_status(self, node: str, contains: str, *, timeout: float = 5.0):
        def found():
            return [s for s in self.status_of(node) if contains in s.reason]

        self.spin_until(lambda: bool(found()), timeout=timeout, what=f"a {node} status containing {contains!r}")
        return found()[-1]

    def close(self) -> None:
        for n in self.nodes:
            self.executor.remove_node(n)
            n.destroy_node()
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        self.executor.shutdown()


def configure_activate(node) -> None:
    assert node.trigger_configure() == SUCCESS
    assert node.trigger_activate() == SUCCESS


# ------------------------------------------------------------------------------------------------ perception
def cloud_msg(buf: CloudBuffer, *, stamp_ns: int = T_CLOUD, frame_id: str | None = None) -> PointCloud2:
    """A PointCloud2 exactly as realsense-ros lays it out (x, y, z, rgb float32; point_step 20)."""
    return cloud_to_msg(dataclasses.replace(buf, stamp_ns=stamp_ns, frame_id=buf.frame_id if frame_id is None else frame_id))


@pytest.fixture(scope="module")
def scene() -> CloudBuffer:
    return scene_cloud(twin_calibration())


TWIN_CALIBRATION = str(TWIN_CALIBRATION_FILE)  # the rigs' synthetic clouds come from the twin's camera


class PerceptionRig:
    def __init__(self, ctx, **overrides) -> None:
        overrides.setdefault("calibration_file", TWIN_CALIBRATION)
        params = [Parameter(k, value=v) for k, v in overrides.items()]
        self.node = PerceptionNode(context=ctx, parameter_overrides=params)
        configure_activate(self.node)
        self.h = Harness(ctx, self.node)
        self.points = self.h.subscribe(PointCloud2, "/t3dp/points", qos.SENSOR_DATA)
        self.obs = self.h.subscribe(Float32MultiArray, "/t3dp/observation", qos.OBSERVATION)
        self.cloud_pub = self.h.publisher(PointCloud2, CLOUD_TOPIC, QoSProfile(depth=1))  # reliable, as realsense-ros
        self.js_pub = self.h.publisher(JointState, "/joint_states_single", qos.JOINT_STATES)
        self.h.spin_until(
            lambda: self.h.node.count_publishers("/t3dp/points") and self.h.node.count_publishers("/t3dp/observation"),
            what="perception publishers",
        )
        self.h.spin_for(0.2)

    def send_state(self, q=HOME, *, stamp_ns: int = T_CLOUD, msg: JointState | None = None) -> None:
        before = self.node.logic.num_states
        self.js_pub.publish(msg if msg is not None else joint_state_msg(q, stamp_ns=stamp_ns))
        if msg is None:
            self.h.spin_until(lambda: self.node.logic.num_states > before, what="the joint state to arrive")

    def send_cloud(self, msg: PointCloud2) -> None:
        self.cloud_pub.publish(msg)

    def good_round(self, scene, stamp_ns: int) -> None:
        """A fresh joint state + a good cloud -> points and an observation with the cloud's stamp."""
        n_pts, n_obs = len(self.points), len(self.obs)
        self.send_state(stamp_ns=stamp_ns)
        self.send_cloud(cloud_msg(scene, stamp_ns=stamp_ns))
        self.h.spin_until(lambda: len(self.points) > n_pts and len(self.obs) > n_obs, what="points and observation")
        assert stamp_to_ns(self.points[-1].header.stamp) == stamp_ns
        assert observation_from_msg(self.obs[-1]).stamp_ns == stamp_ns

    def close(self) -> None:
        self.h.close()


@pytest.fixture
def perception(ctx):
    rig = PerceptionRig(ctx)
    yield rig
    rig.close()


def test_perception_publishes_points_and_observation(perception, scene):
    rig = perception
    q = HOME + 0.01
    rig.send_state(q - 0.001, stamp_ns=T_CLOUD - 20_000_000)
    rig.send_state(q, stamp_ns=T_CLOUD - 5_000_000)  # the newest at or before the cloud: this one pairs
    rig.send_state(q + 0.001, stamp_ns=T_CLOUD + 5_000_000)  # after the cloud: the arm was elsewhere then
    rig.send_state(q + 0.5, stamp_ns=T_CLOUD + 400_000_000)  # too far after the cloud
    rig.send_cloud(cloud_msg(scene))
    rig.h.spin_until(lambda: rig.points and rig.obs, what="points and observation")
    pts_msg = rig.points[-1]
    assert pts_msg.header.frame_id == "base_link" and pts_msg.width * pts_msg.height == 512
    assert stamp_to_ns(pts_msg.header.stamp) == T_CLOUD
    pts = decode_xyz(cloud_from_msg(pts_msg))
    lo, hi = twin_calibration().workspace.as_arrays()
    assert np.all(pts >= lo - 1e-6) and np.all(pts <= hi + 1e-6)
    obs = observation_from_msg(rig.obs[-1])
    assert obs.stamp_ns == T_CLOUD and obs.state_stamp_ns == T_CLOUD - 5_000_000 and obs.frame_id == "base_link"
    np.testing.assert_allclose(obs.state, q, rtol=1e-6)
    np.testing.assert_array_equal(obs.points, pts)
    assert obs.points.shape == (512, 3) and obs.points.dtype == np.float32


def _no_z(msg: PointCloud2) -> PointCloud2:
    msg.fields = [f for f in msg.fields if f.name != "z"]
    return msg


def _all_nan(scene: CloudBuffer) -> PointCloud2:
    return cloud_msg(encode_realsense_cloud(np.full((5000, 3), np.nan, np.float32)))


def _empty(scene: CloudBuffer) -> PointCloud2:
    return cloud_msg(encode_realsense_cloud(np.zeros((0, 3), np.float32)))


def _too_few(scene: CloudBuffer) -> PointCloud2:
    far = np.tile(np.array([[0.0, 0.0, 9.0]], np.float32), (5000, 1))  # 9 m away: outside the workspace
    return cloud_msg(encode_realsense_cloud(far))


@pytest.mark.parametrize(
    ("make", "expect"),
    [
        (lambda scene: _no_z(cloud_msg(scene)), "no z field"),
        (_all_nan, "NaN"),
        (_empty, "empty"),
        (lambda scene: cloud_msg(scene, frame_id="camera_color_optical_frame"), "camera_color_optical_frame"),
        (_too_few, "at least 64"),
    ],
    ids=["no_xyz_fields", "all_nan", "empty", "wrong_frame", "too_few_in_workspace"],
)
def test_perception_bad_cloud_reports_and_keeps_working(perception, scene, make, expect):
    rig = perception
    rig.send_state()
    rig.send_cloud(make(scene))
    line = rig.h.wait_status("perception", expect)
    assert line.level is Level.WARN and line.reason.startswith("cloud rejected:")
    rig.h.spin_for(0.3)
    assert not rig.points and not rig.obs  # nothing derived from the bad cloud
    rig.good_round(scene, T_CLOUD + 10**9)


def test_perception_joint_state_missing_a_joint(perception, scene):
    rig = perception
    bad = joint_state_msg(HOME[:6], stamp_ns=T_CLOUD, names=JOINT_NAMES[:6])
    rig.send_state(msg=bad)
    line = rig.h.wait_status("perception", "lacks gripper")
    assert line.reason.startswith("joint state ignored:")
    assert rig.node.logic.num_states == 0
    rig.send_cloud(cloud_msg(scene))
    rig.h.wait_status("perception", "no joint state received yet")
    assert not rig.obs  # the cloud is fine (points go out) but no observation without a state
    rig.good_round(scene, T_CLOUD + 10**9)


def test_perception_stale_joint_state_gives_no_observation(perception, scene):
    rig = perception
    rig.send_state(stamp_ns=T_CLOUD - 500_000_000)  # 500 ms before the cloud (max_state_age_ms 100)
    rig.send_cloud(cloud_msg(scene))
    line = rig.h.wait_status("perception", "no joint state within 100 ms")
    assert "500 ms before" in line.reason
    rig.h.spin_until(lambda: rig.points, what="the points of the good cloud")
    rig.h.spin_for(0.3)
    assert not rig.obs
    rig.good_round(scene, T_CLOUD + 10**9)


@pytest.mark.parametrize(
    "overrides",
    [{"calibration_file": "/nonexistent/calib.yaml"}, {"max_state_age_ms": -1.0}, {"num_points": "many"},
     {"max_rate_hz": -1.0}],
    ids=["missing_calibration", "negative_age", "wrong_type", "negative_rate"],
)
def test_perception_bad_parameter_fails_configure(ctx, overrides):
    overrides = {"calibration_file": TWIN_CALIBRATION, **overrides}
    node = PerceptionNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
    try:
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
        node.set_parameters([Parameter(k, value=TWIN_CALIBRATION if k == "calibration_file" else _default(k)) for k in overrides])
        assert node.trigger_configure() == SUCCESS  # fixed -> configures
        assert node.trigger_cleanup() == SUCCESS
    finally:
        node.destroy_node()


def test_perception_without_a_calibration_file_refuses_on_the_robot_and_uses_the_twins_on_sim_time(ctx):
    """Unset calibration_file: on the robot (wall clock) configure fails naming the fix; on sim time (the twin, a
    replayed twin bag) the twin's camera calibration is used."""
    from t3dp_core.calibration import CalibrationError
    from t3dp_nodes.perception_node import calibration_path

    with pytest.raises(CalibrationError, match="calibration_file is not set"):
        calibration_path(None, sim_time=False)
    assert calibration_path(None, sim_time=True) == TWIN_CALIBRATION_FILE
    robot = PerceptionNode(context=ctx)
    twin = PerceptionNode(context=ctx, node_name="perception_sim", parameter_overrides=[Parameter("use_sim_time", value=True)])
    try:
        assert robot.trigger_configure() == TransitionCallbackReturn.FAILURE
        assert twin.trigger_configure() == SUCCESS
    finally:
        robot.destroy_node()
        twin.destroy_node()


def _default(name: str):
    from t3dp_nodes.perception_node import PARAMS

    return next(p.default for p in PARAMS if p.name == name)


# ------------------------------------------------------------------------------------------------ language
TASK = get_task("move_pill_bottle")
GOOD = TASK.format_instruction((0.31, -0.04))


@pytest.fixture(scope="module")
def minilm() -> Embedder:
    return build_embedder("minilm")


class LanguageRig:
    def __init__(self, ctx, embedder: Embedder) -> None:
        self.node = LanguageNode(context=ctx, embedder_factory=lambda name: embedder)
        configure_activate(self.node)
        self.h = Harness(ctx, self.node)
        self.emb = self.h.subscribe(Float32MultiArray, "/t3dp/instruction_embedding", qos.LATCHED)
        self.pub = self.h.publisher(String, "/t3dp/instruction", qos.LATCHED)
        self.h.spin_until(lambda: self.h.node.count_publishers("/t3dp/instruction_embedding"), what="embedding pub")

    def close(self) -> None:
        self.h.close()


@pytest.fixture
def language(ctx, minilm):
    rig = LanguageRig(ctx, minilm)
    yield rig
    rig.close()


def test_language_valid_instruction_gives_an_embedding_with_the_fingerprint(language, minilm):
    rig = language
    rig.pub.publish(String(data=GOOD))
    rig.h.spin_until(lambda: rig.emb, what="an embedding")
    emb = embedding_from_msg(rig.emb[-1])
    assert emb.fingerprint == minilm.fingerprint and emb.instruction == GOOD and emb.vector.shape == (256,)
    labels = [d.label for d in rig.emb[-1].layout.dim]
    assert f"fingerprint={minilm.fingerprint}" in labels and f"instruction={GOOD}" in labels
    np.testing.assert_allclose(emb.vector, minilm.embed(GOOD), rtol=1e-5, atol=1e-6)
    rig.h.wait_status("language", "instruction accepted")
    rig.h.spin_for(0.6)
    assert len(rig.emb) == 1  # the latched publisher matches both subscriptions: one sample, one embedding
    # repeated instruction: served from the cache
    rig.pub.publish(String(data=GOOD))
    rig.h.spin_until(lambda: len(rig.emb) >= 2, what="the cached embedding")
    assert rig.node.logic.calls == 1


def test_language_hears_a_default_qos_publisher(language):
    """``ros2 topic pub /t3dp/instruction ...`` without QoS flags (reliable volatile) is heard too."""
    rig = language
    pub = rig.h.publisher(String, "/t3dp/instruction", 10)
    pub.publish(String(data=GOOD))
    rig.h.spin_until(lambda: rig.emb, what="an embedding for a default-QoS instruction")
    assert embedding_from_msg(rig.emb[-1]).instruction == GOOD


@pytest.mark.parametrize(
    ("text", "expect"),
    [
        ("Pick up the pill bottle and place it at x 60 cm, y 0 cm.", "outside the feasible range"),
        ("pick the bottle please", "does not follow the template"),
        ("Pick up the stapler and place it at x 30 cm, y 0 cm.", "does not follow the template"),
    ],
    ids=["infeasible", "no_template", "other_task"],
)
def test_language_rejected_instruction_gives_status_and_no_embedding(language, text, expect):
    """A rejected instruction embeds nothing; the language node withdraws the instruction in force with a
    ``rejected=<reason>`` message on the embedding topic (the policy then holds the arm)."""
    from t3dp_nodes.codecs import rejection_from_msg

    rig = language
    rig.pub.publish(String(data=text))
    line = rig.h.wait_status("language", expect)
    assert line.level is Level.WARN and line.reason.startswith("instruction rejected:")
    rig.h.spin_until(lambda: rig.emb, what="the rejection message")
    assert len(rig.emb) == 1 and expect in rejection_from_msg(rig.emb[0]) and rig.node.logic.calls == 0
    rig.pub.publish(String(data=GOOD))  # still works afterwards
    rig.h.spin_until(lambda: len(rig.emb) >= 2, what="an embedding")
    assert embedding_from_msg(rig.emb[-1]).instruction == GOOD


def test_language_late_subscriber_gets_the_last_embedding(language):
    rig = language
    other = TASK.format_instruction((0.25, 0.10))
    rig.pub.publish(String(data=GOOD))
    rig.h.spin_until(lambda: len(rig.emb) >= 1, what="first embedding")
    rig.pub.publish(String(data=other))
    rig.h.spin_until(lambda: len(rig.emb) >= 2, what="second embedding")
    late = rig.h.subscribe(Float32MultiArray, "/t3dp/instruction_embedding", qos.LATCHED)
    rig.h.spin_until(lambda: late, what="the latched embedding for a late subscriber")
    assert len(late) == 1 and embedding_from_msg(late[0]).instruction == other


def test_language_latched_instruction_before_activation_is_embedded(ctx, minilm):
    h = Harness(ctx)
    pub = h.publisher(String, "/t3dp/instruction", qos.LATCHED, wait=False)
    pub.publish(String(data=GOOD))
    node = LanguageNode(context=ctx, embedder_factory=lambda name: minilm)
    h.nodes.append(node)
    h.executor.add_node(node)
    try:
        emb = h.subscribe(Float32MultiArray, "/t3dp/instruction_embedding", qos.LATCHED)
        configure_activate(node)
        h.spin_until(lambda: emb, what="embedding of the instruction given before the node started")
        assert embedding_from_msg(emb[0]).instruction == GOOD
    finally:
        h.close()


def test_language_bad_parameters_fail_configure(ctx, minilm):
    node = LanguageNode(context=ctx, embedder_factory=lambda name: minilm,
                        parameter_overrides=[Parameter("task", value="fold_laundry")])
    try:
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
    finally:
        node.destroy_node()
    node = LanguageNode(context=ctx, parameter_overrides=[Parameter("text_encoder", value="/nonexistent/encoder")])
    try:
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
    finally:
        node.destroy_node()


# ------------------------------------------------------------------------------------------------ bridge
class BridgeRig:
    """The bridge plus a fake driver: joint states at 50 Hz echoing the last command, a command recorder."""

    def __init__(self, ctx, *, names: tuple[str, ...] = JOINT_NAMES, **overrides) -> None:
        self.names = names  # the fake driver's joint names
        # The fake driver's 50 Hz states come from a timer on the test's one executor, which stalls for more than
        # the shipped 100 ms under load (a suite beside two training runs held on "joint state is stale" in 5
        # tests); tests of staleness itself pass their own state_timeout_ms.
        overrides.setdefault("state_timeout_ms", 500.0)
        self.node = BridgeNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
        configure_activate(self.node)
        self.h = Harness(ctx, self.node)
        self.q = HOME.copy()
        self.silent = False
        self.follows = True  # False: a driver that receives the commands but does not move the arm (not enabled)
        self.cmds = self.h.subscribe(JointState, "/joint_ctrl_single", qos.JOINT_COMMAND)
        self.on_joint_states = self.h.subscribe(JointState, "/joint_states", qos.JOINT_STATES)
        self.h.node.create_subscription(JointState, "/joint_ctrl_single", self._follow, qos.JOINT_COMMAND)
        self.js_pub = self.h.publisher(JointState, "/joint_states_single", qos.JOINT_STATES)
        self.chunk_pub = self.h.publisher(JointTrajectory, "/t3dp/action_chunk", qos.ACTION_CHUNK)
        self.estop_pub = self.h.publisher(Bool, "/t3dp/estop", qos.LATCHED)
        self.client = self.h.node.create_client(SetBool, "/t3dp/enable")
        assert self.client.wait_for_service(timeout_sec=5.0)
        self.h.node.create_timer(0.02, self._publish_state)
        self.h.spin_until(lambda: self.h.node.count_publishers("/joint_ctrl_single"), what="command publisher")
        # A chunk published before discovery has matched this bridge's subscription is lost (volatile QoS). The
        # publisher's own count can be met by another test's bridge still leaving the graph (a fresh-clone run under
        # load never got its chunk's commands), so wait on the receiving side: this bridge sees the rig's publisher.
        chunk_sub = self.node._entities["chunk_sub"]
        self.h.spin_until(lambda: chunk_sub.get_publisher_count() > 0, timeout=10.0, what="the bridge's chunk subscription")
        # A chunk that arrives before the first joint state is dropped (BridgeLogic: no state, no motion), so wait
        # for the bridge to hold a reading: a positive signal, not a sleep (CI failed on this under load).
        self.h.spin_until(lambda: self.node.logic.measured is not None, timeout=10.0, what="the bridge's first joint state")

    def _follow(self, msg: JointState) -> None:
        if self.follows:
            self.q = joint_positions_from_msg(msg, names=self.names)

    def _publish_state(self) -> None:
        if self.silent:
            return
        now = self.h.node.get_clock().now().nanoseconds
        self.js_pub.publish(joint_state_msg(self.q, stamp_ns=now, names=self.names))

    def enable(self, flag: bool = True) -> SetBool.Response:
        future = self.client.call_async(SetBool.Request(data=flag))
        self.h.spin_until(future.done, what="the /t3dp/enable response")
        return future.result()

    def chunk(self, targets: np.ndarray, *, names=JOINT_NAMES, stamp_ns: int | None = None) -> JointTrajectory:
        msg = JointTrajectory()
        msg.header.stamp = ns_to_stamp(self.h.node.get_clock().now().nanoseconds if stamp_ns is None else stamp_ns)
        msg.joint_names = list(names)
        for k, row in enumerate(targets):
            t = (k + 1) * 100_000_000
            msg.points.append(
                JointTrajectoryPoint(positions=[float(v) for v in row], time_from_start=ns_to_duration(t))
            )
        return msg

    def close(self) -> None:
        self.h.close()


@pytest.fixture
def bridge(ctx):
    rig = BridgeRig(ctx)
    yield rig
    rig.close()


def ramp(n: int = 16, step: float = 0.02) -> np.ndarray:
    return HOME + np.array([step] * 6 + [step / 10]) * np.arange(1, n + 1)[:, None]


def test_bridge_executes_chunks_within_limits_and_never_on_joint_states(bridge):
    rig = bridge
    rig.h.spin_for(0.2)
    rig.chunk_pub.publish(rig.chunk(ramp()))
    rig.h.wait_status("bridge", "chunk ignored: bridge disabled")
    rig.h.spin_for(0.3)
    assert not rig.cmds  # disabled by default
    resp = rig.enable()
    assert resp.success and resp.message == "enabled"
    targets = ramp()
    targets[:, 1] += 5.0  # joint2 far beyond its 3.14 rad limit
    rig.chunk_pub.publish(rig.chunk(targets))
    rig.h.spin_until(lambda: len(rig.cmds) >= 8, timeout=5.0, what="8 commands")
    rig.h.spin_for(0.4)
    assert len(rig.cmds) == 8  # the first n_execute only
    prev = HOME
    for msg in rig.cmds:
        assert tuple(msg.name) == JOINT_NAMES
        q = np.array(msg.position)
        assert np.all(np.isfinite(q)) and np.all(q >= POSITION_LOWER) and np.all(q <= POSITION_UPPER)
        assert np.all(np.abs(q - prev) <= BridgeConfig().max_step + 1e-9)
        prev = q
    np.testing.assert_allclose(np.array(rig.cmds[0].position)[[0, 2, 3, 4, 5, 6]], targets[0, [0, 2, 3, 4, 5, 6]])
    assert not rig.on_joint_states
    line = rig.h.wait_status("bridge", "target clamped to the position limits for joint2")
    assert line.level == "warn" and "beyond the tolerance" in line.reason  # 5 rad too far: the operator is told

    def bridge_publishes(topic: str) -> bool:
        return any(i.node_name == "bridge" for i in rig.h.node.get_publishers_info_by_topic(topic))

    # Graph discovery is asynchronous: wait until the bridge's command publisher is visible, then check the rest.
    # (By topic, not by node name: other tests' nodes called "bridge" may still linger in the graph.)
    rig.h.spin_until(lambda: bridge_publishes("/joint_ctrl_single"), timeout=10.0, what="the bridge's publisher in the graph")
    assert not bridge_publishes("/joint_states")


def test_bridge_estop_stops_commands_and_latches(bridge):
    rig = bridge
    assert rig.enable().success
    rig.chunk_pub.publish(rig.chunk(ramp(step=0.005)))
    rig.h.spin_until(lambda: len(rig.cmds) >= 2, what="commands")
    rig.estop_pub.publish(Bool(data=True))
    rig.h.wait_status("bridge", "e-stop pressed")
    n = len(rig.cmds)
    rig.chunk_pub.publish(rig.chunk(ramp(step=0.005)))
    rig.h.spin_for(0.5)
    assert len(rig.cmds) == n  # nothing after the e-stop
    resp = rig.enable()
    assert not resp.success and "pressed" in resp.message
    rig.estop_pub.publish(Bool(data=False))
    rig.h.wait_status("bridge", "still latched")
    rig.chunk_pub.publish(rig.chunk(ramp(step=0.005)))
    rig.h.spin_for(0.4)
    assert len(rig.cmds) == n  # released but not re-enabled
    resp = rig.enable()
    assert resp.success and "latch cleared" in resp.message
    rig.chunk_pub.publish(rig.chunk(ramp(step=0.005)))
    rig.h.spin_until(lambda: len(rig.cmds) > n, what="commands after re-enable")
    assert not rig.on_joint_states


@pytest.mark.parametrize("publisher_qos", ["default", "best_effort", "latched"])
def test_bridge_estop_works_from_any_publisher_within_one_control_period(bridge, publisher_qos):
    """ros2 topic pub / rqt (default QoS: reliable volatile), a best-effort pedal node, a latched publisher: each
    stops the commands within one control period (0.1 s)."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    profile = {"default": 10, "best_effort": QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT),
               "latched": qos.LATCHED}[publisher_qos]
    rig = bridge
    pub = rig.h.publisher(Bool, "/t3dp/estop", profile)
    assert rig.enable().success
    rig.chunk_pub.publish(rig.chunk(ramp(step=0.002)))
    rig.h.spin_until(lambda: len(rig.cmds) >= 2, what="commands")
    pressed_ns = rig.h.node.get_clock().now().nanoseconds
    pub.publish(Bool(data=True))
    rig.h.spin_until(lambda: rig.node.logic.estop_latched, timeout=2.0, what="the e-stop to latch")
    rig.h.spin_for(0.4)
    late = [m for m in rig.cmds if stamp_to_ns(m.header.stamp) > pressed_ns + 100_000_000]
    assert not late, f"{len(late)} commands more than one control period after the press"
    assert not rig.enable().success  # still pressed


def test_bridge_rejects_a_chunk_with_nan(bridge):
    rig = bridge
    assert rig.enable().success
    bad = ramp()
    bad[5, 2] = float("nan")
    rig.chunk_pub.publish(rig.chunk(bad))
    line = rig.h.wait_status("bridge", "non-finite")
    assert line.level is Level.ERROR and line.reason.startswith("chunk rejected:")
    rig.h.spin_for(0.4)
    assert not rig.cmds
    perm = [6, 0, 1, 2, 3, 4, 5]  # reordered names are fine
    rig.chunk_pub.publish(rig.chunk(ramp()[:, perm], names=[JOINT_NAMES[i] for i in perm]))
    rig.h.spin_until(lambda: rig.cmds, what="commands of the reordered chunk")
    np.testing.assert_allclose(rig.cmds[0].position, ramp()[0])


def test_bridge_talks_to_a_2024_driver_by_its_joint_names_and_sets_its_speed(ctx):
    """The 2024 piper_ros branches name the joints joint0..joint6 (gripper joint6): with driver_joint_names
    piper_ros_2024 the bridge reads their states and commands in their names; driver_speed_percent goes in
    velocity[6]."""
    from t3dp_core.robot import DRIVER_JOINT_NAMES

    legacy = DRIVER_JOINT_NAMES["piper_ros_2024"]
    rig = BridgeRig(ctx, names=legacy, driver_joint_names="piper_ros_2024", driver_speed_percent=40)
    try:
        assert rig.enable().success
        rig.chunk_pub.publish(rig.chunk(ramp()))
        rig.h.spin_until(lambda: len(rig.cmds) >= 3, what="commands in the 2024 names")
        msg = rig.cmds[0]
        assert tuple(msg.name) == legacy and list(msg.velocity) == [0.0] * 6 + [40.0]
        np.testing.assert_allclose(msg.position, ramp()[0])  # same order, other names
    finally:
        rig.close()


def test_bridge_with_substeps_streams_interpolated_commands_at_the_driver_rate(ctx):
    """substeps 5: the fake driver receives the chunk as a stream of small commands at ~50 Hz along the chunk's
    path (a straight ramp here), moving forward only, each within max_step / 5 of the one before. (Under load a
    late tick skips what fell due, as the timed schedule does, so the count is not fixed.)"""
    rig = BridgeRig(ctx, substeps=5)
    try:
        assert rig.enable().success
        targets = ramp(step=0.05)
        rig.h.spin_until(lambda: rig.chunk_pub.get_subscription_count() > 0, what="the bridge's chunk subscription")
        rig.chunk_pub.publish(rig.chunk(targets))
        rig.h.spin_until(lambda: rig.cmds and not rig.node.logic.has_chunk, timeout=10.0, what="the chunk executed")
        q = np.array([m.position for m in rig.cmds])
        assert len(q) > 2 * 8  # more than one command per chunk point
        path = np.vstack([HOME, q]) - HOME
        direction = np.array([1.0] * 6 + [0.1]) / np.linalg.norm([1.0] * 6 + [0.1])
        progress = path @ direction
        np.testing.assert_allclose(path, progress[:, None] * direction[None], atol=1e-9)  # on the ramp
        assert np.all(np.diff(progress) > 0) and progress[-1] <= (targets[7] - HOME) @ direction + 1e-9
        assert np.all(np.abs(np.diff(path, axis=0)) <= BridgeConfig().max_step / 5 + 1e-9)
        stamps = np.array([m.header.stamp.sec * 1e9 + m.header.stamp.nanosec for m in rig.cmds])
        assert np.median(np.diff(stamps)) / 1e6 < 40.0  # ~20 ms: 50 Hz, not the 100 ms control period
    finally:
        rig.close()


def test_bridge_on_sim_time_survives_the_clock_jumping_back(ctx):
    """A twin restart or a looping `bag play --clock`: /clock goes back 20 s. The bridge drops its motion, says so,
    and a fresh chunk stamped on the new clock moves again at once (no silence until the clock catches up)."""
    from rosgraph_msgs.msg import Clock

    from t3dp_nodes.codecs import clock_msg

    rig = BridgeRig(ctx, use_sim_time=True)
    sim = {"ns": 100 * 10**9, "rate": 1.0}
    clock_pub = rig.h.publisher(Clock, "/clock", qos.SERIES)
    t_wall = [time.monotonic()]

    def tick_clock() -> None:
        now = time.monotonic()
        sim["ns"] += int((now - t_wall[0]) * 1e9)
        t_wall[0] = now
        clock_pub.publish(clock_msg(stamp_ns=sim["ns"]))

    rig.h.node.create_timer(0.01, tick_clock)
    try:
        rig.h.spin_for(0.3)
        assert rig.enable().success
        rig.chunk_pub.publish(rig.chunk(ramp(step=0.002), stamp_ns=sim["ns"]))
        rig.h.spin_until(lambda: len(rig.cmds) >= 3, what="commands on sim time")
        sim["ns"] -= 20 * 10**9  # the clock restarts
        rig.h.wait_status("bridge", "clock jumped backwards")
        n = len(rig.cmds)
        rig.h.spin_for(0.3)
        assert len(rig.cmds) == n  # the old chunk is dropped
        rig.chunk_pub.publish(rig.chunk(rig.q + ramp(step=0.002) - HOME, stamp_ns=sim["ns"]))
        rig.h.spin_until(lambda: len(rig.cmds) >= n + 3, what="commands again after the jump")
    finally:
        rig.close()


def test_bridge_reports_a_silent_policy(ctx):
    """The policy node dies (no more chunks): the bridge holds and says so within upstream_timeout_ms."""
    rig = BridgeRig(ctx, upstream_timeout_ms=800.0)
    try:
        assert rig.enable().success
        rig.chunk_pub.publish(rig.chunk(ramp()))
        rig.h.spin_until(lambda: len(rig.cmds) >= 8, what="the chunk's commands")
        line = rig.h.wait_status("bridge", "no action chunk")
        assert line.level == "warn" and "policy node" in line.reason
        assert len(rig.cmds) == 8  # held meanwhile
    finally:
        rig.close()


def test_every_report_reaches_diagnostics_and_the_heartbeat_says_ok_again_later():
    from t3dp_nodes.status import Level, StatusReporter

    now = [0.0]
    rep = StatusReporter("bridge", publish=lambda line: None, log=lambda lvl, t: None, clock_s=lambda: now[0], period_s=1.0)
    assert rep.summary() == (Level.INFO, "ok")
    rep.info("enabled")
    rep.warn("no action chunk for 1.5 s")
    rep.error("the arm does not follow")
    assert rep.summary() == (Level.ERROR, "the arm does not follow")
    now[0] = 1.5
    rep.warn("no action chunk for 3.0 s", key="upstream")  # throttled or not, it counts
    now[0] = 2.5
    assert rep.summary() == (Level.WARN, "no action chunk for 3.0 s")  # the error is older than the 2 s window
    now[0] = 10.0
    assert rep.summary() == (Level.INFO, "ok")


def test_nodes_publish_a_diagnostics_heartbeat_with_their_worst_recent_problem(ctx):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

    rig = BridgeRig(ctx, upstream_timeout_ms=800.0)
    try:
        diags = rig.h.subscribe(DiagnosticArray, "/diagnostics", qos.SERIES)
        mine = lambda: [st for m in diags for st in m.status if st.name == "t3dp/bridge"]  # noqa: E731
        rig.h.spin_until(lambda: len(mine()) >= 2, timeout=5.0, what="two bridge heartbeats")
        assert mine()[0].level == DiagnosticStatus.OK and mine()[0].message == "ok"
        assert rig.enable().success  # no chunk comes: after 0.8 s the bridge warns, and its diagnostics say so
        rig.h.spin_until(lambda: any(st.level == DiagnosticStatus.WARN and "no action chunk" in st.message for st in mine()),
                         timeout=5.0, what="a WARN heartbeat")
    finally:
        rig.close()


def test_an_impossible_joint_reading_holds_the_arm_with_an_error_on_status_and_diagnostics(ctx):
    """A driver reading joint1 at 2.9 rad (beyond its 2.618 rad limit: the real driver can publish it) is never
    stepped toward: the bridge stops commanding, says why on /t3dp/status and /diagnostics (ERROR), and moves again
    only on a fresh chunk after readings are back within the limits."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

    rig = BridgeRig(ctx)
    try:
        diags = rig.h.subscribe(DiagnosticArray, "/diagnostics", qos.SERIES)
        assert rig.enable().success
        rig.chunk_pub.publish(rig.chunk(ramp(step=0.01)))
        rig.h.spin_until(lambda: len(rig.cmds) >= 2, what="commands of the first chunk")
        rig.follows = False
        rig.q = rig.q.copy()
        rig.q[0] = 2.9
        line = rig.h.wait_status("bridge", "outside its limits")
        assert line.level == "error" and "joint1" in line.reason
        rig.h.spin_for(0.3)  # readings already in flight
        sent = len(rig.cmds)
        rig.h.spin_for(0.5)
        assert len(rig.cmds) == sent  # nothing while the reading is impossible
        bridge_diag = lambda: [st for m in diags for st in m.status if st.name == "t3dp/bridge"]  # noqa: E731
        rig.h.spin_until(lambda: any(st.level == DiagnosticStatus.ERROR and "outside its limits" in st.message
                                     for st in bridge_diag()), timeout=5.0, what="an ERROR heartbeat")
        assert all(abs(m.position[0]) <= 2.618 + 1e-9 for m in rig.cmds)
        rig.q[0] = HOME[0]
        rig.follows = True
        rig.chunk_pub.publish(rig.chunk(ramp(step=0.01)))
        rig.h.spin_until(lambda: len(rig.cmds) > sent, what="commands again after a valid reading and a fresh chunk")
    finally:
        rig.close()


def test_a_joint_state_jump_stops_the_old_plan_says_why_and_a_chunk_planned_after_it_resumes(ctx):
    """The driver's reading of joint2 jumps 0.5 rad between two 50 Hz readings (a reset twin, a restarted driver, a
    bag replayed beside it): the bridge stops executing the chunk it had (it would step from where the arm now is
    toward the old plan), warns on /t3dp/status, ignores a chunk planned before the jump, and resumes on one planned
    after it, from the new position."""
    rig = BridgeRig(ctx)
    try:
        assert rig.enable().success
        old = rig.chunk(ramp(step=0.01))
        rig.chunk_pub.publish(old)
        rig.h.spin_until(lambda: len(rig.cmds) >= 2, what="commands of the first chunk")
        rig.follows = False
        jumped = rig.q.copy()
        jumped[1] -= 0.5
        rig.q = jumped
        line = rig.h.wait_status("bridge", "joint state jumped")
        assert line.level == "warn" and "joint2 moved" in line.reason and "planned after it" in line.reason
        rig.h.spin_for(0.2)  # commands already in flight
        sent = len(rig.cmds)
        rig.h.spin_for(0.5)
        assert len(rig.cmds) == sent  # the old chunk is not continued
        rig.chunk_pub.publish(old)  # a chunk for an observation before the jump
        assert "planned before" in rig.h.wait_status("bridge", "chunk ignored").reason
        rig.follows = True
        rig.chunk_pub.publish(rig.chunk(jumped + ramp(step=0.01) - HOME))
        rig.h.spin_until(lambda: len(rig.cmds) > sent, what="commands of a chunk planned after the jump")
        first = joint_positions_from_msg(rig.cmds[sent])
        assert np.max(np.abs(first[:6] - jumped[:6])) <= 0.1 + 1e-9  # one max step from where the arm is
    finally:
        rig.close()


def test_bridge_reports_an_arm_that_does_not_follow(ctx):
    """A driver that is not enabled drops the commands: its joint states stay put. The bridge says so on status."""
    rig = BridgeRig(ctx, follow_timeout_ms=300.0)
    try:
        rig.follows = False
        assert rig.enable().success
        rig.chunk_pub.publish(rig.chunk(ramp(step=0.1)))
        line = rig.h.wait_status("bridge", "does not follow")
        assert line.level == "error" and "joint" in line.reason
    finally:
        rig.close()


def test_bridge_says_when_no_driver_listens_on_its_command_topic(ctx):
    """piper_ros's launch file remaps the driver's input away from /joint_ctrl_single: enabling still works, but
    the answer and the status say that the commands reach nobody."""
    node = BridgeNode(context=ctx)
    configure_activate(node)
    h = Harness(ctx, node)
    try:
        client = h.node.create_client(SetBool, "/t3dp/enable")
        assert client.wait_for_service(timeout_sec=5.0)
        future = client.call_async(SetBool.Request(data=True))
        h.spin_until(future.done, what="the /t3dp/enable response")
        assert future.result().success and "no node subscribes to /joint_ctrl_single" in future.result().message
        assert h.wait_status("bridge", "/t3dp/enable True").level == "warn"
        h.spin_until(lambda: any(x.level == "error" and "no node subscribes" in x.reason for x in h.status_of("bridge")),
                     what="the bridge's error: nobody listens")
    finally:
        h.close()


def test_bridge_stale_joint_states_hold(ctx):
    rig = BridgeRig(ctx, state_timeout_ms=100.0)
    try:
        assert rig.enable().success
        rig.silent = True  # the driver goes silent
        rig.h.spin_for(0.3)
        rig.chunk_pub.publish(rig.chunk(ramp()))
        rig.h.wait_status("bridge", "joint state is stale")
        rig.h.spin_for(0.3)
        assert not rig.cmds
        rig.silent = False  # the driver is back: a new chunk moves again
        rig.h.spin_for(0.2)
        rig.chunk_pub.publish(rig.chunk(ramp()))
        rig.h.spin_until(lambda: rig.cmds, what="commands once joint states flow again")
    finally:
        rig.close()


@pytest.mark.parametrize(
    ("overrides", "cli"),
    [
        ({"command_topic": "/joint_states"}, None),
        ({}, ["--ros-args", "-r", "/joint_ctrl_single:=/joint_states"]),
        ({"max_step_rad": 1.0}, None),
        ({"control_rate_hz": "fast"}, None),
        ({"max_step_radd": 0.05}, None),
    ],
    ids=["param_joint_states", "remapped_to_joint_states", "step_too_large", "wrong_type", "misspelled"],
)
def test_bridge_bad_configuration_fails_configure(ctx, overrides, cli):
    node = BridgeNode(
        context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()], cli_args=cli
    )
    try:
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
        assert "/joint_states" not in dict(node.get_publisher_names_and_types_by_node("bridge", "/"))
    finally:
        node.destroy_node()


def test_a_broken_params_file_is_one_line_and_exit_code_1(tmp_path):
    import subprocess
    import sys

    bad = tmp_path / "params.yaml"
    bad.write_text("/**/bridge:\n  ros__parameters:\n    max_step_rad: [0.1\n")
    out = subprocess.run([sys.executable, "-m", "t3dp_nodes.bridge_node", "--ros-args", "--params-file", str(bad)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 1 and "Traceback" not in out.stderr
    assert "bridge: error:" in out.stderr and "Couldn't parse params file" in out.stderr and str(bad) in out.stderr


def test_ctrl_c_that_shut_the_context_while_a_node_starts_is_a_clean_exit_0():
    """Under load Ctrl-C can reach rclpy's signal handler while a node still creates its publishers (the twin
    building its scene): the context is shut down and rclpy raises "context is invalid". That is a stop, not a crash."""
    import subprocess
    import sys

    code = (
        "import sys, rclpy\n"
        "from rclpy._rclpy_pybind11 import RCLError\n"
        "from t3dp_nodes.runner import run_node\n"
        "def make():\n"
        "    rclpy.try_shutdown()  # what rclpy's SIGINT handler does\n"
        "    raise RCLError(\"Failed to create publisher: rcl node's context is invalid\")\n"
        "sys.exit(run_node(make, name='twin', args=[]))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr


def test_ctrl_c_that_shut_the_context_while_the_executor_takes_a_message_is_a_clean_exit_0():
    """Ctrl-C shuts the context down while the executor takes a message (the perception node at the end of a
    demo): rclpy raises a RuntimeError from the destroyed subscription. A stop, not a crash; while the context is
    up the same error is a crash and is not hidden."""
    import subprocess
    import sys

    code = (
        "import sys, rclpy\n"
        "from rclpy.node import Node\n"
        "from t3dp_nodes.runner import run_node\n"
        "SHUT = sys.argv[1] == 'shut'\n"
        "def make():\n"
        "    node = Node('perception')\n"
        "    def take():\n"
        "        if SHUT:\n"
        "            rclpy.try_shutdown()  # what rclpy's SIGINT handler does\n"
        "        raise RuntimeError(\"Unable to convert call argument '0' to Python object\")\n"
        "    node.create_timer(0.01, take)\n"
        "    return node\n"
        "sys.exit(run_node(make, name='perception', args=[], lifecycle=False))\n"
    )
    out = subprocess.run([sys.executable, "-c", code, "shut"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr
    out = subprocess.run([sys.executable, "-c", code, "up"], capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and "Unable to convert call argument" in out.stderr


def test_a_misspelled_parameter_is_refused_with_the_nearest_name():
    from t3dp_nodes.bridge_node import PARAMS
    from t3dp_nodes.params import unknown_names

    assert unknown_names(["max_step_radd", "use_sim_time", "qos_overrides./t3dp/estop.subscription.depth"], PARAMS) == [
        "unknown parameter 'max_step_radd' (did you mean 'max_step_rad'?)"]
    assert unknown_names(["max_step_rad"], PARAMS) == []


def test_bridge_integer_rate_parameter_is_accepted(ctx):
    node = BridgeNode(context=ctx, parameter_overrides=[Parameter("control_rate_hz", value=20)])
    try:
        assert node.trigger_configure() == SUCCESS
        assert node.logic.config.control_rate_hz == 20.0
    finally:
        node.destroy_node()


# ------------------------------------------------------------------------------------------------ pure helpers
def test_status_format_parse_and_throttle():
    from t3dp_nodes.status import StatusFormatError, StatusReporter, format_status

    line = format_status("bridge", "error", "chunk rejected:\n  NaN at point 3")
    assert line == "bridge: error: chunk rejected: NaN at point 3"
    assert parse_status(line).reason == "chunk rejected: NaN at point 3"
    with pytest.raises(StatusFormatError):
        parse_status("bridge - oops")
    published, logged, now = [], [], [0.0]
    rep = StatusReporter("perception", publish=published.append, log=lambda lvl, t: logged.append(t),
                         clock_s=lambda: now[0], period_s=2.0)
    assert rep.warn("no joint state within 100 ms (nearest is 523 ms before it)")
    now[0] = 0.5
    assert not rep.warn("no joint state within 100 ms (nearest is 611 ms before it)")  # same kind, same burst
    assert rep.warn("cloud rejected: cloud is empty")  # another kind goes out at once
    now[0] = 2.6
    assert rep.warn("no joint state within 100 ms (nearest is 700 ms before it)")
    assert published[-1].endswith("(1 similar suppressed)") and len(published) == len(logged) == 3


def test_observation_and_embedding_messages_round_trip():
    from t3dp_core.observation import Observation
    from t3dp_nodes.codecs import EmbeddingMessageError, ObservationMessageError, embedding_to_msg, observation_to_msg

    rng = np.random.default_rng(0)
    obs = Observation(points=rng.normal(size=(512, 3)), state=HOME, stamp_ns=T_CLOUD, state_stamp_ns=T_CLOUD - 3)
    back = observation_from_msg(observation_to_msg(obs))
    np.testing.assert_array_equal(back.points, obs.points)
    np.testing.assert_allclose(back.state, HOME, rtol=1e-6)
    assert (back.stamp_ns, back.state_stamp_ns, back.frame_id) == (T_CLOUD, T_CLOUD - 3, "base_link")
    msg = observation_to_msg(obs)
    msg.data = msg.data[:-1]
    with pytest.raises(ObservationMessageError, match="expected 1543 values"):
        observation_from_msg(msg)
    text = "Pick up the pill bottle and place it at x 31 cm, y -4 cm. (a=b)"
    emb = embedding_from_msg(embedding_to_msg(np.arange(4.0), fingerprint="00ff", instruction=text))
    assert emb.instruction == text and emb.fingerprint == "00ff" and emb.vector.dtype == np.float32
    with pytest.raises(EmbeddingMessageError, match="non-finite|NaN"):
        embedding_to_msg(np.array([np.nan]), fingerprint="00", instruction="x")
    with pytest.raises(EmbeddingMessageError, match="hex"):
        embedding_to_msg(np.zeros(3), fingerprint="", instruction="x")


def test_parameter_checkers():
    from t3dp_nodes.params import ParameterValidationError, ParamSpec, as_float, as_int, check_values, topic_name

    specs = (
        ParamSpec("rate", 10.0, "[Hz]", check=as_float(lo=0.0, lo_open=True)),
        ParamSpec("n", 8, "", check=as_int(lo=1, hi=16)),
        ParamSpec("topic", "/joint_ctrl_single", "", check=topic_name(forbidden=("/joint_states",))),
    )
    assert check_values({"rate": 20}, specs) == {"rate": 20.0, "n": 8, "topic": "/joint_ctrl_single"}
    with pytest.raises(ParameterValidationError) as err:
        check_values({"rate": 0.0, "n": True, "topic": "joint_states"}, specs)
    assert "rate=0.0" in str(err.value) and "n=True" in str(err.value) and "topic='joint_states'" in str(err.value)


def test_language_logic_without_ros():
    from t3dp_nodes.language_node import LanguageLogic

    calls = []
    logic = LanguageLogic(TASK, embed=lambda t: calls.append(t) or np.ones(8), fingerprint="abc1", cache_size=1)
    assert logic.on_instruction("  " + GOOD + "\n").embedding.instruction == GOOD
    assert logic.on_instruction(GOOD).cached and len(calls) == 1
    other = TASK.format_instruction((0.25, 0.10))
    logic.on_instruction(other)
    assert not logic.on_instruction(GOOD).cached  # evicted (cache_size 1)
    res = logic.on_instruction("Pick up the pill bottle and place it at x 20 cm, y 16 cm.")  # r = 25.6 cm: fine
    assert res.embedding is not None
    res = logic.on_instruction("Pick up the pill bottle and place it at x 10 cm, y 0 cm.")
    assert res.embedding is None and "outside the feasible range" in res.error
    bad = LanguageLogic(TASK, embed=lambda t: np.array([np.nan]), fingerprint="abc1")
    assert "non-finite" in bad.on_instruction(GOOD).error


def test_language_takes_any_wording_a_slots_text_side_reads_and_refuses_what_it_cannot(tmp_path):
    """A slots bundle's text side, not the task's template, decides what the language node takes: the numbers in
    another order or wording give the template's embedding; numbers named by words it never saw name numbers, or
    read outside the range its demonstrations covered, are refused with why. Other text sides keep the template."""
    from t3dp_core.models.condition import TextConditioner, build_conditioner
    from t3dp_core.tasks import InstructionError
    from t3dp_nodes.language_node import LanguageLogic

    def TEMPLATE_ONLY_ERROR(text: str) -> str:  # noqa: N802
        with pytest.raises(InstructionError) as info:
            TASK.parse_instruction(text)
        return str(info.value)

    train = TASK.splits()["train"]
    build_conditioner("slots").fit_readout([TASK.format_instruction(s) for s in train], train)[0].save(tmp_path / "text")
    embedder = build_embedder(str(tmp_path / "text"))
    assert embedder.check is not None
    logic = LanguageLogic(TASK, embed=embedder.embed, fingerprint=embedder.fingerprint, check=embedder.check)
    swapped = logic.on_instruction(TASK.format_instruction((0.31, -0.04), phrasing="swapped"))
    np.testing.assert_allclose(swapped.embedding.vector, logic.on_instruction(GOOD).embedding.vector, atol=1e-5)
    assert logic.on_instruction("pill bottle to x 31, y -4").embedding is not None
    res = logic.on_instruction("Place the pill bottle with x at 31 cm and y at -4 cm.")
    assert res.embedding is None and "named by 'at', 'at'" in res.error
    res = logic.on_instruction("Pick up the stapler and place it at x 31 cm, y -4 cm.")  # another task's object
    assert res.embedding is None and "does not name the pill bottle" in res.error
    # what the template's parse refuses, this path refuses too: an infeasible place, another unit, the placeholder
    res = logic.on_instruction("Pick up the pill bottle and place it at x 60 cm, y -4 cm.")
    assert res.embedding is None and "x = 60 cm is outside the feasible range 20 .. 34 cm" in res.error
    res = logic.on_instruction("Pick up the pill bottle and place it at x 34 cm, y 16 cm.")  # in the box, out of reach
    assert res.embedding is None and "37.6 cm from the base axis; the arm reaches 36 cm" in res.error
    assert "the arm reaches" in TEMPLATE_ONLY_ERROR("Pick up the pill bottle and place it at x 34 cm, y 16 cm.")
    res = logic.on_instruction("pill bottle to x 25 mm, y 5 mm")
    assert res.embedding is None and "x 25 is followed by 'mm': give the numbers in cm" in res.error
    res = logic.on_instruction("Pick up the pill bottle and place it at x [MASK] cm, y 31 cm.")
    assert res.embedding is None and "holds '[MASK]'" in res.error
    res = logic.on_instruction("Pick up the stapler next to the pill bottle and place it at x 31 cm, y -4 cm.")
    assert res.embedding is None and "names the stapler, another task's object" in res.error
    conditioner = TextConditioner.load(tmp_path / "text")  # the read-out's own range check, without the task's
    with pytest.raises(InstructionError, match="x = 60.0 cm is outside the range the demonstrations covered"):
        conditioner.check_instruction("Pick up the pill bottle and place it at x 60 cm, y -4 cm.")
    template_only = LanguageLogic(TASK, embed=lambda t: np.ones(4), fingerprint="abc1")
    assert "does not follow the template" in template_only.on_instruction("pill bottle to x 31, y -4").error


def test_perception_logic_pairs_the_state_at_or_before_the_cloud_as_the_dataset_does(scene):
    from t3dp_core.pointcloud import CloudPreprocessor
    from t3dp_core.deploy.perception import PerceptionLogic, StaleStateError

    logic = PerceptionLogic(CloudPreprocessor(calibration=twin_calibration()), max_state_age_ms=50.0)
    with pytest.raises(StaleStateError, match="no joint state received yet"):
        logic.pair(T_CLOUD)
    for dt_ms in (-80, -30, 10, 60):
        logic.on_joint_state(HOME + dt_ms, T_CLOUD + dt_ms * 1_000_000)
    t, q = logic.pair(T_CLOUD)
    assert t == T_CLOUD - 30_000_000 and q[0] == HOME[0] - 30  # the newest at or before it, not the one 10 ms after
    strict = PerceptionLogic(CloudPreprocessor(calibration=twin_calibration()), max_state_age_ms=20.0)
    for dt_ms in (-80, 10, 60):
        strict.on_joint_state(HOME + dt_ms, T_CLOUD + dt_ms * 1_000_000)
    assert strict.pair(T_CLOUD)[0] == T_CLOUD + 10_000_000  # none before within the window: the first after
    same = PerceptionLogic(CloudPreprocessor(calibration=twin_calibration()), max_state_age_ms=50.0)
    for dt_ms in (-20, 0, 20):
        same.on_joint_state(HOME + dt_ms, T_CLOUD + dt_ms * 1_000_000)
    assert same.pair(T_CLOUD)[0] == T_CLOUD  # the same stamp: the twin's (and the demonstrations') pairing
    with pytest.raises(StaleStateError, match="nearest is 120 ms after"):
        logic.pair(T_CLOUD - 200_000_000)
    buf = scene_cloud(twin_calibration(), stamp_ns=T_CLOUD)
    res = logic.on_cloud(buf)
    assert res.observation is not None and res.observation.points.shape == (512, 3)


def test_perception_takes_clouds_at_most_at_max_rate_hz_by_their_stamps():
    """A 30 fps camera gives the 10 Hz policy every third cloud (stamp jitter included), a 10 Hz source every cloud;
    a duplicate stamp is turned away, a backwards stamp restarts; 0 takes everything."""
    from t3dp_core.pointcloud import CloudPreprocessor
    from t3dp_core.deploy.perception import DEFAULT_MAX_RATE_HZ, PerceptionLogic

    def logic(rate: float) -> PerceptionLogic:
        return PerceptionLogic(CloudPreprocessor(calibration=twin_calibration()), max_rate_hz=rate)

    assert DEFAULT_MAX_RATE_HZ == 10.0
    rng = np.random.default_rng(0)
    camera = [T_CLOUD + int(k * 1e9 / 30 + rng.uniform(-3e6, 3e6)) for k in range(30)]  # 1 s of a 30 fps camera
    ten = logic(10.0)
    taken = [k for k, t in enumerate(camera) if ten.admit(t)]
    assert taken == list(range(0, 30, 3)) and ten.throttled == 20
    twin = logic(10.0)
    assert all(twin.admit(T_CLOUD + k * 100_000_000) for k in range(10)) and twin.throttled == 0
    assert not twin.admit(T_CLOUD + 9 * 100_000_000)  # the same stamp again
    assert twin.admit(T_CLOUD) and twin.admit(T_CLOUD + 100_000_000)  # time went backwards: counts from there
    every = logic(0.0)
    assert all(every.admit(t) for t in camera) and every.throttled == 0
    with pytest.raises(ValueError, match="max_rate_hz"):
        logic(-1.0)


def test_the_perception_node_publishes_observations_at_max_rate_hz(perception, scene):
    """Clouds stamped 33 ms apart (a 30 fps camera): observations for the first and the fourth only, the others
    counted as throttled (not as replaced: they never reach the worker)."""
    rig = perception
    assert rig.node.values["max_rate_hz"] == 10.0
    stamps = [T_CLOUD + k * 33_333_333 for k in range(4)]
    for t in stamps:
        rig.send_state(stamp_ns=t)
        rig.send_cloud(cloud_msg(scene, stamp_ns=t))
        rig.h.spin_for(0.3)
    rig.h.spin_until(lambda: len(rig.obs) >= 2, what="two observations")
    rig.h.spin_for(0.3)
    assert [observation_from_msg(m).stamp_ns for m in rig.obs] == [stamps[0], stamps[3]]
    assert rig.node.cloud_stats() == {"throttled_clouds": 2, "replaced_clouds": 0}


def test_an_unpaired_cloud_is_freed_as_soon_as_its_result_is_dropped(scene):
    """A cloud with no joint state near its stamp (every twin episode reset: the clock skips 2 s) gives a result
    whose problem must not carry a traceback: its frames link back to the caller's, which holds the result, and
    that cycle kept each unpaired 6 MB cloud alive until the cyclic garbage collector ran (perception's RSS swung
    by ~100 MB in a twin run with resets, flat without them)."""
    import gc
    import weakref

    from t3dp_core.pointcloud import CloudPreprocessor
    from t3dp_core.deploy.perception import PerceptionLogic, StaleStateError

    logic = PerceptionLogic(CloudPreprocessor(calibration=twin_calibration()))
    logic.on_joint_state(HOME, T_CLOUD + 2_000_000_000)

    def process() -> weakref.ref:  # as the node's worker: its frame holds the result
        buf = scene_cloud(twin_calibration(), stamp_ns=T_CLOUD)
        result = logic.on_cloud(buf)
        assert result.observation is None and isinstance(result.state_problem, StaleStateError)
        assert "nearest is 2000 ms after" in str(result.state_problem)
        return weakref.ref(buf)

    enabled = gc.isenabled()
    gc.disable()
    try:
        assert process()() is None  # freed by reference counting, without a collection
    finally:
        if enabled:
            gc.enable()


def test_language_logs_what_a_readable_text_side_read_when_it_accepts_an_instruction(ctx):
    """The readout variant's text side says what it read (its predicted outcome); the node logs it with the
    acceptance, so an operator sees "x 31 cm" read as 31.0 before the arm moves."""
    fake = Embedder(embed=lambda text: np.ones(4, np.float32), fingerprint="0123", name="fake",
                    describe=lambda text: "read as the tool ending at (31.0, -4.0, 9.5) cm in base_link")
    rig = LanguageRig(ctx, fake)
    try:
        rig.pub.publish(String(data=GOOD))
        rig.h.wait_status("language", f"instruction accepted: {GOOD!r}; read as the tool ending at (31.0, -4.0, 9.5) cm")
    finally:
        rig.close()


def test_every_node_cycles_through_its_lifecycle(ctx):
    fake = Embedder(embed=lambda text: np.ones(4, np.float32), fingerprint="0123", name="fake")
    nodes = [PerceptionNode(context=ctx, parameter_overrides=[Parameter("calibration_file", value=TWIN_CALIBRATION)]),
             LanguageNode(context=ctx, embedder_factory=lambda name: fake), BridgeNode(context=ctx)]
    try:
        for node in nodes:
            for step in ("configure", "activate", "deactivate", "cleanup", "configure", "activate", "shutdown"):
                assert getattr(node, f"trigger_{step}")() == SUCCESS, f"{node.get_name()}: {step}"
    finally:
        for node in nodes:
            node.destroy_node()


def test_parameter_changes_are_checked_when_set(ctx):
    """``ros2 param set`` with an invalid value is refused at once with the reason (it used to be accepted until
    the next configure): single checks (a topic), and the config's own (the max step against the velocity limit)."""
    node = BridgeNode(context=ctx)
    try:
        res = node.set_parameters([Parameter("max_step_rad", value=5.0)])[0]
        assert not res.successful and "max_step_rad" in res.reason
        res = node.set_parameters([Parameter("command_topic", value="/joint_states")])[0]
        assert not res.successful and "joint_states" in res.reason
        assert node.get_parameter("max_step_rad").value == 0.1  # the old value stays
        assert node.set_parameters([Parameter("max_step_rad", value=0.05)])[0].successful
        assert node.get_parameter("max_step_rad").value == 0.05
    finally:
        node.destroy_node()
