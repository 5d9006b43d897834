"""Closed-loop evaluation in the twin (t3dp_sim.evaluate, ``t3dp sim eval``) with a tiny bundle trained here on
tiny twin demonstrations."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from t3dp.cli import main as cli
from t3dp_core.bundle import PolicyBundle
from t3dp_core.data import DemoDataset
from t3dp_core.models.behavior import BehaviorEncoderConfig, RewardDecoderConfig
from t3dp_core.models.dp3 import PolicyTrainConfig
from t3dp_core.models.text_encoder import TextEncoderConfig
from t3dp_core.training.align import AlignTrainConfig
from t3dp_core.training.behavior import BehaviorTrainConfig
from t3dp_core.training.pipeline import PipelineConfig, train_all
from t3dp_core.training.policy import PolicyStageConfig
from t3dp_sim.demos import record_demos
from t3dp_core.tasks import get_task
from t3dp_sim.evaluate import EvaluationError, evaluate_bundle, format_report

pytestmark = pytest.mark.usefixtures("torch_one_thread")
KEYS = {"task", "split", "variant", "episodes", "success_rate", "mean_final_error_cm", "mean_episode_length", "per_spec",
        "policy_ms_p50"}


def _tiny_pipeline() -> PipelineConfig:
    enc = BehaviorEncoderConfig(d_model=32, out_dim=32, n_heads=2, ff_dim=64, pointnet_dims=(16, 32), state_hidden_dim=16,
                                token_hidden_dim=32, dropout=0.0)
    dec = RewardDecoderConfig(embed_dim=32, pointnet_dims=(16, 32), state_hidden_dim=16, obs_proj_dim=16, act_proj_dim=16,
                              hidden_dims=(64, 64))
    return PipelineConfig(
        behavior=BehaviorTrainConfig(window=6, batch_size=8, steps=10, lr=3e-3, eval_every=10, val_windows=8, encoder=enc,
                                     decoder=dec),
        align=AlignTrainConfig(batch_size=4, steps=8, lr=1e-3, eval_every=8, text=TextEncoderConfig(proj_dim=32)),
        policy=PolicyStageConfig(down_dims=(16, 32), batch_size=8, steps=20, eval_every=20,
                                 optim=PolicyTrainConfig(lr=1e-3, lr_warmup_steps=5)),
    )


@pytest.fixture(scope="module")
def bundle_path(tmp_path_factory):
    prev = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny models: OpenMP spinning on a busy 2-core box costs more than it gives
    try:
        out = tmp_path_factory.mktemp("sim_eval")
        demos = record_demos("reach", split="train", out=out, episodes=3, profile="212x120", progress=False)
        run = train_all(dataset=DemoDataset(demos["dataset"]), out=out / "run", config=_tiny_pipeline(), variant="fine",
                        progress=False)
    finally:
        torch.set_num_threads(prev)
    return run["bundle"]


@pytest.mark.slow
def test_report_has_the_shape_and_finite_values(bundle_path, tmp_path):
    rrd = tmp_path / "eval.rrd"
    report = evaluate_bundle(bundle_path, task="reach", split="heldout", episodes=2, max_steps=12, progress=False, record=rrd)
    assert KEYS <= set(report) and json.loads(json.dumps(report)) == report
    assert (report["task"], report["split"], report["variant"], report["episodes"]) == ("reach", "heldout", "fine", 2)
    assert report["start_seed"] == 1 and report["max_steps"] == 12 and report["errors"] == 0
    assert report["success_rate"] == sum(e["success"] for e in report["per_spec"]) / 2  # the rate of its episodes
    for key in ("mean_final_error_cm", "mean_episode_length", "policy_ms_p50"):
        assert math.isfinite(report[key]) and report[key] > 0, key
    assert [e["spec_id"] for e in report["per_spec"]] == [0, 1]
    for e in report["per_spec"]:
        assert {"spec", "instruction", "success", "final_error_cm", "length"} <= set(e)
        assert 1 <= e["length"] <= 12 and math.isfinite(e["final_error_cm"]) and e["instruction"].startswith("Move the gripper")
    # 12 steps = 2 chunks of 8 (the second cut by the step limit), unless an episode settled earlier
    assert report["policy_calls"] <= 4
    assert rrd.stat().st_size > 10_000
    assert "reach / heldout" in format_report(report)
    # deterministic: same seeds, same closed loop
    again = evaluate_bundle(PolicyBundle.load(bundle_path), task="reach", split="heldout", episodes=2, max_steps=12,
                            progress=False)
    assert [e["final_error_cm"] for e in again["per_spec"]] == [e["final_error_cm"] for e in report["per_spec"]]


@pytest.mark.slow
def test_rendering_only_the_observations_a_chunk_reads_changes_nothing(bundle_path):
    """The evaluation renders 2 of every 8 control steps (the next chunk's history); rendering every step
    must give the same closed loop, bit for bit."""
    kw = dict(task="reach", split="heldout", episodes=2, max_steps=20, progress=False, settle_steps=100)
    fast = evaluate_bundle(bundle_path, **kw)
    full = evaluate_bundle(bundle_path, render_every_step=True, **kw)
    assert fast["policy_calls"] == full["policy_calls"] >= 4
    for a, b in zip(fast["per_spec"], full["per_spec"]):
        assert (a["final_error_cm"], a["length"], a["success"]) == (b["final_error_cm"], b["length"], b["success"])


@pytest.mark.slow
def test_several_starts_in_parallel_workers_give_the_in_process_episodes(bundle_path):
    """Powered evaluation: 2 starts per specification, run by 2 worker processes, must be the same episodes
    (same jobs, same seeds) as one process runs; a repeat is another episode, not a copy of the first."""
    kw = dict(task="reach", split="dev", episodes=2, starts=2, max_steps=10, progress=False, settle_steps=100)
    serial = evaluate_bundle(bundle_path, **kw)
    parallel = evaluate_bundle(bundle_path, workers=2, **kw)
    assert serial["episodes"] == 4 and [(e["spec_id"], e["repeat"]) for e in serial["per_spec"]] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    # Same jobs and seeds; a worker runs torch on one thread, this process on all cores, so sums may round in
    # another order (seen in CI: 17.2607269 vs 17.2607277 cm). Same episodes up to that: 10 um, same lengths.
    assert [e["length"] for e in parallel["per_spec"]] == [e["length"] for e in serial["per_spec"]]
    assert [e["final_error_cm"] for e in parallel["per_spec"]] == pytest.approx([e["final_error_cm"] for e in serial["per_spec"]], abs=1e-3)
    assert serial["per_spec"][0]["final_error_cm"] != serial["per_spec"][1]["final_error_cm"]  # other sampling seeds
    assert all(e["outcome"] in ("success", "off_target") for e in serial["per_spec"])  # reach has no object
    assert sum(serial["outcomes"].values()) == 4
    ci = serial["success_ci95"]
    per_spec = [np.mean([e["success"] for e in serial["per_spec"] if e["spec_id"] == k]) for k in (0, 1)]
    assert ci["specs"] == 2 and ci["episodes"] == 4 and ci["rate"] == serial["success_rate"] == np.mean(per_spec)
    assert min(per_spec) <= ci["low"] and ci["high"] <= max(per_spec)  # resampling specifications stays within them
    with pytest.raises(EvaluationError, match="needs workers=1"):
        evaluate_bundle(bundle_path, task="reach", workers=2, record="x.rrd", progress=False)


def test_refused_policy_output_holds_the_arm_and_is_counted_as_on_the_robot(bundle_path, monkeypatch):
    """NaN chunks are never executed: the bridge holds (the arm stays at the ready pose), every observation is
    planned again, and the episode runs out as a failure with its refusals counted."""
    bundle = PolicyBundle.load(bundle_path)
    horizon = bundle.config.horizon

    def nan_sample(points, state, cond, generator=None, denoiser=None, guide=None):
        return torch.full((points.shape[0], horizon, 7), float("nan"))

    monkeypatch.setattr(bundle.policy, "sample", nan_sample)
    report = evaluate_bundle(bundle, task="reach", split="train", episodes=1, max_steps=8, progress=False)
    e = report["per_spec"][0]
    assert report["errors"] == 1 and report["success_rate"] == 0.0 and not e["success"]
    assert e["length"] == 8 and e["refusals"] == 8 and e["holds"] == 8
    assert "invalid chunk" in e["error"] and math.isfinite(e["final_error_cm"])
    assert math.isnan(report["policy_ms_p50"]) and report["policy_calls"] == 0


def test_wiring_errors_are_refused(bundle_path):
    with pytest.raises(EvaluationError, match="trained on 'reach'"):
        evaluate_bundle(bundle_path, task="move_pill_bottle", episodes=1, progress=False)
    with pytest.raises(EvaluationError, match="episodes must be"):
        evaluate_bundle(bundle_path, task="reach", episodes=0, progress=False)
    with pytest.raises(EvaluationError, match="reach: unknown phrasing 'polite'; choose from template, reworded"):
        evaluate_bundle(bundle_path, task="reach", episodes=1, phrasing="polite", progress=False)


def test_an_untrained_phrasing_reaches_the_policy_as_its_instruction(bundle_path, monkeypatch):
    """``--phrasing``: every episode's instruction is the other wording, and the policy is conditioned on it (another
    condition, so another chunk from the same seeds); the oracle, whose condition is the template's parse, is refused
    before any episode runs."""
    from t3dp_core.models.condition import build_conditioner

    kw = dict(task="reach", split="heldout", episodes=1, max_steps=6, progress=False)
    plain = evaluate_bundle(bundle_path, **kw)
    swapped = evaluate_bundle(bundle_path, phrasing="swapped", **kw)
    assert plain["phrasing"] == "template" and swapped["phrasing"] == "swapped"
    spec = get_task("reach").splits()["heldout"][0]
    assert swapped["per_spec"][0]["instruction"] == get_task("reach").format_instruction(spec, phrasing="swapped")
    assert swapped["per_spec"][0]["final_error_cm"] != plain["per_spec"][0]["final_error_cm"]
    oracle = PolicyBundle.load(bundle_path)
    monkeypatch.setattr(oracle, "condition", build_conditioner("spec", task="reach").embed)  # the oracle's text side
    with pytest.raises(EvaluationError, match="cannot read the 'swapped' phrasing"):
        evaluate_bundle(oracle, phrasing="swapped", **kw)


@pytest.mark.slow
def test_eval_cli_json(bundle_path, capsys):
    assert cli(["sim", "eval", "--bundle", str(bundle_path), "--task", "reach", "--split", "heldout", "--episodes", "1",
                "--max-steps", "8", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["episodes"] == 1 and report["per_spec"][0]["length"] <= 8
    assert np.isfinite(report["mean_final_error_cm"])
    assert cli(["sim", "eval", "--bundle", str(bundle_path), "--task", "move_stapler", "--json"]) == 1
    assert "trained on 'reach'" in capsys.readouterr().err


def test_the_twin_renders_the_camera_profile_asked_for(bundle_path, monkeypatch):
    """``t3dp sim eval --camera 424x240``: the episodes see that depth profile's clouds (to check a bundle at the
    profile the robot's camera runs), and the report says which; an unknown profile is refused by name."""
    from t3dp_sim import evaluate

    seen: list[tuple[int, int]] = []
    real = evaluate.make_env

    def spy(*args, **kwargs):
        env = real(*args, **kwargs)
        seen.append((env.camera.intrinsics.width, env.camera.intrinsics.height))
        return env

    monkeypatch.setattr(evaluate, "make_env", spy)
    report = evaluate_bundle(bundle_path, task="reach", split="dev", episodes=1, max_steps=8, camera="424x240", progress=False)
    assert report["camera"] == "424x240" and seen == [(424, 240)] and report["policy_calls"] >= 1
    default = evaluate_bundle(bundle_path, task="reach", split="dev", episodes=1, max_steps=8, progress=False)
    assert default["camera"] == "640x480" and seen[-1] == (640, 480)
    with pytest.raises(EvaluationError, match="unknown camera profile '1280x720'"):
        evaluate_bundle(bundle_path, task="reach", episodes=1, camera="1280x720", progress=False)


