"""The deployment graph: policy and twin nodes, bag replay / recording, ``t3dp up``, the ament package.

In-process rclpy on a random localhost domain (tests/conftest.py). One rclpy context per module; each test
builds its nodes, spins a SingleThreadedExecutor (what the nodes run under) in a background thread and tears everything down. Bundles are
untrained (``t3dp_nodes.bench.graph.make_untrained_bundle``): the graph's plumbing does not depend on weights.
"""

from __future__ import annotations

import ast
import configparser
import json
import os
import signal
import subprocess
import sys
import threading
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(REPO / "config" / "fastdds_shm.xml"))

import rclpy  # noqa: E402
from rclpy.lifecycle import TransitionCallbackReturn  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState, PointCloud2  # noqa: E402
from std_msgs.msg import Float32, Float32MultiArray, String  # noqa: E402
from std_srvs.srv import SetBool  # noqa: E402
from trajectory_msgs.msg import JointTrajectory  # noqa: E402

from t3dp_core import graph  # noqa: E402
from t3dp_core.bags import read_messages  # noqa: E402
from t3dp_core.calibration.defaults import TWIN_CALIBRATION_FILE  # noqa: E402
from t3dp_core.kinematics.piper import READY_Q  # noqa: E402
from t3dp_core.robot import JOINT_NAMES, POSITION_LOWER, POSITION_UPPER  # noqa: E402
from t3dp_nodes import qos  # noqa: E402
from t3dp_nodes.bag_tools import BagPlayer, BagRecorder  # noqa: E402
from t3dp_nodes.bench.graph import make_untrained_bundle, write_twin_bag  # noqa: E402
from t3dp_nodes.runner import make_executor  # noqa: E402
from t3dp_nodes.bridge_node import BridgeNode  # noqa: E402
from t3dp_nodes.codecs import (  # noqa: E402
    cdr_stamp_ns,
    chunk_to_msg,
    embedding_to_msg,
    observation_to_msg,
    restamp_cdr,
    stamp_to_ns,
)
from t3dp_nodes.language_node import LanguageNode  # noqa: E402
from t3dp_nodes.perception_node import Observation, PerceptionNode  # noqa: E402
from t3dp_nodes.policy_node import PolicyNode  # noqa: E402
from t3dp_nodes.status import parse_status  # noqa: E402

pytestmark = [pytest.mark.timeout(90), pytest.mark.usefixtures("torch_one_thread")]

SUCCESS = TransitionCallbackReturn.SUCCESS
CLOUD_TOPIC = "/camera/camera/depth/color/points"
READY = np.r_[np.asarray(READY_Q[:6]), 0.07]
REACH = "Move the gripper to x 30 cm, y 0 cm, z 6 cm."


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    """Untrained tiny bundles: ``none`` (no language) and ``global`` (MiniLM + untrained LoRA, 32-d)."""
    root = tmp_path_factory.mktemp("bundles")
    return {
        "none": make_untrained_bundle(root / "none", task="reach", variant="none", down_dims=(16, 32)),
        "global": make_untrained_bundle(root / "global", task="reach", variant="global", down_dims=(16, 32), proj_dim=32),
    }


@pytest.fixture(scope="module")
def twin_bag(tmp_path_factory):
    """20 twin frames of the reach scene (clouds at 31.25 Hz, joint states at 125 Hz) + the instruction."""
    return write_twin_bag(tmp_path_factory.mktemp("bag") / "reach", task="reach", frames=20)


class Graph:
    """Nodes under test + a probe node, spun by one SingleThreadedExecutor in a background thread."""

    def __init__(self, ctx, *nodes) -> None:
        self.ctx = ctx
        self.probe = rclpy.create_node(f"probe_{os.getpid()}_{time.monotonic_ns()}", context=ctx)
        self.nodes = list(nodes)
        self.executor = make_executor(1, context=ctx)
        for n in (self.probe, *self.nodes):
            self.executor.add_node(n)
        self.lock = threading.Lock()
        self.status: list[str] = []
        self.subscribe(String, "/t3dp/status", qos.STATUS, into=self.status)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def subscribe(self, msg_type, topic: str, profile, *, into: list | None = None) -> list:
        box = [] if into is None else into

        def cb(msg) -> None:
            with self.lock:
                box.append(msg)

        self.probe.create_subscription(msg_type, topic, cb, profile)
        return box

    def publisher(self, msg_type, topic: str, profile):
        pub = self.probe.create_publisher(msg_type, topic, profile)
        wait_until(lambda: pub.get_subscription_count() > 0, what=f"a subscriber on {topic}")
        return pub

    def status_of(self, node: str) -> list:
        with self.lock:
            lines = list(self.status)
        return [parse_status(s.data) for s in lines if s.data.startswith(node + ":")]

    def wait_status(self, node: str, contains: str, *, timeout: float = 10.0):
        def found():
            return [s for s in self.status_of(node) if contains in s.reason]

        wait_until(lambda: bool(found()), timeout=timeout, what=f"a {node} status containing {contains!r}")
        return found()[-1]

    def enable_bridge(self) -> None:
        client = self.probe.create_client(SetBool, "/t3dp/enable")
        assert client.wait_for_service(timeout_sec=5.0)
        future = client.call_async(SetBool.Request(data=True))
        wait_until(future.done, what="the /t3dp/enable response")
        assert future.result().success, future.result().message

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=5.0)
        self.thread.join(timeout=5.0)
        for n in (*self.nodes, self.probe):
            n.destroy_node()


def wait_until(pred: Callable[[], bool], *, timeout: float = 10.0, what: str = "condition") -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.01)
    if not pred():
        raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def configure_activate(*nodes) -> None:
    for node in nodes:
        assert node.trigger_configure() == SUCCESS, node.get_name()
        assert node.trigger_activate() == SUCCESS, node.get_name()


def policy_node(ctx, bundle: Path, **params) -> PolicyNode:
    over = [Parameter("bundle", value=str(bundle))] + [Parameter(k, value=v) for k, v in params.items()]
    node = PolicyNode(context=ctx, parameter_overrides=over)
    return node


def observation(stamp_ns: int, *, seed: int = 0) -> Float32MultiArray:
    rng = np.random.default_rng(seed)
    pts = (rng.uniform(-0.1, 0.1, (512, 3)) + [0.3, 0.0, 0.05]).astype(np.float32)
    return observation_to_msg(Observation(points=pts, state=READY, stamp_ns=stamp_ns, state_stamp_ns=stamp_ns))


def now_ns(node) -> int:
    return int(node.get_clock().now().nanoseconds)


