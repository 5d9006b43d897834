"""A tiny three-stage run on synthetic data: each loss falls, the bundle predicts in robot units, fingerprints guard it."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from t3dp.cli import main as cli
from t3dp_core.bundle import Observation, PolicyBundle
from t3dp_core.checkpoint import CheckpointError
from t3dp_core.config import save_config
from t3dp_core.models.behavior import BehaviorEncoderConfig, RewardDecoderConfig
from t3dp_core.models.dp3 import DP3Config, PolicyTrainConfig
from t3dp_core.models.text_encoder import TextEncoderConfig
from t3dp_core.training.align import AlignTrainConfig
from t3dp_core.training.behavior import BehaviorTrainConfig
from t3dp_core.training.pipeline import PipelineConfig, train_all
from t3dp_core.training.policy import PolicyStageConfig, train_policy

from toy_data import write_toy_dataset

pytestmark = pytest.mark.usefixtures("torch_one_thread")
REPO = Path(__file__).resolve().parents[1]


def tiny_pipeline() -> PipelineConfig:
    enc = BehaviorEncoderConfig(d_model=32, out_dim=32, n_heads=2, ff_dim=64, pointnet_dims=(16, 32), state_hidden_dim=16, token_hidden_dim=32, dropout=0.0)
    dec = RewardDecoderConfig(embed_dim=32, pointnet_dims=(16, 32), state_hidden_dim=16, obs_proj_dim=16, act_proj_dim=16, hidden_dims=(64, 64))
    return PipelineConfig(
        behavior=BehaviorTrainConfig(window=6, batch_size=16, steps=60, lr=3e-3, eval_every=20, val_windows=32, encoder=enc, decoder=dec),
        align=AlignTrainConfig(batch_size=8, steps=24, lr=1e-3, eval_every=8, text=TextEncoderConfig(proj_dim=32)),
        policy=PolicyStageConfig(down_dims=(16, 32), batch_size=8, steps=80, eval_every=20, optim=PolicyTrainConfig(lr=1e-3, lr_warmup_steps=5)),
    )


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return write_toy_dataset(tmp_path_factory.mktemp("toy") / "toy.zarr")


@pytest.fixture(scope="module")
def fine_run(toy, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    return out, train_all(dataset=toy, out=out, config=tiny_pipeline(), variant="fine", progress=False)


@pytest.mark.slow
def test_three_stages_each_loss_falls(fine_run):
    _, r = fine_run
    for stage in ("behavior", "align", "policy"):
        assert r[stage].extra["final_train_loss"] < r[stage].extra["first_train_loss"], stage


@pytest.mark.slow
def test_bundle_predicts_robot_units_deterministically(fine_run, toy):
    _, r = fine_run
    b = PolicyBundle.load(r["bundle"])
    assert b.meta["variant"] == "fine" and b.config.cond_dim == 32 and len(b.fingerprint) == 16 and b.fingerprint == b.conditioner.fingerprint
    ep = toy.episode(0)
    obs = [Observation(ep.point_cloud[i], ep.state[i]) for i in (0, 1)]
    c = b.condition(ep.meta.instruction)
    a1, a2 = b.predict(obs, c, seed=3), b.predict(obs, c, seed=3)
    assert a1.shape == (16, 7) and np.all(np.isfinite(a1))
    np.testing.assert_array_equal(a1, a2)
    lo, hi = b.normalizer.stats["action"]
    assert np.all(a1 >= lo - 1e-4) and np.all(a1 <= hi + 1e-4)  # clip_sample keeps it in the normaliser's range (the demonstrated one + its margin)
    with pytest.raises(ValueError, match="condition must be 32"):
        b.predict(obs, np.zeros(5), seed=0)
    # guided (the planner's consistency): rows of weight 1 come out as the guide, in robot units
    guide = a1 + 0.01 * (hi - lo)
    weights = np.r_[np.ones(4), np.zeros(12)]
    g = b.predict(obs, c, seed=3, guide=(np.where(weights[:, None] > 0, guide, np.nan), weights))
    np.testing.assert_allclose(g[:4], guide[:4], atol=1e-5)
    assert not np.allclose(g[:4], a1[:4], atol=1e-5)
    with pytest.raises(ValueError, match="guide weights"):
        b.predict(obs, c, seed=3, guide=(guide, np.full(16, 1.5)))
    with pytest.raises(ValueError, match="NaN"):
        b.predict([Observation(np.full((512, 3), np.nan, np.float32), ep.state[0])], c)


@pytest.mark.slow
def test_a_bundle_plans_the_same_chunk_onnx_traced_or_eager_and_warms_up_before_the_first(fine_run, toy):
    _, r = fine_run
    b = PolicyBundle.load(r["bundle"])
    assert b.inference == "onnx" and b.info()["inference"] == "onnx"  # the default, the robot's
    assert b.warm_up() > 0 and len(b._denoiser._sessions) == 1  # the export exists before the first real chunk
    ep = toy.episode(0)
    obs, c = [Observation(ep.point_cloud[i], ep.state[i]) for i in (0, 1)], b.condition(ep.meta.instruction)
    onnx = b.predict(obs, c, seed=3)
    b.inference = "traced"
    traced = b.predict(obs, c, seed=3)
    b.inference = "eager"
    eager = b.predict(obs, c, seed=3)
    np.testing.assert_array_equal(traced, eager)
    np.testing.assert_allclose(onnx, eager, atol=1e-5, rtol=0)  # [rad] / [m]: float32 rounding
    with pytest.raises(ValueError, match="onnx, traced, eager"):
        b.inference = "compiled"
    with pytest.raises(ValueError, match="onnx, traced, eager"):
        PolicyBundle.load(r["bundle"], inference="fast")


@pytest.mark.slow
def test_bundle_info_cli(fine_run, capsys):
    _, r = fine_run
    assert cli(["bundle", "info", r["bundle"], "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["variant"] == "fine" and info["horizon"] == 16 and info["size_mb"] > 0


@pytest.mark.slow
def test_bundle_with_other_shapes_or_text_is_refused(fine_run, tmp_path):
    _, r = fine_run
    bad = tmp_path / "bad"
    shutil.copytree(r["bundle"], bad)
    meta = json.loads((bad / "bundle.json").read_text())
    meta["policy"]["down_dims"] = [16, 64]
    (bad / "bundle.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="has shape"):
        PolicyBundle.load(bad)
    shutil.rmtree(bad)
    shutil.copytree(r["bundle"], bad)
    meta = json.loads((bad / "bundle.json").read_text())
    meta["fingerprint"] = "0000000000000000"
    (bad / "bundle.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="fingerprint"):
        PolicyBundle.load(bad)


@pytest.mark.slow
def test_none_and_raw_variants_share_the_behavior_checkpoint(fine_run, toy):
    out, _ = fine_run
    cfg = tiny_pipeline()
    for variant, cond_dim in (("none", 0), ("raw", 384)):
        r = train_all(dataset=toy, out=out, config=cfg, variant=variant, progress=False)
        assert "behavior" not in r  # reused
        assert PolicyBundle.load(r["bundle"]).config.cond_dim == cond_dim


@pytest.mark.slow
def test_policy_training_under_torchrun_two_processes(toy, tmp_path):
    cfg = tiny_pipeline()
    save_config(dataclasses.replace(cfg.behavior, steps=20), tmp_path / "b.yaml")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    torchrun = Path(sys.executable).with_name("torchrun")
    out = subprocess.run(
        [str(torchrun), "--standalone", "--nproc_per_node=2", "-m", "t3dp", "train", "behavior", "--dataset", str(toy.path),
         "--out", str(tmp_path / "ddp"), "--config", str(tmp_path / "b.yaml")],
        capture_output=True, text=True, env=env, cwd=REPO, timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert (tmp_path / "ddp" / "best" / "model.safetensors").is_file()
    rows = (tmp_path / "ddp" / "loss.csv").read_text().splitlines()
    assert len(rows) == 1 + 1  # header + one evaluation at step 20, written once (rank 0 only)
    # stage II under torchrun: rank 0 trains, rank 1 waits at the barrier (no two writers of one file)
    save_config(dataclasses.replace(cfg.align, steps=8), tmp_path / "a.yaml")
    out = subprocess.run(
        [str(torchrun), "--standalone", "--nproc_per_node=2", "-m", "t3dp", "train", "align", "--variant", "fine", "--dataset",
         str(toy.path), "--behavior", str(tmp_path / "ddp" / "best"), "--out", str(tmp_path / "ddp_align"), "--config",
         str(tmp_path / "a.yaml")],
        capture_output=True, text=True, env=env, cwd=REPO, timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert (tmp_path / "ddp_align" / "best" / "text.json").is_file() and '"rank": 1' in out.stdout
    rows = (tmp_path / "ddp_align" / "loss.csv").read_text().splitlines()
    assert len(rows) == 1 + 1  # header + the evaluation at step 8, once


@pytest.mark.slow
def test_stage2_and_stage3_resume_continue_from_last(fine_run, toy, tmp_path):
    from t3dp_core.training.align import train_align
    from t3dp_core.training.policy import train_policy

    out, _ = fine_run
    cfg = tiny_pipeline()
    a_cfg = dataclasses.replace(cfg.align, steps=16)
    train_align(dataset=toy, behavior=out / "behavior" / "best", out=tmp_path / "a", config=a_cfg, progress=False)
    r = train_align(dataset=toy, behavior=out / "behavior" / "best", out=tmp_path / "a", config=dataclasses.replace(a_cfg, steps=24),
                    resume=True, progress=False)
    assert [int(l.split(",")[0]) for l in (tmp_path / "a" / "loss.csv").read_text().splitlines()[1:]] == [8, 16, 24]
    p_cfg = dataclasses.replace(cfg.policy, variant="fine", steps=40)
    train_policy(dataset=toy, text=r.best, out=tmp_path / "p", config=p_cfg, progress=False)
    r = train_policy(dataset=toy, text=r.best, out=tmp_path / "p", config=dataclasses.replace(p_cfg, steps=60), resume=True, progress=False)
    assert [int(l.split(",")[0]) for l in (tmp_path / "p" / "loss.csv").read_text().splitlines()[1:]] == [20, 40, 60]
    assert PolicyBundle.load(r.extra["bundle"]).meta["extra"]["step"] in (20, 40, 60)


@pytest.mark.slow
def test_soft_stage2_trains_on_the_demos_outcomes_and_its_text_side_conditions_a_policy(fine_run, toy, tmp_path):
    """The ``soft`` variant (outcome targets): its stage II loss falls from the same stage I, its checkpoint says
    ``soft`` and differs from ``fine``'s, and stage III trains on it."""
    from t3dp_core.models.condition import TextConditioner
    from t3dp_core.training.align import encode_demonstrations, train_align

    out, r = fine_run
    cfg = tiny_pipeline()
    feats = encode_demonstrations(toy, toy.episode_indices(split="train")[:2], out / "behavior" / "best")
    from t3dp_core.kinematics.piper import tool_position

    ep0 = toy.episode(toy.episode_indices(split="train")[0])
    np.testing.assert_allclose(feats[0].outcome.numpy(), tool_position(ep0.state[-1])[0], atol=1e-6)  # where the demo's tool ended [m]
    a = train_align(dataset=toy, behavior=out / "behavior" / "best", out=tmp_path / "a",
                    config=dataclasses.replace(cfg.align, variant="soft"), progress=False)
    assert a.extra["variant"] == "soft" and a.extra["final_train_loss"] < a.extra["first_train_loss"]
    text = TextConditioner.load(a.best)
    assert text.variant.name == "soft" and text.fingerprint != r["align"].extra["fingerprint"]
    p = train_policy(dataset=toy, text=a.best, out=tmp_path / "p", config=dataclasses.replace(cfg.policy, variant="soft", steps=20),
                     progress=False)
    assert PolicyBundle.load(p.extra["bundle"]).meta["variant"] == "soft"