def test_execution_settings_other_than_the_robots_can_be_compared(bundle_path):
    """For choices on dev: another replan period changes how often the planner plans, and the report says which
    settings ran (the robot's defaults unless given)."""
    from t3dp_core.deploy.planner import PlannerConfig

    default = evaluate_bundle(bundle_path, task="reach", split="dev", episodes=1, max_steps=8, settle_steps=100, progress=False)
    every4 = evaluate_bundle(bundle_path, task="reach", split="dev", episodes=1, max_steps=8, settle_steps=100, progress=False,
                             planner=PlannerConfig(replan_every=4))
    # the robot's latency (one period) by default: the planner plans a period early, at steps 0 and 7 (every 4: 0, 3, 6)
    assert default["execution"]["latency_steps"] == 1
    assert default["policy_calls"] == 2 and every4["policy_calls"] == 3
    assert default["execution"]["planner"]["replan_every"] == -1 and every4["execution"]["planner"]["replan_every"] == 4
    assert default["execution"]["planner"]["consistency"] == 1.0 and default["execution"]["planner"]["consistency_on"] == "gripper"
    assert default["execution"]["bridge"]["max_step_rad"] == 0.1


def test_with_graph_latency_the_robots_scheduler_never_idles_and_dp3s_waits_for_each_chunk(bundle_path):
    """Chunks 2 periods late (as in the graph): the robot's default (timed schedule, lead from the measured latency)
    keeps commanding between chunks; the timed schedule without a lead idles 2 ticks per chunk."""
    from t3dp_core.deploy.bridge import BridgeConfig
    from t3dp_core.deploy.planner import PlannerConfig

    kw = dict(task="reach", split="dev", episodes=2, max_steps=30, settle_steps=100, progress=False, latency_steps=2)
    robot = evaluate_bundle(bundle_path, **kw)
    no_lead = evaluate_bundle(bundle_path, planner=PlannerConfig(lead_steps=0), **kw)
    assert robot["execution"]["latency_steps"] == 2 and robot["execution"]["bridge"]["schedule"] == "timed"
    assert [e["idle_ticks"] for e in robot["per_spec"]] == [0, 0] and robot["mean_idle_ticks"] == 0.0
    assert all(e["idle_ticks"] >= 4 for e in no_lead["per_spec"])  # 2 per chunk boundary, >= 2 boundaries in 30 steps
    assert [e["holds"] for e in robot["per_spec"]] == [2, 2]  # only before the first chunk arrives
    assert 0.0 < robot["max_boundary_step_rad"] <= 0.1 + 1e-9  # the bridge's max step bounds every jump
    sequential = evaluate_bundle(bundle_path, planner=PlannerConfig(lead_steps=0), bridge=BridgeConfig(schedule="sequential"), **kw)
    assert sequential["mean_idle_ticks"] == 0.0  # DP3's execution does not idle: it executes every point 2 periods late


