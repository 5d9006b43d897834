"""Stage I: train the behaviour encoder and the reward decoder on demonstration windows.

    t3dp train behavior --dataset demos.zarr --out runs/move_pill_bottle/behavior [--config stage1.yaml] [--seed 0] [--resume]

Each step draws ``batch_size`` windows (length ``window``) from training episodes plus one query transition of
the same episode outside each window, and regresses the query's reward (MSE). Validation uses held-back
TRAINING episodes (``val_fraction``) with a fixed set of windows; the checkpoint with the lowest validation
loss is kept in ``OUT/best`` (``OUT/last`` holds the latest weights and the optimiser for ``--resume``).
States, actions and rewards are normalised to [-1, 1] with statistics fit on the training episodes only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from t3dp_core.checkpoint import load_weights, read_checkpoint, save_checkpoint
from t3dp_core.config import save_config
from t3dp_core.data import DemoDataset, MinMaxNormalizer, WindowSampler
from t3dp_core.models.behavior import BehaviorEncoderConfig, BehaviorModel, RewardDecoderConfig
from t3dp_core.runtime import tune_allocator
from t3dp_core.training import distributed
from t3dp_core.training.common import LossLog, load_trainer_state, save_trainer_state, seed_everything, split_validation

NORMALIZED_KEYS = ("state", "action", "reward")


@dataclass
class BehaviorTrainConfig:
    """Stage I options (paper: 500 epochs, batch 128, AdamW, weight decay 1e-6)."""

    window: int = 16
    batch_size: int = 128
    steps: int = 2000
    lr: float = 1e-4
    weight_decay: float = 1e-6
    val_fraction: float = 0.15
    val_windows: int = 256
    eval_every: int = 100
    seed: int = 0
    device: str = "cpu"
    encoder: BehaviorEncoderConfig = field(default_factory=BehaviorEncoderConfig)
    decoder: RewardDecoderConfig = field(default_factory=RewardDecoderConfig)


class WindowBatches:
    """Normalised window + query batches from an in-memory dataset."""

    def __init__(self, dataset: DemoDataset, episodes: list[int], *, window: int, normalizer: MinMaxNormalizer) -> None:
        self.sampler = WindowSampler(dataset.episode_ends, window=window, episodes=episodes)
        self.cloud = torch.from_numpy(dataset.array("point_cloud"))
        self.arrays = {
            "state": torch.from_numpy(normalizer.normalize("state", dataset.array("state"))),
            "action": torch.from_numpy(normalizer.normalize("action", dataset.array("action"))),
            "reward": torch.from_numpy(normalizer.normalize("reward", dataset.array("reward")[:, None])[:, 0]),
        }

    def batch(self, rng: np.random.Generator, size: int, device: str = "cpu") -> dict[str, torch.Tensor]:
        draws = [self.sampler.sample(rng) for _ in range(size)]
        win = torch.from_numpy(np.stack([d.window for d in draws]))
        q = torch.tensor([d.query for d in draws])
        out = {"window_point_cloud": self.cloud[win], "query_point_cloud": self.cloud[q]}
        for key, arr in self.arrays.items():
            out[f"window_{key}"] = arr[win]
            out[f"query_{key}"] = arr[q]
        return {k: v.to(device) for k, v in out.items()}


def fit_normalizer(dataset: DemoDataset, episodes: list[int]) -> MinMaxNormalizer:
    return MinMaxNormalizer.fit_dataset(dataset, keys=NORMALIZED_KEYS, episodes=episodes)


def train_behavior(*, dataset: DemoDataset, out: str | Path, config: BehaviorTrainConfig, resume: bool = False, progress: bool = True) -> dict:
    """Run stage I; returns {"best_val_loss", "final_train_loss", "steps", "best": path}."""
    out = Path(out)
    tune_allocator()  # the windows' point-cloud activations are large too (t3dp_core.runtime)
    ctx = distributed.setup(config.device)
    if ctx.is_main:
        out.mkdir(parents=True, exist_ok=True)
        save_config(config, out / "config.yaml")
    seed_everything(config.seed)
    train_eps, val_eps = split_validation(dataset.episode_indices(split="train"), fraction=config.val_fraction, seed=config.seed)
    normalizer = fit_normalizer(dataset, train_eps)
    train = WindowBatches(dataset, train_eps, window=config.window, normalizer=normalizer)
    val = WindowBatches(dataset, val_eps or train_eps, window=config.window, normalizer=normalizer)
    val_batch = val.batch(np.random.default_rng(config.seed + 1), config.val_windows, config.device)

    model = BehaviorModel(config.encoder, config.decoder).to(config.device)  # same init on every rank (same seed)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    step, best = 0, math.inf
    if resume and (out / "last" / "trainer.json").is_file():
        _, tensors, _, extra = read_checkpoint(out / "last", BehaviorTrainConfig)
        load_weights(model, tensors, where=str(out / "last"))
        step, extra = load_trainer_state(out / "last", optimizer=optimizer, scheduler=None)
        best = float(extra.get("best_val_loss", math.inf))
    log = LossLog(out, columns=("train", "val"), resume=resume) if ctx.is_main else None
    rng = np.random.default_rng([config.seed, step, ctx.rank])
    running = []
    ddp = ctx.wrap(model)  # forward == loss(batch)
    bar = tqdm(total=config.steps, initial=step, desc="stage I (behaviour)", disable=not (progress and ctx.is_main))
    while step < config.steps:
        model.train()
        loss = ddp(train.batch(rng, config.batch_size // ctx.world_size or 1, config.device))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        step += 1
        running.append(loss.item())
        bar.update(1)
        if step % config.eval_every == 0 or step == config.steps:
            model.eval()
            with torch.no_grad():
                val_loss = float(model.loss(val_batch))
            train_loss = ctx.mean(float(np.mean(running)))
            running.clear()
            bar.set_postfix(train=f"{train_loss:.4f}", val=f"{val_loss:.4f}")
            if not ctx.is_main:
                continue
            log.write(step, train=train_loss, val=val_loss)
            if val_loss < best:
                best = val_loss
                save_checkpoint(out / "best", model=model, config=config, normalizer=normalizer,
                                extra={"step": step, "val_loss": val_loss, "train_episodes": train_eps, "val_episodes": val_eps})
            save_checkpoint(out / "last", model=model, config=config, normalizer=normalizer, extra={"step": step})
            save_trainer_state(out / "last", optimizer=optimizer, scheduler=None, step=step, extra={"best_val_loss": best})
    bar.close()
    ctx.barrier()
    if not ctx.is_main:
        return {"steps": step, "rank": ctx.rank}
    log.plot("stage I: reward prediction MSE")
    series = log.read()
    return {
        "steps": step,
        "best_val_loss": best,
        "final_train_loss": series["train"][-1][1] if series["train"] else None,
        "first_train_loss": series["train"][0][1] if series["train"] else None,
        "best": str(out / "best"),
        "loss_csv": str(log.csv_path),
        "loss_png": str(log.png_path),
    }