@pytest.mark.slow
def test_no_validation_fraction_trains_stages_2_and_3_on_every_training_demo(fine_run, toy, tmp_path):
    """The ``cpu_all_demos`` budget: nothing held back, the checkpoint is chosen on the training loss."""
    from t3dp_core.training.align import train_align
    from t3dp_core.training.policy import train_policy

    out, _ = fine_run
    cfg = tiny_pipeline()
    a = train_align(dataset=toy, behavior=out / "behavior" / "best", out=tmp_path / "a",
                    config=dataclasses.replace(cfg.align, steps=16, val_fraction=0.0), progress=False)
    rows = [l.split(",") for l in (tmp_path / "a" / "loss.csv").read_text().splitlines()]
    assert rows[0][-1] == "val" and all(r[-1] == "" for r in rows[1:])  # no validation loss
    assert a.best_metric == pytest.approx(min(float(r[1]) for r in rows[1:]), rel=1e-5)  # best = lowest training loss
    p = train_policy(dataset=toy, text=a.best, out=tmp_path / "p",
                     config=dataclasses.replace(cfg.policy, variant="fine", steps=20, val_fraction=0.0), progress=False)
    assert PolicyBundle.load(p.extra["bundle"]).meta["extra"]["train_episodes"] == len(toy.episode_indices(split="train"))