class _ScriptedEnv:
    """The object's story step by step: (lifted, resting, distance to the target [m])."""

    def __init__(self, story):
        self.story, self.t = story, -1

    def advance(self):
        self.t += 1

    def is_lifted(self):
        return self.story[self.t][0]

    def is_resting(self):
        return self.story[self.t][1]

    def final_error(self):
        return self.story[self.t][2]


def test_first_placement_is_where_the_object_first_rests_after_a_lift_whatever_the_arm_does_next():
    from t3dp_sim.evaluate import PlacementWatch, _first_placement

    story = [(False, True, 0.20),  # resting at its start: not a placement
             (True, False, 0.10), (True, False, 0.05),  # carried
             (False, False, 0.04),  # released, still settling
             (False, True, 0.045),  # at rest 4.5 cm off: the placement
             (False, False, 0.02), (False, True, 0.01)]  # then pushed by the arm to 1 cm: not the placement
    env, watch = _ScriptedEnv(story), PlacementWatch()
    for _ in story:
        env.advance()
        watch.update(env)
    assert watch.lifted and watch.first_error_m == pytest.approx(0.045)
    never = PlacementWatch()
    env = _ScriptedEnv([(False, True, 0.2)] * 3)
    for _ in range(3):
        env.advance()
        never.update(env)
    assert not never.lifted and never.first_error_m is None
    episodes = [{"success": False, "first_place_error_cm": 2.0}, {"success": True, "first_place_error_cm": 1.0},
                {"success": False, "first_place_error_cm": 4.5}, {"success": False, "first_place_error_cm": None}]
    assert _first_placement(episodes, 0.03) == {"placed": 3, "within_threshold": 2, "failed_after_placing_within": 1,
                                                "median_error_cm": 2.0}
