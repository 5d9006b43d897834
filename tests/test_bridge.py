"""BridgeLogic without ROS: limits, step clamp, rejection of bad chunks, watchdog, enable and e-stop latch."""

from __future__ import annotations

import numpy as np
import pytest

from t3dp_core.robot import JOINT_NAMES, POSITION_LOWER, POSITION_UPPER
from t3dp_core.deploy.bridge import (
    ActionChunk,
    BridgeConfig,
    BridgeConfigError,
    BridgeLogic,
    ChunkRejectedError,
    HoldReason,
    StateRejectedError,
    clamp_target,
    make_chunk,
)

MS = 1_000_000
PERIOD = 100 * MS  # 10 Hz
HOME = np.array([0.0, 1.0, -1.0, 0.0, 0.5, 0.0, 0.03])


def ramp(start: np.ndarray = HOME, step: float = 0.01, n: int = 16) -> np.ndarray:
    """n targets moving every entry by ``step`` per point (gripper by step/10)."""
    inc = np.array([step] * 6 + [step / 10])
    return start + inc * np.arange(1, n + 1)[:, None]


def ready(config: BridgeConfig | None = None, *, now: int = 10_000 * MS, state: np.ndarray = HOME) -> BridgeLogic:
    logic = BridgeLogic(config or BridgeConfig())
    logic.on_joint_state(state, now)
    ok, _ = logic.set_enabled(True)
    assert ok
    return logic


def run(logic: BridgeLogic, start: int, n: int, *, feed_state: bool = True) -> list:
    """Tick n times at the control period, feeding the last command back as the measured state."""
    out = []
    for k in range(n):
        now = start + k * PERIOD
        if feed_state:
            q = logic.last_command if logic.last_command is not None else HOME
            logic.on_joint_state(q, now)
        out.append(logic.tick(now))
    return out


# ------------------------------------------------------------------------------------------------ config
def test_config_defaults_and_validation():
    cfg = BridgeConfig()
    assert cfg.n_execute == 8 and cfg.chunk_length == 16 and cfg.period_ns == PERIOD
    with pytest.raises(BridgeConfigError, match="max_step_rad"):
        BridgeConfig(max_step_rad=0.5)  # 5 rad/s at 10 Hz exceeds joint6's 3 rad/s
    with pytest.raises(BridgeConfigError, match="n_execute"):
        BridgeConfig(n_execute=17)
    with pytest.raises(BridgeConfigError, match="chunk_timeout_ms"):
        BridgeConfig(chunk_timeout_ms=500)  # shorter than 8 periods
    with pytest.raises(BridgeConfigError, match="control_rate_hz"):
        BridgeConfig(control_rate_hz=float("nan"))
    with pytest.raises(TypeError):
        BridgeConfig(10.0)  # keyword-only


# ------------------------------------------------------------------------------------------------ execution
def test_executes_exactly_the_first_8_actions_at_the_control_period():
    t0 = 10_000 * MS
    logic = ready(now=t0)
    targets = ramp()
    assert logic.on_chunk(make_chunk(targets, stamp_ns=t0), t0)
    cmds = run(logic, t0 + PERIOD, 12)
    sent = [c for c in cmds if c is not None]
    assert len(sent) == 8 and all(c is not None for c in cmds[:8]) and all(c is None for c in cmds[8:])
    assert [c.index for c in sent] == list(range(8))
    np.testing.assert_allclose(np.stack([c.positions for c in sent]), targets[:8])
    assert logic.hold_reason is HoldReason.NO_CHUNK


def test_ticks_faster_than_half_a_period_do_not_advance():
    t0 = 10_000 * MS
    logic = ready(now=t0)
    logic.on_chunk(make_chunk(ramp(), stamp_ns=t0), t0)
    assert logic.tick(t0 + 10 * MS).index == 0
    assert logic.tick(t0 + 20 * MS) is None and logic.hold_reason is HoldReason.TOO_EARLY
    logic.on_joint_state(HOME, t0 + PERIOD)
    assert logic.tick(t0 + 10 * MS + PERIOD).index == 1


def test_substeps_interpolate_evenly_and_reach_each_point_when_it_is_due():
    t0 = 10_000 * MS
    cfg = BridgeConfig(substeps=5)
    assert cfg.tick_ns == 20 * MS and cfg.tick_rate_hz == 50.0
    logic = ready(cfg, now=t0)
    targets = ramp(step=0.05)  # 0.05 rad per point: 0.01 rad per 20 ms tick
    assert logic.on_chunk(make_chunk(targets, stamp_ns=t0), t0)  # point k due at t0 + (k + 1) periods
    cmds = []
    for j in range(1, 45):
        now = t0 + j * cfg.tick_ns
        logic.on_joint_state(logic.last_command if logic.last_command is not None else HOME, now)
        cmds.append(logic.tick(now))
    sent = [c for c in cmds if c is not None]
    assert len(sent) == 40 and all(c is None for c in cmds[40:])  # 8 points x 5 ticks, then nothing
    q = np.stack([HOME] + [c.positions for c in sent])
    np.testing.assert_allclose(q[5::5], targets[:8], atol=1e-12)  # point k commanded at its due time
    np.testing.assert_allclose(np.diff(q, axis=0), np.diff(q, axis=0)[0][None].repeat(40, 0), atol=1e-12)  # evenly
    assert [c.index for c in sent] == [k for k in range(8) for _ in range(5)]
    assert np.all(np.abs(np.diff(q, axis=0)) <= cfg.max_step / 5 + 1e-12)