# ------------------------------------------------------------------------------------------------ replay
def test_bag_replay_through_perception_policy_and_bridge(ctx, bundles, twin_bag, tmp_path):
    # generous time limits: on 2 busy cores, processing a cloud can lag its stamp by a few hundred ms
    perception = PerceptionNode(context=ctx, parameter_overrides=[Parameter("max_state_age_ms", value=300.0),
                                                                  Parameter("calibration_file", value=str(TWIN_CALIBRATION_FILE))])
    policy = policy_node(ctx, bundles["none"], max_observation_age_ms=3000.0, replan_every=1)
    bridge = BridgeNode(context=ctx)
    configure_activate(perception, policy, bridge)
    g = Graph(ctx, perception, policy, bridge)
    try:
        cloud_stamps: list[int] = []  # raw subscription: the stamp is read off the CDR bytes, no deserialisation
        # reliable and deep: the player publishes reliable, so the probe sees every cloud's stamp even under load
        g.probe.create_subscription(PointCloud2, CLOUD_TOPIC, lambda raw: cloud_stamps.append(cdr_stamp_ns(raw)),
                                    qos.profile(graph.Qos("reliable", 100)), raw=True)
        points = g.subscribe(PointCloud2, "/t3dp/points", qos.SENSOR_DATA)
        chunks = g.subscribe(JointTrajectory, "/t3dp/action_chunk", qos.ACTION_CHUNK)
        commands = g.subscribe(JointState, "/joint_ctrl_single", qos.JOINT_COMMAND)
        on_joint_states = g.subscribe(JointState, "/joint_states", qos.JOINT_STATES)
        latency = g.subscribe(Float32, "/t3dp/policy_latency_ms", 10)
        g.enable_bridge()
        recorder = BagRecorder(g.probe, tmp_path / "rec", topics=["/t3dp/action_chunk", "/joint_ctrl_single"])
        player_node = rclpy.create_node("player", context=ctx)
        try:
            # the bag at half speed (~1.3 s a loop), replayed until the bridge has commanded: on two loaded cores the
            # chain cloud -> perception -> policy -> bridge may take seconds to warm up, and the bridge commands
            # only while the joint states are fresh (a positive signal, not a fixed number of loops)
            player = BagPlayer(player_node, twin_bag, rate=0.5, loops=1, restamp=True, topics=[CLOUD_TOPIC, "/joint_states_single"])
            assert player.wait_for_subscribers(5.0)
            for _ in range(12):
                stats = player.play()
                assert stats.published[CLOUD_TOPIC] == 20
                with g.lock:
                    if len(chunks) >= 3 and len(commands) >= 2:
                        break
        finally:
            player_node.destroy_node()
        wait_until(lambda: len(chunks) >= 3 and len(commands) >= 2, what="chunks and bridge commands")
        time.sleep(0.5)
        recorder.close()
        with g.lock:
            stamps = set(cloud_stamps)
            got = list(chunks)
            cmds = list(commands)
        assert len(stamps) >= 10 and points  # the raw CDR bytes went out and perception decoded them
        assert points[0].header.frame_id == "base_link" and stamp_to_ns(points[0].header.stamp) in stamps
        for msg in got:
            assert len(msg.points) == 16 and tuple(msg.joint_names) == JOINT_NAMES
            assert stamp_to_ns(msg.header.stamp) in stamps  # stamp = the cloud's (restamped) stamp
            assert msg.header.frame_id == "base_link"
            t = [p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in msg.points]
            np.testing.assert_allclose(t, np.arange(16) * 0.1, atol=1e-9)
        for msg in cmds:
            q = np.array(msg.position)
            assert tuple(msg.name) == JOINT_NAMES
            assert np.all(np.isfinite(q)) and np.all(q >= POSITION_LOWER) and np.all(q <= POSITION_UPPER)
        assert not on_joint_states and not g.probe.get_publishers_info_by_topic("/joint_states")
        assert latency and all(m.data > 0 for m in latency)
        stats_p = policy.stats()
        assert stats_p["chunks"] == len(got) and stats_p["non_finite"] == 0
        # the recorder wrote the raw bytes it received: they decode to the same chunks
        recorded = [m for topic, _, m in read_messages(tmp_path / "rec", topics=("/t3dp/action_chunk",))]
        assert recorder.counts["/t3dp/action_chunk"] == len(recorded) > 0
        assert list(recorded[0].joint_names) == list(JOINT_NAMES) and len(recorded[0].points) == 16
    finally:
        g.close()


def test_restamp_patches_only_the_header_stamp():
    from t3dp_core.bags.io import TYPESTORE

    T = TYPESTORE.types
    msg = T["sensor_msgs/msg/JointState"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=3, nanosec=5), frame_id="x"),
        name=["joint1"], position=np.array([0.5]), velocity=np.zeros(0), effort=np.zeros(0))
    raw = TYPESTORE.serialize_cdr(msg, msg.__msgtype__)
    assert cdr_stamp_ns(raw) == 3_000_000_005
    back = TYPESTORE.deserialize_cdr(restamp_cdr(raw, 1_700_000_000_123_456_789), msg.__msgtype__)
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == (1_700_000_000, 123_456_789)
    assert back.header.frame_id == "x" and list(back.name) == ["joint1"] and back.position[0] == 0.5


# ------------------------------------------------------------------------------------------------ policy
def test_policy_refuses_a_foreign_embedding_and_accepts_the_bundles_own(ctx, bundles):
    policy = policy_node(ctx, bundles["global"])
    language = LanguageNode(context=ctx, parameter_overrides=[
        Parameter("text_encoder", value=str(bundles["global"])), Parameter("task", value="reach")])
    configure_activate(policy, language)
    g = Graph(ctx, policy, language)
    try:
        chunks = g.subscribe(JointTrajectory, "/t3dp/action_chunk", qos.ACTION_CHUNK)
        emb_pub = g.publisher(Float32MultiArray, "/t3dp/instruction_embedding", qos.LATCHED)
        obs_pub = g.publisher(Float32MultiArray, "/t3dp/observation", qos.OBSERVATION)
        foreign = "0123456789abcdef"  # e.g. the LoRA-free MiniLM encoder or another bundle
        emb_pub.publish(embedding_to_msg(np.ones(32, np.float32), fingerprint=foreign, instruction=REACH))
        line = g.wait_status("policy", "embedding refused")
        assert foreign in line.reason and policy.bundle.fingerprint in line.reason and line.level.value == "error"
        for k in range(3):
            obs_pub.publish(observation(now_ns(g.probe), seed=k))
            time.sleep(0.05)
        g.wait_status("policy", "waiting for an instruction embedding")
        time.sleep(0.3)
        assert not chunks and policy.stats()["refused_embeddings"] == 1
        # the language node with the bundle's text side gives an embedding the policy accepts
        instr = g.publisher(String, "/t3dp/instruction", qos.LATCHED)
        instr.publish(String(data=REACH))
        g.wait_status("policy", "embedding accepted")
        obs_pub.publish(observation(now_ns(g.probe)))
        wait_until(lambda: chunks, what="a chunk after the bundle's own embedding")
        assert policy.logic.embedding.fingerprint == policy.bundle.fingerprint
        # an instruction rejected later withdraws it: the next observation gets a hold chunk (its own state)
        from t3dp_nodes.codecs import rejection_to_msg

        emb_pub.publish(rejection_to_msg("outside the feasible range", instruction="x 90 cm"))
        g.wait_status("policy", "holding the arm")
        n = len(chunks)
        obs_pub.publish(observation(now_ns(g.probe), seed=7))
        wait_until(lambda: len(chunks) > n, what="a hold chunk")
        held = np.array([p.positions for p in chunks[-1].points])
        np.testing.assert_allclose(held, np.repeat(READY[None], 16, axis=0), atol=1e-6)
    finally:
        g.close()


