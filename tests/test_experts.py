"""Scripted experts (t3dp_sim.experts): success on training specifications, limits, grasp alignment, records."""

from __future__ import annotations

import math

import numpy as np
import pytest

from t3dp_core.data.store import DemoDataset, DemoWriter
from t3dp_core.deploy.bridge import BridgeConfig, clamp_target
from t3dp_core.kinematics.piper import tool_pose
from t3dp_core.robot import POSITION_LOWER, POSITION_UPPER, VELOCITY_LIMIT
from t3dp_core.tasks import get_task
from t3dp_sim.env import TwinEnv
from t3dp_sim.experts import ExpertError, plan_expert, run_expert

SAMPLE = (0, 7, 18)  # three of the 20 training specifications per task, spread over the region


def _check_limits(actions: np.ndarray, state0: np.ndarray, period: float) -> None:
    """Within the joint limits, and every action within the bridge's max step of the one before (the first of the
    measured start state): the bridge executes the demonstration unchanged."""
    assert np.all(actions >= POSITION_LOWER) and np.all(actions <= POSITION_UPPER)
    steps = np.abs(np.diff(np.vstack([state0, actions]), axis=0))
    assert np.all(steps / period <= VELOCITY_LIMIT), steps.max(axis=0)
    reference = state0
    for a in actions:
        out, limited, step_limited = clamp_target(a, reference, max_step=BridgeConfig(control_rate_hz=1 / period).max_step)
        assert not limited.any() and not step_limited.any(), (a - reference)
        reference = out


@pytest.mark.slow
@pytest.mark.parametrize("task_name", ["move_pill_bottle", "move_stapler", "reach"])
def test_expert_succeeds_on_training_specs(task_name: str) -> None:
    task = get_task(task_name)
    specs = task.splits()["train"]
    starts = task.start_configurations(len(specs)) if task.object_name else None
    with TwinEnv(task_name, render=False) as env:
        for i in SAMPLE:
            start = None if starts is None else starts[i]
            rec = run_expert(env, spec=specs[i], start=start, seed=i)
            assert rec.success, f"{task_name} spec {specs[i]} start {start}: final error {rec.final_error:.4f} m"
            assert rec.final_error < 0.5 * task.success_threshold
            _check_limits(rec.action, rec.state[0], env.control_period_s)
            assert len(rec) == rec.action.shape[0] == rec.reward.shape[0] <= env.max_steps
            assert rec.points is None and np.all(rec.cloud_stamp_ns == -1)
            assert np.allclose(np.diff(rec.timestamp), env.control_period_s)
            # the reward ends higher than it starts (object / tool brought to the target)
            assert rec.reward[-1] > rec.reward[0]
            if task.object_name:
                assert rec.state[:, 6].min() < 0.045  # the gripper closed on the object
                _check_release_is_visible(rec.action[:, 6], rec.state[:, 6])


def _check_release_is_visible(command: np.ndarray, opening: np.ndarray) -> None:
    """Once the expert starts opening on the object, the measured opening moves within two periods: a policy sees
    the release begin (with a slow ramp the fingers stayed on the object for ~4 observations while the command
    rose, and the policies restarted the ramp instead of releasing)."""
    closed = int(np.argmax(command == 0.0))
    start = closed + int(np.argmax(command[closed:] > 0.0))  # the first opening command after the grasp
    assert start > closed, "the expert never opens again"
    blocked = opening[start]
    assert np.max(opening[start + 1:start + 3]) > blocked + 0.005, (command[start:start + 4], opening[start:start + 4])


def test_stapler_grasp_is_aligned_with_the_box() -> None:
    with TwinEnv("move_stapler", render=False) as env:
        for yaw in (-0.3, 0.25):
            env.reset(spec=(0.30, 0.10), start=(0.27, -0.15, yaw), seed=0)
            pose = env.object_pose()
            w, z = pose[3], pose[6]
            box_yaw = 2.0 * math.atan2(z, w)
            plan = plan_expert(env)
            closing = int(np.flatnonzero(plan[:, 6] < plan[0, 6] - 1e-6)[0])  # first closing step
            rot = tool_pose(plan[closing])[:3, :3]
            long_axis = np.array([math.cos(box_yaw), math.sin(box_yaw), 0.0])
            assert abs(float(rot[:, 1] @ long_axis)) < 0.01  # fingers close across the box
            assert rot[2, 2] < -0.999  # straight down
            assert np.linalg.norm(tool_pose(plan[closing])[:2, 3] - pose[:2]) < 1e-3


def test_rendered_episode_records_and_stores(tmp_path) -> None:
    with TwinEnv("reach", render=True) as env:
        spec = get_task("reach").splits()["train"][3]
        rec = run_expert(env, spec=spec, seed=3)
    assert rec.success
    T = len(rec)
    assert rec.points.shape == (T, 512, 3) and rec.points.dtype == np.float32
    assert np.array_equal(rec.cloud_stamp_ns, np.arange(T) * 100_000_000)
    episode = rec.to_episode(split="train", spec_id=3)
    assert episode.meta.instruction == get_task("reach").format_instruction(spec)
    with DemoWriter(tmp_path / "demo.zarr") as writer:
        writer.add(episode)
    back = DemoDataset(tmp_path / "demo.zarr").episode(0)
    assert np.allclose(back.action, rec.action.astype(np.float32)) and back.meta.extra["success"]


def test_unreachable_plan_raises() -> None:
    with TwinEnv("reach", render=False) as env:
        env.reset(spec=(0.55, 0.30, 0.10), check_feasible=False)  # r = 0.63 m: out of reach straight down
        with pytest.raises(ExpertError, match="unreachable"):
            plan_expert(env)
    rec_env = TwinEnv("move_pill_bottle", render=False)
    with rec_env:
        rec = run_expert(rec_env, spec=(0.25, 0.0), start=(0.27, -0.15, 0.0), seed=0)
        with pytest.raises(ExpertError, match="without rendering"):
            rec.to_episode()
