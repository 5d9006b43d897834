"""Stage-III policy: ConditionalUnet1D, DP3 encoder, DP3Policy (DDIM sampling, loss), optimiser, EMA, bench."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from t3dp_core.bench.policy import bench_policy
from t3dp_core.config import config_to_dict, load_config
from t3dp_core.models.dp3 import (
    PRESETS,
    DP3Config,
    DP3PointEncoder,
    DP3Policy,
    PolicyTrainConfig,
    build_ema,
    build_lr_scheduler,
    build_optimizer,
    make_config,
)
from t3dp_core.models.unet1d import ConditionalUnet1D

NUM_POINTS = 64


def small_cfg(**overrides) -> DP3Config:
    base = dict(num_points=NUM_POINTS, cond_dim=16, down_dims=(16, 32, 64), diffusion_step_embed_dim=32)
    base.update(overrides)
    return DP3Config(**base)


def make_obs(cfg: DP3Config, batch: int, seed: int = 0) -> dict[str, torch.Tensor | None]:
    g = torch.Generator().manual_seed(seed)
    return {
        "point_cloud": torch.rand(batch, cfg.n_obs_steps, cfg.num_points, 3, generator=g) - 0.5,
        "state": torch.rand(batch, cfg.n_obs_steps, cfg.state_dim, generator=g) * 2 - 1,
        "cond": torch.randn(batch, cfg.cond_dim, generator=g) if cfg.cond_dim > 0 else None,
    }


pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def policy() -> DP3Policy:
    torch.manual_seed(0)
    return DP3Policy(small_cfg()).eval()


# ------------------------------------------------------------------------------------------- config
def test_presets_and_yaml_roundtrip() -> None:
    assert PRESETS["paper"].down_dims == (512, 1024, 2048)
    assert set(PRESETS) >= {"paper", "cpu"}
    paper = PRESETS["paper"]
    assert (paper.horizon, paper.n_obs_steps, paper.n_action_steps) == (16, 2, 8)
    assert (paper.action_dim, paper.state_dim, paper.num_points) == (7, 7, 512)
    assert (paper.num_train_timesteps, paper.num_inference_steps) == (100, 10)
    assert paper.global_cond_dim == 2 * (64 + 64) + 256
    assert make_config("cpu", cond_dim=0).cond_dim == 0
    with pytest.raises(KeyError, match="unknown DP3 preset"):
        make_config("gpu-huge")
    cfg = load_config(DP3Config, config_to_dict(PRESETS["cpu"]))
    assert cfg == PRESETS["cpu"]
    train = load_config(PolicyTrainConfig, config_to_dict(PolicyTrainConfig()))
    assert train == PolicyTrainConfig()


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="horizon"):
        DP3Config(horizon=12, down_dims=(16, 32, 64, 128))  # needs a multiple of 8
    with pytest.raises(ValueError, match="n_groups"):
        DP3Config(down_dims=(12, 24))
    with pytest.raises(ValueError, match="prediction_type"):
        DP3Config(prediction_type="noise")


# ---------------------------------------------------------------------------------------- scheduler
def test_scheduler_configuration(policy: DP3Policy) -> None:
    sc = policy.noise_scheduler.config
    assert sc.num_train_timesteps == 100
    assert sc.beta_schedule == "squaredcos_cap_v2"
    assert sc.clip_sample is True
    assert sc.prediction_type == "sample"
    assert sc.set_alpha_to_one is True
    assert sc.steps_offset == 0
    obs = make_obs(policy.cfg, 1)
    policy.sample(obs["point_cloud"], obs["state"], obs["cond"], generator=torch.Generator().manual_seed(0))
    timesteps = policy.noise_scheduler.timesteps
    assert len(timesteps) == 10
    assert timesteps.tolist() == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]


# ---------------------------------------------------------------------------------------- sampling
def test_sample_shape_range_and_determinism(policy: DP3Policy) -> None:
    obs = make_obs(policy.cfg, 3)
    run = lambda seed: policy.sample(  # noqa: E731
        obs["point_cloud"], obs["state"], obs["cond"], generator=torch.Generator().manual_seed(seed)
    )
    a, b, c = run(7), run(7), run(8)
    assert a.shape == (3, 16, 7)
    assert torch.isfinite(a).all()
    assert a.abs().max() <= 1.0
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)


def test_cond_changes_output(policy: DP3Policy) -> None:
    obs = make_obs(policy.cfg, 2)
    other = torch.randn(2, policy.cfg.cond_dim, generator=torch.Generator().manual_seed(99))
    a = policy.sample(obs["point_cloud"], obs["state"], obs["cond"], generator=torch.Generator().manual_seed(1))
    b = policy.sample(obs["point_cloud"], obs["state"], other, generator=torch.Generator().manual_seed(1))
    assert not torch.allclose(a, b)
    with pytest.raises(ValueError, match="cond"):
        policy.sample(obs["point_cloud"], obs["state"], None)
    with pytest.raises(ValueError, match="cond"):
        policy.sample(obs["point_cloud"], obs["state"], torch.zeros(2, 5))


def test_cond_dim_zero_baseline() -> None:
    torch.manual_seed(0)
    cfg = small_cfg(cond_dim=0, down_dims=(16, 32))
    pol = DP3Policy(cfg)
    assert pol.model.global_cond_dim == 2 * 128
    obs = make_obs(cfg, 2)
    batch = {"point_cloud": obs["point_cloud"], "state": obs["state"], "action": torch.rand(2, 16, 7) * 2 - 1}
    loss = pol.compute_loss(batch)  # no "cond" key at all
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss_none = pol.compute_loss({**batch, "cond": None})
    assert torch.isfinite(loss_none)
    out = pol.sample(obs["point_cloud"], obs["state"], None, generator=torch.Generator().manual_seed(0))
    assert out.shape == (2, 16, 7)
    with pytest.raises(ValueError, match="cond_dim=0"):
        pol.sample(obs["point_cloud"], obs["state"], torch.zeros(2, 16))


def test_input_shape_errors(policy: DP3Policy) -> None:
    obs = make_obs(policy.cfg, 2)
    with pytest.raises(ValueError, match="point_cloud"):
        policy.sample(obs["point_cloud"][:, :, :10], obs["state"], obs["cond"])
    with pytest.raises(ValueError, match="point_cloud"):
        policy.sample(obs["point_cloud"][:, :1], obs["state"], obs["cond"])
    with pytest.raises(ValueError, match="state"):
        policy.sample(obs["point_cloud"], obs["state"][..., :6], obs["cond"])
    with pytest.raises(ValueError, match="action"):
        policy.compute_loss({**obs, "action": torch.zeros(2, 8, 7)})
    with pytest.raises(KeyError, match="action"):
        policy.compute_loss(obs)


def test_longer_observation_window_uses_first_steps(policy: DP3Policy) -> None:
    obs = make_obs(policy.cfg, 1)
    pc_long = torch.cat([obs["point_cloud"], torch.rand(1, 3, NUM_POINTS, 3)], dim=1)
    st_long = torch.cat([obs["state"], torch.rand(1, 3, 7)], dim=1)
    a = policy.sample(obs["point_cloud"], obs["state"], obs["cond"], generator=torch.Generator().manual_seed(3))
    b = policy.sample(pc_long, st_long, obs["cond"], generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)


# ------------------------------------------------------------------------------------------- U-Net
def test_unet_horizon16_three_levels_and_film_precompute() -> None:
    torch.manual_seed(0)
    net = ConditionalUnet1D(7, global_cond_dim=10, diffusion_step_embed_dim=32, down_dims=(16, 32, 64))
    x = torch.randn(2, 16, 7)
    g = torch.randn(2, 10)
    out = net(x, torch.tensor([3, 50]), g)
    assert out.shape == (2, 16, 7)
    # Precomputed FiLM for a schedule reproduces the per-step path.
    steps = torch.tensor([90, 40, 0])
    film = net.precompute_film(steps, g)
    for i, t in enumerate(steps):
        ref = net(x, t, g)
        fast = net(x, t, film=[f[i] for f in film])
        torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="multiple of 4"):
        net(torch.randn(1, 10, 7), 0, g[:1])
    with pytest.raises(ValueError, match="global_cond"):
        net(x, 0, None)


# -------------------------------------------------------------------------------------- encoder
def test_point_encoder_permutation_invariant_and_dim() -> None:
    torch.manual_seed(0)
    enc = DP3PointEncoder(out_dim=64)
    pts = torch.randn(3, 100, 3)
    perm = torch.randperm(100)
    out = enc(pts)
    assert out.shape == (3, 64)
    torch.testing.assert_close(enc(pts[:, perm]), out, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(enc(pts * 2.0), out)
    with pytest.raises(ValueError, match="points"):
        enc(torch.randn(3, 100, 6))


def _grads(module: torch.nn.Module, loss: torch.Tensor) -> list[torch.Tensor]:
    module.zero_grad()
    loss.backward()
    return [p.grad.clone() for p in module.parameters()]


@pytest.mark.parametrize("encoder", ["dp3", "pointnet"])
def test_the_winning_points_backward_gives_the_dense_values_and_gradients(encoder: str) -> None:
    """Stage I's and III's point encoders backpropagate through each cloud's winning points only
    (t3dp_core.models.pointpool): the same pooled features and the same parameter gradients as the dense pass,
    also for clouds with duplicated points (tied winners) and with fewer winners than others."""
    from t3dp_core.models.behavior import PointNetEncoder

    torch.manual_seed(0)
    enc = DP3PointEncoder(out_dim=32, hidden_dims=(16, 32, 48)) if encoder == "dp3" else PointNetEncoder((16, 32, 48))
    pts = torch.rand(4, 200, 3) * 0.4
    pts[1, 100:] = pts[1, :100]  # every point twice: each winner is tied with its copy
    pts[2, 1:] = pts[2, 0]  # one point 200 times: a single distinct winner
    weight = torch.randn(enc(pts).shape)

    def run(sparse: bool) -> tuple[torch.Tensor, list[torch.Tensor]]:
        if encoder == "dp3":
            enc.sparse_backward = sparse
            out = enc(pts)
        else:
            from t3dp_core.models.pointpool import max_pool_mlp
            out = max_pool_mlp(enc.mlp, pts, sparse_backward=sparse)
        return out.detach(), _grads(enc, (out * weight).sum() + out.square().sum())

    dense, g_dense = run(False)
    sparse, g_sparse = run(True)
    torch.testing.assert_close(sparse, dense, rtol=0, atol=0)
    for a, b in zip(g_sparse, g_dense):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert any(g.abs().sum() > 0 for g in g_sparse)


def test_winner_points_are_every_channels_argmax_in_order() -> None:
    from t3dp_core.models.pointpool import winner_points

    pts = torch.arange(12, dtype=torch.float32).reshape(1, 4, 3)
    feats = torch.tensor([[[0.0, 5.0], [3.0, 1.0], [1.0, 2.0], [0.5, 0.0]]])  # point 1 wins channel 0, point 0 channel 1
    torch.testing.assert_close(winner_points(pts, feats), pts[:, [0, 1]])
    two = torch.cat([pts, pts]), torch.cat([feats, torch.tensor([[[9.0, 9.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]])])
    out = winner_points(*two)  # the second cloud has one winner: filled with its next point, which wins nothing
    torch.testing.assert_close(out[1], pts[0, [0, 1]])
    assert out.shape == (2, 2, 3)


def test_without_autograd_the_encoder_pools_densely() -> None:
    """Inference (and a frozen encoder) runs the plain max: one MLP pass, no winner search."""
    from t3dp_core.models.pointpool import max_pool_mlp

    calls = []
    mlp = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.ReLU())
    mlp.register_forward_hook(lambda *_: calls.append(1))
    pts = torch.rand(2, 50, 3)
    with torch.no_grad():
        max_pool_mlp(mlp, pts)
    mlp.requires_grad_(False)
    max_pool_mlp(mlp, pts)
    assert len(calls) == 2
    mlp.requires_grad_(True)
    max_pool_mlp(mlp, pts)
    assert len(calls) == 4  # the winner search, then the autograd pass


# -------------------------------------------------------------------------------------- training
@pytest.mark.slow
def test_tiny_overfit_on_cond_dependent_actions() -> None:
    torch.manual_seed(0)
    cfg = small_cfg(down_dims=(32, 64), cond_dim=8, num_points=32)
    pol = DP3Policy(cfg)
    g = torch.Generator().manual_seed(0)
    b = 8
    cond = torch.randn(b, 8, generator=g)
    # Same observation for every sample: only the language condition tells the targets apart.
    pc = (torch.rand(1, 2, 32, 3, generator=g) - 0.5).expand(b, -1, -1, -1).contiguous()
    state = (torch.rand(1, 2, 7, generator=g) * 2 - 1).expand(b, -1, -1).contiguous()
    t = torch.linspace(0, 1, 16)
    w = torch.randn(8, 7, generator=g) * 0.5
    action = torch.tanh((cond @ w)[:, None, :] * (1 + t[None, :, None]))  # (8, 16, 7) in (-1, 1)
    batch = {"point_cloud": pc, "state": state, "action": action, "cond": cond}

    opt = build_optimizer(pol, PolicyTrainConfig(lr=1e-3))
    sched = build_lr_scheduler(opt, PolicyTrainConfig(lr=1e-3, lr_warmup_steps=10), total_steps=150)
    losses = []
    for _ in range(150):
        loss = pol.compute_loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
    first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
    assert last < 0.25 * first, (first, last)
    # The DDIM sampler reproduces the cond-specific targets it was fitted to.
    pol.eval()
    pred = pol.sample(pc, state, cond, generator=torch.Generator().manual_seed(0))
    assert ((pred - action) ** 2).mean() < 0.1 * action.var()


def test_optimizer_and_lr_schedule() -> None:
    pol = DP3Policy(small_cfg(down_dims=(16, 32)))
    opt = build_optimizer(pol)
    group = opt.param_groups[0]
    assert isinstance(opt, torch.optim.AdamW)
    assert group["lr"] == pytest.approx(1e-4)
    assert tuple(group["betas"]) == (0.95, 0.999)
    assert group["weight_decay"] == pytest.approx(1e-6)
    n_params = sum(p.numel() for p in pol.parameters())
    assert sum(p.numel() for p in group["params"]) == n_params
    sched = build_lr_scheduler(opt, PolicyTrainConfig(lr_warmup_steps=10), total_steps=110)
    lrs = []
    for _ in range(110):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[0] == pytest.approx(0.0)
    assert lrs[5] == pytest.approx(0.5e-4)
    assert lrs[10] == pytest.approx(1e-4)
    assert lrs[60] == pytest.approx(0.5e-4, rel=1e-6)  # half-way through the cosine
    assert lrs[-1] < 1e-6
    with pytest.raises(ValueError, match="total_steps"):
        build_lr_scheduler(opt, total_steps=0)


def test_ema_moves_toward_online_weights() -> None:
    torch.manual_seed(0)
    pol = DP3Policy(small_cfg(down_dims=(16, 32)))
    ema = build_ema(pol)
    assert ema.use_ema_warmup and ema.inv_gamma == 1.0 and ema.power == 0.75
    # DP3's warm-up schedule: decay_k = 1 - (1 + (k - 1)) ** -0.75.
    assert ema.get_decay(1) == 0.0
    assert ema.get_decay(11) == pytest.approx(1 - 11**-0.75)
    assert ema.get_decay(10**9) == pytest.approx(0.9999)

    def dist() -> float:
        return math.sqrt(sum(((s - p) ** 2).sum().item() for s, p in zip(ema.shadow_params, pol.parameters())))

    ema.step(pol.parameters())  # decay 0 at step 1: shadow == online
    assert dist() == 0.0
    with torch.no_grad():
        for p in pol.parameters():
            p.add_(1.0)
    before = dist()
    snapshot = [s.clone() for s in ema.shadow_params]
    ema.step(pol.parameters())
    after = dist()
    assert 0.0 < after < before
    decay = ema.cur_decay_value
    assert decay == pytest.approx(1 - 2**-0.75)
    assert after == pytest.approx(decay * before, rel=1e-4)
    for s, old, p in zip(ema.shadow_params, snapshot, pol.parameters()):
        torch.testing.assert_close(s, decay * old + (1 - decay) * p.detach())
    # copy_to puts the averaged weights into an evaluation copy.
    eval_pol = DP3Policy(pol.cfg)
    ema.copy_to(eval_pol.parameters())
    for s, p in zip(ema.shadow_params, eval_pol.parameters()):
        assert torch.equal(s, p)


# ------------------------------------------------------------------------------------------ bench
def test_bench_policy_smoke() -> None:
    res = bench_policy(preset="cpu", iters=2, warmup=1, threads=1, cond_dim=256)
    assert set(res) == {"preset", "p50_ms", "p99_ms", "mean_ms", "traced_p50_ms", "baseline_p50_ms", "baseline_p99_ms",
                        "speedup", "max_abs_diff", "trace_s", "inference", "matmul_convs", "params", "threads", "horizon",
                        "inference_steps", "iters"}
    assert res["preset"] == "cpu" and res["iters"] == 2 and res["threads"] == 1
    assert res["inference"] == "onnx" and res["traced_p50_ms"] > 0  # the deployed backend, the trace beside it
    # the optimised path gives DP3's actions (batched FiLM: float32 rounding only); no matmul convs at this width
    assert res["max_abs_diff"] < 1e-4 and res["matmul_convs"] == 0
    assert res["speedup"] == pytest.approx(res["baseline_p50_ms"] / res["p50_ms"])
    assert res["horizon"] == 16 and res["inference_steps"] == 10
    assert res["params"] == sum(p.numel() for p in DP3Policy(make_config("cpu", cond_dim=256)).parameters())
    assert res["p50_ms"] > 0 and res["mean_ms"] > 0  # timings are measured, not checked against a bar here
    with pytest.raises(KeyError):
        bench_policy(preset="nope", iters=1)


def test_dataclass_fields_are_yaml_friendly() -> None:
    allowed = (str, int, float, bool, tuple)
    for cls in (DP3Config, PolicyTrainConfig):
        for f in dataclasses.fields(cls):
            assert isinstance(getattr(cls(), f.name), allowed), f.name


def test_spec_condition_is_linear_in_the_target_and_round_trips(tmp_path) -> None:
    from t3dp_core.models.condition import SPEC_TILE, ConditionError, TextConditioner, build_conditioner
    from t3dp_core.tasks import InstructionError, get_task

    task = get_task("move_pill_bottle")
    cond = build_conditioner("spec", task=task.name)
    assert cond.cond_dim == SPEC_TILE * 2
    lo, hi = task.format_instruction(task.spec_low), task.format_instruction((0.34, 0.16))
    np.testing.assert_allclose(cond.embed(lo), -1.0)
    np.testing.assert_allclose(cond.embed(hi), 1.0)
    mid = cond.embed(task.format_instruction((0.27, 0.05)))  # the box's centre
    np.testing.assert_allclose(mid, 0.0, atol=1e-6)
    a, b = cond.embed(task.format_instruction((0.22, 0.0))), cond.embed(task.format_instruction((0.26, 0.0)))
    np.testing.assert_allclose(cond.embed(task.format_instruction((0.24, 0.0))), (a + b) / 2, atol=1e-6)  # linear
    loaded = TextConditioner.load(cond.save(tmp_path / "text"))
    assert loaded.fingerprint == cond.fingerprint and loaded.task.name == task.name
    np.testing.assert_array_equal(loaded.embed(lo), cond.embed(lo))
    assert build_conditioner("spec", task="reach").fingerprint != cond.fingerprint
    with pytest.raises(InstructionError, match="does not follow the template"):
        cond.embed("go somewhere")
    with pytest.raises(ConditionError, match="needs the task"):
        build_conditioner("spec")


def test_precision_auto_picks_bf16_only_where_the_cpu_computes_it() -> None:
    from t3dp_core.precision import autocast, cpu_bf16_native, resolve_precision

    assert resolve_precision("auto") == ("bf16" if cpu_bf16_native() else "fp32")
    assert resolve_precision("fp32") == "fp32" and resolve_precision("bf16") == "bf16"
    with pytest.raises(ValueError, match="precision must be one of"):
        resolve_precision("fp16")
    x = torch.ones(4, 4)
    with autocast("bf16"):
        assert (x @ x).dtype == torch.bfloat16
    with autocast("fp32"):
        assert (x @ x).dtype == torch.float32


def test_a_standardised_condition_is_centred_and_scaled_on_the_training_instructions_and_travels_with_the_checkpoint(tmp_path) -> None:
    """cond_standardize: a condition whose instructions differ by a few percent of its norm (frozen MiniLM) reaches
    the U-Net centred and at unit spread; the same shift and gain are applied after a save and load, and a
    condition the fit never saw is mapped by the same affine map (not re-fitted)."""
    from t3dp_core.checkpoint import load_weights, read_checkpoint, save_checkpoint

    torch.manual_seed(0)
    cfg = small_cfg(cond_standardize=True)
    policy = DP3Policy(cfg).eval()
    g = torch.Generator().manual_seed(3)
    base = 5.0 * torch.randn(cfg.cond_dim, generator=g)
    train = base + 0.05 * torch.randn(6, cfg.cond_dim, generator=g)
    policy.fit_condition_scale(torch.cat([train, train[:2]]))  # repeated instructions count once
    obs = make_obs(cfg, 6)
    out = policy.global_condition(obs["point_cloud"], obs["state"], train)[:, -cfg.cond_dim:]
    torch.testing.assert_close(out.mean(0), torch.zeros(cfg.cond_dim), atol=1e-5, rtol=0)
    torch.testing.assert_close(out.pow(2).mean().sqrt(), torch.tensor(1.0), atol=1e-5, rtol=0)
    unseen = (train[0] + train[1]) / 2
    one = policy.global_condition(obs["point_cloud"][:1], obs["state"][:1], unseen[None])[0, -cfg.cond_dim:]
    torch.testing.assert_close(one, (out[0] + out[1]) / 2, atol=1e-5, rtol=0)

    config, tensors, _, _ = read_checkpoint(save_checkpoint(tmp_path / "ckpt", model=policy, config=cfg), DP3Config)
    assert config.cond_standardize
    loaded = DP3Policy(config).eval()
    load_weights(loaded, tensors)
    torch.testing.assert_close(loaded.global_condition(obs["point_cloud"], obs["state"], train), policy.global_condition(
        obs["point_cloud"], obs["state"], train), atol=0, rtol=0)
    with pytest.raises(ValueError, match=">= 2 distinct"):
        policy.fit_condition_scale(train[:1].repeat(3, 1))
    with pytest.raises(ValueError, match="cond_standardize=False"):
        DP3Policy(small_cfg()).fit_condition_scale(train)
    assert "cond_shift" not in DP3Policy(small_cfg()).state_dict()  # bundles made without it load as before
