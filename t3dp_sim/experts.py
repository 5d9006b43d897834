"""Scripted experts of the twin's tasks: the demonstrations a policy learns from.

Each expert plans, from the settled scene after :meth:`TwinEnv.reset` (privileged object pose), a sequence of
tool waypoints with a straight-down gripper (:func:`t3dp_core.kinematics.top_down_rotation`), turns it into joint
targets with :func:`t3dp_core.kinematics.solve_ik` at every control period (each solve seeded by the previous
one, so the joint path is continuous), and plays them as the env's 7-d actions (joint1..joint6 [rad], gripper
opening [m]): exactly what a policy must output.

Placement (pill bottle, stapler):

    ready -> above the object at the carry height -> descend to the grasp height -> close -> lift ->
    carry to above the target -> descend to the grasp height (+ clearance) -> open -> let go -> retreat up -> hold

The gripper opens in ``open_s`` (0.2 s: two control periods) and the arm then waits ``let_go_s`` for the fingers
to clear. A slower opening ramp is invisible to a policy: the fingers blocked on the object do not move until the
command passes the object's width, so several observations of "lowered at the target, closed" would be followed
by the ramp's first rows or by nothing, and a policy replanning there restarts the ramp (session 7, docs/results.md).

The carry height respects the straight-down reachability (:mod:`t3dp_core.kinematics.piper`: straight down only
up to ~0.10 m tool height, r <= 0.36 m at 0.10 m): 0.095 m for the pill bottle (its bottom clears the table by
4.5 cm), 0.080 m for the stapler. The stapler's grasp yaw is aligned with its box (fingers closing across its
3.5 cm width, the yaw or its pi-flip nearest the wrist's natural yaw) and held during the carry; the pill bottle
(rotationally symmetric) turns the wrist gradually back to its natural yaw. Reach: ready -> the target tool point
-> hold.

Every segment follows a minimum-jerk profile in Cartesian space at :attr:`ExpertConfig.speed`; a segment whose
joint path would exceed :attr:`ExpertConfig.max_speed_fraction` of :data:`t3dp_core.robot.VELOCITY_LIMIT` is
slowed down until it does not, and so is one whose action changes by more than
:attr:`ExpertConfig.max_step_fraction` of the bridge's max step per control period. :func:`plan_expert` raises
:class:`ExpertError` when a waypoint is unreachable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from t3dp_core.data.store import Episode, EpisodeMeta
from t3dp_core.deploy.bridge import BridgeConfig
from t3dp_core.kinematics.piper import solve_ik, top_down_rotation
from t3dp_core.kinematics.rotation import from_mujoco_quat, quat_xyzw_to_yaw
from t3dp_core.robot import ACTION_DIM, POSITION_LOWER, POSITION_UPPER, VELOCITY_LIMIT
from t3dp_sim.env import TwinEnv

__all__ = [
    "ExpertConfig",
    "ExpertError",
    "Segment",
    "EpisodeRecord",
    "plan_expert",
    "run_expert",
    "evaluate_expert",
]


class ExpertError(RuntimeError):
    """The expert cannot plan the episode (an unreachable waypoint or a joint path beyond the limits)."""


@dataclass(frozen=True)
class ExpertConfig:
    """Timing and geometry of the scripted experts.

    Speeds [m/s], times [s], lengths [m]. ``place_clearance``: the object is released this far above its resting
    height. ``max_speed_fraction``: largest joint speed of the plan as a fraction of the velocity limits.
    ``ik_tolerance``: largest accepted IK position error [m]. ``max_step_fraction``: largest change of
    an action per control period as a fraction of the bridge's default max step
    (:attr:`t3dp_core.deploy.bridge.BridgeConfig.max_step`: 0.1 rad, 0.01 m), so that the bridge executes the
    demonstrations unchanged and a policy learns motions the robot's path can follow.
    """

    speed: float = 0.10
    vertical_speed: float = 0.06
    min_segment_s: float = 0.5
    close_s: float = 0.8
    grip_settle_s: float = 0.3
    open_s: float = 0.2
    let_go_s: float = 0.3
    hold_s: float = 0.5
    place_clearance: float = 0.003
    max_speed_fraction: float = 0.5
    ik_tolerance: float = 5e-4
    max_step_fraction: float = 0.9

    def __post_init__(self) -> None:
        for name in ("speed", "vertical_speed", "min_segment_s", "max_speed_fraction", "ik_tolerance", "max_step_fraction"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ExpertConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("close_s", "grip_settle_s", "open_s", "let_go_s", "hold_s", "place_clearance"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"ExpertConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.max_speed_fraction > 1.0:
            raise ValueError(f"max_speed_fraction must be <= 1, got {self.max_speed_fraction}")
        if self.max_step_fraction > 1.0:
            raise ValueError(f"max_step_fraction must be <= 1, got {self.max_step_fraction}")


@dataclass(frozen=True)
class Segment:
    """One straight tool move to ``position`` [m, base_link] with gripper ``yaw`` [rad] and ``opening`` [m].

    ``duration`` [s]: ``None`` derives it from the distance and the configured speeds (minimum
    ``min_segment_s``); a pure gripper or hold segment gives its duration explicitly.
    """

    name: str
    position: tuple[float, float, float]
    yaw: float
    opening: float
    duration: float | None = None


@dataclass
class EpisodeRecord:
    """One expert episode, frame t = (observation t, action t, reward after action t).

    ``points`` (T, 512, 3) float32 [m, base_link] (``None`` when the env does not render), ``state`` (T, 7) the
    measured joints [rad] and opening [m], ``action`` (T, 7) the commanded targets, ``reward`` (T,),
    ``cloud_stamp_ns`` (T,) the observation clouds' stamps [ns] (sim time; -1 without rendering),
    ``timestamp`` (T,) [s] since the episode start. ``success`` / ``final_error`` [m] at the episode end.
    """

    task: str
    spec: np.ndarray
    start: np.ndarray | None
    seed: int
    points: np.ndarray | None
    state: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    cloud_stamp_ns: np.ndarray
    timestamp: np.ndarray
    success: bool
    final_error: float
    control_period_s: float
    info: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.state.shape[0])

    def to_episode(self, *, split: str = "train", spec_id: int = -1, instruction: str | None = None,
                   source: str = "sim") -> Episode:
        """The dataset form (:class:`t3dp_core.data.store.Episode`); needs a rendered episode (points)."""
        from t3dp_core.tasks import get_task

        if self.points is None:
            raise ExpertError("this episode was recorded without rendering: it has no point clouds to store")
        task = get_task(self.task)
        meta = EpisodeMeta(
            task=self.task, spec=tuple(float(v) for v in self.spec),
            instruction=instruction if instruction is not None else task.format_instruction(self.spec),
            split=split, source=source, spec_id=spec_id, seed=self.seed, control_period_s=self.control_period_s,
            extra={"start": None if self.start is None else [float(v) for v in self.start],
                   "success": bool(self.success), "final_error_m": float(self.final_error), "expert": "scripted"},
        )
        return Episode(point_cloud=self.points, state=self.state, action=self.action, reward=self.reward,
                       meta=meta, timestamp=self.timestamp)


# ----------------------------------------------------------------------------------------------------------
# Planning
# ----------------------------------------------------------------------------------------------------------


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _natural_yaw(x: float, y: float) -> float:
    """Yaw of :func:`top_down_rotation` at which joint 6 is 0 over (x, y): joint6 = joint1 - yaw, joint1 = atan2."""
    return math.atan2(y, x)


def _min_jerk(n: int) -> np.ndarray:
    tau = np.arange(1, n + 1, dtype=np.float64) / n
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)


def _placement_segments(env: TwinEnv, cfg: ExpertConfig, tool0: np.ndarray, yaw0: float) -> list[Segment]:
    obj = env.object
    assert obj is not None
    pose = env.object_pose()
    ox, oy = float(pose[0]), float(pose[1])
    tx, ty = (float(v) for v in env.spec[:2])
    obj_yaw = quat_xyzw_to_yaw(from_mujoco_quat(pose[3:]))
    if obj.kind == "box":
        # fingers close along the tool y axis = Rz(yaw) e_y: across the box (its body y) when yaw = box yaw
        nat = _natural_yaw(ox, oy)
        grasp_yaw = min((obj_yaw + k * math.pi for k in (-2, -1, 0, 1, 2)), key=lambda a: abs(a - nat))
        place_yaw = grasp_yaw
    else:
        grasp_yaw = _natural_yaw(ox, oy)
        place_yaw = _natural_yaw(tx, ty)
    open_w = float(POSITION_UPPER[6])
    hc, hg = obj.carry_height, obj.grasp_height
    hp = hg + cfg.place_clearance
    return [
        Segment("approach", (tool0[0], tool0[1], hc), yaw0, open_w),
        Segment("above_object", (ox, oy, hc), grasp_yaw, open_w),
        Segment("descend", (ox, oy, hg), grasp_yaw, open_w),
        Segment("close", (ox, oy, hg), grasp_yaw, 0.0, cfg.close_s),
        Segment("grip", (ox, oy, hg), grasp_yaw, 0.0, cfg.grip_settle_s),
        Segment("lift", (ox, oy, hc), grasp_yaw, 0.0),
        Segment("carry", (tx, ty, hc), place_yaw, 0.0),
        Segment("lower", (tx, ty, hp), place_yaw, 0.0),
        Segment("release", (tx, ty, hp), place_yaw, open_w, cfg.open_s),
        Segment("let_go", (tx, ty, hp), place_yaw, open_w, cfg.let_go_s),
        Segment("retreat", (tx, ty, hc), place_yaw, open_w),
        Segment("hold", (tx, ty, hc), place_yaw, open_w, cfg.hold_s),
    ]


def _reach_segments(env: TwinEnv, cfg: ExpertConfig, yaw0: float, opening0: float) -> list[Segment]:
    tx, ty, tz = (float(v) for v in env.spec)
    return [
        Segment("reach", (tx, ty, tz), _natural_yaw(tx, ty), opening0),
        Segment("hold", (tx, ty, tz), _natural_yaw(tx, ty), opening0, cfg.hold_s),
    ]


def _segment_duration(seg: Segment, p0: np.ndarray, cfg: ExpertConfig) -> float:
    if seg.duration is not None:
        return seg.duration
    delta = np.asarray(seg.position) - p0
    t = max(float(np.linalg.norm(delta[:2])) / cfg.speed, abs(float(delta[2])) / cfg.vertical_speed)
    return max(t * 1.875, cfg.min_segment_s)  # min-jerk peak speed = 1.875 x the mean speed


def _solve(p: np.ndarray, yaw: float, q_prev: np.ndarray, cfg: ExpertConfig, what: str) -> np.ndarray:
    res = solve_ik(p, target_rot=top_down_rotation(yaw), q0=q_prev, restarts=0, tol_pos=1e-5)
    if res.position_error > cfg.ik_tolerance or res.orientation_error > 1e-2:
        res = solve_ik(p, target_rot=top_down_rotation(yaw), q0=q_prev, restarts=8, tol_pos=1e-5)
    if res.position_error > cfg.ik_tolerance or res.orientation_error > 1e-2:
        raise ExpertError(f"{what}: straight-down tool pose at {np.round(p, 4).tolist()} m, yaw {yaw:.3f} rad is "
                          f"unreachable (IK error {res.position_error * 1e3:.1f} mm, "
                          f"{math.degrees(res.orientation_error):.1f} deg)")
    return res.q


def plan_expert(env: TwinEnv, *, config: ExpertConfig | None = None) -> np.ndarray:
    """The expert's whole action sequence (T, 7) for the env's current episode (call after ``reset``).

    Joint targets [rad] and gripper openings [m] at the env's control period, within the joint limits and within
    ``config.max_speed_fraction`` of the velocity limits.

    Raises:
        ExpertError: a waypoint is unreachable straight down, or the plan would break the limits.
    """
    cfg = config or ExpertConfig()
    period = env.control_period_s
    state = env.measured_state()
    tool0 = env.tool_position()
    # the ready pose points straight down; a top-down pose at yaw has joint6 = joint1 - yaw
    yaw0 = float(state[0] - state[5])
    if env.object is not None:
        segments = _placement_segments(env, cfg, tool0, yaw0)
    else:
        segments = _reach_segments(env, cfg, yaw0, float(state[6]))
    vmax = cfg.max_speed_fraction * VELOCITY_LIMIT
    max_step = cfg.max_step_fraction * BridgeConfig(control_rate_hz=1.0 / period).max_step
    p_prev, yaw_prev, open_prev = tool0.copy(), yaw0, float(state[6])
    q_prev = _solve(p_prev, yaw_prev, state, cfg, "start")
    q_prev[6] = open_prev
    actions: list[np.ndarray] = []
    for seg in segments:
        target = np.asarray(seg.position, dtype=np.float64)
        n = max(1, int(math.ceil(_segment_duration(seg, p_prev, cfg) / period - 1e-9)))
        for _ in range(8):  # slow the segment down until its joint speeds are within the budget
            s = _min_jerk(n)
            qs = []
            q = q_prev.copy()
            for si in s:
                p = p_prev + si * (target - p_prev)
                yaw = yaw_prev + si * (seg.yaw - yaw_prev)
                q = _solve(p, yaw, q, cfg, seg.name)
                q[6] = open_prev + si * (seg.opening - open_prev)
                qs.append(q.copy())
            arr = np.asarray(qs)
            steps = np.abs(np.diff(np.vstack([q_prev, arr]), axis=0))
            ratio = float(max(np.max(steps / period / vmax), np.max(steps / max_step)))
            if ratio <= 1.0:
                break
            n = int(math.ceil(n * ratio * 1.1))
        else:
            raise ExpertError(f"segment {seg.name!r} exceeds the joint velocity or step budget even when slowed down")
        actions.extend(arr)
        q_prev = arr[-1].copy()
        p_prev, yaw_prev, open_prev = target, seg.yaw, seg.opening
    plan = np.asarray(actions, dtype=np.float64)
    if np.any(plan < POSITION_LOWER - 1e-9) or np.any(plan > POSITION_UPPER + 1e-9):
        raise ExpertError("the plan leaves the joint limits")  # solve_ik clamps, so this is a logic error
    if plan.shape[0] > env.max_steps:
        raise ExpertError(f"the plan needs {plan.shape[0]} steps but the episode allows {env.max_steps}")
    assert plan.shape[1] == ACTION_DIM
    return plan


# ----------------------------------------------------------------------------------------------------------
# Running
# ----------------------------------------------------------------------------------------------------------


def run_expert(env: TwinEnv, *, spec, start=None, seed: int = 0, config: ExpertConfig | None = None) -> EpisodeRecord:
    """Reset ``env`` to (spec, start, seed), plan and play the expert, and record every frame.

    Args:
        env: the task's :class:`TwinEnv` (rendering or not).
        spec: the specification [m, base_link]; start: object (x, y, yaw) [m, m, rad] or ``None`` (reach, or a
            seeded draw); seed: episode seed.

    Returns:
        :class:`EpisodeRecord` with success and final error at the end of the plan.
    """
    obs = env.reset(spec=spec, start=start, seed=seed)
    plan = plan_expert(env, config=config)
    points, states, actions, rewards, stamps, times = [], [], [], [], [], []
    info: dict[str, Any] = {}
    for t, action in enumerate(plan):
        if obs.points is not None:
            points.append(obs.points)
        states.append(obs.state)
        stamps.append(obs.cloud.stamp_ns if obs.cloud is not None else -1)
        times.append(obs.stamp_ns * 1e-9)
        actions.append(action)
        obs, reward, done, info = env.step(action)
        rewards.append(reward)
        if done:
            break
    return EpisodeRecord(
        task=env.task_name, spec=np.asarray(env.spec), start=env.start, seed=int(seed),
        points=np.asarray(points, dtype=np.float32) if points else None,
        state=np.asarray(states, dtype=np.float64), action=np.asarray(actions, dtype=np.float64),
        reward=np.asarray(rewards, dtype=np.float64), cloud_stamp_ns=np.asarray(stamps, dtype=np.int64),
        timestamp=np.asarray(times, dtype=np.float64), success=env.success(), final_error=env.final_error(),
        control_period_s=env.control_period_s,
        info={k: info[k] for k in ("object_pose", "tool_position") if k in info},
    )


def evaluate_expert(task_name: str, *, split: str = "train", pairing: str = "paired", render: bool = False,
                    seed: int = 0, config: ExpertConfig | None = None) -> dict[str, Any]:
    """Expert success on a task's split.

    ``pairing="paired"``: specification i with start configuration i (20 episodes); ``"all"``: every
    specification with every start configuration (400 episodes; reach has no starts, so 20 either way).

    Returns:
        ``{"task", "episodes", "successes", "success_rate", "final_error_m": {"mean", "max"}, "failures": [...]}``.
    """
    from t3dp_core.tasks import get_task

    task = get_task(task_name)
    specs = task.splits()[split]
    starts = task.start_configurations(len(specs), seed=seed) if task.object_name else None
    if pairing not in ("paired", "all"):
        raise ValueError(f"pairing must be 'paired' or 'all', got {pairing!r}")
    jobs: list[tuple[int, np.ndarray, np.ndarray | None]] = []
    for i, spec in enumerate(specs):
        if starts is None:
            jobs.append((i, spec, None))
        elif pairing == "paired":
            jobs.append((i, spec, starts[i]))
        else:
            jobs.extend((i, spec, s) for s in starts)
    errors, failures = [], []
    with TwinEnv(task_name, render=render, seed=seed) as env:
        for k, (i, spec, start) in enumerate(jobs):
            entry: dict[str, Any] = {"spec_id": i, "spec": spec.tolist(),
                                     "start": None if start is None else start.tolist()}
            try:
                rec = run_expert(env, spec=spec, start=start, seed=seed + k, config=config)
            except ExpertError as exc:
                errors.append(float("inf"))
                failures.append({**entry, "error": str(exc)})
                continue
            errors.append(rec.final_error)
            if not rec.success:
                failures.append({**entry, "final_error_m": rec.final_error})
    e = np.asarray(errors)
    succ = len(jobs) - len(failures)
    return {"task": task_name, "split": split, "pairing": pairing, "episodes": len(jobs), "successes": succ,
            "success_rate": succ / len(jobs), "final_error_m": {"mean": float(np.mean(e[np.isfinite(e)])),
                                                                 "max": float(np.max(e))},
            "failures": failures}