def test_substeps_carry_on_from_the_last_command_when_a_chunk_replaces_another_mid_way():
    t0 = 10_000 * MS
    cfg = BridgeConfig(substeps=5)
    logic = ready(cfg, now=t0)
    logic.on_chunk(make_chunk(ramp(step=0.05), stamp_ns=t0), t0)
    prev = None
    for j in range(1, 13):  # 2.4 points into the first chunk
        now = t0 + j * cfg.tick_ns
        logic.on_joint_state(logic.last_command, now) if logic.last_command is not None else logic.on_joint_state(HOME, now)
        prev = logic.tick(now).positions
    now = t0 + 12 * cfg.tick_ns
    other = np.repeat((HOME - 0.2)[None], 16, axis=0)  # the new chunk wants to go back
    assert logic.on_chunk(make_chunk(other, stamp_ns=now), now)
    now += cfg.tick_ns
    logic.on_joint_state(prev, now)
    first = logic.tick(now).positions
    step = first - prev
    assert np.all(step[:6] < 0) and np.all(np.abs(step) <= cfg.max_step / 5 + 1e-12)  # turns back without a jump


def test_substeps_are_checked():
    with pytest.raises(BridgeConfigError, match="substeps"):
        BridgeConfig(substeps=0)
    with pytest.raises(BridgeConfigError, match="200 Hz"):
        BridgeConfig(substeps=20, control_rate_hz=15.0)
    with pytest.raises(BridgeConfigError, match="timed"):
        BridgeConfig(substeps=5, schedule="sequential")


def test_new_chunk_replaces_the_rest_of_the_old_one():
    t0 = 10_000 * MS
    logic = ready(now=t0)
    first = ramp()
    logic.on_chunk(make_chunk(first, stamp_ns=t0), t0)
    cmds = run(logic, t0 + PERIOD, 3)
    np.testing.assert_allclose(cmds[-1].positions, first[2])
    t1 = t0 + 3 * PERIOD
    second = ramp(start=first[2], step=-0.01)
    logic.on_chunk(make_chunk(second, stamp_ns=t1), t1)
    cmds = run(logic, t1 + PERIOD, 10)
    sent = [c for c in cmds if c is not None]
    assert len(sent) == 8 and [c.index for c in sent] == list(range(8))
    np.testing.assert_allclose(np.stack([c.positions for c in sent]), second[:8])


def test_timed_schedule_executes_the_point_due_now_and_skips_the_ones_past():
    t0 = 10_000 * MS
    logic = ready(now=t0)
    targets = ramp()
    # point k is due at stamp + (k + 1) periods; the chunk arrives 250 ms after its observation
    stamp = t0 - 250 * MS
    logic.on_chunk(make_chunk(targets, stamp_ns=stamp), t0)
    cmds = run(logic, t0 + 30 * MS, 8)  # ticks at stamp + 280, 380, ... ms
    sent = [c for c in cmds if c is not None]
    assert [c.index for c in sent] == [2, 3, 4, 5, 6, 7]  # points 0 and 1 were due before arrival: skipped
    assert cmds[-1] is None and logic.hold_reason is HoldReason.NO_CHUNK
    np.testing.assert_allclose(sent[0].positions, HOME + np.clip(targets[2] - HOME, -0.1, 0.1))


def test_timed_schedule_never_repeats_a_point_when_ticks_jitter():
    t0 = 10_000 * MS
    logic = ready(now=t0)
    logic.on_chunk(make_chunk(ramp(), stamp_ns=t0), t0)
    index = []
    for now in (t0 + 100 * MS, t0 + 200 * MS, t0 + 430 * MS, t0 + 500 * MS, t0 + 560 * MS, t0 + 590 * MS):
        logic.on_joint_state(HOME, now)
        cmd = logic.tick(now)
        index.append(None if cmd is None else cmd.index)
    # point k is due at t0 + (k + 1) * 100 ms. 430 ms: point 3 is due (2 is skipped, not executed late);
    # 560 ms (an early tick): the next point, never one again; 590 ms: under half a period since the last: hold
    assert index == [0, 1, 3, 4, 5, None]


def test_a_chunk_that_arrives_after_all_its_executable_points_is_dropped_and_reported():
    t0 = 10_000 * MS
    logic = ready(now=t0)
    logic.on_chunk(make_chunk(ramp(), stamp_ns=t0 - 900 * MS), t0)  # point 7 was due at t0 - 100 ms
    assert logic.tick(t0 + 10 * MS) is None
    assert logic.hold_reason is HoldReason.LATE_CHUNK and not logic.has_chunk
    sequential = ready(BridgeConfig(schedule="sequential"), now=t0)
    sequential.on_chunk(make_chunk(ramp(), stamp_ns=t0 - 900 * MS), t0)
    assert sequential.tick(t0 + 10 * MS).index == 0  # DP3's execution: from the first point, however late


def test_blending_cross_fades_the_first_commands_of_a_new_chunk_with_the_old_prediction():
    t0 = 10_000 * MS
    cfg = BridgeConfig(blend_steps=2, max_step_rad=0.3)
    logic = ready(cfg, now=t0)
    old = np.repeat(HOME[None], 16, axis=0)
    new = old + np.array([0.09] * 6 + [0.0])
    logic.on_chunk(make_chunk(old, stamp_ns=t0, first_at_zero=True), t0)
    run(logic, t0, 3)  # points 0, 1, 2 of the old chunk
    t1 = t0 + 3 * PERIOD
    logic.on_chunk(make_chunk(new, stamp_ns=t1, first_at_zero=True), t1)
    cmds = run(logic, t1, 4)
    jumps = [float(c.positions[0] - HOME[0]) for c in cmds]
    np.testing.assert_allclose(jumps, [0.03, 0.06, 0.09, 0.09])  # weights 1/3, 2/3, then the new chunk alone
    assert [c.index for c in cmds] == [0, 1, 2, 3]
    # without blending the boundary is one jump
    plain = ready(BridgeConfig(max_step_rad=0.3), now=t0)
    plain.on_chunk(make_chunk(old, stamp_ns=t0, first_at_zero=True), t0)
    run(plain, t0, 3)
    plain.on_chunk(make_chunk(new, stamp_ns=t1, first_at_zero=True), t1)
    assert float(run(plain, t1, 1)[0].positions[0] - HOME[0]) == pytest.approx(0.09)