def test_policy_refuses_stale_observations(ctx, bundles):
    policy = policy_node(ctx, bundles["none"], max_observation_age_ms=200.0)
    configure_activate(policy)
    g = Graph(ctx, policy)
    try:
        chunks = g.subscribe(JointTrajectory, "/t3dp/action_chunk", qos.ACTION_CHUNK)
        obs_pub = g.publisher(Float32MultiArray, "/t3dp/observation", qos.OBSERVATION)
        obs_pub.publish(observation(now_ns(g.probe) - 2_000_000_000))
        line = g.wait_status("policy", "observation stale")
        assert "limit 200 ms" in line.reason
        time.sleep(0.3)
        assert not chunks and policy.stats()["stale"] == 1
        fresh = now_ns(g.probe)
        obs_pub.publish(observation(fresh))
        wait_until(lambda: chunks, what="a chunk for a fresh observation")
        assert stamp_to_ns(chunks[-1].header.stamp) == fresh
    finally:
        g.close()


def test_policy_never_publishes_a_nan_chunk(ctx, bundles):
    policy = policy_node(ctx, bundles["none"])
    configure_activate(policy)
    policy.bundle.predict = lambda history, condition, *, seed=None: np.full((16, 7), np.nan)
    g = Graph(ctx, policy)
    try:
        chunks = g.subscribe(JointTrajectory, "/t3dp/action_chunk", qos.ACTION_CHUNK)
        obs_pub = g.publisher(Float32MultiArray, "/t3dp/observation", qos.OBSERVATION)
        obs_pub.publish(observation(now_ns(g.probe)))
        line = g.wait_status("policy", "NaN")
        assert line.level.value == "error" and "not published" in line.reason
        time.sleep(0.3)
        assert not chunks and policy.stats()["non_finite"] == 1
    finally:
        g.close()


def slow_down(policy: PolicyNode, delay_s: float) -> threading.Event:
    """Make every chunk of ``policy`` take ``delay_s`` longer; the event is set when the first one starts."""
    real, started = policy.bundle.predict, threading.Event()

    def slow(history, condition, *, seed=None):
        started.set()
        time.sleep(delay_s)
        return real(history, condition, seed=seed)

    policy.bundle.predict = slow
    return started


def test_policy_skips_when_busy_and_the_newest_observation_wins(ctx, bundles):
    policy = policy_node(ctx, bundles["none"], max_observation_age_ms=0.0)
    configure_activate(policy)
    slow_down(policy, 0.25)
    g = Graph(ctx, policy)
    try:
        chunks = g.subscribe(JointTrajectory, "/t3dp/action_chunk", qos.ACTION_CHUNK)
        obs_pub = g.publisher(Float32MultiArray, "/t3dp/observation", qos.OBSERVATION)
        stamps = [10**9 * (k + 1) for k in range(12)]
        for k, s in enumerate(stamps):
            obs_pub.publish(observation(s, seed=k))
            time.sleep(0.03)  # 33 Hz: the subscriptions keep flowing while a chunk is computed
        wait_until(lambda: chunks and stamp_to_ns(chunks[-1].header.stamp) == stamps[-1], what="the newest chunk")
        time.sleep(0.4)
        st = policy.stats()
        assert st["received"] == 12 and st["skipped"] > 0 and st["chunks"] + st["skipped"] == 12
        assert len(chunks) == st["chunks"] < 12
        got = [stamp_to_ns(c.header.stamp) for c in chunks]
        assert got == sorted(got)
    finally:
        g.close()


def test_deactivating_the_policy_mid_chunk_sends_nothing_and_ends_its_worker(ctx, bundles):
    """Deactivation is how an operator stops the policy: a chunk still being computed is not published, and
    the inference thread is gone when the transition returns (also destroy_node without a transition)."""
    policy = policy_node(ctx, bundles["none"], max_observation_age_ms=0.0)
    configure_activate(policy)
    started = slow_down(policy, 0.5)
    g = Graph(ctx, policy)
    try:
        chunks = g.subscribe(JointTrajectory, "/t3dp/action_chunk", qos.ACTION_CHUNK)
        obs_pub = g.publisher(Float32MultiArray, "/t3dp/observation", qos.OBSERVATION)
        obs_pub.publish(observation(10**9))
        assert started.wait(5.0)
        assert policy.trigger_deactivate() == SUCCESS
        assert not [t for t in threading.enumerate() if t.name == "t3dp-policy"]
        time.sleep(0.3)
        assert chunks == [] and policy.stats()["chunks"] == 0
        assert policy.trigger_activate() == SUCCESS  # a new worker; destroy_node (in close) stops it
    finally:
        g.close()
    assert not [t for t in threading.enumerate() if t.name == "t3dp-policy"]