@pytest.mark.slow
def test_oracle_variant_trains_without_text_and_snapshots_feed_the_curve(toy, tmp_path):
    """spec: stage II only writes the parser condition; stage III snapshots its EMA policy at the asked steps,
    each a loadable bundle with the oracle's condition, and the training curve lists them in step order."""
    from t3dp_core.training.align import train_align
    from t3dp_core.training.policy import train_policy
    from t3dp_sim.curve import CurveError, snapshot_bundles, training_curve

    cfg = tiny_pipeline()
    a = train_align(dataset=toy, behavior=tmp_path / "unused", out=tmp_path / "a", config=dataclasses.replace(cfg.align, variant="spec"),
                    progress=False)
    p = train_policy(dataset=toy, text=a.best, out=tmp_path / "p", progress=False,
                     config=dataclasses.replace(cfg.policy, variant="spec", steps=30, snapshot_steps=(10, 30)))
    snaps = snapshot_bundles(tmp_path / "p")
    assert list(snaps) == [10, 30] and p.extra["snapshots"] == [str(snaps[10]), str(snaps[30])]
    b = PolicyBundle.load(snaps[10])
    assert b.meta["variant"] == "spec" and b.meta["extra"]["step"] == 10 and b.config.cond_dim == 32
    task = toy.episodes[0]
    np.testing.assert_array_equal(b.condition(task.instruction), PolicyBundle.load(p.extra["bundle"]).condition(task.instruction))
    with pytest.raises(CurveError, match="never on held-out"):
        training_curve(tmp_path / "p", task="move_pill_bottle", splits=("train", "heldout"))
    with pytest.raises(CurveError, match="no snapshots"):
        snapshot_bundles(tmp_path / "a")
    with pytest.raises(ValueError, match="snapshot_steps must lie in"):
        dataclasses.replace(cfg.policy, steps=30, snapshot_steps=(40,))