def test_no_blending_after_a_hold_or_a_first_chunk():
    t0 = 10_000 * MS
    logic = ready(BridgeConfig(blend_steps=3, max_step_rad=0.3), now=t0)
    new = np.repeat(HOME[None], 16, axis=0) + np.array([0.09] * 6 + [0.0])
    logic.on_chunk(make_chunk(new, stamp_ns=t0, first_at_zero=True), t0)
    assert float(logic.tick(t0).positions[0] - HOME[0]) == pytest.approx(0.09)  # nothing to blend with
    logic.set_enabled(False)
    logic.set_enabled(True)
    logic.on_chunk(make_chunk(new, stamp_ns=t0 + PERIOD, first_at_zero=True), t0 + PERIOD)
    logic.on_joint_state(HOME, t0 + PERIOD)
    assert float(logic.tick(t0 + PERIOD).positions[0] - HOME[0]) == pytest.approx(0.09)


def test_schedule_and_blend_steps_are_checked():
    with pytest.raises(BridgeConfigError, match="schedule"):
        BridgeConfig(schedule="asap")
    with pytest.raises(BridgeConfigError, match="blend_steps"):
        BridgeConfig(blend_steps=8)  # n_execute 8: at most 7


def test_reordered_joint_names_are_matched_by_name():
    t0 = 10_000 * MS
    logic = ready(now=t0)
    targets = ramp()
    perm = [6, 5, 4, 3, 2, 1, 0]
    chunk = make_chunk(targets[:, perm], stamp_ns=t0, names=[JOINT_NAMES[i] for i in perm])
    assert logic.on_chunk(chunk, t0)
    cmd = logic.tick(t0 + PERIOD)
    np.testing.assert_allclose(cmd.positions, targets[0])


def test_time_from_start_may_begin_at_zero_or_one_period():
    t0 = 10_000 * MS
    logic = ready(now=t0)
    assert logic.on_chunk(make_chunk(ramp(), stamp_ns=t0, first_at_zero=True), t0)
    assert logic.on_chunk(make_chunk(ramp(), stamp_ns=t0), t0)


# ------------------------------------------------------------------------------------------------ clamping
def test_a_gripper_target_a_hair_past_its_end_stop_is_clamped_within_the_tolerance():
    """A policy commanding the gripper fully open overshoots 0.07 m by a fraction of a millimetre: clamped, and
    its excess is within the reading tolerance (the node reports it as info, not as a warning)."""
    t0 = 10_000 * MS
    cfg = BridgeConfig()
    start = np.r_[HOME[:6], 0.069]
    logic = ready(cfg, now=t0, state=start)
    targets = np.tile(np.r_[HOME[:6], 0.0702], (16, 1))
    logic.on_chunk(make_chunk(targets, stamp_ns=t0), t0)
    cmd = logic.tick(t0 + PERIOD)
    assert cmd.positions[6] == POSITION_UPPER[6] and cmd.limited[6] and not cmd.limited[:6].any()
    assert cmd.limit_excess[6] == pytest.approx(0.0002) and np.all(cmd.limit_excess <= cfg.state_tolerance)


def test_targets_are_clamped_to_the_piper_limits():
    t0 = 10_000 * MS
    big = BridgeConfig(max_step_rad=0.3, max_step_gripper_m=0.2)
    start = np.array([2.55, 3.1, -0.05, 1.7, 1.2, 2.05, 0.065])
    logic = ready(big, now=t0, state=start)
    targets = np.tile(np.array([9.0, 9.0, 9.0, 9.0, 9.0, 9.0, 9.0]), (16, 1))
    logic.on_chunk(make_chunk(targets, stamp_ns=t0), t0)
    cmd = logic.tick(t0 + PERIOD)
    np.testing.assert_allclose(cmd.positions, POSITION_UPPER)
    assert cmd.limited.all()
    np.testing.assert_allclose(cmd.limit_excess, 9.0 - POSITION_UPPER)
    assert np.all(cmd.limit_excess > big.state_tolerance)
    low = np.tile(np.full(7, -9.0), (16, 1))
    logic.on_chunk(make_chunk(low, stamp_ns=t0 + PERIOD), t0 + PERIOD)
    for k in range(2, 40):
        logic.on_joint_state(logic.last_command, t0 + k * PERIOD)
        cmd = logic.tick(t0 + k * PERIOD)
        if cmd is None:
            logic.on_chunk(make_chunk(low, stamp_ns=t0 + k * PERIOD), t0 + k * PERIOD)
            continue
        assert np.all(cmd.positions >= POSITION_LOWER - 1e-12) and np.all(cmd.positions <= POSITION_UPPER + 1e-12)
    np.testing.assert_allclose(logic.last_command, POSITION_LOWER)


def test_max_step_clamp_from_the_measured_then_the_last_commanded_position():
    t0 = 10_000 * MS
    cfg = BridgeConfig(max_step_rad=0.05, max_step_gripper_m=0.005)
    logic = ready(cfg, now=t0)
    far = np.tile(HOME + np.array([1.0, 1.0, -1.0, 1.0, 0.5, 1.0, 0.03]), (16, 1))
    logic.on_chunk(make_chunk(far, stamp_ns=t0), t0)
    # the measured state does not follow (arm slow): steps still continue from the last command
    prev = HOME
    for k in range(1, 5):
        logic.on_joint_state(HOME, t0 + k * PERIOD)
        cmd = logic.tick(t0 + k * PERIOD)
        np.testing.assert_allclose(np.abs(cmd.positions - prev), cfg.max_step, atol=1e-12)
        assert cmd.step_limited.all()
        prev = cmd.positions
    np.testing.assert_allclose(prev, HOME + 4 * cfg.max_step * np.sign(far[0] - HOME))