# ------------------------------------------------------------------------------------------------ twin
def test_twin_closed_loop_with_the_bridge(ctx):
    from t3dp_nodes.twin_node import TwinNode

    twin = TwinNode(context=ctx, parameter_overrides=[
        Parameter("task", value="reach"), Parameter("instruction", value=REACH), Parameter("episode_s", value=2.5)])
    bridge = BridgeNode(context=ctx, parameter_overrides=[Parameter("use_sim_time", value=True)])
    configure_activate(bridge)
    g = Graph(ctx, twin, bridge)
    try:
        states = g.subscribe(JointState, "/joint_states_single", qos.JOINT_STATES)
        clouds = g.subscribe(PointCloud2, CLOUD_TOPIC, qos.SENSOR_DATA)
        on_joint_states = g.subscribe(JointState, "/joint_states", qos.JOINT_STATES)
        wait_until(lambda: len(states) >= 10 and clouds, what="twin joint states and a cloud")
        assert clouds[-1].header.frame_id == "camera_depth_optical_frame" and clouds[-1].point_step == 20
        with g.lock:
            q_hold = np.array(states[-1].position)
        np.testing.assert_allclose(q_hold[:6], READY[:6], atol=0.02)  # no command: the arm holds the ready pose
        g.enable_bridge()
        wait_until(lambda: bridge.logic.measured is not None, what="the bridge to see joint states")
        target = READY.copy()
        target[0] += 0.4
        chunk = chunk_to_msg(np.tile(target, (16, 1)), stamp_ns=twin.sim_time_ns, period_s=0.1)
        pub = g.publisher(JointTrajectory, "/t3dp/action_chunk", qos.ACTION_CHUNK)
        pub.publish(chunk)

        def joint1() -> float:
            with g.lock:
                return float(states[-1].position[0])

        wait_until(lambda: joint1() > READY[0] + 0.3, timeout=10.0, what="joint1 to move toward the command")
        assert joint1() <= target[0] + 0.02
        line = g.wait_status("twin", "episode 1/1 done", timeout=60.0)  # a correctness check: slow rendering on a loaded CI box must not fail it
        assert "final error" in line.reason and twin.results and twin.results[0].commands > 0
        assert np.isfinite(twin.results[0].final_error_m)
        assert not on_joint_states
        def graph() -> tuple[dict, dict]:
            return (dict(g.probe.get_subscriber_names_and_types_by_node("twin", "/")),
                    dict(g.probe.get_publisher_names_and_types_by_node("twin", "/")))

        # Graph discovery is asynchronous: wait for the twin's endpoints before checking what is absent.
        wait_until(lambda: "/joint_ctrl_single" in graph()[0] and {"/joint_states_single", "/clock"} <= set(graph()[1]),
                   timeout=10.0, what="the twin's endpoints in the graph")
        subs, pubs = graph()
        assert "/joint_states" not in subs and "/joint_states" not in pubs
    finally:
        g.close()


@pytest.mark.parametrize("end_on_success", [True, False])
def test_a_twin_episode_ends_once_success_held_as_the_evaluators_do(ctx, monkeypatch, end_on_success):
    """The twin node's protocol is the evaluator's: success held SETTLE_STEPS control periods ends the episode
    (as an operator stops the arm), so the policy acting on cannot undo a finished placement; off, it runs
    episode_s."""
    from t3dp_nodes.twin_node import TwinNode
    from t3dp_sim import env as twin_env

    monkeypatch.setattr(twin_env.TwinEnv, "success", lambda self: True)  # the task is done from the first tick
    twin = TwinNode(context=ctx, parameter_overrides=[
        Parameter("task", value="reach"), Parameter("instruction", value=REACH), Parameter("episode_s", value=1.0),
        Parameter("real_time_factor", value=0.0), Parameter("end_on_success", value=end_on_success)])
    try:
        wait_until(lambda: twin.finished, timeout=60.0, what="the twin's episode to end")
        (result,) = twin.results
        assert result.success
        assert result.duration_s == pytest.approx(twin_env.SETTLE_STEPS * 0.1 if end_on_success else 1.0)
    finally:
        twin.stop()
        twin.destroy_node()


def test_a_twin_episode_reset_skips_more_sim_time_than_any_plan_of_the_episode_before_lasts(ctx):
    """Back-to-back twin episodes: the reset puts the arm and the object back at once, so the clock must move on by
    more than a chunk stays executable (the bridge's chunk_timeout_ms) and a chunk's horizon (the planner's
    consistency guide), or the bridge goes on with the old episode's chunk from the teleported arm and the
    planner's first chunk sees two scenes (the second and third of three episodes failed, 21 cm off). Each
    episode's time line is otherwise one joint-state tick per step."""
    from t3dp_core.deploy.bridge import BridgeConfig
    from t3dp_nodes.twin_node import TwinNode

    twin = TwinNode(context=ctx, parameter_overrides=[
        Parameter("task", value="reach"), Parameter("instruction", value=REACH), Parameter("episode_s", value=0.3),
        Parameter("episodes", value=2), Parameter("real_time_factor", value=0.0), Parameter("end_on_success", value=False)])
    g = Graph(ctx, twin)
    try:
        states = g.subscribe(JointState, "/joint_states_single", qos.JOINT_STATES)
        wait_until(lambda: twin.finished, timeout=60.0, what="the twin's two episodes")
        time.sleep(0.5)
        with g.lock:
            stamps = np.array([stamp_to_ns(m.header.stamp) for m in states])
    finally:
        g.close()
    gaps = np.diff(stamps) / 1e9
    pause = float(twin.values["reset_pause_s"])
    bridge = BridgeConfig()
    assert pause > bridge.chunk_timeout_ms / 1e3 and pause > bridge.chunk_length / bridge.control_rate_hz
    assert len(twin.results) == 2 and np.all(gaps > 0)
    big = np.flatnonzero(gaps > 0.1)
    assert big.size == 1 and gaps[big[0]] == pytest.approx(pause + 0.02, abs=1e-6)  # the reset, once
    np.testing.assert_allclose(np.delete(gaps, big), 0.02, atol=1e-6)


def test_a_twin_start_puts_the_object_there_and_a_bad_one_is_refused_by_name(ctx):
    """``start`` (the evaluator's start configurations, used by ``t3dp demo``): the object begins where it says."""
    from t3dp_nodes.twin_node import TwinNode, TwinNodeError

    twin = TwinNode(context=ctx, parameter_overrides=[
        Parameter("task", value="move_pill_bottle"), Parameter("start", value="0.28,-0.16,0.2"),
        Parameter("real_time_factor", value=0.0), Parameter("episodes", value=1), Parameter("episode_s", value=0.2)])
    try:
        wait_until(lambda: twin.finished, timeout=60.0, what="the twin's episode to end")
        xy = twin._env.object_pose()[:2]
        np.testing.assert_allclose(xy, [0.28, -0.16], atol=0.01)
    finally:
        twin.stop()
        twin.destroy_node()
    for bad, why in (("0.28,-0.16", "3 finite values"), ("a,b,c", "not comma-separated numbers")):
        with pytest.raises(TwinNodeError, match=why):
            TwinNode(context=ctx, parameter_overrides=[Parameter("task", value="move_pill_bottle"), Parameter("start", value=bad),
                                                       Parameter("autostart", value=False)])
    with pytest.raises(TwinNodeError, match="no object"):
        TwinNode(context=ctx, parameter_overrides=[Parameter("task", value="reach"), Parameter("start", value="0.3,0,0"),
                                                   Parameter("autostart", value=False)])


