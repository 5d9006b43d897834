"""The deployment path without ROS: the planner feeding the bridge (ExecutionLoop), as the twin evaluator runs it.

A fake bundle stands in for the policy: its predicted sequence is a ramp from the newest observation's state, so
every command can be traced to the chunk row it came from.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from t3dp_core.deploy.bridge import BridgeConfig, HoldReason
from t3dp_core.deploy.embedding import InstructionEmbedding
from t3dp_core.deploy.loop import ExecutionLoop, LoopConfigError
from t3dp_core.deploy.planner import (ChunkResult, NoConditionError, NonFiniteActionError, PlannerConfig, PolicyLogic,
                                      StaleObservationError, chunk_rows, consistency_guide)
from t3dp_core.observation import Observation

PERIOD_NS = 100_000_000
HOME = np.array([0.0, 1.0, -1.0, 0.0, 0.5, 0.0, 0.03])
STEP = np.array([0.02] * 6 + [0.001])


class FakeBundle:
    """Row k of the predicted sequence = newest state + (k - 1) * step (row 1 is the current step's action)."""

    fingerprint = "0123abcd"
    control_period_s = 0.1

    def __init__(self, *, cond_dim: int = 0, step: np.ndarray = STEP, nan_calls: tuple[int, ...] = (), obs_stride: int = 1) -> None:
        self.config = SimpleNamespace(n_obs_steps=2, horizon=16, n_action_steps=8, cond_dim=cond_dim, obs_stride=obs_stride)
        self.step = step
        self.nan_calls = nan_calls
        self.calls: list[tuple[tuple[int, ...], int | None]] = []
        self.guides: list = []

    def predict(self, history, condition, *, seed=None, guide=None):
        self.calls.append((tuple(int(o.stamp_ns) for o in history), seed))
        self.guides.append(guide)
        if len(self.calls) - 1 in self.nan_calls:
            return np.full((16, 7), np.nan)
        newest = history[-1]
        offset = float(newest.points[0, 0])  # the points matter: a wrong observation gives other actions
        return newest.state + offset + (np.arange(16)[:, None] - 1) * self.step


def obs(k: int, state: np.ndarray, *, seed: int | None = None) -> Observation:
    rng = np.random.default_rng(k if seed is None else seed)
    pts = rng.uniform(-0.001, 0.001, (512, 3)).astype(np.float32)
    return Observation(points=pts, state=state, stamp_ns=k * PERIOD_NS, state_stamp_ns=k * PERIOD_NS)


def run(loop: ExecutionLoop, steps: int, *, render=lambda loop, k: True) -> list:
    """Drive the loop like the evaluator: the arm reaches every command (state = last target)."""
    q, out = HOME.copy(), []
    for k in range(steps):
        ob = obs(k, q) if render(loop, k) else None
        res = loop.step(state=q, now_ns=k * PERIOD_NS, observation=ob)
        out.append(res)
        if res.command is not None:
            q = res.command.positions.copy()
    return out


def test_chunk_rows_start_at_the_current_step_and_pad_with_the_last():
    seq = np.arange(16)[:, None] * np.ones((1, 7))
    rows = chunk_rows(seq, n_obs_steps=2)
    assert rows[:, 0].tolist() == list(range(1, 16)) + [15]
    assert np.array_equal(chunk_rows(seq, n_obs_steps=2, first_point="sequence"), seq)


def test_loop_executes_eight_rows_per_chunk_and_replans_every_eight_steps():
    bundle = FakeBundle()
    loop = ExecutionLoop.for_bundle(bundle)
    loop.start()
    out = run(loop, 24)
    planned = [k for k, r in enumerate(out) if r.chunk is not None]
    assert planned == [0, 8, 16]
    assert all(r.command is not None for r in out)  # no idle tick between chunks
    # step k executes row (k - planned) + 1 of its chunk: the newest state + (k - planned) * step
    for p in planned:
        base = out[p - 1].command.positions if p else HOME
        for j in range(8):
            offset = float(obs(p, base).points[0, 0])
            np.testing.assert_allclose(out[p + j].command.positions, base + offset + j * STEP, atol=1e-9)
            assert out[p + j].command.index == j
    # the history pairs the newest observation with the one a control period before it
    assert [c[0] for c in bundle.calls] == [(0, 0), (7 * PERIOD_NS, 8 * PERIOD_NS), (15 * PERIOD_NS, 16 * PERIOD_NS)]


def test_loop_never_steps_further_than_the_bridge_allows():
    bundle = FakeBundle(step=np.array([0.5] * 6 + [0.05]))  # 5 rad/s asked for: 5x the bridge's max step
    loop = ExecutionLoop.for_bundle(bundle)
    loop.start()
    out = run(loop, 16)
    q = np.vstack([HOME] + [r.command.positions for r in out if r.command is not None])
    steps = np.abs(np.diff(q, axis=0))
    limit = BridgeConfig().max_step
    assert np.all(steps <= limit + 1e-12) and np.any(np.isclose(steps, limit))
    assert any(r.command.step_limited.any() for r in out)


def test_rendering_only_the_observations_the_planner_reads_changes_nothing():
    every = FakeBundle()
    a = ExecutionLoop.for_bundle(every)
    a.start()
    ra = run(a, 30)
    sparse = FakeBundle()
    b = ExecutionLoop.for_bundle(sparse)
    b.start()
    rendered = []

    def render(loop, k):
        wanted = k == 0 or loop.needs_observation(k * PERIOD_NS)
        rendered.append(wanted)
        return wanted

    rb = run(b, 30, render=render)
    assert sparse.calls == every.calls
    for x, y in zip(ra, rb):
        np.testing.assert_array_equal(x.command.positions, y.command.positions)
    assert sum(rendered) <= 2 * 4 + 1  # two observations per chunk, not thirty


def test_a_strided_bundle_gets_the_observation_a_stride_back_and_sparse_rendering_still_matches():
    every = FakeBundle(obs_stride=8)
    a = ExecutionLoop.for_bundle(every)
    a.start()
    ra = run(a, 30)
    # trained on frames 8 control periods apart (DP3Config.obs_stride): the planner pairs the newest observation
    # with the one 0.8 s before it; at the episode start there is none, and the newest is repeated
    assert [c[0] for c in every.calls] == [(0, 0), (0, 8 * PERIOD_NS), (8 * PERIOD_NS, 16 * PERIOD_NS),
                                           (16 * PERIOD_NS, 24 * PERIOD_NS)]
    sparse = FakeBundle(obs_stride=8)
    b = ExecutionLoop.for_bundle(sparse)
    b.start()
    rb = run(b, 30, render=lambda loop, k: k == 0 or loop.needs_observation(k * PERIOD_NS))
    assert sparse.calls == every.calls
    for x, y in zip(ra, rb):
        np.testing.assert_array_equal(x.command.positions, y.command.positions)


def test_a_refused_chunk_publishes_nothing_and_the_next_observation_is_planned():
    bundle = FakeBundle(nan_calls=(1,))  # the second chunk comes back NaN
    loop = ExecutionLoop.for_bundle(bundle)
    loop.start()
    out = run(loop, 12)
    assert isinstance(out[8].refusal, NonFiniteActionError)
    assert out[8].command is None and out[8].hold_reason is HoldReason.NO_CHUNK  # the first chunk's 8 rows are spent
    assert out[9].chunk is not None and out[9].command is not None  # planned at once on the next observation
    assert all(np.all(np.isfinite(r.command.positions)) for r in out if r.command is not None)


def test_an_impossible_joint_state_holds_the_arm_and_the_loop_goes_on_as_the_bridge_node_does():
    """The twin's fingers forced open past the gripper's limit and tolerance: the bridge refuses the reading and holds,
    dropping its chunk (the twin evaluation used to end with the error); once the reading is within the limits, the
    next chunk planned after it (at the planner's next replan, 8 periods on) moves the arm again. NaN positions are
    refused and the last good reading stands."""
    loop = ExecutionLoop.for_bundle(FakeBundle())
    loop.start()
    q = HOME.copy()
    assert loop.step(state=q, now_ns=0, observation=obs(0, q)).command is not None
    forced = q.copy()
    forced[6] = 0.0755  # [m]: the gripper's limit is 0.07, its tolerance 0.005
    out = loop.step(state=forced, now_ns=PERIOD_NS, observation=obs(1, forced))
    assert "impossible joint state" in out.state_rejected and "gripper" in out.state_rejected
    assert out.command is None and out.hold_reason is HoldReason.STATE_OUT_OF_LIMITS
    back = [loop.step(state=q, now_ns=k * PERIOD_NS, observation=obs(k, q)) for k in range(2, 10)]
    assert all(r.state_rejected is None for r in back)
    assert [r.command is not None for r in back] == [False] * 6 + [True] * 2  # held until the chunk planned at step 8
    nan = q.copy()
    nan[0] = np.nan
    out = loop.step(state=nan, now_ns=10 * PERIOD_NS)
    assert "NaN" in out.state_rejected and out.command is not None  # ignored: the last good reading stands


def test_a_conditioned_bundle_plans_only_with_its_own_embedding():
    bundle = FakeBundle(cond_dim=4)
    loop = ExecutionLoop.for_bundle(bundle)
    loop.start()
    first = loop.step(state=HOME, now_ns=0, observation=obs(0, HOME))
    assert isinstance(first.refusal, NoConditionError) and first.command is None
    loop = ExecutionLoop.for_bundle(bundle)
    loop.start(InstructionEmbedding(vector=np.ones(4, np.float32), fingerprint=bundle.fingerprint, instruction="go"))
    assert loop.step(state=HOME, now_ns=0, observation=obs(0, HOME)).command is not None


def test_loop_refuses_a_bridge_that_does_not_fit_the_bundle():
    with pytest.raises(LoopConfigError, match="substeps"):  # it ticks once per control period
        ExecutionLoop.for_bundle(FakeBundle(), bridge=BridgeConfig(substeps=5))
    with pytest.raises(LoopConfigError, match="horizon"):
        ExecutionLoop.for_bundle(FakeBundle(), bridge=BridgeConfig(chunk_length=8))
    with pytest.raises(LoopConfigError, match="Hz"):
        ExecutionLoop.for_bundle(FakeBundle(), bridge=BridgeConfig(control_rate_hz=20.0))


def test_planner_config_is_checked_and_fixes_every_chunks_seed():
    with pytest.raises(ValueError, match="first_point"):
        PlannerConfig(first_point="middle")
    with pytest.raises(ValueError, match="replan_every"):
        PlannerConfig(replan_every=0)
    bundle = FakeBundle()
    loop = ExecutionLoop.for_bundle(bundle, planner=PlannerConfig(seed=7))
    loop.start()
    run(loop, 17)
    assert [seed for _, seed in bundle.calls] == [7, 7, 7]


def test_a_refused_embedding_or_rejected_instruction_stops_the_arm_until_a_valid_one():
    """on_refusal hold (default): the next observation gets a hold chunk (its own state repeated) at once, even
    mid-chunk; a valid embedding resumes; on_refusal keep goes on with the previous instruction."""
    from t3dp_core.deploy.planner import EmbeddingRefusedError

    bundle = FakeBundle(cond_dim=4)
    good = InstructionEmbedding(vector=np.ones(4, np.float32), fingerprint=bundle.fingerprint, instruction="go")
    foreign = InstructionEmbedding(vector=np.ones(4, np.float32), fingerprint="ffff", instruction="go")
    loop = ExecutionLoop.for_bundle(bundle)
    loop.start(good)
    q = HOME.copy()
    for k in range(3):  # moving: the ramp's rows
        out = loop.step(state=q, now_ns=k * PERIOD_NS, observation=obs(k, q))
        q = out.command.positions
    with pytest.raises(EmbeddingRefusedError):
        loop.planner.on_embedding(foreign)
    out = loop.step(state=q, now_ns=3 * PERIOD_NS, observation=obs(3, q))
    assert out.chunk is not None and out.chunk.hold is not None and "fingerprint" in out.chunk.hold
    np.testing.assert_allclose(out.chunk.positions, np.repeat(q[None], 16, axis=0))
    np.testing.assert_allclose(out.command.positions, q)  # the arm stays where it is
    calls = len(bundle.calls)
    for k in range(4, 14):  # later plans hold too, without inference
        out = loop.step(state=q, now_ns=k * PERIOD_NS, observation=obs(k, q))
        if out.command is not None:
            np.testing.assert_allclose(out.command.positions, q)
    assert len(bundle.calls) == calls
    loop.planner.on_embedding(good)
    loop.planner.clear_condition("instruction rejected: outside the feasible range")  # the language side's rejection
    assert loop.planner.hold_reason.startswith("instruction rejected")
    loop.planner.on_embedding(good)
    assert loop.planner.hold_reason is None
    keep = ExecutionLoop.for_bundle(bundle, planner=PlannerConfig(on_refusal="keep"))
    keep.start(good)
    with pytest.raises(EmbeddingRefusedError):
        keep.planner.on_embedding(foreign)
    out = keep.step(state=HOME, now_ns=0, observation=obs(0, HOME))
    assert out.chunk is not None and out.chunk.hold is None  # the previous instruction goes on


def test_with_latency_the_planner_plans_ahead_and_the_bridge_executes_the_points_due():
    """Chunks reach the bridge 2 periods after their observation. The default (timed schedule, lead from the
    measured latency) plans every 6 steps after the first chunk and executes at step k the point due at k: no idle
    tick, no point late. DP3's execution (sequential, no lead) executes every point 2 steps late; timed without a
    lead idles 2 ticks per chunk."""
    def planned_and_points(**kw):
        bridge = BridgeConfig(schedule=kw.pop("schedule", "timed"))
        loop = ExecutionLoop.for_bundle(FakeBundle(), bridge=bridge, latency_steps=2, **kw)
        loop.start()
        out = run(loop, 40)
        planned = [k for k, r in enumerate(out) if r.chunk is not None]
        owner = {}
        for k in range(40):  # the chunk a command at step k came from: the last one delivered by then
            owner[k] = max((p for p in planned if p + 2 <= k), default=None)
        late = [k - owner[k] - r.command.index for k, r in enumerate(out) if r.command is not None]
        idle = [k for k, r in enumerate(out) if r.command is None]
        return loop, planned, late, idle

    loop, planned, late, idle = planned_and_points()
    assert loop.planner.lead == 2
    assert planned[:5] == [0, 6, 12, 18, 24]
    assert idle == [0, 1]  # only before the first chunk arrives
    assert set(late) == {0}  # every command is its chunk's point due at that step

    _, planned, late, idle = planned_and_points(schedule="sequential", planner=PlannerConfig(lead_steps=0))
    assert planned[:3] == [0, 8, 16] and idle == [0, 1] and set(late) == {2}

    _, planned, late, idle = planned_and_points(planner=PlannerConfig(lead_steps=0))
    assert set(late) == {0} and idle[:6] == [0, 1, 8, 9, 16, 17]


def _released(logic: PolicyLogic, ms: float, *, stamp_ns: int = 0) -> float:
    """Release a chunk of observation ``stamp_ns`` ``ms`` after it (the latency the node measures)."""
    chunk = ChunkResult(positions=np.zeros((16, 7)), stamp_ns=stamp_ns, inference_ms=1.0, history_stamps_ns=(stamp_ns,))
    return logic.release(chunk, stamp_ns + int(ms * 1e6))


def test_the_automatic_lead_follows_the_measured_latency_and_is_capped():
    logic = PolicyLogic(FakeBundle(), config=PlannerConfig(max_observation_age_ms=0.0))
    assert logic.lead == 0 and logic.replan_ns == int(7.5 * PERIOD_NS)  # nothing measured yet: DP3's 8 steps
    for ms in (80.0, 90.0, 85.0):
        assert _released(logic, ms) == pytest.approx(ms)
    assert logic.lead == 1 and logic.replan_ns == int(6.5 * PERIOD_NS)
    for ms in (160.0, 170.0, 60.0, 50.0):
        _released(logic, ms)  # two slow chunks among seven: the median still says one period
    assert logic.lead == 1
    for _ in range(30):
        _released(logic, 2500.0)  # 25 periods: more than a chunk executes
    assert logic.lead == 7  # at most replan_every - 1: one new chunk per control period at the worst
    assert logic.stats.chunks == 37
    fixed = PolicyLogic(FakeBundle(), config=PlannerConfig(lead_steps=3))
    _released(fixed, 10.0)
    assert fixed.lead == 3
    with pytest.raises(ValueError, match="lead_steps"):
        PlannerConfig(lead_steps=-2)
    with pytest.raises(LoopConfigError, match="latency_steps"):
        ExecutionLoop.for_bundle(FakeBundle(), latency_steps=-1)


def test_a_chunk_whose_observation_went_stale_while_computed_is_not_released_and_leaves_no_trace():
    """A slow inference (or a twin reset, which skips 2 s) makes the observation stale before its chunk is out:
    the chunk is refused and counted, the next observation is planned for at once (not 8 periods later), and the
    next chunk is guided by the chunk the bridge has, not by the refused one."""
    bundle = FakeBundle()
    logic = PolicyLogic(bundle, config=PlannerConfig(max_observation_age_ms=500.0, consistency=1.0,
                                                     consistency_on="all", lead_steps=0))
    logic.on_observation(obs(0, HOME), now_ns=0)
    first = logic.infer(*logic.take_pending(), now_ns=0)
    logic.release(first, PERIOD_NS)  # out one period later: fine
    logic.on_observation(obs(8, HOME), now_ns=8 * PERIOD_NS)
    late = logic.infer(*logic.take_pending(), now_ns=8 * PERIOD_NS)
    assert bundle.guides[-1] is not None  # guided by the first chunk
    with pytest.raises(StaleObservationError, match=r"chunk not published: its observation was 600 ms old \(limit 500 ms\)"):
        logic.release(late, 14 * PERIOD_NS)
    assert logic.stats.stale == 1 and logic.stats.chunks == 1
    # planned for at once: one period after the refused chunk's observation, inside its replan gate
    logic.on_observation(obs(9, HOME), now_ns=9 * PERIOD_NS)
    assert logic.has_pending
    nxt = logic.infer(*logic.take_pending(), now_ns=9 * PERIOD_NS)
    # guided toward the first chunk (the one the bridge executes) at 9 periods, as if the refused one never was
    guide_actions = bundle.guides[-1][0]
    first_seq = FakeBundle().predict([obs(0, HOME)] * 2, None)
    expected = consistency_guide(first_seq, 0, 9 * PERIOD_NS, period_ns=PERIOD_NS, n_obs_steps=2, lead=0,
                                 strength=1.0, on="all")[0]
    np.testing.assert_array_equal(guide_actions, expected)
    assert logic.release(nxt, 10 * PERIOD_NS) == pytest.approx(100.0) and logic.stats.chunks == 2


def test_the_consistency_guide_holds_what_is_past_or_due_and_fades_over_the_overlap():
    prev = np.arange(16)[:, None] * np.ones((1, 7))  # row i of the previous sequence = i
    # 8 periods later, no lead: new row i is old row i + 8 (rows 0..7 overlap); row 0 (the past) is held
    actions, w = consistency_guide(prev, 0, 8 * PERIOD_NS, period_ns=PERIOD_NS, n_obs_steps=2, lead=0, strength=1.0)
    assert actions[:8, 0].tolist() == list(range(8, 16)) and np.all(np.isnan(actions[8:]))
    assert w[0] == 1.0 and np.all(np.diff(w[:8]) < 0) and 0 < w[7] < 0.05 and np.all(w[8:] == 0)
    # one period of lead: the current step (executed from the previous chunk) is held too
    _, w1 = consistency_guide(prev, 0, 7 * PERIOD_NS, period_ns=PERIOD_NS, n_obs_steps=2, lead=1, strength=0.5)
    assert w1[:2].tolist() == [0.5, 0.5] and 0 < w1[2] < 0.5 and np.all(w1[9:] == 0)
    # no overlap, or off
    assert consistency_guide(prev, 0, 16 * PERIOD_NS, period_ns=PERIOD_NS, n_obs_steps=2, lead=0, strength=1.0) is None
    assert consistency_guide(prev, 0, 8 * PERIOD_NS, period_ns=PERIOD_NS, n_obs_steps=2, lead=0, strength=0.0) is None


def test_with_consistency_each_chunk_is_guided_by_the_previous_until_an_instruction_changes():
    bundle = FakeBundle(cond_dim=4)
    logic = PolicyLogic(bundle, config=PlannerConfig(consistency=1.0, consistency_on="all", lead_steps=0))

    def emb(text, v):
        return InstructionEmbedding(vector=np.full(4, v, np.float32), fingerprint=bundle.fingerprint, instruction=text)

    def plan(k):
        logic.on_observation(obs(k, HOME), k * PERIOD_NS)
        item = logic.take_pending()
        return logic.infer(*item, now_ns=k * PERIOD_NS)

    logic.on_embedding(emb("a", 0.1))
    first = plan(0)
    plan(8)
    assert bundle.guides[0] is None  # nothing to be consistent with yet
    actions, weights = bundle.guides[1]
    seq0 = first.positions  # rows 0.. = sequence rows 1.. (first_point current)
    np.testing.assert_allclose(actions[1:8], seq0[8:15])  # the same times, from the previous prediction
    assert weights[0] == 1.0 and weights[8:].sum() == 0
    logic.on_embedding(emb("a", 0.1))  # the same instruction again: still guided
    plan(16)
    assert bundle.guides[2] is not None
    logic.on_embedding(emb("b", 0.2))  # a new instruction starts over
    plan(24)
    assert bundle.guides[3] is None
    off = FakeBundle()
    plain = ExecutionLoop.for_bundle(off, planner=PlannerConfig(consistency=0.0))
    plain.start()
    run(plain, 17)
    assert len(off.guides) == 3 and all(g is None for g in off.guides)  # consistency 0: DP3's independent chunks
    gripper = FakeBundle()
    default = ExecutionLoop.for_bundle(gripper)  # the robot's default: only the gripper opening is pulled
    default.start()
    run(default, 17)
    _, w = gripper.guides[1]
    assert w.shape == (16, 7) and w[0, 6] == 1.0 and np.all(w[:, :6] == 0)


def test_consistency_settings_out_of_range_are_refused_by_name():
    from t3dp_core.training.policy import PolicyStageConfig

    with pytest.raises(ValueError, match="consistency must be in 0 .. 1"):
        PlannerConfig(consistency=1.5)
    with pytest.raises(ValueError, match="consistency_on must be one of"):
        PlannerConfig(consistency_on="arm")
    with pytest.raises(ValueError, match="state_min_range must be"):
        PolicyStageConfig(state_min_range=(0.2, 0.2))
