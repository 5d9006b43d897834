"""Bridge: action chunks -> joint commands for the PiPer driver (lifecycle node ``bridge``).

A thin wrapper around :class:`t3dp_core.deploy.bridge.BridgeLogic` (every safety rule lives and is tested there):

* ``/t3dp/action_chunk`` (trajectory_msgs/JointTrajectory, reliable depth 1): 16 points, names joint1..joint6 +
  gripper in any order, ``time_from_start`` at the control period, ``header.stamp`` = observation stamp.
* ``joint_state_topic`` (default ``/joint_states_single``, best effort depth 20): the measured state, matched
  by name; its time of receipt feeds the watchdog.
* ``/t3dp/estop`` (std_msgs/Bool): true = stop now and latch; subscribed from ``on_configure`` on, so the e-stop
  also latches while the node is inactive, and from any publisher (reliable or best effort, volatile or latched:
  :data:`t3dp_nodes.qos.ESTOP_SUBSCRIPTIONS`).
* service ``/t3dp/enable`` (std_srvs/SetBool): the bridge starts **disabled**; enabling is refused while the
  e-stop is pressed or the node is not active, and clears the e-stop latch once the e-stop is released.
* A timer at ``control_rate_hz`` x ``substeps`` (10 Hz x 1; 5 substeps = 50 Hz interpolated commands, for
  continuous motion on the real arm) calls ``tick`` and publishes the command, if any, on ``command_topic``
  (default ``/joint_ctrl_single``; sensor_msgs/JointState, names joint1..joint6 + gripper, positions [rad, m],
  reliable depth 1, stamp = now). ``velocity`` is empty (the driver's default speed) unless
  ``driver_speed_percent`` is set; ``effort`` is empty. Holding means publishing nothing.

Never ``/joint_states``: a ``command_topic`` (after remapping) whose last name is ``joint_states`` makes
configure fail, because the AgileX launch file remaps the driver's command input to ``/joint_states``.

Upstream liveliness (``watch_nodes``, default ``policy,perception``): the bridge watches ``/t3dp/alive/<node>``
(DDS liveliness, 0.5 s lease: :mod:`t3dp_core.graph`). A watched node that dies (kill -9, a crash), wedges (its
executor stops for a lease) or leaves is reported within about one lease (measured 0.4-0.5 s after SIGKILL),
before its silence would trip ``upstream_timeout_ms``: ``bridge: error: policy node is gone (liveliness lost, 0.5 s lease): holding ...`` on
``/t3dp/status`` and as a standing error in ``/diagnostics`` (sent at once), and the bridge drops its chunk and
sends no command (:attr:`HoldReason.UPSTREAM_LOST`) until the node is back (said once, info) and a fresh chunk
arrives. A node never seen alive is not watched (a bridge fed by a bag or by hand). The bridge offers its own
liveliness on ``/t3dp/alive/bridge``.

Deactivating disables the bridge (a later activate needs a new ``/t3dp/enable``). Refusals, watchdog holds,
clamps and e-stop events go to ``/t3dp/status`` as ``bridge: <level>: <reason>`` (throttled).

Backends (parameter ``backend``; one place decides: the command sink made in ``on_configure``)
    ``piper_ros`` (default): all of the above; AgileX's ROS driver talks to the arm.
    ``piper_sdk``: no ROS driver; the bridge opens ``can_port`` itself (:class:`t3dp_core.deploy.piper_can.PiperCanArm`)
    in ``on_configure`` (configure fails with the reason when the port or the arm is not there) and closes it in
    cleanup / shutdown / ``destroy_node``. No ``command_topic`` publisher and no ``joint_state_topic`` subscription:
    a timer at 100 Hz reads the arm's feedback, feeds it to the logic as a received joint state would be (its
    age counts for the watchdog) and publishes it on ``joint_state_topic`` (never ``/joint_states``), so perception
    gets its joint states as from piper_ros. ``/t3dp/enable`` true first energises the motors (``EnablePiper``,
    blocking up to 3 s; nothing moves) and then enables the logic; false and the e-stop only stop the commands (the
    motors stay energised and hold the last target). Each tick's command goes to the arm as ``MotionCtrl_2`` +
    ``JointCtrl`` + ``GripperCtrl`` at ``driver_speed_percent`` (0: 100 %, piper_ros's default).

Run: ``python -m t3dp_nodes.bridge_node [--ros-args -p max_step_rad:=0.05]``.
"""