def test_tracking_guard_takes_steps_from_the_measured_position_when_the_arm_lags():
    t0 = 10_000 * MS
    cfg = BridgeConfig(max_step_rad=0.1, max_tracking_rad=0.15)
    logic = ready(cfg, now=t0)
    far = np.tile(HOME + np.array([1.0, 0, 0, 0, 0, 0, 0]), (16, 1))
    logic.on_chunk(make_chunk(far, stamp_ns=t0), t0)
    joint1 = []
    for k in range(1, 9):
        logic.on_joint_state(HOME, t0 + k * PERIOD)  # blocked arm: never moves
        joint1.append(logic.tick(t0 + k * PERIOD).positions[0])
    assert max(joint1) <= 0.15 + 0.1 + 1e-12  # never runs away from the real arm


def test_clamp_target_limits_win_over_the_step():
    out, limited, step = clamp_target(
        np.zeros(7), np.array([3.0, 0, 0, 0, 0, 0, 0]), max_step=np.full(7, 0.1)
    )
    assert out[0] == pytest.approx(POSITION_UPPER[0]) and step[0]


# ------------------------------------------------------------------------------------------------ rejection
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_chunk_with_any_non_finite_value_is_rejected_whole(bad):
    t0 = 10_000 * MS
    logic = ready(now=t0)
    targets = ramp()
    targets[11, 3] = bad  # beyond n_execute: still rejected whole
    with pytest.raises(ChunkRejectedError, match="non-finite value.*point 11 for joint4"):
        logic.on_chunk(make_chunk(targets, stamp_ns=t0), t0)
    assert logic.tick(t0 + PERIOD) is None and not logic.has_chunk


def test_non_finite_time_from_start_is_rejected():
    t0 = 10_000 * MS
    logic = ready(now=t0)
    chunk = make_chunk(ramp(), stamp_ns=t0)
    t = chunk.time_from_start_s.copy()
    t[4] = np.nan
    with pytest.raises(ChunkRejectedError, match="time_from_start"):
        logic.on_chunk(ActionChunk(chunk.names, chunk.positions, t, t0), t0)


def test_rejected_chunk_leaves_the_current_one_running():
    t0 = 10_000 * MS
    logic = ready(now=t0)
    good = ramp()
    logic.on_chunk(make_chunk(good, stamp_ns=t0), t0)
    run(logic, t0 + PERIOD, 2)
    bad = ramp()
    bad[0, 0] = np.nan
    with pytest.raises(ChunkRejectedError):
        logic.on_chunk(make_chunk(bad, stamp_ns=t0), t0 + 2 * PERIOD)
    cmd = run(logic, t0 + 3 * PERIOD, 1)[0]
    assert cmd.index == 2 and np.allclose(cmd.positions, good[2])