def test_the_bundle_executes_at_the_period_its_demonstrations_were_recorded_at(tmp_path):
    """A dataset recorded at 20 Hz gives a 20 Hz bundle (the bridge and the evaluator execute at the bundle's
    period); a config naming another period, or episodes of two rates, are refused before any training."""
    from t3dp_core.training.policy import ControlPeriodError, dataset_control_period

    ds = write_toy_dataset(tmp_path / "fast.zarr", episodes=4, length=24, control_period_s=0.05)
    assert dataset_control_period(ds, list(range(4))) == 0.05
    cfg = PolicyStageConfig(variant="none", preset="cpu", down_dims=(16, 32, 64), batch_size=4, steps=2, eval_every=2, val_fraction=0.0)
    result = train_policy(dataset=ds, text=None, out=tmp_path / "run", config=cfg, progress=False)
    assert PolicyBundle.load(result.extra["bundle"]).control_period_s == 0.05
    with pytest.raises(ControlPeriodError, match="0.1 s but .* recorded at 0.05 s"):
        train_policy(dataset=ds, text=None, out=tmp_path / "run2", config=dataclasses.replace(cfg, control_period_s=0.1), progress=False)
    for e in (0, 1):
        ds.episodes[e].control_period_s = 0.1
    with pytest.raises(ControlPeriodError, match="different control periods"):
        dataset_control_period(ds, list(range(4)))


