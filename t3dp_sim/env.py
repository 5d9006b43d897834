"""The twin as a control environment: joint-target actions at the policy's control period, D435i observations.

    env = TwinEnv("move_pill_bottle")
    obs = env.reset(spec=(0.30, 0.05), start=(0.27, -0.15, 0.0), seed=0)
    obs, reward, done, info = env.step(action)     # action (7,): joint1..joint6 [rad], gripper opening [m]

Frames and units
----------------
Everything is in ``base_link`` [m] (the table top is z = 0); joint vectors follow
:data:`t3dp_core.robot.JOINT_NAMES` (joint1..joint6 [rad], then the gripper opening [m]); times are simulation
time (``stamp_ns`` [ns], reset to 0 when an episode starts).

Control
-------
One control period (default 0.1 s) = ``control_period_s / 0.002`` physics steps of 2 ms (50 by default). The
action is a position target for the PiPer's servos, as the AgileX driver takes it on ``joint_ctrl_single``:

* a non-finite action (NaN / inf) or one of the wrong shape **raises** :class:`ActionError` and nothing reaches
  the physics;
* a finite action outside the joint limits (:data:`t3dp_core.robot.POSITION_LOWER` / ``POSITION_UPPER``) is
  **clamped** to them (``info["action_clamped"]`` says so; ``info["applied_action"]`` is what was applied);
* like the driver's trajectory generator, the servo setpoint then moves toward the target at most at the
  velocity limits (:data:`t3dp_core.robot.VELOCITY_LIMIT`) per physics step, so a far target is approached at
  the joints' top speed instead of as a step.

Observation: ``cloud`` (the D435i's realsense-layout :class:`~t3dp_core.pointcloud.CloudBuffer` in
``camera_depth_optical_frame``), ``points`` (512 x 3 [m, base_link] from :class:`CloudPreprocessor` with the
shipped calibration file ``calibration/twin_d435i.yaml``), ``state`` (measured joint positions and measured
opening) and ``stamp_ns``. With ``render=False`` the cloud and the points are ``None`` (fast physics-only runs).

Reward and success
------------------
Placement tasks (the specification is the object's target centre (x, y) on the table):
``reward = -d_place - 0.5 d_reach + 0.25 [lifted] + 1.0 [success]`` with ``d_place`` the table-plane distance of
the object centre to the target [m] and ``d_reach`` the distance of the tool point to the object's grasp point
[m]. Success: ``d_place <= task.success_threshold`` (3 cm) with the object released (no contact with the arm),
resting (speed < 2 cm/s) upright (tilt < 15 deg) on the table. Reach (the specification is the tool point
(x, y, z)): ``reward = -d_tool + 1.0 [success]``; success when ``d_tool <= 2.5 cm``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from t3dp_core.calibration import Calibration, load_calibration
from t3dp_core.calibration.defaults import TWIN_CALIBRATION_FILE
from t3dp_core.kinematics.piper import READY_Q
from t3dp_core.pointcloud import CloudBuffer, CloudPreprocessor
from t3dp_core.robot import ACTION_DIM, ARM_JOINT_NAMES, POSITION_LOWER, POSITION_UPPER, VELOCITY_LIMIT
from t3dp_core.tasks import TASKS, TaskSpec, get_task
from t3dp_sim.camera import DepthCamera, DepthNoise
from t3dp_sim.piper_mjcf import ACTUATOR_NAMES, GRIPPER_TENDON, TOOL_SITE
from t3dp_sim.scene import (
    OBJECT_BODY,
    OBJECT_GEOM,
    TASK_OBJECTS,
    ObjectSpec,
    build_scene,
    get_object_pose,
    set_object_pose,
)

__all__ = [
    "Observation",
    "TwinEnv",
    "EnvError",
    "ActionError",
    "READY_OPENING",
    "CONTROL_PERIOD_S",
    "DEFAULT_MAX_STEPS",
    "SETTLE_TIME_S",
]

#: Gripper opening at the ready pose [m] (fully open).
READY_OPENING = 0.07
#: The twin's control period [s]: demonstrations, the evaluator and the twin node step the policy at 10 Hz.
CONTROL_PERIOD_S = 0.1
#: Episode length limit per task [control steps] (``done`` turns True when it is reached).
DEFAULT_MAX_STEPS = {"move_pill_bottle": 240, "move_stapler": 240, "reach": 80}
#: Consecutive successful control steps that end an episode (0.3 s at 10 Hz): the protocol of the twin evaluator
#: (:mod:`t3dp_sim.evaluate`) and of the twin node (``end_on_success``), as an operator stops the arm once the task is
#: done. A placement's success already requires the object released and at rest.
SETTLE_STEPS = 3
#: Physics time run at reset, arm held at the ready pose, so the object settles on the table [s].
SETTLE_TIME_S = 0.2
#: What an episode can come to (:meth:`TwinEnv.outcome`); ``refused`` is kept to read results of evaluators before
#: session 6, which ended an episode on a refused chunk (the robot's path now holds and replans instead).
OUTCOMES = ("success", "never_lifted", "toppled", "not_released", "placed_off", "unsettled", "off_target", "refused")
#: Resting / upright thresholds of the success test.
REST_SPEED = 0.02  # [m/s]
MAX_TILT = math.radians(15.0)
#: Shaping weights of the placement reward.
REACH_WEIGHT = 0.5
LIFT_BONUS = 0.25
SUCCESS_BONUS = 1.0


class EnvError(RuntimeError):
    """The environment was used out of order (step before reset) or reset with an invalid option."""


class ActionError(ValueError):
    """An action is malformed (wrong shape, NaN or inf); it is refused before it reaches the physics."""


@dataclass(frozen=True)
class Observation:
    """What the policy sees after a reset or a step.

    ``cloud``: the D435i frame (realsense layout, ``camera_depth_optical_frame``), ``None`` without rendering.
    ``points``: (512, 3) float32 [m, base_link] from the shipped calibration, ``None`` without rendering.
    ``state``: (7,) measured joint1..joint6 [rad] and measured gripper opening [m].
    ``stamp_ns``: simulation time of the observation [ns] since the episode start.
    """

    cloud: CloudBuffer | None
    points: np.ndarray | None
    state: np.ndarray
    stamp_ns: int


class TwinEnv:
    """MuJoCo twin of one task family (see the module docstring for control, reward and success).

    Args:
        task_name: ``move_pill_bottle``, ``move_stapler`` or ``reach``.
        control_period_s: one action's duration [s]; a multiple of the 2 ms physics step.
        seed: default seed of :meth:`reset` (object start, camera noise); frame k's point sampling uses seed k.
        camera_noise: optional :class:`DepthNoise` of the D435i model.
        render: render the camera (``False``: observations without cloud / points, much faster).
        calibration_path: calibration file the observation points are computed with (the shipped twin file).
        max_steps: episode length limit [control steps]; default :data:`DEFAULT_MAX_STEPS`.
    """

    def __init__(self, task_name: str, *, control_period_s: float = CONTROL_PERIOD_S, seed: int = 0,
                 camera_noise: DepthNoise | None = None, render: bool = True,
                 calibration_path: str | Path = TWIN_CALIBRATION_FILE, max_steps: int | None = None) -> None:
        if task_name not in TASKS:
            raise EnvError(f"unknown task {task_name!r}; choose from {', '.join(TASKS)}")
        self.task: TaskSpec = get_task(task_name)
        self.task_name = task_name
        self.object: ObjectSpec | None = TASK_OBJECTS.get(task_name)
        self.model = build_scene(task_name)
        self.data = mujoco.MjData(self.model)
        dt = float(self.model.opt.timestep)
        n_sub = int(round(control_period_s / dt))
        if not math.isfinite(control_period_s) or n_sub < 1 or abs(n_sub * dt - control_period_s) > 1e-9:
            raise EnvError(f"control_period_s must be a positive multiple of the {dt * 1e3:g} ms physics step, "
                           f"got {control_period_s}")
        self.control_period_s = float(control_period_s)
        self.physics_steps_per_control = n_sub
        self.max_steps = int(max_steps if max_steps is not None else DEFAULT_MAX_STEPS[task_name])
        if self.max_steps < 1:
            raise EnvError(f"max_steps must be >= 1, got {self.max_steps}")
        self.seed = int(seed)
        self.render = bool(render)
        self.calibration: Calibration = load_calibration(calibration_path)
        self.preprocessor = CloudPreprocessor(calibration=self.calibration)
        self.camera: DepthCamera | None = (
            DepthCamera(self.model, self.data, noise=camera_noise, seed=self.seed) if self.render else None)
        m = self.model
        self._arm_qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in ARM_JOINT_NAMES])
        self._arm_dadr = np.array([m.jnt_dofadr[m.joint(n).id] for n in ARM_JOINT_NAMES])
        self._act = np.array([m.actuator(n).id for n in ACTUATOR_NAMES])
        self._tendon = m.tendon(GRIPPER_TENDON).id
        self._tool = m.site(TOOL_SITE).id
        self._finger_qadr = [m.jnt_qposadr[m.joint(n).id] for n in ("joint7", "joint8")]
        robot_bodies = {m.body(n).id for n in ("base_link",)} | {
            b for b in range(m.nbody) if m.body_gravcomp[b] > 0}
        self._robot_geoms = np.array([m.geom_bodyid[g] in robot_bodies for g in range(m.ngeom)])
        self._object_geom = m.geom(OBJECT_GEOM).id if self.object is not None else -1
        self._object_body = m.body(OBJECT_BODY).id if self.object is not None else -1
        self._max_rate = VELOCITY_LIMIT * dt  # setpoint change per physics step
        self._spec: np.ndarray | None = None
        self._start: np.ndarray | None = None
        self._episode_seed = self.seed
        self._steps = 0

    # ------------------------------------------------------------------------------------------ lifecycle

    def close(self) -> None:
        """Release the renderer (idempotent)."""
        if self.camera is not None:
            self.camera.close()

    def __enter__(self) -> TwinEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------ episode

    @property
    def spec(self) -> np.ndarray:
        """The current episode's specification [m, base_link]."""
        if self._spec is None:
            raise EnvError("call reset() first")
        return self._spec.copy()

    @property
    def start(self) -> np.ndarray | None:
        """The current episode's object start (x, y, yaw) [m, m, rad], None for reach."""
        return None if self._start is None else self._start.copy()

    @property
    def steps(self) -> int:
        """Control steps taken in this episode."""
        return self._steps

    def reset(self, *, spec, start=None, seed: int | None = None, check_feasible: bool = True) -> Observation:
        """Start an episode: arm at the ready pose (:data:`READY_Q`, gripper open), object at ``start``.

        Args:
            spec: the task's specification [m, base_link] ((x, y) target for placements, (x, y, z) for reach).
            start: object start (x, y, yaw) [m, m, rad]; ``None`` draws one uniformly from the task's start
                region with ``seed``. Must be ``None`` for ``reach`` (no object).
            seed: episode seed (start draw, camera noise); default the env's seed. The 512-point sampling of
                frame k uses seed k (the bag converter's convention), whatever the episode seed.
            check_feasible: refuse a specification outside the task's feasible region.

        Raises:
            EnvError: malformed / infeasible spec, malformed start, or a start given for ``reach``.
        """
        spec_arr = np.asarray(spec, dtype=np.float64).reshape(-1)
        if spec_arr.size != self.task.dim or not np.all(np.isfinite(spec_arr)):
            raise EnvError(f"{self.task_name}: spec must be {self.task.dim} finite values "
                           f"({', '.join(self.task.spec_names)}) [m], got {spec!r}")
        if check_feasible and not self.task.feasible(spec_arr):
            raise EnvError(f"{self.task_name}: spec {spec_arr.tolist()} is outside the feasible region")
        seed = self.seed if seed is None else int(seed)
        rng = np.random.default_rng([seed, 104729])
        if self.object is None:
            if start is not None:
                raise EnvError(f"{self.task_name} has no object: start must be None, got {start!r}")
            start_arr = None
        elif start is None:
            t = self.task
            xy = np.asarray(t.nominal_start) + rng.uniform(-t.start_jitter, t.start_jitter, 2)
            yaw = rng.uniform(-t.start_yaw_range, t.start_yaw_range) if t.start_yaw_range else 0.0
            start_arr = np.array([xy[0], xy[1], yaw])
        else:
            start_arr = np.asarray(start, dtype=np.float64).reshape(-1)
            if start_arr.size != 3 or not np.all(np.isfinite(start_arr)):
                raise EnvError(f"start must be finite (x [m], y [m], yaw [rad]), got {start!r}")
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self._arm_qadr] = READY_Q[:6]
        d.qpos[self._finger_qadr[0]] = READY_OPENING / 2.0
        d.qpos[self._finger_qadr[1]] = -READY_OPENING / 2.0
        d.ctrl[self._act[:6]] = READY_Q[:6]
        d.ctrl[self._act[6]] = READY_OPENING
        if start_arr is not None:
            set_object_pose(m, d, float(start_arr[0]), float(start_arr[1]), float(start_arr[2]), obj=self.object)
        mujoco.mj_forward(m, d)
        for _ in range(int(round(SETTLE_TIME_S / m.opt.timestep))):
            mujoco.mj_step(m, d)
        d.time = 0.0
        self._target = np.r_[np.asarray(READY_Q[:6], np.float64), READY_OPENING]
        self._spec, self._start = spec_arr, start_arr
        self._episode_seed = seed
        self._steps = 0
        if self.camera is not None:
            self.camera.reseed(int(np.random.SeedSequence([seed, 1]).generate_state(1)[0]))
        return self._observe()

    def step(self, action, *, observe: bool = True) -> tuple[Observation, float, bool, dict[str, Any]]:
        """Apply one joint-target action for one control period.

        Args:
            action: (7,) joint1..joint6 targets [rad] and the gripper opening target [m].
            observe: render the camera for this step's observation (``False``: ``cloud`` and ``points`` are
                ``None``, for steps whose observation nobody reads). Later frames do not change (frame k's
                sampling seed is k) unless the camera has a noise model, whose generator then draws less.

        Returns:
            ``(observation, reward, done, info)``; ``done`` when the episode reached ``max_steps``. ``info``:
            ``object_pose`` (7,: position [m, base_link], quaternion in MuJoCo's w, x, y, z order; absent for reach),
            ``tool_position`` (3,) [m, base_link], ``applied_action``, ``action_clamped``, ``success``,
            ``final_error`` [m], ``step``, ``time_s``.

        Raises:
            ActionError: wrong shape or non-finite entries (nothing is applied).
            EnvError: called before :meth:`reset`.
        """
        if self._spec is None:
            raise EnvError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (ACTION_DIM,):
            raise ActionError(f"action must have shape ({ACTION_DIM},) (joint1..joint6 [rad], gripper opening [m]), "
                              f"got {a.shape}")
        if not np.all(np.isfinite(a)):
            bad = [n for n, v in zip(ACTUATOR_NAMES, a) if not math.isfinite(v)]
            raise ActionError(f"action has non-finite entries for {', '.join(bad)}; nothing was applied")
        target = np.clip(a, POSITION_LOWER, POSITION_UPPER)
        clamped = bool(np.any(target != a))
        self._target = target.copy()
        m, d = self.model, self.data
        ctrl = d.ctrl[self._act].copy()
        for _ in range(self.physics_steps_per_control):
            ctrl += np.clip(target - ctrl, -self._max_rate, self._max_rate)
            d.ctrl[self._act] = ctrl
            mujoco.mj_step(m, d)
        self._steps += 1
        obs = self._observe(render=observe)
        success = self.success()
        info: dict[str, Any] = {
            "tool_position": self.tool_position(),
            "applied_action": target,
            "action_clamped": clamped,
            "success": success,
            "final_error": self.final_error(),
            "step": self._steps,
            "time_s": float(d.time),
        }
        if self.object is not None:
            info["object_pose"] = self.object_pose()
        return obs, self.reward(), self._steps >= self.max_steps, info

    # ------------------------------------------------------------------------------------------ observation

    @property
    def target(self) -> np.ndarray:
        """(7,) the joint target the arm servos to: the last applied action, the ready pose after reset [rad x6, m].

        A caller with no new command (a holding bridge) steps with it, as the PiPer driver keeps servoing to the
        last command it received."""
        if self._spec is None:
            raise EnvError("call reset() before reading the target")
        return self._target.copy()

    def measured_state(self) -> np.ndarray:
        """(7,) measured joint1..joint6 [rad] and the measured gripper opening [m] (finger separation)."""
        return np.r_[self.data.qpos[self._arm_qadr], self.data.ten_length[self._tendon]].astype(np.float64)

    def _observe(self, *, render: bool = True) -> Observation:
        stamp = int(round(self.data.time * 1e9))
        cloud = points = None
        if self.camera is not None and render:
            cloud = self.camera.capture(stamp_ns=stamp)
            # frame k of an episode (k = control steps taken) samples its 512 points with seed k: the convention
            # of t3dp_core.bags.to_dataset, so a dataset rebuilt from the twin's bags is bit-identical
            points = self.preprocessor(cloud, seed=self._steps).points
        return Observation(cloud=cloud, points=points, state=self.measured_state(), stamp_ns=stamp)

    # ------------------------------------------------------------------------------------------ task state

    def tool_position(self) -> np.ndarray:
        """Tool point (midpoint of the finger pads) [m, base_link]."""
        return self.data.site_xpos[self._tool].copy()

    def object_pose(self) -> np.ndarray:
        """Object pose (7,): centre [m, base_link] and quaternion in MuJoCo's (w, x, y, z) order, the free joint's
        qpos as is (:func:`t3dp_sim.scene.get_object_pose`; ``from_mujoco_quat`` gives t3dp's x, y, z, w). EnvError
        for reach."""
        if self.object is None:
            raise EnvError(f"{self.task_name} has no object")
        return get_object_pose(self.model, self.data)

    def place_object(self, x: float, y: float, yaw: float = 0.0, *, settle_s: float = 0.0) -> None:
        """Put the object upright at (x, y) [m, base_link], ``yaw`` [rad], at rest; optionally let the physics
        run ``settle_s`` [s] with the servos holding their setpoints (for tests and scripted set-ups)."""
        if self.object is None:
            raise EnvError(f"{self.task_name} has no object")
        set_object_pose(self.model, self.data, x, y, yaw, obj=self.object)
        mujoco.mj_forward(self.model, self.data)
        for _ in range(int(round(settle_s / self.model.opt.timestep))):
            mujoco.mj_step(self.model, self.data)

    def _object_touches_robot(self) -> bool:
        d = self.data
        og = self._object_geom
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            if (g1 == og and self._robot_geoms[g2]) or (g2 == og and self._robot_geoms[g1]):
                return True
        return False

    def _grasp_point(self) -> np.ndarray:
        assert self.object is not None
        p = self.object_pose()[:3].copy()
        p[2] += self.object.grasp_height - self.object.rest_height
        return p

    def _tilt(self) -> float:
        zaxis = self.data.xmat[self._object_body].reshape(3, 3)[:, 2]
        return float(np.arccos(np.clip(zaxis[2], -1.0, 1.0)))

    def is_lifted(self) -> bool:
        """The object is off the table (> 1 cm) and in contact with the arm (held)."""
        if self.object is None:
            return False
        return bool(self.object_pose()[2] > self.object.rest_height + 0.01 and self._object_touches_robot())

    def is_resting(self) -> bool:
        """The object is released (no arm contact), upright and at rest on the table."""
        if self.object is None:
            return False
        d = self.data
        dof = int(self.model.jnt_dofadr[self.model.body_jntadr[self._object_body]])
        speed = float(np.linalg.norm(d.qvel[dof:dof + 3]))
        on_table = abs(self.object_pose()[2] - self.object.rest_height) < 0.005
        return bool(on_table and speed < REST_SPEED and self._tilt() < MAX_TILT and not self._object_touches_robot())

    def outcome(self, *, lifted: bool) -> str:
        """What the episode came to, for telling execution failures apart (one of :data:`OUTCOMES`).

        ``lifted``: whether the object was lifted at any step (the caller tracks :meth:`is_lifted`). Placement:
        ``success``; ``never_lifted`` (no grasp that lifted it); ``toppled`` (lying or tilted past 15 deg);
        ``not_released`` (still touched by the arm); ``placed_off`` (resting upright, but beyond the threshold);
        ``unsettled`` (anything else: still moving, off the table). Reach: ``success`` or ``off_target``.
        """
        if self.success():
            return "success"
        if self.object is None:
            return "off_target"
        if not lifted:
            return "never_lifted"
        if self._tilt() >= MAX_TILT:
            return "toppled"
        if self._object_touches_robot():
            return "not_released"
        if self.is_resting():
            return "placed_off"
        return "unsettled"

    def final_error(self) -> float:
        """Placement: table-plane distance of the object centre to the target [m]; reach: tool-to-target [m]."""
        spec = self.spec
        if self.object is None:
            return float(np.linalg.norm(self.tool_position() - spec))
        return float(np.linalg.norm(self.object_pose()[:2] - spec[:2]))

    def success(self) -> bool:
        """Task success now (see the module docstring)."""
        err = self.final_error()
        if self.object is None:
            return bool(err <= self.task.success_threshold)
        return bool(err <= self.task.success_threshold and self.is_resting())

    def reward(self) -> float:
        """Dense, specification-dependent reward of the current state (see the module docstring)."""
        success = self.success()
        if self.object is None:
            return float(-self.final_error() + SUCCESS_BONUS * success)
        d_reach = float(np.linalg.norm(self.tool_position() - self._grasp_point()))
        return float(-self.final_error() - REACH_WEIGHT * d_reach + LIFT_BONUS * self.is_lifted()
                     + SUCCESS_BONUS * success)
