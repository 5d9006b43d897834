"""Stage III: train the DP3 policy conditioned on the frozen text side of one variant; write the bundle.

    t3dp train policy --variant fine --text runs/pill/align_fine/best --dataset demos.zarr --out runs/pill/policy_fine

Sequences: horizon 16, 2 observation steps, edge padding (t3dp_core.data.SequenceSampler). States and actions
are normalised to [-1, 1] with statistics of the training episodes; point clouds stay in metres. The
condition of each demonstration is its instruction through the FROZEN text side (computed once). EMA
weights (power 0.75) are validated on held-back training demos; the best ones go to ``OUT/best`` and into
``OUT/bundle`` (see t3dp_core.bundle). Runs under ``torchrun`` unchanged (DDP, gloo on CPU).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from t3dp_core.bundle import write_bundle
from safetensors.torch import load_file, save_file

from t3dp_core.checkpoint import load_weights, read_checkpoint, save_checkpoint
from t3dp_core.config import save_config
from t3dp_core.data import DemoDataset, MinMaxNormalizer, SequenceSampler
from t3dp_core.models.condition import TextConditioner, get_variant
from t3dp_core.models.dp3 import DP3Config, DP3Policy, PolicyTrainConfig, build_ema, build_lr_scheduler, build_optimizer, make_config
from t3dp_core.training import distributed
from t3dp_core.training.common import LossLog, load_trainer_state, save_trainer_state, seed_everything, split_validation


@dataclass
class PolicyStageConfig:
    """Stage III options (paper: 300-600 epochs, batch 128-512, horizon 16, 2 obs, 8 executed)."""

    variant: str = "fine"
    preset: str = "cpu"
    #: Override the preset's U-Net widths (empty: the preset's).
    down_dims: tuple[int, ...] = ()
    batch_size: int = 128
    steps: int = 3000
    val_fraction: float = 0.15
    eval_every: int = 100
    seed: int = 0
    device: str = "cpu"
    control_period_s: float = 0.1
    optim: PolicyTrainConfig = field(default_factory=PolicyTrainConfig)


class SequenceBatches:
    def __init__(self, dataset: DemoDataset, episodes: list[int], *, sampler_kw: dict, normalizer: MinMaxNormalizer,
                 conditions: dict[int, np.ndarray]) -> None:
        self.sampler = SequenceSampler(dataset.episode_ends, episodes=episodes, **sampler_kw)
        self.n_obs = self.sampler.n_obs_steps
        self.cloud = torch.from_numpy(dataset.array("point_cloud"))
        self.state = torch.from_numpy(normalizer.normalize("state", dataset.array("state")))
        self.action = torch.from_numpy(normalizer.normalize("action", dataset.array("action")))
        self.conditions = conditions

    def batch(self, which: np.ndarray, device: str) -> dict[str, torch.Tensor | None]:
        idx = torch.from_numpy(np.stack([self.sampler.indices(int(i)) for i in which]))
        obs = idx[:, : self.n_obs]
        eps = [self.sampler.episode_of(int(i)) for i in which]
        cond = np.stack([self.conditions[e] for e in eps]) if self.conditions[eps[0]].size else None
        return {
            "point_cloud": self.cloud[obs].to(device),
            "state": self.state[obs].to(device),
            "action": self.action[idx].to(device),
            "cond": torch.from_numpy(cond).to(device) if cond is not None else None,
        }


class _LossModule(torch.nn.Module):
    """DDP calls forward: route it to compute_loss."""

    def __init__(self, policy: DP3Policy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, batch):  # type: ignore[override]
        return self.policy.compute_loss(batch)


def _save_last(directory: Path, *, policy: DP3Policy, ema, optimizer, scheduler, step: int, best: float, normalizer) -> None:
    """Online weights, EMA shadow weights, optimiser and schedule: everything ``--resume`` needs."""
    save_checkpoint(directory, model=policy, config=policy.cfg, normalizer=normalizer, extra={"step": step})
    sd = ema.state_dict()
    save_file({f"shadow.{i}": t.detach().cpu().contiguous() for i, t in enumerate(sd.pop("shadow_params"))}, str(directory / "ema.safetensors"))
    save_trainer_state(directory, optimizer=optimizer, scheduler=scheduler, step=step, extra={"best_val_loss": best, "ema": sd})


def _load_last(directory: Path, *, policy: DP3Policy, ema, optimizer, scheduler) -> tuple[int, float]:
    _, tensors, _, _ = read_checkpoint(directory, DP3Config)
    load_weights(policy, tensors, where=str(directory))
    step, extra = load_trainer_state(directory, optimizer=optimizer, scheduler=scheduler)
    shadow = load_file(str(directory / "ema.safetensors"))
    ema.load_state_dict({**extra["ema"], "shadow_params": [shadow[f"shadow.{i}"] for i in range(len(shadow))]})
    return step, float(extra["best_val_loss"])


def train_policy(*, dataset: DemoDataset, text: str | Path | None, out: str | Path, config: PolicyStageConfig, resume: bool = False,
                 progress: bool = True) -> dict:
    out = Path(out)
    ctx = distributed.setup(config.device)
    variant = get_variant(config.variant)
    if variant.uses_text and text is None:
        raise ValueError(f"variant {variant.name!r} needs --text (a stage II checkpoint)")
    conditioner = TextConditioner.load(text) if variant.uses_text else TextConditioner(variant, None)
    if conditioner.variant.name != variant.name:
        raise ValueError(f"text checkpoint {text} is variant {conditioner.variant.name!r}, not {variant.name!r}")
    if ctx.is_main:
        out.mkdir(parents=True, exist_ok=True)
        save_config(config, out / "config.yaml")
    seed_everything(config.seed)

    train_eps, val_eps = split_validation(dataset.episode_indices(split="train"), fraction=config.val_fraction, seed=config.seed)
    normalizer = MinMaxNormalizer.fit_dataset(dataset, keys=("state", "action"), episodes=train_eps)
    conditions = {e: conditioner.embed(dataset.episodes[e].instruction) for e in train_eps + val_eps}
    overrides = {"cond_dim": conditioner.cond_dim}
    if config.down_dims:
        overrides["down_dims"] = tuple(config.down_dims)
    cfg = make_config(config.preset, **overrides)
    sampler_kw = {"horizon": cfg.horizon, "n_obs_steps": cfg.n_obs_steps, "n_action_steps": cfg.n_action_steps}
    train = SequenceBatches(dataset, train_eps, sampler_kw=sampler_kw, normalizer=normalizer, conditions=conditions)
    val = SequenceBatches(dataset, val_eps or train_eps, sampler_kw=sampler_kw, normalizer=normalizer, conditions=conditions)
    val_rng = np.random.default_rng(config.seed + 1)
    val_batch = val.batch(val_rng.choice(len(val.sampler), size=min(256, len(val.sampler)), replace=False), config.device)

    policy = DP3Policy(cfg).to(config.device)
    optimizer = build_optimizer(policy, config.optim)
    scheduler = build_lr_scheduler(optimizer, config.optim, total_steps=config.steps)
    ema = build_ema(policy, config.optim)
    ema_policy = copy.deepcopy(policy).eval()
    start, best = 0, math.inf
    if resume and (out / "last" / "trainer.json").is_file():
        start, best = _load_last(out / "last", policy=policy, ema=ema, optimizer=optimizer, scheduler=scheduler)
    ddp = ctx.wrap(_LossModule(policy))
    log = LossLog(out, columns=("train", "val_ema"), resume=resume) if ctx.is_main else None
    rng = np.random.default_rng([config.seed, ctx.rank, start])
    per_rank = max(1, config.batch_size // ctx.world_size)
    running: list[float] = []
    bar = tqdm(range(start + 1, config.steps + 1), desc=f"stage III ({variant.name})", initial=start, total=config.steps,
               disable=not (progress and ctx.is_main))
    for step in bar:
        policy.train()
        loss = ddp(train.batch(rng.integers(len(train.sampler), size=per_rank), config.device))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        scheduler.step()
        ema.step(policy.parameters())
        running.append(loss.item())
        if step % config.eval_every == 0 or step == config.steps:
            ema.copy_to(ema_policy.parameters())
            with torch.no_grad():
                torch.manual_seed(config.seed + 99)  # same noise for every validation
                val_loss = float(ema_policy.compute_loss(val_batch))
            train_loss = ctx.mean(float(np.mean(running)))
            running.clear()
            if not ctx.is_main:
                continue
            log.write(step, train=train_loss, val_ema=val_loss)
            if val_loss < best:
                best = val_loss
                save_checkpoint(out / "best", model=ema_policy, config=cfg, normalizer=normalizer,
                                extra={"step": step, "val_loss": val_loss, "variant": variant.name, "fingerprint": conditioner.fingerprint})
                write_bundle(out / "bundle", conditioner=conditioner, policy=ema_policy, normalizer=normalizer,
                             task=dataset.episodes[train_eps[0]].task, control_period_s=config.control_period_s,
                             extra={"step": step, "val_loss": val_loss, "train_episodes": len(train_eps), "seed": config.seed})
            _save_last(out / "last", policy=policy, ema=ema, optimizer=optimizer, scheduler=scheduler, step=step, best=best, normalizer=normalizer)
    ctx.barrier()
    if not ctx.is_main:
        return {"steps": config.steps, "rank": ctx.rank}
    log.plot(f"stage III: DP3 ({variant.name})")
    series = log.read()
    return {
        "variant": variant.name,
        "steps": config.steps,
        "best_val_loss": best,
        "first_train_loss": series["train"][0][1],
        "final_train_loss": series["train"][-1][1],
        "bundle": str(out / "bundle"),
        "fingerprint": conditioner.fingerprint,
        "params": sum(p.numel() for p in policy.parameters()),
    }