def test_a_tool_frame_strided_policy_trains_and_its_bundle_reads_points_relative_to_the_gripper(tmp_path):
    """point_frame base+tool and obs_stride 8 travel with the bundle: it plans from (N, 3) observations like any
    other, the tool-relative half of its input comes from the state's forward kinematics, and moving the arm with
    the cloud fixed changes that half (so the policy can see where the object is relative to the gripper)."""
    from t3dp_core.kinematics.piper import tool_position
    from t3dp_core.models.dp3 import point_features

    ds = write_toy_dataset(tmp_path / "toy.zarr", episodes=4, length=24)
    cfg = PolicyStageConfig(variant="none", preset="cpu", down_dims=(16, 32, 64), batch_size=4, steps=2, eval_every=2,
                            val_fraction=0.0, point_frame="base+tool", obs_stride=8)
    bundle = PolicyBundle.load(train_policy(dataset=ds, text=None, out=tmp_path / "run", config=cfg, progress=False).extra["bundle"])
    assert bundle.config.point_frame == "base+tool" and bundle.config.obs_stride == 8 and bundle.config.point_channels == 6
    q = ds.array("state")[0].astype(np.float64)
    obs = Observation(points=ds.array("point_cloud")[0], state=q)
    assert np.all(np.isfinite(bundle.predict([obs, obs], None, seed=0)))
    feats = point_features(obs.points, q, "base+tool")
    np.testing.assert_allclose(feats[:, :3], obs.points)
    np.testing.assert_allclose(feats[:, 3:], obs.points - tool_position(q)[0].astype(np.float32), atol=1e-6)
    moved = q.copy()
    moved[0] += 0.3  # the base joint turns: the tool point moves, the cloud does not
    assert np.abs(point_features(obs.points, moved, "base+tool")[:, 3:] - feats[:, 3:]).max() > 0.01
    with pytest.raises(ValueError, match="point_frame"):
        DP3Config(point_frame="camera")


