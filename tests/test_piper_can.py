"""The direct CAN backend (t3dp_core.deploy.piper_can, the bridge's ``backend:=piper_sdk``) end to end on python-can's
``virtual`` bus, against :class:`FakeArm`: a PiPer that keeps emitting its feedback frames, answers "enable", records
the commands it receives and moves to them. The real piper_sdk encodes and decodes every frame; the fake arm decodes
and encodes the bytes itself, from the layout the SDK documents (big endian), so a unit or layout slip on our side
shows up here.
"""

from __future__ import annotations

import dataclasses
import math
import struct
import threading
import time
import uuid

import numpy as np
import pytest

pytest.importorskip("piper_sdk")
can = pytest.importorskip("can")

from t3dp_core.deploy.piper_can import (  # noqa: E402
    PiperCanArm,
    PiperCanConfig,
    PiperCanConfigError,
    PiperCanError,
    PiperCanUnavailableError,
    PiperConnectError,
    PiperEnableError,
    from_sdk_units,
    to_sdk_units,
)
from t3dp_core.robot import JOINT_NAMES, POSITION_LOWER, POSITION_UPPER  # noqa: E402

pytestmark = [pytest.mark.timeout(60),
              # piper_sdk 0.6.2 opens its buses with python-can's old keyword (its code, not ours)
              pytest.mark.filterwarnings("ignore:The 'bustype' argument is deprecated:DeprecationWarning")]

# CAN ids (piper_sdk piper_msgs/msg_v2/can_id.py)
STATUS, JOINT_12, JOINT_34, JOINT_56, GRIPPER = 0x2A1, 0x2A5, 0x2A6, 0x2A7, 0x2A8
LOW_SPD = tuple(range(0x261, 0x267))
MOTION_CTRL_2, JOINT_CTRL_12, JOINT_CTRL_34, JOINT_CTRL_56, GRIPPER_CTRL, MOTOR_ENABLE = 0x151, 0x155, 0x156, 0x157, 0x159, 0x471
FEEDBACK_IDS = (STATUS, JOINT_12, JOINT_34, JOINT_56, GRIPPER, *LOW_SPD)