@pytest.mark.parametrize(
    ("names", "match"),
    [
        (["joint1", "joint2", "joint3", "joint4", "joint5", "joint6"], "lacks gripper"),
        (["j1", "joint2", "joint3", "joint4", "joint5", "joint6", "gripper"], "lacks joint1"),
        (["joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "gripper", "joint7"], "unknown joints joint7"),
        (["joint1", "joint1", "joint3", "joint4", "joint5", "joint6", "gripper"], "more than once: joint1"),
    ],
)
def test_wrong_joint_names_are_rejected(names, match):
    t0 = 10_000 * MS
    logic = ready(now=t0)
    pos = np.zeros((16, len(names)))
    with pytest.raises(ChunkRejectedError, match=match):
        logic.on_chunk(make_chunk(pos, stamp_ns=t0, names=names), t0)


@pytest.mark.parametrize("n", [1, 8, 15, 17])
def test_wrong_point_count_is_rejected(n):
    t0 = 10_000 * MS
    logic = ready(now=t0)
    with pytest.raises(ChunkRejectedError, match=f"chunk has {n} points, expected 16"):
        logic.on_chunk(make_chunk(ramp(n=n), stamp_ns=t0), t0)


def test_points_with_missing_positions_are_rejected():
    t0 = 10_000 * MS
    logic = ready(now=t0)
    chunk = make_chunk(np.zeros((16, 6)), stamp_ns=t0)
    with pytest.raises(ChunkRejectedError, match="6 positions for 7 joint names"):
        logic.on_chunk(chunk, t0)


def test_time_from_start_at_another_rate_is_rejected():
    t0 = 10_000 * MS
    logic = ready(now=t0)
    with pytest.raises(ChunkRejectedError, match="control period 100 ms"):
        logic.on_chunk(make_chunk(ramp(), stamp_ns=t0, control_rate_hz=20.0), t0)


def test_stale_or_future_chunk_is_rejected_on_arrival():
    t0 = 10_000 * MS
    logic = ready(now=t0)
    with pytest.raises(ChunkRejectedError, match="stale"):
        logic.on_chunk(make_chunk(ramp(), stamp_ns=t0 - 2000 * MS), t0)
    with pytest.raises(ChunkRejectedError, match="future"):
        logic.on_chunk(make_chunk(ramp(), stamp_ns=t0 + 2000 * MS), t0)


def test_bad_joint_state_is_refused():
    logic = BridgeLogic()
    with pytest.raises(StateRejectedError, match="NaN"):
        logic.on_joint_state(np.full(7, np.nan), 0)
    with pytest.raises(StateRejectedError, match="7 positions"):
        logic.on_joint_state(np.zeros(6), 0)


# ------------------------------------------------------------------------------------------------ watchdog
@pytest.mark.parametrize("schedule", ["timed", "sequential"])
def test_chunk_older_than_the_timeout_holds(schedule):
    t0 = 10_000 * MS
    cfg = BridgeConfig(chunk_timeout_ms=1000.0, n_execute=10, schedule=schedule)
    logic = ready(cfg, now=t0)
    logic.on_chunk(make_chunk(ramp(), stamp_ns=t0 - 500 * MS), t0)  # 500 ms inference latency
    cmds = run(logic, t0 + PERIOD, 8)
    # stamp + 1000 ms = t0 + 500 ms: ticks at t0+100..t0+500 execute, later ones hold
    assert [c is not None for c in cmds] == [True] * 5 + [False] * 3
    # timed: points 5.. (the ones due at t0+100 ..); sequential: from point 0 however late
    assert [c.index for c in cmds[:5]] == list(range(5, 10) if schedule == "timed" else range(5))
    assert logic.hold_reason is HoldReason.NO_CHUNK  # dropped after the trip
    logic.on_joint_state(logic.last_command, t0 + 9 * PERIOD)
    logic.on_chunk(make_chunk(ramp(), stamp_ns=t0 + 9 * PERIOD), t0 + 9 * PERIOD)
    assert logic.tick(t0 + 9 * PERIOD + 1) is not None


def test_stale_chunk_reason_is_reported():
    t0 = 10_000 * MS
    logic = ready(BridgeConfig(chunk_timeout_ms=1000.0), now=t0)
    logic.on_chunk(make_chunk(ramp(), stamp_ns=t0), t0)
    logic.on_joint_state(HOME, t0 + 1001 * MS)
    assert logic.tick(t0 + 1001 * MS) is None and logic.hold_reason is HoldReason.STALE_CHUNK


def test_stale_joint_state_holds_and_drops_the_chunk():
    t0 = 10_000 * MS
    logic = ready(now=t0)
    logic.on_chunk(make_chunk(ramp(), stamp_ns=t0), t0)
    logic.on_joint_state(HOME, t0 + PERIOD)
    assert logic.tick(t0 + PERIOD) is not None
    # no joint state for 200 ms (> state_timeout_ms 100)
    assert logic.tick(t0 + 3 * PERIOD) is None and logic.hold_reason is HoldReason.STALE_STATE
    logic.on_joint_state(HOME, t0 + 4 * PERIOD)
    assert logic.tick(t0 + 4 * PERIOD) is None and logic.hold_reason is HoldReason.NO_CHUNK


def test_no_joint_state_at_all_holds():
    t0 = 10_000 * MS
    logic = BridgeLogic()
    logic.set_enabled(True)
    logic.on_chunk(make_chunk(ramp(), stamp_ns=t0), t0)
    assert logic.tick(t0 + PERIOD) is None and logic.hold_reason is HoldReason.NO_STATE


def test_after_a_hold_steps_start_from_the_measured_position():
    t0 = 10_000 * MS
    logic = ready(BridgeConfig(max_step_rad=0.05), now=t0)
    logic.on_chunk(make_chunk(np.tile(HOME + 0.5, (16, 1)), stamp_ns=t0), t0)
    run(logic, t0 + PERIOD, 3, feed_state=True)
    t1 = t0 + 10 * PERIOD  # watchdog trip in between (state stale)
    assert logic.tick(t1) is None
    measured = HOME + np.array([0.01] * 6 + [0.0])
    logic.on_joint_state(measured, t1)
    logic.on_chunk(make_chunk(np.tile(HOME + 0.5, (16, 1)), stamp_ns=t1), t1)
    cmd = logic.tick(t1 + 1)
    np.testing.assert_allclose(cmd.positions[:6], measured[:6] + 0.05)


# ------------------------------------------------------------------------------------------------ enable / e-stop
def test_disabled_by_default_publishes_nothing():
    t0 = 10_000 * MS
    logic = BridgeLogic()
    assert not logic.enabled
    logic.on_joint_state(HOME, t0)
    assert logic.on_chunk(make_chunk(ramp(), stamp_ns=t0), t0) is False  # valid, dropped
    assert all(c is None for c in run(logic, t0 + PERIOD, 10))
    assert logic.hold_reason is HoldReason.DISABLED


def test_disabling_stops_and_enabling_needs_a_new_chunk():
    t0 = 10_000 * MS
    logic = ready(now=t0)
    logic.on_chunk(make_chunk(ramp(), stamp_ns=t0), t0)
    assert run(logic, t0 + PERIOD, 1)[0] is not None
    assert logic.set_enabled(False) == (True, "disabled")
    assert run(logic, t0 + 2 * PERIOD, 1)[0] is None
    logic.set_enabled(True)
    assert run(logic, t0 + 3 * PERIOD, 1)[0] is None and logic.hold_reason is HoldReason.NO_CHUNK


def test_estop_latches_until_released_and_re_enabled():
    t0 = 10_000 * MS
    logic = ready(now=t0)
    logic.on_chunk(make_chunk(ramp(), stamp_ns=t0), t0)
    assert run(logic, t0 + PERIOD, 1)[0] is not None
    assert "pressed" in logic.on_estop(True)
    assert logic.estop_latched and not logic.enabled
    t = t0 + 2 * PERIOD
    assert logic.on_chunk(make_chunk(ramp(), stamp_ns=t), t) is False
    assert all(c is None for c in run(logic, t, 3)) and logic.hold_reason is HoldReason.ESTOP
    ok, msg = logic.set_enabled(True)
    assert not ok and "pressed" in msg
    assert "still latched" in logic.on_estop(False)
    t = t0 + 6 * PERIOD
    assert logic.on_chunk(make_chunk(ramp(), stamp_ns=t), t) is False  # release alone resumes nothing
    assert all(c is None for c in run(logic, t, 3)) and logic.hold_reason is HoldReason.ESTOP
    ok, msg = logic.set_enabled(True)
    assert ok and "latch cleared" in msg and not logic.estop_latched
    t = t0 + 10 * PERIOD
    logic.on_joint_state(HOME, t)
    assert logic.on_chunk(make_chunk(ramp(), stamp_ns=t), t)
    assert run(logic, t + PERIOD, 1)[0] is not None


def test_reset_disables_but_keeps_the_estop_latch():
    logic = ready()
    logic.on_estop(True)
    logic.on_estop(False)
    logic.reset()
    assert not logic.enabled and logic.estop_latched


def test_no_command_ever_holds_non_finite_values_under_random_input(rng):
    """Fuzz: random chunks (some with NaN, random names order, out-of-range values) never yield a bad command."""
    t = 10_000 * MS
    logic = ready(now=t)
    for _ in range(300):
        t += PERIOD
        q = logic.last_command if logic.last_command is not None else HOME
        logic.on_joint_state(q, t)
        if rng.random() < 0.3:
            pos = rng.normal(scale=3.0, size=(16, 7))
            if rng.random() < 0.3:
                pos[rng.integers(16), rng.integers(7)] = np.nan
            perm = rng.permutation(7)
            try:
                logic.on_chunk(make_chunk(pos[:, perm], stamp_ns=t, names=[JOINT_NAMES[i] for i in perm]), t)
            except ChunkRejectedError:
                pass
        cmd = logic.tick(t)
        if cmd is not None:
            assert np.all(np.isfinite(cmd.positions))
            assert np.all(cmd.positions >= POSITION_LOWER) and np.all(cmd.positions <= POSITION_UPPER)
            assert np.all(np.abs(cmd.positions - q) <= logic.config.max_step + 1e-12)


# ------------------------------------------------------------------------------------------------ impossible states
def test_a_reading_outside_the_limits_holds_and_never_becomes_a_jump():
    """joint1 read at 2.9 rad (the driver can publish it): refused, the bridge holds; the command never jumps to the
    limit (before, the reference switched to the reading and the command went -0.335 -> 2.618 rad in one tick)."""
    t0 = 10_000 * MS
    logic = ready(now=t0)
    logic.on_chunk(make_chunk(ramp(), stamp_ns=t0), t0)
    first = logic.tick(t0 + PERIOD)
    assert first is not None
    bad = HOME.copy()
    bad[0] = 2.9
    with pytest.raises(StateRejectedError, match="joint1 measured at 2.900 rad, outside its limits"):
        logic.on_joint_state(bad, t0 + 2 * PERIOD)
    assert logic.tick(t0 + 2 * PERIOD) is None and logic.hold_reason is HoldReason.STATE_OUT_OF_LIMITS
    assert logic.state_problem is not None and not logic.has_chunk
    # a valid reading again: still nothing until a fresh chunk, then steps continue from where the arm is
    logic.on_joint_state(first.positions, t0 + 3 * PERIOD)
    assert logic.tick(t0 + 3 * PERIOD) is None and logic.hold_reason is HoldReason.NO_CHUNK
    logic.on_chunk(make_chunk(ramp(first.positions), stamp_ns=t0 + 3 * PERIOD), t0 + 3 * PERIOD)
    cmd = logic.tick(t0 + 4 * PERIOD)
    assert cmd is not None and np.all(np.abs(cmd.positions - first.positions) <= BridgeConfig().max_step + 1e-12)
    # within the tolerance is a reading, not an error (encoders overshoot the limits a little)
    edge = HOME.copy()
    edge[0] = POSITION_UPPER[0] + 0.04
    logic.on_joint_state(edge, t0 + 5 * PERIOD)


def test_a_backwards_clock_jump_drops_motion_and_a_fresh_chunk_resumes_at_once():
    """A restarted twin or a looping bag rewinds /clock: the bridge resets its motion instead of falling silent
    until the clock catches up (it used to hold 75 s: its last command lay 'in the future')."""
    t0 = 100_000 * MS
    logic = ready(now=t0)
    logic.on_chunk(make_chunk(ramp(), stamp_ns=t0), t0)
    assert all(c is not None for c in run(logic, t0 + PERIOD, 3))
    back = 1_000 * MS  # the clock restarts near zero
    logic.on_joint_state(logic.last_command, back)
    assert logic.tick(back) is None and logic.hold_reason is HoldReason.CLOCK_JUMPED and not logic.has_chunk
    logic.on_chunk(make_chunk(ramp(logic.last_command), stamp_ns=back), back)
    resumed = run(logic, back + PERIOD, 3)
    assert all(c is not None for c in resumed)


def test_a_joint_state_that_jumps_faster_than_the_joints_can_move_drops_the_plan_made_before_it():
    """A twin reset without a pause, a re-homed driver or a second publisher on the joint state topic: the arm
    'moves' 0.4 rad in 20 ms (the limit allows 0.1 + the 0.1 rad tolerance). The bridge must not go on with the
    pre-jump chunk from where the arm now is (it did: back-to-back twin episodes stepped joint2 back toward the
    previous episode's pose), nor execute a chunk planned before the jump; a chunk planned after it resumes from the
    measured state."""
    t0 = 100_000 * MS
    logic = ready(now=t0)
    assert logic.on_chunk(make_chunk(ramp(), stamp_ns=t0), t0)
    assert all(c is not None for c in run(logic, t0 + PERIOD, 3))
    jumped = logic.measured.copy()  # the last reading
    jumped[1] -= 0.4
    t_jump = t0 + 3 * PERIOD + 20 * MS
    why = logic.on_joint_state(jumped, t_jump)
    assert why is not None and "joint2 moved 0.400 rad in 20 ms" in why
    t = t0 + 4 * PERIOD
    logic.on_joint_state(jumped, t)
    assert logic.tick(t) is None and logic.hold_reason is HoldReason.STATE_JUMPED and not logic.has_chunk
    # the policy's chunk for an observation before the jump (it was being computed) is dropped, and says why
    assert logic.on_chunk(make_chunk(ramp(), stamp_ns=t0 + 3 * PERIOD), t) is False
    assert "before the measured joint state jumped" in logic.ignored
    assert logic.tick(t + PERIOD) is None and logic.hold_reason is HoldReason.NO_CHUNK
    # a chunk planned after it runs, stepping from where the arm is
    t_new = t + PERIOD
    logic.on_joint_state(jumped, t_new)
    assert logic.on_chunk(make_chunk(ramp(jumped), stamp_ns=t_new), t_new) and logic.ignored is None
    cmd = logic.tick(t_new + PERIOD)
    assert cmd is not None and np.max(np.abs(cmd.positions[:6] - jumped[:6])) <= logic.config.max_step_rad + 1e-12


def test_fast_motion_and_bursts_of_readings_are_not_jumps():
    """What the arm can do is not a jump: 0.4 rad in 100 ms (the 5 rad/s limit allows 0.5), and readings taken 5 ms
    apart but delivered in one burst (judged by their stamps, not their common time of receipt)."""
    t0 = 100_000 * MS
    logic = ready(now=t0)
    fast = HOME.copy()
    fast[1] += 0.4
    assert logic.on_joint_state(fast, t0 + PERIOD) is None
    q = fast.copy()
    for k in range(1, 6):  # 0.02 rad per 5 ms reading (4 rad/s), all received at the same instant
        q[0] += 0.02
        assert logic.on_joint_state(q, t0 + 2 * PERIOD, steady_ns=t0 + 2 * PERIOD,
                                    stamp_ns=t0 + 2 * PERIOD - (5 - k) * 5 * MS) is None
    assert logic.on_chunk(make_chunk(ramp(q), stamp_ns=t0 + 2 * PERIOD), t0 + 2 * PERIOD)
    assert logic.tick(t0 + 3 * PERIOD) is not None


def test_the_state_watchdog_runs_on_the_steady_clock_when_the_node_clock_stalls():
    """A paused /clock (bag paused, twin frozen) must not blind the watchdog: state age is measured on the steady
    clock the node passes."""
    t0 = 10_000 * MS
    logic = BridgeLogic(BridgeConfig())
    logic.on_joint_state(HOME, t0, steady_ns=5 * MS)
    assert logic.set_enabled(True)[0]
    logic.on_chunk(make_chunk(ramp(), stamp_ns=t0), t0)
    assert logic.tick(t0, steady_ns=50 * MS) is not None  # 45 ms old on the steady clock
    # the node clock stands still at t0 while 2 s pass on the steady clock: the reading is stale
    assert logic.tick(t0 + PERIOD // 2 + 1, steady_ns=2_000 * MS) is None
    assert logic.hold_reason is HoldReason.STALE_STATE


# ------------------------------------------------------------------------------------------------ invariants
def _invariant_run(ops, cfg: BridgeConfig) -> None:
    logic = BridgeLogic(cfg)
    tick, bound = cfg.tick_ns, cfg.max_step / cfg.substeps
    now, steady = 10_000 * MS, 0
    measured, measured_at, enabled, prev_cmd = None, None, False, None
    commands = 0
    for op, value in ops:
        if op == "period":  # one tick of a driver that follows its commands, then the tick
            now += tick
            steady += tick
            q = logic.last_command if logic.last_command is not None else HOME
            reading = q + value * np.array([1.0] * 6 + [0.0])
            try:
                logic.on_joint_state(reading, now, steady_ns=steady)
                measured, measured_at = reading, steady
            except StateRejectedError:  # lagging past a limit: an impossible reading
                measured = None
            op = "tick"
        if op == "advance":
            now += int(value * MS)
            steady += abs(int(value * MS))
        elif op == "state":
            try:
                logic.on_joint_state(value, now, steady_ns=steady)
                measured, measured_at = np.asarray(value, float), steady
            except StateRejectedError:  # NaN readings are ignored; impossible (out-of-limit) ones stop everything
                if logic.state_problem is not None:
                    measured = None
        elif op == "chunk":
            stamp, targets = value
            try:
                logic.on_chunk(make_chunk(targets, stamp_ns=now + int(stamp * MS)), now)
            except ChunkRejectedError:
                pass
        elif op == "enable":
            ok = logic.set_enabled(value)[0]
            enabled = bool(value and ok)
        elif op == "estop":
            logic.on_estop(value)
            if value:
                enabled = False
        elif op == "tick":
            cmd = logic.tick(now, steady_ns=steady)
            if cmd is None:
                continue
            commands += 1
            q = cmd.positions
            assert enabled and not logic.estop_latched, "a command while disabled or e-stopped"
            assert np.all(np.isfinite(q)), "a non-finite command"
            assert np.all(q >= POSITION_LOWER) and np.all(q <= POSITION_UPPER), "a command outside the limits"
            assert measured is not None and steady - measured_at <= cfg.state_timeout_ms * MS, "a command on a stale state"
            near_prev = prev_cmd is not None and np.all(np.abs(q - prev_cmd) <= bound + 1e-9)
            near_measured = np.all(np.abs(q - np.clip(measured, POSITION_LOWER, POSITION_UPPER)) <= bound + 1e-9)
            assert near_prev or near_measured, "a step larger than the max step from both the last command and the arm"
            prev_cmd = q.copy()
    return commands


@pytest.mark.parametrize("substeps", [1, 5])
def test_bridge_invariants_hold_for_any_sequence_of_inputs(substeps):
    """Property test (hypothesis) over chunks, states, clock and enable/e-stop sequences: every command is finite,
    within the limits, within the max step (per tick: / substeps) of the previous command or of the measured arm,
    and none is issued while disabled, e-stopped or on a stale (or impossible) joint state."""
    cfg = BridgeConfig(substeps=substeps)
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    joint = st.one_of(st.floats(min_value=-4.0, max_value=4.0), st.sampled_from([np.nan, np.inf, -np.inf]))
    vec7 = st.lists(joint, min_size=7, max_size=7).map(np.array)
    near = st.lists(st.floats(min_value=-0.5, max_value=0.5), min_size=7, max_size=7).map(lambda v: HOME + np.array(v))
    far_chunk = st.lists(st.one_of(vec7, near), min_size=16, max_size=16).map(np.array)
    near_chunk = near.map(lambda row: np.repeat(row[None], 16, axis=0))
    chunk = st.tuples(st.sampled_from([0.0, 0.0, -50.0, -900.0, -2000.0, 300.0]), st.one_of(near_chunk, near_chunk, far_chunk))
    lag = st.sampled_from([0.0, 0.0, 0.02, -0.05, 0.2])  # the arm on the command, lagging, or blocked
    period = st.tuples(st.just("period"), lag)
    op = st.one_of(
        period, period, period, period,
        st.tuples(st.just("chunk"), chunk), st.tuples(st.just("chunk"), chunk), st.tuples(st.just("chunk"), chunk),
        st.tuples(st.just("advance"), st.sampled_from([1.0, 50.0, 250.0, -5_000.0])),
        st.tuples(st.just("state"), st.one_of(vec7, near)),
        st.tuples(st.just("enable"), st.sampled_from([True, True, False])),
        st.tuples(st.just("estop"), st.booleans()),
        st.tuples(st.just("tick"), st.none()),
    )
    start = [("enable", True), ("state", HOME), ("chunk", (0.0, np.repeat((HOME + 0.4)[None], 16, axis=0)))]
    total = []

    @settings(max_examples=150, deadline=None, derandomize=True, database=None, suppress_health_check=[HealthCheck.too_slow])
    @given(st.lists(op, min_size=10, max_size=60))
    def check(ops):
        total.append(_invariant_run(start + ops, cfg))

    check()
    assert sum(total) > 100  # the sequences do reach the arm: the invariants are checked on real commands


# ------------------------------------------------------------------------------------------------ following
def test_an_arm_that_does_not_follow_is_reported_after_the_timeout_and_one_that_follows_never():
    """Commands that reach no arm (driver not enabled, listening elsewhere): the arm stays put while the commands
    walk away; after follow_timeout_ms of more than follow_tolerance_rad the bridge says so, naming the joint."""
    t0 = 10_000 * MS
    cfg = BridgeConfig(follow_tolerance_rad=0.25, follow_timeout_ms=500.0)
    follows = ready(cfg, now=t0)
    follows.on_chunk(make_chunk(ramp(step=0.1), stamp_ns=t0), t0)
    run(follows, t0 + PERIOD, 8)  # the arm reaches each command
    assert follows.follow_problem(t0 + 20 * PERIOD) is None

    stuck = ready(cfg, now=t0)
    far = np.tile(HOME + np.array([0.0, 0.8, 0.0, 0.0, 0.0, 0.0, 0.0]), (16, 1))
    stuck.on_chunk(make_chunk(far, stamp_ns=t0), t0)
    first_late = None
    for k in range(1, 12):
        now = t0 + k * PERIOD
        stuck.on_joint_state(HOME, now)  # never moves
        if not stuck.has_chunk:  # the policy keeps sending chunks
            stuck.on_chunk(make_chunk(far, stamp_ns=now), now)
        assert stuck.tick(now) is not None  # steps stay bounded (max_tracking_rad), the bridge keeps commanding
        if stuck.follow_problem(now) and first_late is None:
            first_late = k
    # the reading before the 4th command is 0.3 rad off (0.1 rad per command); 500 ms later = 5 periods after it.
    # The gap then saw-tooths (commands re-referenced to the arm) but never closes, so the report stands.
    assert first_late == 4 + 5
    text = stuck.follow_problem(t0 + 11 * PERIOD)
    assert "joint2" in text and "does not follow" in text
    stuck.set_enabled(False)
    assert stuck.follow_problem(t0 + 12 * PERIOD) is None  # disabled: nothing is expected of the arm


def test_a_silent_policy_side_is_reported_after_the_timeout():
    """kill -9 of the policy (or perception) leaves the bridge holding: after upstream_timeout_ms without any chunk
    it says so; a chunk resets the count, and a disabled bridge expects none."""
    t0 = 10_000 * MS
    logic = ready(BridgeConfig(upstream_timeout_ms=1000.0), now=t0)
    logic.tick(t0)  # the first tick after enabling: silence counts from here
    assert logic.upstream_problem(t0 + 9 * PERIOD) is None
    assert "no action chunk for 1.0 s" in logic.upstream_problem(t0 + 10 * PERIOD)
    logic.on_chunk(make_chunk(ramp(), stamp_ns=t0 + 10 * PERIOD), t0 + 10 * PERIOD)
    assert logic.upstream_problem(t0 + 15 * PERIOD) is None
    assert logic.upstream_problem(t0 + 20 * PERIOD) is not None
    logic.set_enabled(False)
    assert logic.upstream_problem(t0 + 40 * PERIOD) is None
    with pytest.raises(BridgeConfigError, match="upstream_timeout_ms"):
        BridgeConfig(upstream_timeout_ms=500.0)  # shorter than the policy's 8-period replanning
