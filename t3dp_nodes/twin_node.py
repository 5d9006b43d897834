"""The MuJoCo twin as a ROS 2 node ``twin``: stands in for the D435i (realsense-ros) and the PiPer driver.

Publishes
    ``/camera/camera/depth/color/points`` (sensor_msgs/PointCloud2): the twin camera's realsense-layout cloud in
    ``camera_depth_optical_frame`` [m] (x, y, z, rgb float32, point_step 20, unorganised) at
    ``camera_rate_hz`` (10) of sim time; reliable depth 1 like realsense-ros (``cloud_reliable`` false: best
    effort). Header stamp = sim time of the render.
    ``/joint_states_single`` (sensor_msgs/JointState, joint1..joint6 [rad], gripper opening [m]) at
    ``joint_state_rate_hz`` (50) of sim time, reliable depth 10. As the AgileX driver, nothing is published while
    any joint is beyond +-3.5 rad. Never ``/joint_states``.
    ``/clock`` (rosgraph_msgs/Clock): the sim time after every physics tick (``publish_clock``). The twin's own
    timer runs on the wall clock; every other node of a twin graph runs with ``use_sim_time``.
    ``/t3dp/status``: ``twin: info: episode 1/1 done: success ... final error 0.012 m ...`` at every episode end.

Obeys
    ``/joint_ctrl_single`` (sensor_msgs/JointState, reliable depth 1), as ``piper_single_ctrl`` does: the
    latest command (matched by name; joint1..joint6 [rad], gripper [m]) is the servo target until the next one;
    before any command (and after each episode reset) the arm holds the ready pose. Commands are clamped to the
    joint limits and approached at the velocity limits by the twin's servos (:class:`t3dp_sim.env.TwinEnv`);
    ``velocity[6]`` (the driver's speed percentage) is ignored. A command with a missing joint or NaN is ignored
    with a status line. ``/joint_states`` is never subscribed or published.

Time and stepping
    One tick = ``1 / joint_state_rate_hz`` s of physics (TwinEnv with that control period). The simulation runs
    on the node's own thread (MuJoCo + the EGL renderer stay on one thread; commands arrive through the
    executor and are handed over under a lock), paced so that sim time = ``real_time_factor`` x wall time: a
    tick that comes late (rendering) is followed by ticks without sleeping until the sim caught up, unless it is
    more than ``max_ticks_per_callback`` ticks behind, in which case it continues from now (slower than real
    time, as fast as rendering allows). ``real_time_factor`` 0 never sleeps. Sim time starts at
    ``start_time_s`` and never goes backwards: each episode continues the time line (TwinEnv's own episode
    clock restarts at 0; the node adds an offset). An episode reset skips ``reset_pause_s`` (2 s) of sim time, as
    an operator's reset of the scene takes seconds on the robot: the arm and the object are put back at once, and
    the clock moves on by more than the bridge's ``chunk_timeout_ms`` (1.5 s) and a chunk's horizon (1.6 s), so
    nothing planned in the episode before (the chunk being executed, the planner's history and its consistency
    guide) is used in the next. Without the pause (0) the bridge would go on executing the pre-reset chunk from
    the teleported arm and the first chunk after it would be planned on a history spanning two scenes: the next
    episodes failed (``docs/deployment.md``, "Soak").

Episodes
    The target (for success and final error) is ``spec`` (``"x,y"`` for placements, ``"x,y,z"`` for reach [m,
    base_link]) or, when empty, the one ``instruction`` asks for (in the task's template or one of its phrasings; give
    ``spec`` for any other wording), or, when both are empty,
    the task's first training specification. The object starts at ``start`` (``"x,y,yaw"``) or, when empty, at a
    point drawn from the task's start region with the episode's seed. An episode lasts ``episode_s`` of sim time (0: the task's
    :data:`t3dp_sim.env.DEFAULT_MAX_STEPS` x :data:`~t3dp_sim.env.CONTROL_PERIOD_S`), or, with ``end_on_success`` (default), until the task has been
    successful for :data:`t3dp_sim.env.SETTLE_STEPS` control periods (checked every tick), as the twin evaluator's
    episodes end: the arm acting on after a finished placement can knock the object over, and an operator stops
    it instead; at its end the final error and success are reported and the
    next episode starts (``episodes``; 0 = forever) with seed ``seed + episode``. After the last episode the arm
    keeps being simulated (commands still obeyed) but nothing more is evaluated; :attr:`TwinNode.finished`
    turns true.

Run: ``python -m t3dp_nodes.twin_node --ros-args -p task:=reach`` (``t3dp up --twin reach`` runs it with the
whole graph).
"""

