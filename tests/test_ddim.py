"""Our DDIM scheduler, LR schedules and EMA against diffusers (a dev-only oracle), and checkpoint round trips.

diffusers is imported inside fixtures only: its import costs 7-13 s, paid by the (xdist) worker that runs these
tests, not by every worker at collection.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from t3dp_core.models.ddim import DDIMConfig, DDIMScheduler
from t3dp_core.models.dp3 import LR_SCHEDULES, PolicyTrainConfig, build_ema, build_lr_scheduler, build_noise_scheduler, make_config
from t3dp_core.models.ema import EMA

pytestmark = pytest.mark.usefixtures("torch_one_thread")
REPO = Path(__file__).resolve().parents[1]

CONFIGS = [
    DDIMConfig(),  # DP3's: 100 steps, squaredcos_cap_v2, clip, alpha_T = 1, offset 0, sample prediction
    DDIMConfig(prediction_type="epsilon"),
    DDIMConfig(prediction_type="v_prediction"),
    DDIMConfig(num_train_timesteps=50, beta_schedule="linear", set_alpha_to_one=False, steps_offset=1, prediction_type="epsilon"),
    DDIMConfig(beta_schedule="scaled_linear", clip_sample=False, clip_sample_range=2.0),
]
SHAPES = [(1, 16, 7), (3, 16, 7), (2, 4, 3, 5)]
SEEDS = [0, 1, 2]


@pytest.fixture(scope="module")
def diffusers_ddim():
    return pytest.importorskip("diffusers").DDIMScheduler


def oracle(cls, cfg: DDIMConfig):
    return cls(num_train_timesteps=cfg.num_train_timesteps, beta_schedule=cfg.beta_schedule, beta_start=cfg.beta_start,
               beta_end=cfg.beta_end, clip_sample=cfg.clip_sample, clip_sample_range=cfg.clip_sample_range,
               set_alpha_to_one=cfg.set_alpha_to_one, steps_offset=cfg.steps_offset, prediction_type=cfg.prediction_type)


def fake_model(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """A fixed, deterministic stand-in for the network: depends on the sample and the step."""
    tf = float(t)
    return torch.tanh(1.3 * x + 0.01 * tf) * 0.9 + 0.2 * torch.sin(x * (1 + tf / 25.0))


def max_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).abs().max())


# ---------------------------------------------------------------------------------------------- DDIM
@pytest.mark.parametrize("cfg", CONFIGS, ids=lambda c: f"{c.beta_schedule}-{c.prediction_type}-T{c.num_train_timesteps}")
def test_ddim_matches_diffusers(diffusers_ddim, cfg: DDIMConfig) -> None:
    ours, ref = DDIMScheduler(cfg), oracle(diffusers_ddim, cfg)
    assert torch.equal(ours.betas, ref.betas) and torch.equal(ours.alphas_cumprod, ref.alphas_cumprod)
    assert torch.equal(ours.final_alpha_cumprod, ref.final_alpha_cumprod)
    assert torch.equal(ours.timesteps, ref.timesteps)
    worst = 0.0
    for seed in SEEDS:
        for shape in SHAPES:
            g = torch.Generator().manual_seed(seed)
            x0 = torch.rand(shape, generator=g) * 2 - 1
            noise = torch.randn(shape, generator=g)
            t = torch.randint(0, cfg.num_train_timesteps, (shape[0],), generator=g)
            worst = max(worst, max_diff(ours.add_noise(x0, noise, t), ref.add_noise(x0, noise, t)))
            worst = max(worst, max_diff(ours.get_velocity(x0, noise, t), ref.get_velocity(x0, noise, t)))
            # A full 10-step sampling loop, each scheduler on its own trajectory.
            ours.set_timesteps(10)
            ref.set_timesteps(10)
            assert torch.equal(ours.timesteps, ref.timesteps)
            a = b = torch.randn(shape, generator=g)
            for t_ours, t_ref in zip(ours.timesteps, ref.timesteps):
                out_a, out_b = ours.step(fake_model(a, t_ours), t_ours, a), ref.step(fake_model(b, t_ref), t_ref, b)
                worst = max(worst, max_diff(out_a.pred_original_sample, out_b.pred_original_sample))
                a, b = out_a.prev_sample, out_b.prev_sample
            worst = max(worst, max_diff(a, b))
    print(f"DDIM {cfg}: max abs difference {worst:.3g}")
    assert worst <= 1e-6


def test_dp3_scheduler_and_contract() -> None:
    s = build_noise_scheduler(make_config("cpu"))
    assert s.config == DDIMConfig()  # DP3's settings are DDIMConfig's defaults
    assert len(s) == 100 and s.timesteps.tolist() == list(range(99, -1, -1))
    with pytest.raises(RuntimeError, match="set_timesteps"):
        s.step(torch.zeros(1, 16, 7), 90, torch.zeros(1, 16, 7))
    s.set_timesteps(10)
    assert s.timesteps.tolist() == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    with pytest.raises(ValueError, match="num_inference_steps"):
        s.set_timesteps(101)
    with pytest.raises(ValueError, match="beta_schedule"):
        DDIMConfig(beta_schedule="sigmoid")
    # The last step (alpha_prev = 1) returns the clipped x0 prediction itself.
    x = torch.randn(2, 16, 7) * 3
    out = s.step(x, 0, torch.randn(2, 16, 7))
    assert torch.equal(out.prev_sample, x.clamp(-1, 1))


# ----------------------------------------------------------------------------------------- LR schedule
@pytest.mark.parametrize("name", LR_SCHEDULES)
@pytest.mark.parametrize("warmup,total", [(25, 300), (0, 200), (500, 400)])
def test_lr_schedule_matches_diffusers(name: str, warmup: int, total: int) -> None:
    get_scheduler = pytest.importorskip("diffusers.optimization").get_scheduler
    p_ours, p_ref = torch.nn.Parameter(torch.zeros(1)), torch.nn.Parameter(torch.zeros(1))
    opt_ours, opt_ref = torch.optim.SGD([p_ours], lr=1e-3), torch.optim.SGD([p_ref], lr=1e-3)
    ours = build_lr_scheduler(opt_ours, PolicyTrainConfig(lr=1e-3, lr_scheduler=name, lr_warmup_steps=warmup), total_steps=total)
    ref = get_scheduler(name, opt_ref, num_warmup_steps=warmup, num_training_steps=total)
    assert isinstance(ours, torch.optim.lr_scheduler.LambdaLR)
    lrs_ours, lrs_ref = [], []
    for _ in range(total + 20):
        lrs_ours.append(opt_ours.param_groups[0]["lr"])
        lrs_ref.append(opt_ref.param_groups[0]["lr"])
        opt_ours.step(), opt_ref.step()
        ours.step(), ref.step()
    assert lrs_ours == lrs_ref  # bit for bit
    # Scheduler state as checkpoints store it (JSON in trainer.json): the same keys, and one loads into the other.
    sd_ours, sd_ref = ours.state_dict(), json.loads(json.dumps(ref.state_dict(), default=float))
    assert sd_ours["lr_lambdas"] == sd_ref["lr_lambdas"] == [None]
    fresh = build_lr_scheduler(torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1e-3),
                               PolicyTrainConfig(lr=1e-3, lr_scheduler=name, lr_warmup_steps=warmup), total_steps=total)
    fresh.load_state_dict(sd_ref)
    assert fresh.last_epoch == ref.last_epoch and fresh.get_last_lr() == ref.get_last_lr()


def test_unknown_lr_schedule_is_refused() -> None:
    with pytest.raises(ValueError, match="lr_scheduler"):
        PolicyTrainConfig(lr_scheduler="cosine_with_restarts")


# ------------------------------------------------------------------------------------------------ EMA
class Small(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.a = torch.nn.Linear(6, 5)
        self.norm = torch.nn.LayerNorm(5)
        self.b = torch.nn.Linear(5, 3)
        self.frozen = torch.nn.Parameter(torch.randn(4), requires_grad=False)


def perturb(module: torch.nn.Module, g: torch.Generator, scale: float) -> None:
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn(p.shape, generator=g) * scale)


@pytest.fixture(scope="module")
def diffusers_ema():
    return pytest.importorskip("diffusers.training_utils").EMAModel


@pytest.mark.parametrize("foreach", [True, False])
@pytest.mark.parametrize("kw", [{}, {"ema_update_after_step": 3, "ema_min_decay": 0.2, "ema_max_decay": 0.9}, {"ema_inv_gamma": 2.0, "ema_power": 2 / 3}],
                         ids=["dp3", "after3-min0.2-max0.9", "gamma2-power2/3"])
def test_ema_matches_diffusers(diffusers_ema, foreach: bool, kw: dict) -> None:
    torch.manual_seed(0)
    net = Small()
    cfg = PolicyTrainConfig(**kw)
    ours = build_ema(net, cfg)
    ours.foreach = foreach
    ref = diffusers_ema(net.parameters(), decay=cfg.ema_max_decay, min_decay=cfg.ema_min_decay, update_after_step=cfg.ema_update_after_step,
                        use_ema_warmup=True, inv_gamma=cfg.ema_inv_gamma, power=cfg.ema_power, foreach=foreach)
    g = torch.Generator().manual_seed(1)
    worst = 0.0
    for k in range(1, 201):
        perturb(net, g, 0.1)
        ours.step(net.parameters())
        ref.step(net.parameters())
        assert ours.cur_decay_value == ref.cur_decay_value and ours.optimization_step == ref.optimization_step == k
        worst = max(worst, max(max_diff(s, r) for s, r in zip(ours.shadow_params, ref.shadow_params)))
    for k in (0, 1, 2, 3, 4, 5, 11, 1000, 10**9):
        assert ours.get_decay(k) == ref.get_decay(k)
    print(f"EMA foreach={foreach} {kw}: max abs difference over 200 steps {worst:.3g}")
    assert worst <= 1e-7
    # The frozen parameter is copied, not averaged.
    frozen = [name for name, _ in net.named_parameters()].index("frozen")
    assert torch.equal(ours.shadow_params[frozen], net.frozen)
    # Scalar state with diffusers' keys and values (trainer.json keeps them).
    sd_ours, sd_ref = ours.state_dict(), ref.state_dict()
    assert set(sd_ours) == set(sd_ref)
    assert {k: v for k, v in sd_ours.items() if k != "shadow_params"} == {k: v for k, v in sd_ref.items() if k != "shadow_params"}


def test_ema_state_roundtrips_through_the_checkpoint_format(diffusers_ema, tmp_path) -> None:
    """As stage III's ``_save_last`` / ``_load_last`` do: shadows -> ema.safetensors, scalars -> JSON; also a
    state written by diffusers' EMAModel (checkpoints from before our EMA) loads and continues identically."""
    torch.manual_seed(0)
    net = Small()
    g = torch.Generator().manual_seed(2)
    ref = diffusers_ema(net.parameters(), decay=0.9999, use_ema_warmup=True, inv_gamma=1.0, power=0.75, foreach=True)
    ours = build_ema(net)
    for _ in range(30):
        perturb(net, g, 0.1)
        ref.step(net.parameters())
        ours.step(net.parameters())

    def save(ema, name: str) -> None:
        sd = dict(ema.state_dict())
        save_file({f"shadow.{i}": t.detach().contiguous() for i, t in enumerate(sd.pop("shadow_params"))}, str(tmp_path / f"{name}.safetensors"))
        (tmp_path / f"{name}.json").write_text(json.dumps(sd, default=float))

    def load(name: str) -> EMA:
        fresh = build_ema(Small())  # other initial weights: everything must come from the file
        shadow = load_file(str(tmp_path / f"{name}.safetensors"))
        fresh.load_state_dict({**json.loads((tmp_path / f"{name}.json").read_text()), "shadow_params": [shadow[f"shadow.{i}"] for i in range(len(shadow))]})
        return fresh

    save(ours, "ours")
    save(ref, "diffusers")
    for name in ("ours", "diffusers"):
        back = load(name)
        assert back.optimization_step == 30 and back.state_dict().keys() == ours.state_dict().keys()
        for s, r in zip(back.shadow_params, ours.shadow_params):
            assert torch.equal(s, r)
        # ... and continues exactly as the original.
        g2 = torch.Generator().manual_seed(3)
        twin = Small()
        twin.load_state_dict(net.state_dict())
        for _ in range(5):
            perturb(twin, g2, 0.1)
            back.step(twin.parameters())
        g2 = torch.Generator().manual_seed(3)
        ref_twin = Small()
        ref_twin.load_state_dict(net.state_dict())
        ref_copy = diffusers_ema(net.parameters(), decay=0.9999, use_ema_warmup=True, inv_gamma=1.0, power=0.75, foreach=True)
        ref_copy.load_state_dict(ref.state_dict())
        for _ in range(5):
            perturb(ref_twin, g2, 0.1)
            ref_copy.step(ref_twin.parameters())
        assert max(max_diff(s, r) for s, r in zip(back.shadow_params, ref_copy.shadow_params)) <= 1e-7
    with pytest.raises(ValueError, match="shadow"):
        build_ema(Small()).load_state_dict({"shadow_params": ours.shadow_params[:-1]})
    with pytest.raises(ValueError, match="optimization_step"):
        build_ema(Small()).load_state_dict({"optimization_step": 1.5})