def test_a_ctrl_c_inside_the_sim_threads_start_still_stops_the_twin_cleanly(ctx):
    """Ctrl-C can land inside ``Thread.start()``: ``stop()`` (from ``main()``'s cleanup) then meets a thread not
    started, or still starting; it must return without raising (an exit 1 on Ctrl-C) and stop one that does start."""
    from t3dp_nodes.twin_node import TwinNode

    twin = TwinNode(context=ctx, parameter_overrides=[Parameter("task", value="move_pill_bottle"),
                                                      Parameter("autostart", value=False)])
    try:
        twin._thread = threading.Thread(target=lambda: None)  # assigned; the interrupt came before it started
        twin.stop()
        late = threading.Thread(target=lambda: twin._stop.wait(30.0))
        twin._thread = late
        threading.Timer(0.1, late.start).start()  # launched, its start not yet acknowledged when stop() comes
        twin.stop()
        assert late.ident is not None and not late.is_alive()
    finally:
        twin.destroy_node()


#: A twin whose scene takes a second to build (the EGL context on a loaded machine): it says "building" when the
#: sim thread is inside it, and after ``main()`` returns it says which of its threads are still running.
_SLOW_TWIN = """
import sys, threading, time
from t3dp_nodes import twin_node
from t3dp_sim import env

class SlowEnv(env.TwinEnv):
    def __init__(self, *args, **kwargs):
        print("building", flush=True)
        time.sleep(1.5)
        super().__init__(*args, **kwargs)

env.TwinEnv = SlowEnv
code = twin_node.main(["--ros-args", "-r", "__node:=slow_twin", "-p", "task:=reach", "-p", "instruction:=%s"])
print("alive:", sorted(t.name for t in threading.enumerate() if t.name.startswith("t3dp")), flush=True)
sys.exit(code)
"""


def test_ctrl_c_while_the_twin_builds_its_scene_stops_its_sim_thread_and_exits_0():
    """Ctrl-C during the twin's start-up (the node is already in the ROS graph: ``ros2 launch`` or a test may
    interrupt it then) stops the sim thread before the process exits. A daemon thread left inside MuJoCo / EGL at
    interpreter exit is a SIGSEGV (exit -11)."""
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-c", _SLOW_TWIN % REACH], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        assert proc.stdout.readline().strip() == "building"
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, out
    assert "alive: []" in out and "Traceback" not in out, out


# ------------------------------------------------------------------------------------------------ t3dp up
@pytest.mark.slow
def test_t3dp_up_with_the_twin_runs_and_exits_0(bundles, tmp_path, capsys):
    """The default bring-up (a process per node) with the twin: summary from the children, logs per node."""
    from t3dp.cli import main as cli

    rrd = tmp_path / "up.rrd"
    logs = tmp_path / "logs"
    code = cli(["up", "--twin", "reach", "--bundle", str(bundles["global"]), "--duration", "7",
                "--instruction", REACH, "--rrd", str(rrd), "--log-dir", str(logs)])
    captured = capsys.readouterr()
    out = captured.out
    assert code == 0, out + captured.err[-3000:]
    assert "bridge enabled (twin)" in out
    for node in ("perception", "policy", "language", "bridge", "twin", "viz"):
        assert f"started {node} (pid " in out, node
        assert (logs / f"{node}.log").is_file() and json.loads((logs / f"{node}.0.json").read_text())["exit_code"] == 0
    assert "configured: bundle" in (logs / "policy.log").read_text()
    assert "[policy] " in captured.err  # each child's lines also reach stderr, prefixed with its node
    # the graph stops downstream first: no node saw its upstream leave
    assert "node is gone" not in captured.err, [l for l in captured.err.splitlines() if "node is gone" in l]
    assert "episode 1:" in out and "final error" in out
    policy_line = next(line for line in out.splitlines() if line.startswith("policy:"))
    assert " 0 chunks" not in policy_line and "inference p50 n/a" not in policy_line
    bridge_line = next(line for line in out.splitlines() if line.startswith("bridge:"))
    # the run ends at --duration, or earlier when the reach episode succeeds and settles first
    assert " 0 commands" not in bridge_line and ("(duration 7 s)" in bridge_line or "(twin episodes done)" in bridge_line)
    assert rrd.is_file() and rrd.stat().st_size > 1000


@pytest.mark.slow
def test_bench_graph_runs_perception_and_the_policy_as_t3dp_up_does(bundles):
    """``t3dp bench graph``: a replay at 30 Hz through a perception and a policy process; perception takes every
    third cloud (max_rate_hz 10), and every played cloud is accounted for (taken, throttled or dropped)."""
    from t3dp_nodes.bench.graph import bench_graph

    out = bench_graph(bundle=bundles["none"], frames=12, duration_s=4.0)
    assert out["processes"].startswith("player | perception | policy") and out["perception_max_rate_hz"] == 10.0
    assert (out["camera"], out["inference"]) == ("424x240", "onnx")  # the robot's depth profile and denoiser
    assert out["chunks"] >= 2 and out["p50_ms"] > 0 and out["observations"] > 0
    assert out["clouds_played"] == out["perception_clouds"] + out["throttled_clouds"] + out["dropped_clouds"], out
    # two of three turned away by stamp; a loaded machine's late, bunched clouds (or DDS overwrites) shift that a bit
    assert out["throttled_clouds"] >= 0.4 * out["clouds_played"] and out["perception_clouds"] <= 0.5 * out["clouds_played"], out


def test_the_bench_bag_carries_the_camera_profile_asked_for(tmp_path):
    """``t3dp bench graph --camera 424x240`` replays the clouds of that depth profile (2.0 MB, not 6.1 MB)."""
    from t3dp_core.bags import read_messages

    widths = {}
    for camera in ("640x480", "424x240"):
        bag = write_twin_bag(tmp_path / camera, task="reach", frames=2, joint_states_per_frame=1, camera=camera)
        widths[camera] = [m.width * m.height for _, _, m in read_messages(bag, topics=(graph.CLOUD,))]
    assert len(widths["424x240"]) == 2 and all(0.5 * 424 * 240 < n <= 424 * 240 for n in widths["424x240"]), widths
    assert all(n > 424 * 240 for n in widths["640x480"]), widths
    with pytest.raises(ValueError, match="unknown depth profile"):
        write_twin_bag(tmp_path / "bad", frames=2, camera="1280x720")


# ------------------------------------------------------------------------------------------------ config + ament
def _node_params() -> dict[str, tuple]:
    from t3dp_nodes import bridge_node, language_node, perception_node, policy_node, twin_node, viz_node

    return {m.NODE_NAME: m.PARAMS for m in (perception_node, language_node, policy_node, bridge_node, twin_node, viz_node)}