from __future__ import annotations

import sys
import threading
import time
import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import String

from t3dp_core import graph
from t3dp_core.kinematics.piper import READY_Q
from t3dp_core.robot import JOINT_NAMES
from t3dp_core.tasks import TASKS, InstructionError, get_task, parse_numbers
from t3dp_nodes import qos
from t3dp_nodes.runner import run_node
from t3dp_nodes.codecs import NS_PER_S, JointStateError, clock_msg, cloud_to_msg, joint_positions_from_msg, joint_state_msg
from t3dp_nodes.params import (
    ParameterValidationError,
    ParamSpec,
    as_bool,
    as_float,
    as_int,
    check_values,
    declare_parameters,
    one_of,
    topic_name,
)
from t3dp_nodes.status import StatusReporter, ros_reporter

NODE_NAME = "twin"
STATUS_TOPIC = graph.STATUS
DRIVER_SILENT_RAD = 3.5  # the AgileX driver publishes no joint state beyond this


class TwinNodeError(ValueError):
    """A twin setting is invalid (unknown task, unparsable spec, rates that do not fit the physics step)."""


@dataclass(frozen=True)
class EpisodeResult:
    """One finished episode: ``final_error_m`` (placement: object to target in the table plane; reach: tool to
    target [m]), ``success`` (the task's test), the specification [m] and its sim duration [s]."""

    index: int
    success: bool
    final_error_m: float
    spec: tuple[float, ...]
    duration_s: float
    commands: int


PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("task", "reach", "task family of the twin scene", check=one_of(TASKS)),
    ParamSpec("spec", "", "episode target 'x,y' (placements) or 'x,y,z' (reach) [m, base_link]; empty = instruction"),
    ParamSpec("instruction", "", "instruction whose target is the episode's (used when spec is empty)"),
    ParamSpec("start", "", "object start 'x,y,yaw' [m, m, rad, base_link] of every episode; empty = drawn from the "
              "task's start region with the episode's seed (no object: must be empty)"),
    ParamSpec("seed", 0, "seed of episode 0 (object start, camera noise); episode k uses seed + k",
              check=as_int(lo=0, hi=2**31 - 1)),
    ParamSpec("episodes", 1, "episodes to evaluate; 0 = forever", check=as_int(lo=0, hi=1_000_000)),
    ParamSpec("episode_s", 0.0, "sim duration of an episode [s]; 0 = the task's default (max steps x 0.1 s)",
              check=as_float(lo=0.0, hi=86_400.0)),
    ParamSpec("joint_state_rate_hz", 50.0, "joint state rate = physics tick rate [Hz of sim time]",
              check=as_float(lo=1.0, hi=500.0)),
    ParamSpec("camera_rate_hz", 10.0, "cloud rate [Hz of sim time]", check=as_float(lo=0.1, hi=90.0)),
    ParamSpec("end_on_success", True, "end an episode once the task has been successful for SETTLE_STEPS control "
              "periods (0.3 s), as the twin evaluator's episodes end; false: only at episode_s", check=as_bool()),
    ParamSpec("reset_pause_s", 2.0, "sim time skipped at each episode reset [s] (module doc: longer than the "
              "bridge's chunk_timeout_ms and a chunk's horizon, so no plan of one episode runs in the next)",
              check=as_float(lo=0.0, hi=3600.0)),
    ParamSpec("real_time_factor", 1.0, "sim time per wall time; 0 = as fast as possible",
              check=as_float(lo=0.0, hi=100.0)),
    ParamSpec("max_ticks_per_callback", 10, "ticks the simulation may fall behind real time and still catch up "
              "(stepping without sleeping); further behind it continues from now", check=as_int(lo=1, hi=1000)),
    ParamSpec("start_time_s", 1.0, "sim time of the first tick [s] (ROS time 0 means unset)",
              check=as_float(lo=0.0, hi=1e9, lo_open=True)),
    ParamSpec("camera_noise", False, "apply the D435i depth-noise model", check=as_bool()),
    ParamSpec("cloud_reliable", True, "publish clouds reliable (as realsense-ros) instead of best effort",
              check=as_bool()),
    ParamSpec("publish_clock", True, "publish /clock", check=as_bool()),
    ParamSpec("cloud_topic", graph.CLOUD, "cloud out", check=topic_name()),
    ParamSpec("joint_state_topic", graph.JOINT_STATES, "joint states out (never /joint_states)",
              check=topic_name(forbidden=(graph.DRIVER_JOINT_STATES,))),
    ParamSpec("command_topic", graph.JOINT_COMMANDS, "driver command topic in (never /joint_states)",
              check=topic_name(forbidden=(graph.DRIVER_JOINT_STATES,))),
    ParamSpec("status_period_s", 2.0, "the same problem is reported at most once per this period [s]",
              check=as_float(lo=0.0, hi=3600.0)),
    ParamSpec("autostart", True, "start stepping when constructed (else call start())", check=as_bool()),
)


