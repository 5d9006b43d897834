"""Stage I: train the behaviour encoder and the reward decoder on demonstration windows.

    t3dp train behavior --dataset demos.zarr --out runs/move_pill_bottle/behavior [--config stage1.yaml] [--seed 0] [--resume]

Each step draws ``batch_size`` windows (length ``window``) from training episodes plus one query transition of
the same episode outside each window, and regresses the query's reward (MSE). Validation uses held-back
TRAINING episodes (``val_fraction``) with a fixed set of windows; the checkpoint with the lowest validation
loss is kept in ``OUT/best`` (``OUT/last`` holds the latest weights and the optimiser for ``--resume``).
States, actions and rewards are normalised to [-1, 1] with statistics fit on the training episodes only.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from t3dp_core.checkpoint import load_weights, read_checkpoint, save_checkpoint
from t3dp_core.config import save_config
from t3dp_core.data import DemoDataset, MinMaxNormalizer, WindowSampler
from t3dp_core.models.behavior import BehaviorEncoderConfig, BehaviorModel, RewardDecoderConfig
from t3dp_core.runtime import tune_allocator
from t3dp_core.training import distributed
from t3dp_core.training.common import load_trainer_state, save_trainer_state, seed_everything, split_validation
from t3dp_core.training.loop import Evaluation, LoopConfig, StageHooks, StageResult, run_loop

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


def train_behavior(*, dataset: DemoDataset, out: str | Path, config: BehaviorTrainConfig, resume: bool = False,
                   progress: bool = True) -> StageResult:
    """Run stage I (metric ``val_loss``, the reward MSE on the validation windows; lower is better).

    ``extra``: the first/final training loss and the loss log's paths (t3dp_core.training.loop.LoopOutcome)."""
    t0 = time.perf_counter()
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
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay, fused=True)  # one kernel (dp3.build_optimizer)
    ddp = ctx.wrap(model)  # forward == loss(batch)
    per_rank = config.batch_size // ctx.world_size or 1

    def step(rng: np.random.Generator) -> dict[str, float]:
        model.train()
        loss = ddp(train.batch(rng, per_rank, config.device))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return {"train": loss.item()}

    def evaluate(_step: int, train_losses: Mapping[str, float]) -> Evaluation:
        model.eval()
        with torch.no_grad():
            val_loss = float(model.loss(val_batch))
        return Evaluation(metric=val_loss, row={"train": train_losses["train"], "val": val_loss})

    def save_best(directory: Path, at: int, evaluation: Evaluation) -> None:
        save_checkpoint(directory, model=model, config=config, normalizer=normalizer,
                        extra={"step": at, "val_loss": evaluation.metric, "train_episodes": train_eps, "val_episodes": val_eps})

    def save_last(directory: Path, at: int, extra: dict) -> None:
        save_checkpoint(directory, model=model, config=config, normalizer=normalizer, extra={"step": at})
        save_trainer_state(directory, optimizer=optimizer, scheduler=None, step=at, extra=extra)

    def load_last(directory: Path) -> tuple[int, dict]:
        _, tensors, _, _ = read_checkpoint(directory, BehaviorTrainConfig)
        load_weights(model, tensors, where=str(directory))
        return load_trainer_state(directory, optimizer=optimizer, scheduler=None)

    loop = LoopConfig(steps=config.steps, eval_every=config.eval_every, metric="val_loss", columns=("train", "val"),
                      rng_seed=lambda start: [config.seed, start, ctx.rank], desc="stage I (behaviour)",
                      plot_title="stage I: reward prediction MSE")
    outcome = run_loop(out=out, config=loop, hooks=StageHooks(step=step, evaluate=evaluate, save_best=save_best, save_last=save_last,
                                                              load_last=load_last), ctx=ctx, resume=resume, progress=progress)
    return StageResult(stage="behavior", best=out / "best", last=out / "last", metric=loop.metric, best_metric=outcome.best_metric,
                       best_step=outcome.best_step, steps=outcome.steps, seconds=time.perf_counter() - t0, rank=ctx.rank,
                       extra=outcome.log_summary() if ctx.is_main else {})