from __future__ import annotations

import sys
from dataclasses import fields
import threading
import time
from typing import Any, Callable

import numpy as np
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, String
from std_srvs.srv import SetBool
from trajectory_msgs.msg import JointTrajectory

from t3dp_core import graph
from t3dp_core.robot import DRIVER_JOINT_NAMES, JOINT_NAMES
from t3dp_nodes import qos
from t3dp_nodes.runner import ReleasingNode, run_node
from t3dp_core.deploy.piper_can import PiperCanArm, PiperCanConfig, PiperCanError
from t3dp_core.deploy.bridge import (
    WATCHDOG_REASONS,
    BridgeConfig,
    BridgeLogic,
    ChunkRejectedError,
    Command,
    StateRejectedError,
)
from t3dp_nodes.codecs import JointStateError, chunk_from_msg, joint_positions_from_msg, joint_state_msg, stamp_to_ns
from t3dp_nodes.params import (
    ParameterValidationError,
    ParamSpec,
    as_bool,
    params_from_config,
    DRIVER_JOINT_NAMES_PARAM,
    as_float,
    as_int,
    declare_parameters,
    non_empty_string,
    one_of,
    read_parameters,
    topic_name,
)
from t3dp_nodes.status import PeerChange, PeerWatcher, StatusReporter, ros_reporter, watch_list

NODE_NAME = "bridge"
CHUNK_TOPIC = graph.ACTION_CHUNK
ESTOP_TOPIC = graph.ESTOP
ENABLE_SERVICE = graph.ENABLE
STATUS_TOPIC = graph.STATUS
FORBIDDEN_COMMAND_TOPICS = ("joint_states",)
#: ``backend`` values: who talks to the arm.
BACKENDS = ("piper_ros", "piper_sdk")
#: piper_sdk backend: feedback read + published at this rate [Hz].
FEEDBACK_RATE_HZ = 100.0
#: Nodes whose liveliness the bridge can watch (``watch_nodes``).
WATCHABLE = ("policy", "perception", "language")


#: The bridge's defaults are the node's (one definition: :class:`BridgeConfig`).
_BRIDGE = BridgeConfig()

PARAMS: tuple[ParamSpec, ...] = (
    *params_from_config(_BRIDGE),
    ParamSpec("command_topic", graph.JOINT_COMMANDS, "driver command topic (never /joint_states)",
              check=topic_name(forbidden=(graph.DRIVER_JOINT_STATES,))),
    ParamSpec("joint_state_topic", graph.JOINT_STATES, "measured joint states of the driver (piper_sdk backend: published by "
              "the bridge, never /joint_states)", check=topic_name()),
    ParamSpec("backend", "piper_ros", "who talks to the arm: piper_ros (the AgileX ROS driver, command_topic) | piper_sdk "
              "(the bridge itself over CAN, can_port; no ROS driver)", check=one_of(BACKENDS)),
    ParamSpec("can_port", "can0", "piper_sdk backend: the arm's CAN interface (1 Mbit/s, up)", check=non_empty_string()),
    DRIVER_JOINT_NAMES_PARAM,
    ParamSpec("driver_speed_percent", 0, "the driver's speed (piper_ros: velocity[6] of each command, 1..100 %); "
              "0 = leave velocity empty (the driver's default); piper_sdk: MotionCtrl_2's speed, 0 = 100 %",
              check=as_int(lo=0, hi=100)),
    ParamSpec("watch_nodes", "policy,perception", "nodes whose liveliness (/t3dp/alive/<node>) the bridge watches: one "
              "that dies is reported within ~0.5 s and the bridge holds until it is back and sends a fresh chunk "
              "(comma-separated; empty: none)", check=watch_list(WATCHABLE)),
    ParamSpec("status_period_s", 2.0, "the same problem is reported at most once per this period [s]",
              check=as_float(lo=0.0, hi=3600.0)),
    ParamSpec("autostart", True, "main(): configure and activate on start (the bridge stays disabled)",
              check=as_bool()),
)