def _parse_start(text: str, *, has_object: bool) -> np.ndarray | None:
    """``"x,y,yaw"`` -> (3,) [m, m, rad]; empty -> None (drawn per episode). TwinNodeError when malformed."""
    if not text.strip():
        return None
    if not has_object:
        raise TwinNodeError(f"start {text!r} given, but the task has no object")
    try:
        values = parse_numbers(text)
    except ValueError:
        raise TwinNodeError(f"start {text!r} is not comma-separated numbers (x [m], y [m], yaw [rad])") from None
    if values.size != 3 or not np.all(np.isfinite(values)):
        raise TwinNodeError(f"start needs 3 finite values (x [m], y [m], yaw [rad]), got {text!r}")
    return values


class TwinNode(Node):
    """The twin (see the module doc). Parameters are read once at construction (invalid ones raise
    :class:`ParameterValidationError` / :class:`TwinNodeError`); ``start()`` begins stepping."""

    def __init__(self, *, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        overrides = list(kwargs.pop("parameter_overrides", None) or [])
        overrides.append(Parameter("use_sim_time", value=False))  # the twin is the clock's source
        super().__init__(node_name, parameter_overrides=overrides, **kwargs)
        declare_parameters(self, PARAMS)
        values = check_values({s.name: self.get_parameter(s.name).value for s in PARAMS}, PARAMS)
        self.values = values
        self.task = get_task(values["task"])
        try:
            self.spec = self.task.resolve_target(spec=values["spec"], instruction=values["instruction"])
        except InstructionError as exc:
            raise TwinNodeError(str(exc)) from None
        self.start_pose = _parse_start(values["start"], has_object=bool(self.task.object_name))
        tick_s = 1.0 / values["joint_state_rate_hz"]
        from t3dp_sim.env import CONTROL_PERIOD_S, DEFAULT_MAX_STEPS, READY_OPENING, SETTLE_STEPS
        from t3dp_sim.piper_mjcf import PHYSICS_TIMESTEP_S

        steps = int(round(tick_s / PHYSICS_TIMESTEP_S))
        if steps < 1 or abs(steps * PHYSICS_TIMESTEP_S - tick_s) > 1e-9:
            raise TwinNodeError(f"1 / joint_state_rate_hz must be a multiple of the {PHYSICS_TIMESTEP_S * 1e3:g} ms physics "
                                f"step, got {values['joint_state_rate_hz']} Hz")
        self.tick_ns = int(round(steps * PHYSICS_TIMESTEP_S * NS_PER_S))
        ticks_per_frame = values["joint_state_rate_hz"] / values["camera_rate_hz"]
        if ticks_per_frame < 1 or abs(ticks_per_frame - round(ticks_per_frame)) > 1e-6:
            raise TwinNodeError("joint_state_rate_hz must be a whole multiple of camera_rate_hz")
        self.ticks_per_frame = int(round(ticks_per_frame))
        episode_s = values["episode_s"] or DEFAULT_MAX_STEPS[self.task.name] * CONTROL_PERIOD_S
        self.episode_ticks = max(1, int(round(episode_s * NS_PER_S / self.tick_ns)))
        # success held this long ends the episode (end_on_success): SETTLE_STEPS control periods
        self.settle_ticks = max(1, int(round(SETTLE_STEPS * CONTROL_PERIOD_S * NS_PER_S / self.tick_ns)))
        self._success_ticks = 0
        self.hold_target = np.r_[np.asarray(READY_Q[:6], np.float64), READY_OPENING]

        self._lock = threading.Lock()
        self._env = None
        self._camera = None
        self._target: np.ndarray | None = None
        self._commands = 0
        self._episode = 0
        self._ticks = 0  # ticks of the current episode
        self._total_ticks = 0
        self._time_base_ns = int(values["start_time_s"] * NS_PER_S)
        self._sim_ns = self._time_base_ns
        self.results: list[EpisodeResult] = []
        self.finished = False
        self.clouds_published = 0
        self.joint_states_published = 0

        self._cmd_group = MutuallyExclusiveCallbackGroup()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        cloud_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, durability=DurabilityPolicy.VOLATILE,
                               reliability=ReliabilityPolicy.RELIABLE if values["cloud_reliable"] else ReliabilityPolicy.BEST_EFFORT)
        js_qos = qos.DRIVER_STATE
        self._cloud_pub = self.create_publisher(PointCloud2, values["cloud_topic"], cloud_qos)
        self._js_pub = self.create_publisher(JointState, values["joint_state_topic"], js_qos)
        self._clock_pub = self.create_publisher(Clock, graph.CLOCK, qos.SERIES) if values["publish_clock"] else None
        self._status_pub = self.create_publisher(String, STATUS_TOPIC, qos.STATUS)
        self.status: StatusReporter = ros_reporter(self, self._status_pub, period_s=values["status_period_s"])
        self._cmd_sub = self.create_subscription(JointState, values["command_topic"], self._on_command,
                                                 qos.JOINT_COMMAND, callback_group=self._cmd_group)
        if values["autostart"]:
            self.start()

    # ---------------------------------------------------------------------------------------- control
    @property
    def sim_time_ns(self) -> int:
        """Current sim time [ns] (what ``/clock`` says)."""
        return self._sim_ns

    @property
    def target(self) -> np.ndarray:
        """The servo target now (7,) [rad x6, m]: the latest command, else the ready pose."""
        with self._lock:
            return (self._target if self._target is not None else self.hold_target).copy()

    def measured_state(self) -> np.ndarray | None:
        """(7,) measured joints [rad x6, m], None before start."""
        return None if self._env is None else self._env.measured_state()

    def current_result(self) -> EpisodeResult | None:
        """The running episode evaluated now (None before start or after the last episode)."""
        env = self._env
        if env is None or self.finished:
            return None
        with self._lock:
            commands = self._commands
        return EpisodeResult(index=self._episode, success=bool(env.success()), final_error_m=float(env.final_error()),
                             spec=tuple(float(v) for v in self.spec), duration_s=self._ticks * self.tick_ns / NS_PER_S,
                             commands=commands)

    def start(self) -> None:
        """Start the simulation thread (idempotent): it builds the scene and the camera, runs the episodes and
        publishes. Everything MuJoCo / GL happens on that one thread (an EGL context is bound to the thread that
        made it current, and executor callbacks hop between pool threads)."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._ready.clear()
        self._thread = threading.Thread(target=self._run, name="t3dp-twin", daemon=True)
        _STARTED.add(self)
        try:
            self._thread.start()
            ready = self._ready.wait(timeout=60.0)
        except BaseException:
            # Ctrl-C while the thread starts or builds the scene and the EGL context: stop it before the process
            # exits (a daemon thread inside MuJoCo / EGL at interpreter exit is a SIGSEGV), then let the interrupt go on
            self.stop()
            raise
        if not ready or self._error is not None:
            self.stop()
            raise TwinNodeError(f"twin failed to start: {self._error!r}")

    def stop(self) -> None:
        """Stop the simulation thread and free the renderer (idempotent)."""
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            join_thread(thread, timeout_s=10.0)

    def destroy_node(self) -> None:
        self.stop()
        super().destroy_node()

    def _reset_episode(self) -> None:
        seed = self.values["seed"] + self._episode
        self._env.reset(spec=self.spec, start=self.start_pose, seed=seed)
        self._camera.reseed(seed)
        with self._lock:
            self._target = None
            self._commands = 0
        self._ticks = 0
        self._success_ticks = 0

    # ---------------------------------------------------------------------------------------- callbacks
    def _on_command(self, msg: JointState) -> None:
        try:
            q = joint_positions_from_msg(msg)
        except JointStateError as exc:
            self.status.warn(f"command ignored: {exc}", key="cmd:bad")
            return
        with self._lock:
            self._target = q
            self._commands += 1

    def _run(self) -> None:
        from t3dp_sim.camera import DepthCamera, DepthNoise
        from t3dp_sim.env import TwinEnv

        try:
            self._env = TwinEnv(self.task.name, control_period_s=self.tick_ns / NS_PER_S, render=False,
                                max_steps=10**9, seed=self.values["seed"])
            noise = DepthNoise() if self.values["camera_noise"] else None
            self._camera = DepthCamera(self._env.model, self._env.data, noise=noise, seed=self.values["seed"])
            self._reset_episode()
        except Exception as exc:  # noqa: BLE001 - reported by start()
            self._error = exc
            self._ready.set()
            self._close_sim()
            return
        rtf = self.values["real_time_factor"]
        self.get_logger().info(
            f"twin {self.task.name}: target {np.round(self.spec, 3).tolist()} m, "
            f"{NS_PER_S / self.tick_ns:g} Hz joint states, {self.values['camera_rate_hz']:g} Hz clouds, "
            f"episodes of {self.episode_ticks * self.tick_ns / NS_PER_S:g} s, real-time factor {rtf:g}"
        )
        self._ready.set()
        tick_wall_s = self.tick_ns / NS_PER_S / rtf if rtf > 0 else 0.0
        next_wall = time.monotonic()
        try:
            while not self._stop.is_set():
                self._tick()
                if self._total_ticks % self.ticks_per_frame == 0:
                    self._publish_cloud()
                if rtf > 0:
                    next_wall += tick_wall_s
                    late = time.monotonic() - next_wall
                    if late > self.values["max_ticks_per_callback"] * tick_wall_s:
                        next_wall = time.monotonic()  # too far behind: continue from now (slower than real time)
                    elif late < 0:
                        self._stop.wait(-late)
        except Exception as exc:  # noqa: BLE001 - keep the node alive, say why the twin stopped
            if not self.context.ok():
                return  # the process is shutting down (Ctrl-C / SIGTERM): nothing to report to
            self._error = exc
            self.status.error(f"twin stopped: {type(exc).__name__}: {exc}", key="twin:crash")
        finally:
            self._close_sim()

    def _close_sim(self) -> None:
        if self._camera is not None:
            self._camera.close()
        if self._env is not None:
            self._env.close()

    def _tick(self) -> None:
        from t3dp_sim.env import ActionError

        target = self.target
        try:
            self._env.step(target)
        except ActionError as exc:  # joint_positions_from_msg already refuses NaN; keep the twin alive anyway
            self.status.error(f"command not applied: {exc}", key="cmd:action")
            self._env.step(self.hold_target)
        self._ticks += 1
        self._total_ticks += 1
        self._sim_ns = self._time_base_ns + int(round(self._env.data.time * NS_PER_S))
        if self._clock_pub is not None:
            self._clock_pub.publish(clock_msg(stamp_ns=self._sim_ns))
        q = self._env.measured_state()
        if np.all(np.abs(q[:6]) <= DRIVER_SILENT_RAD):
            self._js_pub.publish(joint_state_msg(q, stamp_ns=self._sim_ns, names=JOINT_NAMES))
            self.joint_states_published += 1
        if self.finished:
            return
        if self.values["end_on_success"]:
            self._success_ticks = self._success_ticks + 1 if self._env.success() else 0
        if self._ticks >= self.episode_ticks or self._success_ticks >= self.settle_ticks:
            self._end_episode()

    def _publish_cloud(self) -> None:
        cloud = self._camera.capture(stamp_ns=self._sim_ns)
        self._cloud_pub.publish(cloud_to_msg(cloud))
        self.clouds_published += 1

    def _end_episode(self) -> None:
        env = self._env
        with self._lock:
            commands = self._commands
        result = EpisodeResult(
            index=self._episode, success=bool(env.success()), final_error_m=float(env.final_error()),
            spec=tuple(float(v) for v in self.spec), duration_s=self._ticks * self.tick_ns / NS_PER_S,
            commands=commands,
        )
        self.results.append(result)
        total = self.values["episodes"]
        of = f"/{total}" if total else ""
        last = bool(total) and result.index + 1 >= total
        pause = self.values["reset_pause_s"]
        skips = f", sim time skips {pause:g} s (the graph's stale-chunk holds that follow are the reset's)" if pause > 0 else ""
        reset = "" if last else "; resetting the scene" + skips
        self.status.info(
            f"episode {result.index + 1}{of} done: {'success' if result.success else 'failure'}, final error "
            f"{result.final_error_m:.4f} m ({self.task.name}, target {[round(v, 3) for v in result.spec]} m, "
            f"{result.duration_s:g} s sim, {commands} commands)" + reset,
            key=f"episode:{result.index}",
        )
        self._episode += 1
        if total and self._episode >= total:
            self.finished = True
            return
        # the first tick of the next episode (TwinEnv time one tick) comes one tick + the pause after the last one
        self._time_base_ns = self._sim_ns + int(round(pause * NS_PER_S))
        self._reset_episode()


#: Twin nodes whose sim thread was started in this process (:func:`main` stops them all on its way out).
_STARTED: "weakref.WeakSet[TwinNode]" = weakref.WeakSet()


def join_thread(thread: threading.Thread, *, timeout_s: float, launch_s: float = 1.0) -> None:
    """Join ``thread`` [s], which a Ctrl-C inside ``Thread.start()`` may have left not started or still starting.

    ``Thread.join`` raises ``RuntimeError`` on a thread whose start has not been acknowledged yet: that is retried for
    up to ``launch_s`` (a thread that was launched acknowledges within milliseconds, then sees the stop event); a
    thread that never started is given up on after that, as there is nothing to stop.
    """
    give_up = time.monotonic() + launch_s
    while True:
        try:
            thread.join(timeout=timeout_s)
            return
        except RuntimeError:
            if time.monotonic() >= give_up:
                return
            time.sleep(0.005)


def main(args: list[str] | None = None) -> int:
    """Run the twin alone (the rest of the graph elsewhere) until Ctrl-C; exit 1 on invalid parameters."""
    # MuJoCo and the renderer load before the node exists: a Ctrl-C that comes once the node is in the ROS graph
    # cannot land inside MuJoCo's module initialisation (ImportError: initialization failed, exit 1). Here, not at
    # module import: t3dp up imports this module to run the twin in-process, and MuJoCo costs ~0.9 s and ~55 MB there.
    import t3dp_sim.camera  # noqa: F401
    import t3dp_sim.env  # noqa: F401

    try:
        return run_node(TwinNode, name="twin", args=args, threads=2, lifecycle=False,
                        startup_errors=(ParameterValidationError, TwinNodeError, ValueError))
    finally:
        # a Ctrl-C that shut the context while the node was still being made leaves run_node without the node
        # to destroy: stop every sim thread started here before the interpreter exits (a daemon thread inside
        # MuJoCo / EGL at exit is a SIGSEGV)
        for node in list(_STARTED):
            node.stop()


__all__ = ["EpisodeResult", "TwinNode", "TwinNodeError", "join_thread", "main"]

if __name__ == "__main__":
    sys.exit(main())
