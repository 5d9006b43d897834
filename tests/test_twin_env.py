"""The twin environment (t3dp_sim.env): reset, observations, action checks, reward and success."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from t3dp_core.calibration import load_calibration
from t3dp_core.calibration.defaults import TWIN_CALIBRATION_FILE
from t3dp_core.kinematics.piper import READY_Q, tool_position
from t3dp_core.robot import POSITION_LOWER, POSITION_UPPER, VELOCITY_LIMIT
from t3dp_sim.camera import DepthNoise
from t3dp_sim.env import ActionError, EnvError, TwinEnv
from t3dp_sim.scene import PILL_BOTTLE, object_qpos_address

READY_ACTION = np.r_[READY_Q[:6], 0.07]


@pytest.fixture(scope="module")
def bottle_env():
    with TwinEnv("move_pill_bottle", camera_noise=DepthNoise()) as env:
        yield env


@pytest.fixture(scope="module")
def fast_env():
    with TwinEnv("move_pill_bottle", render=False) as env:
        yield env


def test_reset_is_deterministic_and_observes(bottle_env: TwinEnv) -> None:
    env = bottle_env
    a = env.reset(spec=(0.30, 0.05), seed=7)
    start_a = env.start
    b = env.reset(spec=(0.30, 0.05), seed=7)
    assert np.array_equal(env.start, start_a)
    assert np.array_equal(a.state, b.state) and np.array_equal(a.points, b.points)
    assert bytes(a.cloud.data) == bytes(b.cloud.data)  # same noise too
    c = env.reset(spec=(0.30, 0.05), seed=8)
    assert not np.array_equal(env.start, start_a)
    assert not np.array_equal(a.points, c.points)
    # the start draw stays in the task's start region
    t = env.task
    assert np.all(np.abs(env.start[:2] - t.nominal_start) <= t.start_jitter)
    # observation contents
    assert a.points.shape == (512, 3) and a.points.dtype == np.float32
    ws = load_calibration(TWIN_CALIBRATION_FILE).workspace
    assert np.all(ws.contains(a.points))
    assert a.cloud.frame_id == "camera_depth_optical_frame" and a.cloud.point_step == 20
    assert a.stamp_ns == 0 == a.cloud.stamp_ns
    assert a.state.shape == (7,)
    assert np.allclose(a.state[:6], READY_Q[:6], atol=0.01) and a.state[6] == pytest.approx(0.07, abs=2e-3)
    # arm at the ready pose above the table, object at rest where it was put
    assert np.allclose(env.tool_position(), tool_position(READY_Q)[0], atol=5e-3)
    env.reset(spec=(0.30, 0.05), start=(0.27, -0.14, 0.0), seed=0)
    pose = env.object_pose()
    assert np.allclose(pose[:3], [0.27, -0.14, PILL_BOTTLE.rest_height], atol=1e-3)
    # the bottle's top shows up in the policy points
    near = np.linalg.norm(env.reset(spec=(0.30, 0.05), start=(0.27, -0.14, 0.0)).points[:, :2] - (0.27, -0.14), axis=1)
    assert np.any(near < 0.02)


def test_step_timing_and_stamps(bottle_env: TwinEnv) -> None:
    env = bottle_env
    env.reset(spec=(0.30, 0.05), seed=0)
    assert env.physics_steps_per_control == 50
    obs, reward, done, info = env.step(READY_ACTION)
    assert obs.stamp_ns == 100_000_000 == obs.cloud.stamp_ns
    assert info["time_s"] == pytest.approx(0.1) and info["step"] == 1 and not done
    assert info["object_pose"].shape == (7,) and info["tool_position"].shape == (3,)
    assert np.isfinite(reward)
    with pytest.raises(EnvError, match="multiple"):
        TwinEnv("reach", control_period_s=0.003, render=False)


def test_actions_are_checked_and_clamped(fast_env: TwinEnv) -> None:
    env = fast_env
    env.reset(spec=(0.30, 0.05), seed=0)
    before = env.measured_state()
    t_before = env.data.time
    bad = READY_ACTION.copy()
    bad[2] = np.nan
    with pytest.raises(ActionError, match="joint3"):
        env.step(bad)
    with pytest.raises(ActionError, match="shape"):
        env.step(READY_ACTION[:6])
    with pytest.raises(ActionError):
        env.step(np.r_[READY_ACTION[:6], np.inf])
    # nothing of the refused actions reached the physics
    assert env.data.time == t_before and np.array_equal(env.measured_state(), before)
    assert np.all(np.isfinite(env.data.ctrl))
    far = np.r_[POSITION_UPPER[:6] + 1.0, 0.5]
    far[1] = -3.0
    for _ in range(15):
        _, _, _, info = env.step(far)
        assert info["action_clamped"]
        applied = info["applied_action"]
        assert np.all(applied >= POSITION_LOWER) and np.all(applied <= POSITION_UPPER)
        ctrl = env.data.ctrl
        assert np.all(ctrl >= POSITION_LOWER - 1e-12) and np.all(ctrl <= POSITION_UPPER + 1e-12)
        state = env.measured_state()
        assert np.all(state >= POSITION_LOWER - 0.05) and np.all(state <= POSITION_UPPER + 0.05)
    _, _, _, info = env.step(READY_ACTION)
    assert not info["action_clamped"]


def test_setpoint_moves_at_most_at_the_velocity_limits(fast_env: TwinEnv) -> None:
    env = fast_env
    env.reset(spec=(0.30, 0.05), seed=0)
    ctrl0 = env.data.ctrl.copy()
    target = READY_ACTION.copy()
    target[0] += 2.0  # 2 rad away: more than one period at 5 rad/s
    env.step(target)
    moved = np.abs(env.data.ctrl - ctrl0)
    assert moved[0] == pytest.approx(VELOCITY_LIMIT[0] * env.control_period_s, rel=1e-6)
    assert np.all(moved <= VELOCITY_LIMIT * env.control_period_s + 1e-9)


def test_reward_decreases_with_distance_to_the_target(fast_env: TwinEnv) -> None:
    env = fast_env
    start = (0.27, -0.05, 0.0)
    rewards = []
    for dist in (0.0, 0.02, 0.05, 0.10, 0.15):
        env.reset(spec=(0.27, -0.05 + dist), start=start, seed=0)
        rewards.append(env.reward())
        assert env.final_error() == pytest.approx(dist, abs=2e-3)
    assert all(a > b for a, b in zip(rewards, rewards[1:])), rewards
    # shaping: at the same distance to the target (10 cm), the object nearer the tool scores higher
    env.reset(spec=(0.25, 0.10), start=(0.27, -0.15, 0.0), seed=0)
    env.place_object(0.35, 0.10, settle_s=0.05)  # 15 cm from the tool's grasp point
    r_far = env.reward()
    env.place_object(0.25, 0.0, settle_s=0.05)  # right below the (ready) gripper: 5 cm
    r_near = env.reward()
    assert env.final_error() == pytest.approx(0.10, abs=2e-3)
    assert r_near - r_far == pytest.approx(0.5 * 0.10, abs=0.01)
    with TwinEnv("reach", render=False) as reach:
        tool = tool_position(READY_Q)[0]
        r = []
        for dz in (0.0, -0.01, -0.03, -0.06):
            reach.reset(spec=(tool[0], tool[1], tool[2] + dz), check_feasible=False)
            r.append(reach.reward())
        assert all(a > b for a, b in zip(r, r[1:])), r


def test_success_on_a_hand_placed_object(fast_env: TwinEnv) -> None:
    env = fast_env
    target = (0.30, 0.08)
    env.reset(spec=target, start=(0.27, -0.15, 0.0), seed=0)
    assert not env.success()
    env.place_object(0.31, 0.085, settle_s=0.3)  # 1.1 cm off: within 3 cm
    assert env.success() and env.final_error() == pytest.approx(np.hypot(0.01, 0.005), abs=1e-3)
    assert env.outcome(lifted=True) == "success"
    env.place_object(0.30, 0.12, settle_s=0.3)  # 4 cm off
    assert not env.success() and env.final_error() == pytest.approx(0.04, abs=1e-3)
    # what a failed episode came to: placed upright 4 cm off, or never lifted in the first place
    assert env.outcome(lifted=True) == "placed_off" and env.outcome(lifted=False) == "never_lifted"
    env.place_object(*target)  # at the target but not at rest on the table: lifted 5 cm, falling
    env.data.qpos[object_qpos_address(env.model) + 2] += 0.05
    mujoco.mj_forward(env.model, env.data)
    assert env.final_error() < 1e-6 and not env.success() and env.outcome(lifted=True) == "unsettled"
    env.place_object(*target)  # lying on its side
    env.data.qpos[object_qpos_address(env.model) + 3: object_qpos_address(env.model) + 7] = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0)
    mujoco.mj_forward(env.model, env.data)
    assert env.outcome(lifted=True) == "toppled"
    with TwinEnv("reach", render=False) as reach:
        tool = tool_position(READY_Q)[0]
        reach.reset(spec=tool, check_feasible=False)
        assert reach.success() and reach.final_error() < 5e-3
        reach.reset(spec=tool + (0.0, 0.0, -0.03), check_feasible=False)
        assert not reach.success() and reach.outcome(lifted=False) == "off_target"


def test_reset_refuses_bad_options(fast_env: TwinEnv) -> None:
    with TwinEnv("reach", render=False) as reach:
        with pytest.raises(EnvError, match="call reset"):
            reach.step(READY_ACTION)
        with pytest.raises(EnvError, match="no object"):
            reach.reset(spec=(0.25, 0.0, 0.05), start=(0.27, -0.15, 0.0))
        obs = reach.reset(spec=(0.25, 0.0, 0.05))
        assert obs.cloud is None and obs.points is None
    with pytest.raises(EnvError, match="feasible"):
        fast_env.reset(spec=(0.60, 0.0))
    with pytest.raises(EnvError, match="2 finite values"):
        fast_env.reset(spec=(0.30, np.nan))
    with pytest.raises(EnvError, match="start"):
        fast_env.reset(spec=(0.30, 0.0), start=(0.3, 0.1))
    with pytest.raises(EnvError, match="unknown task"):
        TwinEnv("juggle")