#: Parameters that are :class:`BridgeConfig` fields.
BRIDGE_PARAMS: tuple[str, ...] = tuple(f.name for f in fields(BridgeConfig) if f.name != "joint_names")


def config_from_values(values: dict[str, Any]) -> BridgeConfig:
    """:class:`BridgeConfig` from checked parameter values (raises ``BridgeConfigError``)."""
    return BridgeConfig(**{k: values[k] for k in BRIDGE_PARAMS})


def _is_forbidden(resolved: str) -> bool:
    return resolved.rstrip("/").rsplit("/", 1)[-1] in FORBIDDEN_COMMAND_TOPICS


class TopicSink:
    """``piper_ros`` backend: each command as a JointState on ``command_topic`` (a lifecycle publisher)."""

    def __init__(self, node: Any, topic: str, names: tuple[str, ...], speed_percent: int) -> None:
        self._node = node
        self.pub = node.create_lifecycle_publisher(JointState, topic, qos.JOINT_COMMAND)
        self.target = self.pub.topic_name
        self._names = names
        self._speed_percent = speed_percent

    def enable(self) -> str | None:
        """Nothing to do before the logic is enabled (the driver enables the arm itself)."""
        return None

    def send(self, positions: np.ndarray, now_ns: int) -> None:
        msg = joint_state_msg(positions, stamp_ns=now_ns, names=self._names)
        if self._speed_percent:
            msg.velocity = [0.0] * 6 + [float(self._speed_percent)]
        self.pub.publish(msg)

    def unheard(self) -> str | None:
        """Why commands reach no driver (nobody subscribes to the command topic), or None."""
        if self.pub.get_subscription_count() > 0:
            return None
        return (f"no node subscribes to {self.target}: the commands reach no driver (piper_ros's "
                "start_single_piper.launch.py remaps the driver's input to /joint_states; see docs/deployment.md)")

    def close(self) -> None:
        self._node.destroy_lifecycle_publisher(self.pub)


class CanSink:
    """``piper_sdk`` backend: each command straight to the arm over CAN (:class:`PiperCanArm`, connected)."""

    def __init__(self, arm: PiperCanArm) -> None:
        self.arm = arm
        self.target = f"piper_sdk on {arm.config.can_port}"

    def enable(self) -> str | None:
        """Energise the motors (``EnablePiper``, blocking up to ``enable_timeout_s``); None or why it failed."""
        try:
            self.arm.enable()
        except PiperCanError as exc:
            return str(exc)
        return None

    def send(self, positions: np.ndarray, now_ns: int) -> None:
        self.arm.send(positions)

    def unheard(self) -> str | None:
        return None  # a silent arm shows as stale feedback (the feedback timer reports it; the watchdog holds)

    def close(self) -> None:
        self.arm.close()