def test_condition_noise_is_scaled_to_the_nearest_instruction_and_reproducible(toy, tmp_path):
    """cond_noise 1: per-dimension std = the median nearest-neighbour distance / sqrt(dim); the noise reaches the
    training batches (other weights than without it) and is drawn from the run's seed (the same weights twice)."""
    from safetensors.numpy import load_file

    from t3dp_core.training.align import train_align
    from t3dp_core.training.policy import condition_noise_std

    pts = [np.array([0.0, 0.0]), np.array([3.0, 4.0]), np.array([3.0, 4.0]), np.array([0.0, 1.0])]  # distinct: 3
    assert condition_noise_std(pts, 1.0) == pytest.approx(np.median([1.0, np.hypot(3, 3), 1.0]) / np.sqrt(2))
    assert condition_noise_std(pts, 0.0) == 0.0 and condition_noise_std(pts[1:3], 1.0) == 0.0
    with pytest.raises(ValueError, match="cond_noise"):
        PolicyStageConfig(cond_noise=-0.5)

    cfg = tiny_pipeline()
    a = train_align(dataset=toy, behavior=tmp_path / "unused", out=tmp_path / "a", config=dataclasses.replace(cfg.align, variant="spec"),
                    progress=False)
    weights = {}
    for name, noise in (("plain", 0.0), ("noisy", 1.0), ("noisy_again", 1.0)):
        r = train_policy(dataset=toy, text=a.best, out=tmp_path / name, progress=False,
                         config=dataclasses.replace(cfg.policy, variant="spec", steps=3, eval_every=3, cond_noise=noise))
        assert (r.extra["cond_noise_std"] > 0) == (noise > 0)
        weights[name] = load_file(str(Path(r.extra["bundle"]) / "policy.safetensors"))
    differs = lambda x, y: any(not np.array_equal(x[k], y[k]) for k in x)  # noqa: E731
    assert differs(weights["plain"], weights["noisy"]) and not differs(weights["noisy"], weights["noisy_again"])


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["readout", "slots"])
def test_readout_stage2_fits_where_the_demos_ended_and_its_bundle_conditions_on_that(toy, tmp_path, variant):
    """readout / slots: stage II trains nothing by gradient and needs no stage I; it fits a linear map from the frozen
    text features (pooled tokens / each numeral with the word before it) to each demonstration's final tool point,
    and the bundle's condition of a training instruction is that outcome in [-1, 1] over the training range,
    tiled; an unfitted read-out is refused by name."""
    from t3dp_core.kinematics.piper import tool_position
    from t3dp_core.models.condition import ConditionError, TextConditioner, build_conditioner
    from t3dp_core.models.readout import OUTCOME_TILE
    from t3dp_core.training.align import train_align

    cfg = tiny_pipeline()
    a = train_align(dataset=toy, behavior=tmp_path / "unused", out=tmp_path / "a", progress=False,
                    config=dataclasses.replace(cfg.align, variant=variant))
    assert a.extra["instructions"] == len(toy.episodes) and a.extra["train_readout_cm"] < 0.5
    cond = TextConditioner.load(a.best)
    assert cond.cond_dim == OUTCOME_TILE * 3 and cond.fingerprint == a.extra["fingerprint"]
    ep = toy.episode(3)
    outcome = tool_position(ep.state[-1])[0]
    unit = 2 * (outcome - cond.readout.low) / (cond.readout.high - cond.readout.low) - 1
    # slots' features span only each coordinate's value and offset, so it does not fit the expert's placement noise
    np.testing.assert_allclose(cond.embed(ep.meta.instruction), np.tile(unit, OUTCOME_TILE), atol=0.02 if variant == "readout" else 0.05)
    read = cond.describe(ep.meta.instruction)  # what the language node logs when it accepts the instruction
    numbers = [float(v) for v in read[read.index("(") + 1:read.index(")")].split(",")]
    np.testing.assert_allclose(numbers, 100 * outcome, atol=0.2)
    assert build_conditioner("spec", task="move_pill_bottle").describe(ep.meta.instruction) is None
    p = train_policy(dataset=toy, text=a.best, out=tmp_path / "p", progress=False,
                     config=dataclasses.replace(cfg.policy, variant=variant, steps=10))
    bundle = PolicyBundle.load(p.extra["bundle"])
    assert bundle.config.cond_dim == OUTCOME_TILE * 3
    np.testing.assert_array_equal(bundle.condition(ep.meta.instruction), cond.embed(ep.meta.instruction))
    unfitted = build_conditioner(variant)
    with pytest.raises(ConditionError, match="read-out is not fitted"):
        unfitted.embed(ep.meta.instruction)
    with pytest.raises(ConditionError, match="read-out is not fitted"):
        unfitted.save(tmp_path / "unfitted")
    (a.best / "text.safetensors").unlink()
    with pytest.raises(ConditionError, match="needs text.safetensors"):
        TextConditioner.load(a.best)