def test_params_file_covers_every_node_parameter_with_the_defaults_and_their_types():
    data = yaml.safe_load((REPO / "config" / "params.yaml").read_text())
    machine_dependent = {"calibration_file"}  # documented in the file's header
    for node, specs in _node_params().items():
        section = data[f"/**/{node}"]["ros__parameters"]
        names = {s.name for s in specs}
        assert set(section) <= names, f"{node}: unknown keys {set(section) - names}"
        for spec in specs:
            if spec.name in machine_dependent:
                continue
            assert spec.name in section, f"{node}.{spec.name} missing from config/params.yaml"
            assert type(section[spec.name]) is type(spec.default), f"{node}.{spec.name}"
            # the shipped file is the defaults, which come from the config dataclasses the twin evaluator runs with
            # (BridgeConfig, PlannerConfig, ...): a value changed here alone would make the robot differ from it
            assert section[spec.name] == spec.default, f"{node}.{spec.name}: {section[spec.name]!r} != {spec.default!r}"
            if spec.check is not None and spec.name != "bundle":  # bundle: empty until the user names one
                spec.check(section[spec.name])
    assert data["/**/bridge"]["ros__parameters"]["command_topic"] != "/joint_states"


def test_the_bridge_and_planner_parameters_take_their_ranges_from_the_config_dataclasses():
    """One definition of each range and meaning: every BridgeConfig / PlannerConfig field with a range is a node
    parameter whose check refuses what the dataclass refuses (just outside either bound), says the range in its
    descriptor, and whose description is the class docstring's entry for it."""
    import dataclasses

    from t3dp_core.config import Bounds, field_docs, field_rule
    from t3dp_core.deploy.bridge import BridgeConfig
    from t3dp_core.deploy.planner import PlannerConfig
    from t3dp_nodes import bridge_node, policy_node

    for cls, specs in ((BridgeConfig, bridge_node.PARAMS), (PlannerConfig, policy_node.PARAMS)):
        by_name = {s.name: s for s in specs}
        ruled = [f.name for f in dataclasses.fields(cls) if field_rule(cls, f.name) is not None]
        assert len(ruled) >= 9
        for name in ruled:
            spec, rule = by_name[name], field_rule(cls, name)
            assert spec.default == getattr(cls(), name)
            assert spec.description == field_docs(cls)[name] and len(spec.description) > 20, name
            assert "``" not in spec.description and ":meth:" not in spec.description, spec.description
            if isinstance(rule, Bounds):
                assert rule.describe() in spec.descriptor().additional_constraints, name
                step = 1 if isinstance(spec.default, int) else 1e-6
                outside = [v for v in ((rule.lo if rule.lo_open else rule.lo - step) if rule.lo is not None else None,
                                       rule.hi + step if rule.hi is not None else None) if v is not None and v not in rule.special]
            else:
                outside = ["no such choice"]
            if isinstance(rule, Bounds) and isinstance(spec.default, float):
                outside += [float("nan"), float("inf")]  # a NaN or infinite timeout would switch a watchdog off
            for value in outside:
                with pytest.raises(ValueError):
                    spec.check(value)
                with pytest.raises(ValueError, match=name):
                    cls(**{name: value})


PKG = REPO / "ros2_ws" / "src" / "t3dp_ros"