class BridgeNode(ReleasingNode):
    """Lifecycle node; everything is made in on_configure and freed in on_cleanup, commands flow only while
    active *and* enabled.

    ``arm_factory`` (default :class:`PiperCanArm`) makes the arm of the ``piper_sdk`` backend from its
    :class:`PiperCanConfig` (the tests pass one on python-can's virtual bus)."""

    def __init__(self, *, node_name: str = NODE_NAME, arm_factory: Callable[[PiperCanConfig], PiperCanArm] = PiperCanArm,
                 **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        declare_parameters(self, PARAMS, validate=config_from_values)
        self._lock = threading.Lock()
        self.logic: BridgeLogic | None = None
        self.status: StatusReporter | None = None
        self._active = False
        self._entities: dict[str, Any] = {}
        self._sink: TopicSink | CanSink | None = None
        self._driver_names: tuple[str, ...] = JOINT_NAMES
        self._arm_factory = arm_factory
        self.peers: PeerWatcher | None = None

    # lifecycle ---------------------------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            values = read_parameters(self, PARAMS)
            config = config_from_values(values)
        except (ParameterValidationError, ValueError) as exc:
            self.get_logger().error(f"configure failed: {exc}")
            return TransitionCallbackReturn.FAILURE
        self._driver_names = DRIVER_JOINT_NAMES[values["driver_joint_names"]]
        state_entities = self._make_sink(values)
        if state_entities is None:
            return TransitionCallbackReturn.FAILURE
        self.logic = BridgeLogic(config)
        status_pub = self.create_publisher(String, STATUS_TOPIC, qos.STATUS)
        self.status = ros_reporter(self, status_pub, period_s=values["status_period_s"], alive=NODE_NAME)
        self.peers = PeerWatcher.watch_nodes(
            self, self.status, values["watch_nodes"], on_change=self._on_peer,
            lost_note=": holding, no command until it is back and sends a fresh chunk",
            back_note=": resuming on its next chunk")
        self._entities = {
            "status_pub": status_pub,
            "chunk_sub": self.create_subscription(JointTrajectory, CHUNK_TOPIC, self._on_chunk, qos.ACTION_CHUNK),
            **state_entities,
            **{f"estop_sub_{k}": self.create_subscription(Bool, ESTOP_TOPIC, self._on_estop, profile)
               for k, profile in enumerate(qos.ESTOP_SUBSCRIPTIONS)},
            "enable_srv": self.create_service(SetBool, ENABLE_SERVICE, self._on_enable),
            "timer": self.create_timer(1.0 / config.tick_rate_hz, self._on_timer),
        }
        resolved = self._sink.target
        self.get_logger().info(
            f"configured: {CHUNK_TOPIC} -> {resolved} at {config.tick_rate_hz:g} Hz "
            f"({config.substeps} per {config.control_rate_hz:g} Hz control period), first {config.n_execute} of "
            f"{config.chunk_length} actions, max step {config.max_step_rad} rad / {config.max_step_gripper_m} m; "
            f"disabled until {ENABLE_SERVICE}"
        )
        return super().on_configure(state)

    def _make_sink(self, values: dict[str, Any]) -> dict[str, Any] | None:
        """The backend's command sink (``self._sink``) and its joint state entities, or None after logging why not."""
        if values["backend"] == "piper_ros":
            sink = TopicSink(self, values["command_topic"], self._driver_names, values["driver_speed_percent"])
            if _is_forbidden(sink.target):
                sink.close()
                self.get_logger().error(
                    f"configure failed: command topic resolves to {sink.target!r}; the bridge never publishes joint_states"
                )
                return None
            self._sink = sink
            return {"state_sub": self.create_subscription(
                JointState, values["joint_state_topic"], self._on_joint_state, qos.JOINT_STATES)}
        state_pub = self.create_publisher(JointState, values["joint_state_topic"], qos.DRIVER_STATE)
        if _is_forbidden(state_pub.topic_name):
            self.destroy_publisher(state_pub)
            self.get_logger().error(f"configure failed: joint_state_topic resolves to {state_pub.topic_name!r}; the bridge "
                                    "never publishes joint_states")
            return None
        try:
            arm = self._arm_factory(PiperCanConfig(can_port=values["can_port"], speed_percent=values["driver_speed_percent"] or 100))
            arm.connect()
        except (PiperCanError, ValueError) as exc:
            self.destroy_publisher(state_pub)
            self.get_logger().error(f"configure failed: {exc}")
            return None
        self._sink = CanSink(arm)
        return {"state_pub": state_pub, "feedback_timer": self.create_timer(1.0 / FEEDBACK_RATE_HZ, self._on_feedback)}

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        with self._lock:
            self._active = True
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        with self._lock:
            self._active = False
            if self.logic is not None:
                self.logic.reset()
        return super().on_deactivate(state)

    def _release(self) -> None:
        with self._lock:
            self._active = False
            self.logic = None
        ents, self._entities = self._entities, {}
        for name, ent in ents.items():
            if name.endswith("timer"):
                self.destroy_timer(ent)
            elif name.endswith("_sub"):
                self.destroy_subscription(ent)
            elif name.endswith("_srv"):
                self.destroy_service(ent)
            else:
                self.destroy_publisher(ent)
        self._close_sink()
        if self.status is not None:
            self.status.close()  # its /diagnostics heartbeat, liveliness beacon and peer watcher
        self.status = None
        self.peers = None

    def _close_sink(self) -> None:
        with self._lock:
            sink, self._sink = self._sink, None
        if sink is not None:
            sink.close()

    def _stop_workers(self) -> None:
        self._close_sink()  # destroy_node without cleanup (Ctrl-C, tests): the CAN bus is closed all the same

    # callbacks ---------------------------------------------------------------------------------------
    def _now_ns(self) -> int:
        return int(self.get_clock().now().nanoseconds)

    def _on_joint_state(self, msg: JointState) -> None:
        self._take_state(msg, self._now_ns(), stamp_ns=stamp_to_ns(msg.header.stamp) or None)

    def _on_feedback(self) -> None:
        """piper_sdk backend: the arm's newest feedback -> ``joint_state_topic`` and the logic (its age counts)."""
        sink, pub = self._sink, self._entities.get("state_pub")
        if not isinstance(sink, CanSink) or pub is None or not sink.arm.connected:
            return
        feedback = sink.arm.read_feedback()
        if feedback is None:
            with self._lock:
                if self.status is not None:
                    self.status.warn(f"no fresh joint feedback from the arm on {sink.arm.config.can_port} (holding)",
                                     key="arm:feedback")
            return
        now = self._now_ns()
        pub.publish(joint_state_msg(feedback.positions, stamp_ns=now, names=self._driver_names))
        self._take_state(feedback.positions, now, steady_ns=time.monotonic_ns() - int(feedback.age_s * 1e9))

    def _take_state(self, source: JointState | np.ndarray, now: int, *, steady_ns: int | None = None,
                    stamp_ns: int | None = None) -> None:
        """A measured state (a JointState matched by name, or positions in JOINT_NAMES order; ``stamp_ns`` its
        header stamp, 0 or None: unstamped) into the logic."""
        with self._lock:
            if self.logic is None:
                return
            try:
                q = joint_positions_from_msg(source, names=self._driver_names) if isinstance(source, JointState) else source
                jump = self.logic.on_joint_state(q, now, steady_ns=time.monotonic_ns() if steady_ns is None else steady_ns,
                                                 stamp_ns=stamp_ns)
                if jump is not None:
                    self.status.warn(f"joint state jumped: {jump} (a reset twin, a restarted driver, or a second "
                                     "publisher on the joint state topic?): motion dropped, waiting for a "
                                     "chunk planned after it", key="state:jump")
            except (JointStateError, StateRejectedError) as exc:
                if self.logic.state_problem is not None:  # an impossible reading: holding, an error
                    self.status.error(str(exc), key="state:impossible")
                else:
                    self.status.warn(f"joint state ignored: {exc}")

    def _on_chunk(self, msg: JointTrajectory) -> None:
        now = self._now_ns()
        with self._lock:
            if self.logic is None:
                return
            try:
                accepted = self.logic.on_chunk(chunk_from_msg(msg), now)
            except ChunkRejectedError as exc:
                self.status.error(f"chunk rejected: {exc}")
                return
            if not accepted:
                self.status.info(f"chunk ignored: {self.logic.ignored}", key="chunk:ignored")

    def _on_peer(self, change: PeerChange) -> None:
        """A watched node went or came back (its liveliness; the executor thread): hold at once, or may resume."""
        with self._lock:
            if self.logic is None:
                return
            if change.alive:
                self.logic.upstream_back(change.node)
            else:
                self.logic.upstream_lost(change.node, change.reason)

    def _on_estop(self, msg: Bool) -> None:
        with self._lock:
            if self.logic is None:
                return
            text = self.logic.on_estop(bool(msg.data))
            if msg.data:
                self.status.throttle.reset("estop")
                self.status.error(text, key="estop")
            else:
                self.status.info(text, key="estop:released")

    def _on_enable(self, request: SetBool.Request, response: SetBool.Response) -> SetBool.Response:
        with self._lock:
            unheard = None
            if self.logic is None or not self._active:
                response.success, response.message = False, "refused: the bridge node is not active"
            elif request.data and not self.logic.estop_pressed and (problem := self._sink.enable()):
                response.success, response.message = False, f"refused: {problem}"  # piper_sdk: the motors did not enable
            else:
                response.success, response.message = self.logic.set_enabled(bool(request.data))
                unheard = self._unheard() if response.success and request.data else None
                if unheard:
                    response.message += f"; but {unheard}"
            if self.status is not None:
                level = "info" if response.success and not unheard else "warn"
                self.status.throttle.reset()
                self.status.report(level, f"{graph.ENABLE} {bool(request.data)}: {response.message}")
        return response

    def _on_timer(self) -> None:
        now = self._now_ns()
        with self._lock:
            if self.logic is None or not self._active:
                return
            steady = time.monotonic_ns()
            cmd = self.logic.tick(now, steady_ns=steady)
            if self.logic.enabled:
                unheard = self._unheard()
                if unheard:
                    self.status.error(unheard, key="cmd:unheard")
                problem = self.logic.follow_problem(steady)
                if problem:
                    self.status.error(problem, key="cmd:not_followed")
                silent = None if self.logic.lost_upstream else self.logic.upstream_problem(now)  # gone says more
                if silent:
                    self.status.warn(silent, key="upstream:silent")
            if cmd is None:
                reason = self.logic.hold_reason
                if reason in WATCHDOG_REASONS:
                    self.status.warn(f"holding (no command published): {reason.value}", key=f"hold:{reason.name}")
                return
            self._publish(cmd, now)

    def _unheard(self) -> str | None:
        """Why commands reach no driver (nobody subscribes to the command topic), or None."""
        return None if self._sink is None else self._sink.unheard()

    def _publish(self, cmd: Command, now_ns: int) -> None:
        if not np.all(np.isfinite(cmd.positions)):  # BridgeLogic guarantees this; never forward NaN/inf anyway
            self.status.error("internal: non-finite command suppressed", key="cmd:nonfinite")
            return
        try:
            self._sink.send(cmd.positions, now_ns)
        except (PiperCanError, ValueError) as exc:  # piper_sdk: the bus went away, or a target it refuses
            self.status.error(f"command not sent: {exc}", key="cmd:send")
            return
        if cmd.limited.any():
            # beyond the reading tolerance: the policy asked for a pose the arm cannot take (a warning); within
            # it: the routine overshoot of a target at an end stop (the gripper fully open or closed), info
            far = cmd.limit_excess > self.logic.config.state_tolerance
            joints = ", ".join(n for n, f in zip(JOINT_NAMES, far if far.any() else cmd.limited) if f)
            if far.any():
                self.status.warn(f"target clamped to the position limits for {joints} (beyond the tolerance, by up "
                                 f"to {float(np.max(cmd.limit_excess[far])):.3g} rad or m)", key="clamp:limits")
            else:
                self.status.info(f"target clamped to the position limits for {joints} (within "
                                 f"state_limit_tolerance_rad)", key="clamp:limits-small")
        if cmd.step_limited.any():
            joints = ", ".join(n for n, f in zip(JOINT_NAMES, cmd.step_limited) if f)
            self.status.info(f"target change clamped to the max step for {joints}", key="clamp:step")


def main(args: list[str] | None = None) -> int:
    """Run the node (configure + activate unless ``autostart`` is false; it stays disabled) until Ctrl-C."""
    return run_node(BridgeNode, name="bridge", args=args, threads=1, lifecycle=True)


__all__ = ["BridgeNode", "config_from_values", "main"]

if __name__ == "__main__":
    sys.exit(main())