def test_ema_copy_to_store_restore() -> None:
    torch.manual_seed(0)
    net, other = Small(), Small()
    ema = build_ema(net)
    ema.step(net.parameters())
    perturb(net, torch.Generator().manual_seed(0), 1.0)
    ema.step(net.parameters())
    online = [p.detach().clone() for p in other.parameters()]
    ema.store(other.parameters())
    ema.copy_to(other.parameters())
    for s, p in zip(ema.shadow_params, other.parameters()):
        assert torch.equal(s, p)
    ema.restore(other.parameters())
    for o, p in zip(online, other.parameters()):
        assert torch.equal(o, p)
    with pytest.raises(RuntimeError, match="store"):
        ema.restore(other.parameters())
    with pytest.raises(ValueError, match="parameters"):
        ema.step(list(net.parameters())[:-1])


# --------------------------------------------------------------------------------------------- imports
@pytest.mark.slow
def test_runtime_imports_no_diffusers_and_the_policy_node_no_transformers() -> None:
    """Loading (bundle) and training (stage III, its bench) a policy imports neither diffusers nor torch._dynamo
    (which diffusers pulled in); the policy node's bundle load (text side deferred) imports no transformers either,
    so a restarted policy node is back quickly. The text side still loads when asked for."""
    code = ("import sys; import t3dp_core.bundle, t3dp_core.training.policy, t3dp_core.bench.training, t3dp_core.models.dp3; "
            "from t3dp_nodes.policy_node import load_bundle; b = load_bundle(t3dp_core.paths.SHIPPED_BUNDLE); "
            "bad = [m for m in ('diffusers', 'torch._dynamo', 'transformers') if m in sys.modules]; print(bad); "
            "assert b.config.cond_dim > 0 and b.condition('move the pill bottle to x 30 cm, y 5 cm').shape == (b.config.cond_dim,); "
            "assert 'transformers' in sys.modules; sys.exit(1 if bad else 0)")
    out = subprocess.run([sys.executable, "-c", "import t3dp_core.paths; " + code], cwd=REPO, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr


def test_guided_step_returns_the_target_where_its_weight_is_one() -> None:
    """Inpainting by replacement: rows of weight 1 end equal to the target, rows of weight 0 follow the network."""
    sched = DDIMScheduler(DDIMConfig())
    sched.set_timesteps(10)
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(1, 16, 7, generator=gen)
    target = torch.rand(1, 16, 7, generator=gen) * 2 - 1
    weight = torch.zeros(1, 16, 1)
    weight[:, :4] = 1.0
    plain = x.clone()
    for t in sched.timesteps:
        out = 0.5 * x  # any network
        x = sched.step(out, t, x, x0_target=target, x0_weight=weight).prev_sample
        plain = sched.step(0.5 * plain, t, plain).prev_sample
    torch.testing.assert_close(x[:, :4], target[:, :4])
    assert not torch.allclose(x[:, :4], plain[:, :4])
    with pytest.raises(ValueError, match="x0_weight"):
        sched.step(x, sched.timesteps[0], x, x0_target=target)