def _console_scripts() -> dict[str, str]:
    tree = ast.parse((PKG / "setup.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.keyword) and node.arg == "entry_points":
            entry = ast.literal_eval(node.value)
            return dict(s.replace(" ", "").split("=", 1) for s in entry["console_scripts"])
    raise AssertionError("setup.py has no entry_points")


def test_ament_package_is_consistent():
    import importlib

    root = ET.parse(PKG / "package.xml").getroot()
    assert root.tag == "package" and root.get("format") == "3"
    assert root.findtext("name") == "t3dp_ros"
    assert root.find("export").findtext("build_type") == "ament_python"
    deps = {e.text for e in root if e.tag in ("exec_depend", "depend")}
    assert {"rclpy", "sensor_msgs", "std_msgs", "std_srvs", "trajectory_msgs", "rosgraph_msgs", "launch", "launch_ros"} <= deps
    assert (PKG / "resource" / "t3dp_ros").is_file() and (PKG / "t3dp_ros" / "__init__.py").is_file()
    cfg = configparser.ConfigParser()
    cfg.read(PKG / "setup.cfg")
    assert cfg["develop"]["script_dir"] == "$base/lib/t3dp_ros" and cfg["install"]["install_scripts"] == "$base/lib/t3dp_ros"
    setup_src = (PKG / "setup.py").read_text()
    for needed in ("resource/t3dp_ros", "package.xml", "launch/t3dp.launch.py", "config/params.yaml"):
        assert needed in setup_src
    scripts = _console_scripts()
    assert set(scripts) == {"perception", "language", "policy", "bridge", "twin", "viz"}
    for name, target in scripts.items():
        module, func = target.split(":")
        assert module.startswith("t3dp_nodes.") and func == "main"
        assert callable(getattr(importlib.import_module(module), func)), target
    # the package holds the params file itself (a copied package builds); config/params.yaml links to it
    params = PKG / "config" / "params.yaml"
    assert params.is_file() and not params.is_symlink()
    assert (REPO / "config" / "params.yaml").resolve() == params.resolve()
    # the launch file only starts those scripts with the params file (+ tf2_ros's static publisher for camera_tf)
    launch = ast.parse((PKG / "launch" / "t3dp.launch.py").read_text())
    nodes, strings = [], []
    for node in ast.walk(launch):
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "Node":
            kw = {k.arg: k.value for k in node.keywords}
            nodes.append((ast.literal_eval(kw["package"]), ast.literal_eval(kw["executable"])))
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            strings.append(node.value)
    ours = {e for p, e in nodes if p == "t3dp_ros"}
    assert ours and ours <= set(scripts)
    assert {(p, e) for p, e in nodes if p != "t3dp_ros"} == {("tf2_ros", "static_transform_publisher")}
    assert "tf2_ros" in deps
    files = [s for s in strings if s.endswith((".yaml", ".yml", ".py", ".xml", ".json"))]
    assert files == ["params.yaml"], files


def test_policy_replans_every_n_action_steps_like_dp3(bundles):
    """Observations every control period; a chunk only every 8 (the bridge executes 8 points of each)."""
    from t3dp_core.bundle import PolicyBundle
    from t3dp_nodes.codecs import observation_from_msg
    from t3dp_core.deploy.planner import PlannerConfig, PolicyLogic

    def obs(stamp_ns: int, seed: int = 0):
        return observation_from_msg(observation(stamp_ns, seed=seed))

    bundle = PolicyBundle.load(bundles["none"])
    period_ns = int(bundle.control_period_s * 1e9)
    logic = PolicyLogic(bundle, config=PlannerConfig(max_observation_age_ms=0.0))
    planned = []
    for k in range(24):
        ob = obs(k * period_ns + 1_000_000 * (k % 3), seed=k)  # a little stamp jitter
        logic.on_observation(ob, now_ns=ob.stamp_ns)
        item = logic.take_pending()
        if item is not None:
            planned.append(logic.infer(*item, now_ns=ob.stamp_ns).stamp_ns // period_ns)
    assert planned == [0, 8, 16]
    every = PolicyLogic(bundle, config=PlannerConfig(max_observation_age_ms=0.0, replan_every=1))
    every.on_observation(obs(0), now_ns=0)
    every.infer(*every.take_pending(), now_ns=0)
    every.on_observation(obs(period_ns, seed=1), now_ns=period_ns)
    assert every.take_pending() is not None


def test_policy_plans_once_for_observations_arriving_during_a_chunk(bundles):
    """Observations that arrive while a chunk is computed do not start a second chunk right after it; an
    inference that publishes nothing (stale) lets the next observation be planned at once."""
    from t3dp_core.bundle import PolicyBundle
    from t3dp_nodes.codecs import observation_from_msg
    from t3dp_core.deploy.planner import PlannerConfig, PolicyLogic, StaleObservationError

    bundle = PolicyBundle.load(bundles["none"])
    period_ns = int(bundle.control_period_s * 1e9)
    logic = PolicyLogic(bundle, config=PlannerConfig(max_observation_age_ms=500.0))
    first = observation_from_msg(observation(period_ns))
    logic.on_observation(first, now_ns=first.stamp_ns)
    item = logic.take_pending()
    assert item is not None
    during = observation_from_msg(observation(2 * period_ns, seed=1))  # arrives while the chunk is computed
    logic.on_observation(during, now_ns=during.stamp_ns)
    logic.infer(*item, now_ns=first.stamp_ns)
    assert not logic.has_pending and logic.take_pending() is None
    # a chunk refused as stale withdraws its plan: the next observation is planned for
    late = observation_from_msg(observation(9 * period_ns, seed=2))
    logic.on_observation(late, now_ns=late.stamp_ns)
    item = logic.take_pending()
    assert item is not None
    with pytest.raises(StaleObservationError):
        logic.infer(*item, now_ns=late.stamp_ns + 10 * period_ns)
    nxt = observation_from_msg(observation(10 * period_ns, seed=3))
    logic.on_observation(nxt, now_ns=nxt.stamp_ns)
    assert logic.has_pending


def test_policy_node_publishes_the_chunks_the_twin_evaluator_executes(ctx, bundles):
    """Parity: for the same observations and seed, the node's chunks (positions, stamps) are the ones the twin
    evaluator's ExecutionLoop plans, so evaluation numbers come from what the robot would be sent."""
    from t3dp_core.bundle import PolicyBundle
    from t3dp_core.deploy.loop import ExecutionLoop
    from t3dp_core.deploy.planner import PlannerConfig
    from t3dp_nodes.codecs import observation_from_msg

    # lead_steps 0 on both sides: the node's clock is wall time against stamps from 0, so its measured latency
    # (and an automatic lead) would be meaningless here
    policy = policy_node(ctx, bundles["none"], max_observation_age_ms=0.0, lead_steps=0)
    configure_activate(policy)
    g = Graph(ctx, policy)
    try:
        chunks = g.subscribe(JointTrajectory, "/t3dp/action_chunk", qos.ACTION_CHUNK)
        obs_pub = g.publisher(Float32MultiArray, "/t3dp/observation", qos.OBSERVATION)
        period_ns = int(policy.bundle.control_period_s * 1e9)
        msgs = [observation(k * period_ns, seed=k) for k in range(18)]
        for k, msg in enumerate(msgs):
            before = len(chunks)
            obs_pub.publish(msg)
            wait_until(lambda: policy.stats()["received"] == k + 1 and not policy.logic.has_pending,
                       what=f"the policy to take observation {k}")
            if k % 8 == 0:
                wait_until(lambda: len(chunks) == before + 1, what=f"the chunk of observation {k}")
        time.sleep(0.2)
        with g.lock:
            published = [(stamp_to_ns(m.header.stamp), np.array([p.positions for p in m.points])) for m in chunks]
    finally:
        g.close()
    loop = ExecutionLoop.for_bundle(PolicyBundle.load(bundles["none"]), planner=PlannerConfig(lead_steps=0))
    loop.start()
    planned = []
    for msg in msgs:
        ob = observation_from_msg(msg)
        out = loop.step(state=ob.state, now_ns=ob.stamp_ns, observation=ob)
        if out.chunk is not None:
            planned.append((out.chunk.stamp_ns, out.chunk.positions))
    assert [s for s, _ in published] == [s for s, _ in planned] == [0, 8 * period_ns, 16 * period_ns]
    for (_, a), (_, b) in zip(published, planned):
        np.testing.assert_allclose(a, b, atol=1e-6)


def test_the_bridge_node_sends_the_arm_the_commands_the_twin_evaluator_executes(ctx, bundles):
    """Parity at the arm: the policy node and the bridge node on a sim clock (this test's /clock) send on
    /joint_ctrl_single, step for step, the commands the twin evaluator's ExecutionLoop executes at one period of
    latency (its default): the planner's history, replan gate and automatic lead (lead_steps -1, measured from
    the chunks' latency as the node measures it), then the bridge's timed schedule, limits and max step.

    Step k of the loop (sim time s_k) hands the bridge the chunk of observation k-1 and ticks. Here, at s_k the
    observation of s_{k-1} arrives (so its chunk is published one period after its stamp: the latency the loop
    models), and the bridge's timer fires 10 ms later, executing the point nearest to that time."""
    from rosgraph_msgs.msg import Clock

    from t3dp_core.bundle import PolicyBundle
    from t3dp_core.deploy.loop import ExecutionLoop
    from t3dp_nodes.codecs import clock_msg, joint_positions_from_msg, joint_state_msg, observation_from_msg

    period_ns = 100_000_000
    t0 = 20 * 10**9
    stamps = [t0 + (k + 1) * period_ns - 10_000_000 for k in range(20)]  # s_k: 10 ms before the bridge's tick k
    msgs = [observation(s, seed=k) for k, s in enumerate(stamps)]
    loop = ExecutionLoop.for_bundle(PolicyBundle.load(bundles["none"]), latency_steps=1)
    loop.start()
    expected, planned = [], []
    for msg in msgs:
        ob = observation_from_msg(msg)
        out = loop.step(state=ob.state, now_ns=ob.stamp_ns, observation=ob)
        expected.append(None if out.command is None else out.command.positions)
        planned.append(out.chunk is not None)
    assert sum(c is not None for c in expected) >= 12  # the comparison covers two chunks' commands

    probe = rclpy.create_node("clock_source", context=ctx)
    clock_pub = probe.create_publisher(Clock, "/clock", qos.SERIES)
    sim = [Parameter("use_sim_time", value=True)]
    policy = policy_node(ctx, bundles["none"], use_sim_time=True)
    # the state watchdog measures on the wall clock, which this test does not hurry
    bridge = BridgeNode(context=ctx, parameter_overrides=sim + [Parameter("state_timeout_ms", value=60_000.0)])
    g = Graph(ctx, probe, policy, bridge)
    try:
        def set_clock(ns: int) -> None:
            clock_pub.publish(clock_msg(stamp_ns=ns))
            wait_until(lambda: now_ns(policy) == ns and now_ns(bridge) == ns, what=f"the nodes' clocks at {ns}")

        set_clock(t0)
        configure_activate(policy, bridge)  # the bridge's 10 Hz timer fires at t0 + k periods
        cmds = g.subscribe(JointState, "/joint_ctrl_single", qos.JOINT_COMMAND)
        chunks = g.subscribe(JointTrajectory, "/t3dp/action_chunk", qos.ACTION_CHUNK)
        obs_pub = g.publisher(Float32MultiArray, "/t3dp/observation", qos.OBSERVATION)
        js_pub = g.publisher(JointState, "/joint_states_single", qos.JOINT_STATES)
        g.enable_bridge()
        sent = []
        for k, s in enumerate(stamps):
            set_clock(s)
            js_pub.publish(joint_state_msg(READY, stamp_ns=s))
            wait_until(lambda: bridge.logic.measured is not None, what="the bridge's joint state")
            if k > 0:
                before = len(chunks)
                obs_pub.publish(msgs[k - 1])
                wait_until(lambda: policy.stats()["received"] == k and not policy.logic.has_pending,
                           what=f"the policy to take observation {k - 1}")
                if planned[k - 1]:
                    wait_until(lambda: len(chunks) > before, what=f"the chunk of observation {k - 1}")
                    wait_until(lambda: bridge.logic.chunk_stamp_ns == stamps[k - 1], what="the bridge to take it")
            n = len(cmds)
            set_clock(s + 10_000_000)  # the bridge's tick k
            if expected[k] is not None:
                wait_until(lambda: len(cmds) > n, what=f"the command of tick {k}")
            else:
                time.sleep(0.05)
            with g.lock:
                sent.append(joint_positions_from_msg(cmds[-1]) if len(cmds) > n else None)
    finally:
        g.close()
    with g.lock:
        assert [stamp_to_ns(m.header.stamp) for m in chunks] == [s for s, p in zip(stamps, planned) if p][:len(chunks)]
    assert [c is None for c in sent] == [c is None for c in expected]
    for k, (a, b) in enumerate(zip(sent, expected)):
        if b is not None:
            np.testing.assert_allclose(a, b, atol=1e-6, err_msg=f"tick {k}")
    assert policy.logic.lead == loop.planner.lead == 1


def test_bag_play_never_publishes_robot_commands_unless_asked(ctx):
    """A bag's /joint_ctrl_single (the driver's input) is not replayed by default: it would move the arm outside
    the bridge. Asked by name it plays, but never while a driver subscribes."""
    from t3dp_nodes.bag_tools import BagToolError

    twin_bag = REPO / "bags" / "reach_train_000"  # a shipped twin recording: it holds /joint_ctrl_single
    node = rclpy.create_node("cmd_player", context=ctx)
    driver = None
    try:
        player = BagPlayer(node, twin_bag)
        assert "/joint_ctrl_single" in player.skipped and "/joint_ctrl_single" not in player.topics
        assert CLOUD_TOPIC in player.topics
        with pytest.raises(BagToolError, match="--allow-command /joint_ctrl_single"):
            BagPlayer(node, twin_bag, topics=["/joint_ctrl_single"])
        driver = rclpy.create_node("piper_ctrl_single_node", context=ctx)
        driver.create_subscription(JointState, "/joint_ctrl_single", lambda m: None, qos.JOINT_COMMAND)
        wait_until(lambda: node.get_subscriptions_info_by_topic("/joint_ctrl_single"), what="the driver's subscription")
        with pytest.raises(BagToolError, match="piper_ctrl_single_node subscribes to it"):
            BagPlayer(node, twin_bag, allow_commands=["/joint_ctrl_single"])
        driver.destroy_node()
        driver = None
        wait_until(lambda: not node.get_subscriptions_info_by_topic("/joint_ctrl_single"), what="the driver to leave")
        assert "/joint_ctrl_single" in BagPlayer(node, twin_bag, allow_commands=["/joint_ctrl_single"]).topics
    finally:
        if driver is not None:
            driver.destroy_node()
        node.destroy_node()


def _driver_process(delay_s: float) -> subprocess.Popen:
    """A stand-in for the AgileX driver in its own process (its own DDS participant, so it is seen only once
    discovery has run): subscribes to /joint_ctrl_single after ``delay_s`` and stays until killed."""
    code = (f"import time, rclpy; from sensor_msgs.msg import JointState; from t3dp_nodes import qos; time.sleep({delay_s}); "
            "rclpy.init(); n = rclpy.create_node('piper_ctrl_single_node'); "
            "n.create_subscription(JointState, '/joint_ctrl_single', lambda m: None, qos.JOINT_COMMAND); "
            "print('up', flush=True); rclpy.spin(n)")
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=os.environ.copy())


@pytest.mark.slow
def test_bag_play_waits_for_discovery_and_stops_when_a_driver_appears(ctx):
    """``t3dp bag play --allow-command``: a driver in another process, not yet discovered when the player is made,
    is still found (the player looks for COMMAND_DISCOVERY_S); one that comes up while the bag plays stops it."""
    from t3dp_nodes.bag_tools import BagToolError

    twin_bag = REPO / "bags" / "reach_train_000"
    node = rclpy.create_node("cmd_player_discovery", context=ctx)
    driver = _driver_process(0.0)
    try:
        assert driver.stdout.readline().strip() == "up"
        with pytest.raises(BagToolError, match="refusing to play /joint_ctrl_single: piper_ctrl_single_node"):
            BagPlayer(node, twin_bag, allow_commands=["/joint_ctrl_single"])  # made right away: discovery pending
    finally:
        driver.send_signal(signal.SIGINT)  # a clean exit announces that its participant leaves
        try:
            driver.wait(timeout=20)
        except subprocess.TimeoutExpired:  # the stand-in's own rclpy teardown hung once in 3 fresh-clone runs
            driver.kill()  # then its participant leaves when its DDS lease expires (20 s): waited for below
            driver.wait()
    wait_until(lambda: not node.get_subscriptions_info_by_topic("/joint_ctrl_single"), timeout=45.0,
               what="the stopped driver to leave the graph")
    player = BagPlayer(node, twin_bag, allow_commands=["/joint_ctrl_single"], loops=0)
    late = _driver_process(1.0)
    guard = threading.Timer(60.0, player.stop)  # a driver that never comes would leave play looping
    guard.start()
    try:
        with pytest.raises(BagToolError, match="stopped playing /joint_ctrl_single: piper_ctrl_single_node"):
            player.play()  # loops over the bag until the driver's subscription is seen
    finally:
        guard.cancel()
        late.kill()
        late.wait()
        node.destroy_node()