class FakeArm:
    """A PiPer on a virtual CAN channel of its own: from a thread, feedback at ``rate_hz`` (arm status, joints,
    gripper; the six drivers' low-speed frames with their enable bit at a fifth of it), "enable all" / "disable
    all" on 0x471, and every command recorded with its receive time (``time.monotonic``). While enabled it is at
    the last JointCtrl / GripperCtrl target at once."""

    def __init__(self, *, q_mdeg=(0, 0, 0, 0, 0, 0), gripper_um: int = 0, rate_hz: float = 200.0) -> None:
        self.channel = f"t3dp_test_{uuid.uuid4().hex[:12]}"  # one channel (and one SDK instance) per test
        self.bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        self.q_mdeg, self.gripper_um = list(q_mdeg), int(gripper_um)
        self.period = 1.0 / rate_hz
        self.enabled = False
        self.accept_enable = True  # False: an arm whose drivers do not come up (e-stop button pressed, no power)
        self.emitting = True  # False: the arm went silent (cable pulled)
        self.lock = threading.Lock()
        self.motion: list[tuple[float, tuple[int, ...]]] = []  # (t, (ctrl_mode, move_mode, speed %, mit_mode))
        self.joint_cmds: list[tuple[float, tuple[int, ...]]] = []  # (t, joint1..6 [0.001 deg]) once all three frames came
        self.gripper_cmds: list[tuple[float, tuple[int, int, int, int]]] = []  # (t, (0.001 mm, 0.001 N m, code, set_zero))
        self.enable_requests: list[tuple[int, int]] = []  # (motor, flag)
        self._partial: dict[int, tuple[int, int]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _send(self, can_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def _emit(self, k: int) -> None:
        with self.lock:
            q, g, on = list(self.q_mdeg), self.gripper_um, self.enabled
        self._send(STATUS, struct.pack(">BBBBBBH", 0x01 if on else 0x00, 0, 0x01, 0, 0, 0, 0))
        self._send(JOINT_12, struct.pack(">ii", q[0], q[1]))
        self._send(JOINT_34, struct.pack(">ii", q[2], q[3]))
        self._send(JOINT_56, struct.pack(">ii", q[4], q[5]))
        self._send(GRIPPER, struct.pack(">ihBB", g, 1000, 0x40 if on else 0x00, 0))
        if k % 5 == 0:
            for can_id in LOW_SPD:  # voltage 0.1 V, driver / motor temperature, status (bit 6: enabled), current
                self._send(can_id, struct.pack(">HhbBH", 240, 30, 30, 0x40 if on else 0x00, 0))

    def _receive(self, msg) -> None:
        t, i, d = time.monotonic(), msg.arbitration_id, bytes(msg.data)
        with self.lock:
            if i == MOTION_CTRL_2:
                self.motion.append((t, tuple(d[:4])))
            elif i in (JOINT_CTRL_12, JOINT_CTRL_34, JOINT_CTRL_56):
                self._partial[i] = struct.unpack(">ii", d[:8])
                if i == JOINT_CTRL_56 and len(self._partial) == 3:
                    cmd = self._partial[JOINT_CTRL_12] + self._partial[JOINT_CTRL_34] + self._partial[JOINT_CTRL_56]
                    self._partial = {}
                    self.joint_cmds.append((t, cmd))
                    if self.enabled:
                        self.q_mdeg = list(cmd)
            elif i == GRIPPER_CTRL:
                angle, effort, code, zero = struct.unpack(">iHBB", d[:8])
                self.gripper_cmds.append((t, (angle, effort, code, zero)))
                if self.enabled and code in (0x01, 0x03):
                    self.gripper_um = angle
            elif i == MOTOR_ENABLE:
                motor, flag = d[0], d[1]
                self.enable_requests.append((motor, flag))
                if motor == 7 and flag == 0x02 and self.accept_enable:
                    self.enabled = True
                elif motor == 7 and flag == 0x01:
                    self.enabled = False

    def _run(self) -> None:
        k, next_t = 0, time.monotonic()
        while not self._stop.is_set():
            if self.emitting:
                self._emit(k)
            k += 1
            next_t += self.period
            while not self._stop.is_set() and (wait := next_t - time.monotonic()) > 0:
                msg = self.bus.recv(timeout=wait)
                if msg is not None and msg.arbitration_id not in FEEDBACK_IDS:
                    self._receive(msg)
            if time.monotonic() - next_t > 0.5:  # far behind (a busy machine): no burst to catch up
                next_t = time.monotonic()

    def wait(self, pred, *, timeout: float = 3.0, what: str = "condition") -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.lock:
                if pred():
                    return
            time.sleep(0.005)
        raise AssertionError(f"timed out after {timeout} s waiting for {what}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.bus.shutdown()


Q_START = np.array([0.1, 1.0, -1.0, -0.2, 0.5, -0.3, 0.03])  # [rad x6, m]


@pytest.fixture
def fake():
    joints, gripper = to_sdk_units(Q_START)
    arm = FakeArm(q_mdeg=joints, gripper_um=gripper)
    yield arm
    arm.close()


@pytest.fixture
def arm(fake):
    a = PiperCanArm(PiperCanConfig(can_port=fake.channel, bustype="virtual", speed_percent=30, gripper_effort_mNm=1500,
                                   enable_timeout_s=1.0))
    a.connect()
    yield a
    a.close()


def wait_for(pred, *, timeout: float = 3.0, what: str = "condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = pred()
        if value is not None and value is not False and not (isinstance(value, np.bool_) and not value):
            return value
        time.sleep(0.005)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


# ------------------------------------------------------------------------------------------------ without a bus
def test_units_convert_both_ways():
    q = np.array([1.0, -0.5, math.pi / 2, -2.5, 1e-6, 0.0, 0.0345])
    joints, gripper = to_sdk_units(q)
    assert joints == (57296, -28648, 90000, -143239, 0, 0)  # round(degrees(q) * 1000)
    assert joints == tuple(round(math.degrees(v) * 1000) for v in q[:6])
    assert gripper == 34500  # 0.0345 m = 34.5 mm = 34500 x 0.001 mm: the full opening, not half of it
    back = from_sdk_units(joints, gripper)
    np.testing.assert_allclose(back[:6], q[:6], atol=1e-5)  # 0.001 deg = 1.7e-5 rad: half of it at worst
    assert back[6] == pytest.approx(0.0345, abs=1e-9)
    with pytest.raises(ValueError, match="NaN/inf"):
        to_sdk_units(np.array([0.0, float("nan"), 0, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match="7 positions"):
        to_sdk_units(np.zeros(6))


@pytest.mark.parametrize("bad", [dict(speed_percent=0), dict(speed_percent=101), dict(gripper_effort_mNm=5001),
                                 dict(gripper_effort_mNm=-1), dict(can_port=""), dict(feedback_timeout_s=0.0),
                                 dict(enable_timeout_s=float("nan")), dict(speed_percent=True)])
def test_config_is_checked(bad):
    with pytest.raises(PiperCanConfigError, match=next(iter(bad))):
        PiperCanConfig(**bad)


def test_without_piper_sdk_connect_says_what_to_install(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "piper_sdk", None)  # import piper_sdk -> ImportError
    with pytest.raises(PiperCanUnavailableError, match=r"pip install .*\[piper\]"):
        PiperCanArm(PiperCanConfig(can_port="can0")).connect()


def test_a_missing_can_interface_is_one_clear_error():
    arm = PiperCanArm(PiperCanConfig(can_port="t3dpnocan9"))
    with pytest.raises(PiperConnectError, match=r"no CAN interface 't3dpnocan9'.*ip link set t3dpnocan9 up type can bitrate 1000000"):
        arm.connect()
    assert not arm.connected
    with pytest.raises(PiperCanError, match="not connected"):
        arm.read_state()


# ------------------------------------------------------------------------------------------------ on the virtual bus
def test_units_round_trip_through_the_fake_arm(fake, arm):
    start = arm.read_state()
    np.testing.assert_allclose(start[:6], Q_START[:6], atol=1e-5)
    assert start[6] == pytest.approx(Q_START[6], abs=1e-6)
    arm.enable()
    q = np.array([-1.234567, 2.5, -2.9, 1.7, -1.2, 2.0, 0.061234])
    arm.send(q)
    fake.wait(lambda: fake.joint_cmds and fake.gripper_cmds, what="a JointCtrl and a GripperCtrl")
    assert fake.joint_cmds[-1][1] == tuple(round(math.degrees(v) * 1000) for v in q[:6])
    assert fake.gripper_cmds[-1][1] == (round(q[6] * 1e6), 1500, 0x01, 0)  # 0.001 mm, 1.5 N m, enable, no zeroing
    assert fake.motion[-1][1] == (0x01, 0x01, 30, 0x00)  # CAN command mode, MOVE J, 30 %, not MIT
    def moved():
        s = arm.read_state()
        return s if s is not None and abs(s[0] - q[0]) < 1e-4 else None

    got = wait_for(moved, what="the arm at the new target")
    np.testing.assert_allclose(got[:6], q[:6], atol=1e-5)
    assert got[6] == pytest.approx(q[6], abs=1e-6)


def test_enable_comes_first_and_a_refusing_arm_is_named(fake, arm):
    with pytest.raises(PiperCanError, match="not enabled"):
        arm.send(Q_START)
    fake.accept_enable = False
    t0 = time.monotonic()
    with pytest.raises(PiperEnableError, match=f"on '{fake.channel}' did not report its six motors enabled within 0.3 s"):
        arm.enable(timeout_s=0.3)
    assert 0.3 <= time.monotonic() - t0 < 1.5
    assert (7, 0x02) in fake.enable_requests  # it asked ("enable all motors")
    with pytest.raises(PiperCanError, match="not enabled"):
        arm.send(Q_START)
    fake.accept_enable = True
    arm.enable()
    assert fake.enabled and arm.enabled
    target = Q_START + np.array([0.05, 0.05, -0.05, 0.05, 0.05, 0.05, 0.01])
    arm.send(target)
    fake.wait(lambda: fake.joint_cmds, what="the command after enabling")
    assert fake.joint_cmds[0][1] == to_sdk_units(target)[0]
    with fake.lock:
        assert not fake.joint_cmds[1:]  # the one command, nothing before enabling
    arm.disable()
    assert not fake.enabled and (7, 0x01) in fake.enable_requests
    with pytest.raises(PiperCanError, match="not enabled"):
        arm.send(target)


@pytest.mark.parametrize("bad_value, index, match", [(float("nan"), 2, "NaN/inf"), (float("inf"), 6, "NaN/inf"),
                                                     (-float("inf"), 0, "NaN/inf"), (3.5, 1, "limits for joint2"),
                                                     (0.08, 6, "limits for gripper")])
def test_non_finite_or_out_of_limit_targets_are_refused_and_nothing_is_sent(fake, arm, bad_value, index, match):
    arm.enable()
    q = Q_START.copy()
    q[index] = bad_value
    with pytest.raises(ValueError, match=match):
        arm.send(q)
    time.sleep(0.1)
    with fake.lock:
        assert not fake.joint_cmds and not fake.gripper_cmds and not fake.motion


def test_stale_feedback_is_detected_and_recovers(fake, arm):
    assert arm.read_feedback().age_s < arm.config.feedback_timeout_s
    fake.emitting = False
    t0 = time.monotonic()
    wait_for(lambda: arm.read_state() is None, timeout=2.0, what="the feedback to go stale")
    assert time.monotonic() - t0 < arm.config.feedback_timeout_s + 0.3
    time.sleep(0.05)
    assert arm.read_feedback() is None  # and it stays so
    fake.emitting = True
    got = wait_for(arm.read_state, timeout=2.0, what="fresh feedback again")
    np.testing.assert_allclose(got[:6], Q_START[:6], atol=1e-5)


def test_close_and_connect_again_on_the_same_port(fake, arm):
    arm.close()
    assert not arm.connected
    arm.close()  # idempotent
    arm.connect()  # the SDK keeps one interface object per port name: it opens its bus again
    np.testing.assert_allclose(arm.read_state()[:6], Q_START[:6], atol=1e-5)


def test_connect_waits_for_the_arm_and_names_a_silent_one():
    silent = FakeArm()
    silent.emitting = False
    try:
        arm = PiperCanArm(PiperCanConfig(can_port=silent.channel, bustype="virtual", connect_timeout_s=0.3))
        with pytest.raises(PiperConnectError, match=f"no joint and gripper feedback from the arm on '{silent.channel}'"):
            arm.connect()
        assert not arm.connected
    finally:
        silent.close()


# ------------------------------------------------------------------------------------------------ the bridge node
rclpy = pytest.importorskip("rclpy")
from rclpy.lifecycle import TransitionCallbackReturn  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Bool  # noqa: E402
from std_srvs.srv import SetBool  # noqa: E402
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint  # noqa: E402

from t3dp_core.deploy.bridge import ActionChunk, BridgeConfig, make_chunk  # noqa: E402
from t3dp_nodes import qos  # noqa: E402
from t3dp_nodes.bridge_node import BridgeNode  # noqa: E402
from t3dp_nodes.codecs import ns_to_duration, ns_to_stamp  # noqa: E402
from test_nodes import Harness, configure_activate  # noqa: E402  (the node tests' harness: executor, spin_until)


def chunk_msg(chunk: ActionChunk) -> JointTrajectory:
    msg = JointTrajectory()
    msg.header.stamp = ns_to_stamp(chunk.stamp_ns)
    msg.joint_names = list(chunk.names)
    for row, t in zip(chunk.positions, chunk.time_from_start_s):
        ns = int(round(t * 1e9))
        msg.points.append(JointTrajectoryPoint(positions=[float(v) for v in row],
                                               time_from_start=ns_to_duration(ns)))
    return msg


def sdk_bridge(ctx, channel: str, made: list, **overrides) -> BridgeNode:
    def on_virtual_bus(config: PiperCanConfig) -> PiperCanArm:
        made.append(PiperCanArm(dataclasses.replace(config, bustype="virtual")))
        return made[-1]

    params = {"backend": "piper_sdk", "can_port": channel, **overrides}
    return BridgeNode(context=ctx, arm_factory=on_virtual_bus, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])


def test_bridge_on_piper_sdk_commands_the_arm_over_can_and_the_estop_stops_it(ctx, fake):
    made: list[PiperCanArm] = []
    node = sdk_bridge(ctx, fake.channel, made)
    configure_activate(node)
    h = Harness(ctx, node)
    try:
        states = h.subscribe(JointState, "/joint_states_single", qos.JOINT_STATES)
        client = h.node.create_client(SetBool, "/t3dp/enable")
        assert client.wait_for_service(timeout_sec=5.0)
        chunk_pub = h.publisher(JointTrajectory, "/t3dp/action_chunk", qos.ACTION_CHUNK)
        estop_pub = h.publisher(Bool, "/t3dp/estop", 10)  # default QoS, as `ros2 topic pub`

        def enable(flag: bool = True) -> SetBool.Response:
            future = client.call_async(SetBool.Request(data=flag))
            h.spin_until(future.done, what="the /t3dp/enable response")
            return future.result()

        # perception's joint states come from the bridge now: the arm's feedback, in rad / m
        h.spin_until(lambda: len(states) >= 3, what="joint states published by the bridge")
        assert tuple(states[-1].name) == JOINT_NAMES
        np.testing.assert_allclose(states[-1].position[:6], Q_START[:6], atol=1e-5)
        assert states[-1].position[6] == pytest.approx(Q_START[6], abs=1e-6)
        h.spin_for(0.3)
        assert not fake.enabled and not fake.joint_cmds  # configured + active: nothing energised, nothing sent

        resp = enable()
        assert resp.success and resp.message == "enabled", resp.message
        assert fake.enabled  # /t3dp/enable energised the motors
        targets = Q_START + np.array([0.02] * 6 + [0.002]) * np.arange(1, 17)[:, None]
        targets[:, 1] += 5.0  # joint2 far beyond its 3.14 rad limit: clamped, and stepped at most max_step
        chunk_pub.publish(chunk_msg(make_chunk(targets, stamp_ns=h.node.get_clock().now().nanoseconds)))
        h.spin_until(lambda: len(fake.joint_cmds) >= 3, what="three commands at the arm")

        with fake.lock:
            sent = [from_sdk_units(j, g[0]) for (_, j), (_, g) in zip(fake.joint_cmds, fake.gripper_cmds)]
            motion = [m for _, m in fake.motion]
        max_step = BridgeConfig().max_step
        prev = Q_START
        for q in sent:
            assert np.all(q >= POSITION_LOWER - 1e-5) and np.all(q <= POSITION_UPPER + 1e-5)
            assert np.all(np.abs(q - prev) <= max_step + 3e-5)
            prev = q
        unclamped = [0, 2, 3, 4, 5, 6]
        np.testing.assert_allclose(sent[0][unclamped], targets[0, unclamped], atol=1e-5)
        # a max step toward the limit, from the measured joint2 (quantized twice, 0.001 deg each)
        assert sent[0][1] == pytest.approx(Q_START[1] + max_step[1], abs=3e-5)
        assert set(motion) == {(0x01, 0x01, 100, 0x00)}  # driver_speed_percent 0 -> 100 %, piper_ros's default

        pressed = time.monotonic()
        estop_pub.publish(Bool(data=True))
        h.spin_until(lambda: node.logic.estop_latched, timeout=2.0, what="the e-stop to latch")
        h.spin_for(0.4)
        with fake.lock:
            late = [t for t, _ in fake.joint_cmds if t > pressed + BridgeConfig().period_ns / 1e9]
            n = len(fake.joint_cmds)
        assert not late, f"{len(late)} JointCtrl frames more than one control period after the e-stop"
        assert n < BridgeConfig().n_execute  # it did cut the chunk short
        assert fake.enabled  # the e-stop stops the commands; it does not de-energise (docs/robot.md)
        assert not enable().success  # still pressed

        assert node.trigger_deactivate() == TransitionCallbackReturn.SUCCESS
        assert node.trigger_cleanup() == TransitionCallbackReturn.SUCCESS
        assert len(made) == 1 and not made[0].connected  # cleanup closed the bus
    finally:
        h.close()
    assert not made[0].connected


def test_bridge_on_piper_sdk_fails_configure_with_the_reason(ctx):
    node = BridgeNode(context=ctx, parameter_overrides=[Parameter("backend", value="piper_sdk"),
                                                        Parameter("can_port", value="t3dpnocan9")])
    try:
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE  # no such interface on this machine
        assert node.logic is None
    finally:
        node.destroy_node()
    bad = BridgeNode(context=ctx, parameter_overrides=[Parameter("backend", value="piper_can")])
    try:
        assert bad.trigger_configure() == TransitionCallbackReturn.FAILURE  # not a backend
    finally:
        bad.destroy_node()