def test_the_recipe_budget_is_the_configuration_the_tables_were_trained_with():
    """`t3dp train all --budget recipe` reproduces the runs behind docs/results.md since session 15: the files they
    were trained with (language variants: fine600_all.yaml; the oracle and readout: pol_spec_floor.yaml)."""
    from t3dp_core.config import config_to_dict, load_config
    from t3dp_core.training.budgets import get_budget

    recipe = get_budget("recipe")
    for variant, path in (("fine", "results/reach_session21/fine600_all.yaml"), ("fine_num", "results/reach_session21/num600_all.yaml")):
        used = load_config(PipelineConfig, REPO / path)
        assert config_to_dict(recipe.behavior) == config_to_dict(used.behavior)
        assert config_to_dict(dataclasses.replace(recipe.align, variant=variant)) == config_to_dict(used.align)
        assert config_to_dict(recipe.policy_config(variant)) == config_to_dict(used.policy)
    oracle = load_config(PolicyStageConfig, REPO / "results/readout_session22/pol_spec_floor.yaml")
    for variant in ("spec", "readout", "slots"):  # a box-encoded target is not blurred; everything else as the language variants
        assert config_to_dict(recipe.policy_config(variant)) == config_to_dict(dataclasses.replace(oracle, variant=variant))
    assert recipe.policy_config("raw").cond_noise == 1.0


def test_per_variant_stage3_options_are_checked_and_read_from_yaml(tmp_path):
    """policy_by_variant: a misspelt variant or option is named with the nearest real one; a value its
    PolicyStageConfig refuses is refused when the config is made, not when that variant's stage III starts."""
    from t3dp_core.config import ConfigError, load_config
    from t3dp_core.training.pipeline import PipelineConfigError

    path = tmp_path / "p.yaml"
    path.write_text("policy:\n  cond_noise: 1.0\npolicy_by_variant:\n  spec:\n    cond_noise: 0.0\n")
    cfg = load_config(PipelineConfig, path)
    assert cfg.policy_config("spec").cond_noise == 0.0 and cfg.policy_config("fine").cond_noise == 1.0
    assert cfg.policy_config("spec").variant == "spec"
    with pytest.raises(PipelineConfigError, match="unknown variant 'spce' \\(did you mean 'spec'\\?\\)"):
        PipelineConfig(policy_by_variant={"spce": {"cond_noise": 0.0}})
    with pytest.raises(PipelineConfigError, match="spec: unknown stage III option 'cond_nois' \\(did you mean 'cond_noise'\\?\\)"):
        PipelineConfig(policy_by_variant={"spec": {"cond_nois": 0.0}})
    with pytest.raises(PipelineConfigError, match="cond_noise must be in \\[0, 10\\]"):
        PipelineConfig(policy_by_variant={"spec": {"cond_noise": 20.0}})
    assert PipelineConfig(policy_by_variant={"spec": {"down_dims": [8, 16]}}).policy_config("spec").down_dims == (8, 16)
    with pytest.raises(PipelineConfigError, match="policy_by_variant\\['spec'\\]"):
        PipelineConfig(policy_by_variant={"spec": {"cond_noise": "lots"}})
    with pytest.raises(PipelineConfigError, match="unknown stage III option 'variant'"):  # the key is the variant
        PipelineConfig(policy_by_variant={"spec": {"variant": "fine"}})
    path.write_text("policy_by_variant:\n  spec: 0.0\n")
    with pytest.raises((ConfigError, PipelineConfigError)):
        load_config(PipelineConfig, path)
