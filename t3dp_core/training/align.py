"""Stage II: align the text encoder (LoRA + projection) with the frozen behaviour encoder.

    t3dp train align --variant fine --behavior runs/pill/behavior/best --dataset demos.zarr --out runs/pill/align_fine

Each training demonstration is encoded ONCE by the frozen stage I encoder (full trajectory): its pooled
embedding c_tau and its state + action hidden states Z (reward tokens excluded). A step draws a batch of
(trajectory, instruction) pairs; two demos of the same specification are not negatives of each other.
``global`` optimises L_global; ``fine`` optimises L_global + 0.25 L_local; ``soft`` (not in the paper) is ``fine``
with soft L_global targets from the demonstrations' outcomes (where each one's tool ended: two demos that end
2 cm apart are near-positives, 20 cm apart negatives; see ``outcome_targets``). ``raw`` and ``none`` train nothing
and just write their text checkpoint, so every variant has one. Validation: the same loss on held-back
training demos; the best text checkpoint is kept in ``OUT/best``.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from t3dp_core.checkpoint import load_weights, read_checkpoint
from t3dp_core.config import save_config
from t3dp_core.data import DemoDataset
from t3dp_core.kinematics.piper import tool_position
from t3dp_core.models.alignment_losses import AlignmentLoss, AlignmentLossConfig, global_infonce, outcome_targets
from t3dp_core.models.behavior import BehaviorModel, encode_trajectory
from t3dp_core.models.condition import TextConditioner, build_conditioner, get_variant
from t3dp_core.models.text_encoder import TextEncoderConfig
from t3dp_core.training.behavior import BehaviorTrainConfig
from t3dp_core.training import distributed
from t3dp_core.training.common import load_trainer_state, save_trainer_state, seed_everything, split_validation
from t3dp_core.training.loop import Evaluation, LoopConfig, StageHooks, StageResult, run_loop

#: Stage II's checkpoint metric: the validation loss, or the training loss where nothing is held back (lower is better).
METRIC = "score"


@dataclass
class AlignTrainConfig:
    """Stage II options (paper: 375 epochs, batch 128, AdamW, weight decay 1e-6)."""

    variant: str = "fine"
    batch_size: int = 128
    steps: int = 1000
    lr: float = 1e-4
    weight_decay: float = 1e-6
    val_fraction: float = 0.15
    eval_every: int = 50
    seed: int = 0
    device: str = "cpu"
    text: TextEncoderConfig = field(default_factory=TextEncoderConfig)
    loss: AlignmentLossConfig = field(default_factory=AlignmentLossConfig)


@dataclass
class BehaviorFeatures:
    """Frozen stage I features of one demonstration."""

    c_tau: torch.Tensor  # (256,)
    Z: torch.Tensor  # (2T, 256) state + action hidden states, temporal order
    instruction: str
    spec_id: int
    outcome: torch.Tensor  # (3,) the tool point at the demonstration's last frame [m], in base_link


def encode_demonstrations(dataset: DemoDataset, episodes: list[int], behavior_dir: str | Path, *, progress: bool = False) -> list[BehaviorFeatures]:
    """Run the frozen stage I encoder over full demonstrations (normalised with stage I's normaliser)."""
    cfg, tensors, normalizer, _ = read_checkpoint(behavior_dir, BehaviorTrainConfig)
    model = BehaviorModel(cfg.encoder, cfg.decoder)
    load_weights(model, tensors, where=str(behavior_dir))
    model.eval()
    specs: dict[tuple, int] = {}
    feats = []
    for e in tqdm(episodes, desc="encoding demonstrations", disable=not progress):
        ep = dataset.episode(e)
        out = encode_trajectory(
            model.encoder,
            ep.point_cloud,
            normalizer.normalize("state", ep.state),
            normalizer.normalize("action", ep.action),
            normalizer.normalize("reward", ep.reward[:, None])[:, 0],
        )
        spec_id = ep.meta.spec_id if ep.meta.spec_id >= 0 else specs.setdefault((ep.meta.task, ep.meta.spec), len(specs))
        outcome = torch.as_tensor(demonstration_outcomes(dataset, [e])[0], dtype=torch.float32)
        feats.append(BehaviorFeatures(out.embedding[0], out.state_action_hidden[0][out.state_action_mask[0]], ep.meta.instruction, int(spec_id),
                                      outcome))
    return feats


def demonstration_outcomes(dataset: DemoDataset, episodes: list[int]) -> np.ndarray:
    """(N, 3) where each episode's tool ended [m], in base_link (forward kinematics of its last joint state)."""
    last = dataset.array("state")[np.asarray(dataset.episode_ends, np.int64)[episodes] - 1]
    return np.stack([tool_position(q)[0] for q in last]).astype(np.float64)


def _fit_outcome_readout(*, dataset: DemoDataset, conditioner: TextConditioner, out: Path, t0: float) -> StageResult:
    """Stage II of ``readout`` / ``slots``: a ridge map from what the variant reads of each training demonstration's
    instruction (:meth:`TextConditioner.readout_inputs`: the frozen pooled tokens, or each numeral with the word
    before it) to where its tool ended, fitted on every demonstration of the train split (the penalty by
    leave-one-out CV), written as the text checkpoint ``out/best``."""
    episodes = dataset.episode_indices(split="train")
    instructions = [dataset.episodes[e].instruction for e in episodes]
    fitted, fit = conditioner.fit_readout(instructions, demonstration_outcomes(dataset, episodes))
    fitted.save(out / "best")
    return StageResult(stage="align", best=out / "best", last=None, metric=METRIC, best_metric=None, best_step=None, steps=0,
                       seconds=time.perf_counter() - t0,
                       extra={"variant": fitted.variant.name, "fingerprint": fitted.fingerprint, "demonstrations": len(episodes), **fit})


def _batch(feats: list[BehaviorFeatures]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    n = max(f.Z.shape[0] for f in feats)
    Z = torch.zeros(len(feats), n, feats[0].Z.shape[1])
    mask = torch.zeros(len(feats), n, dtype=torch.bool)
    for i, f in enumerate(feats):
        Z[i, : f.Z.shape[0]] = f.Z
        mask[i, : f.Z.shape[0]] = True
    return torch.stack([f.c_tau for f in feats]), Z, mask, torch.tensor([f.spec_id for f in feats])


class AlignmentObjective(torch.nn.Module):
    """L_global (``global``) or L_global + w L_local (``fine``; ``soft``: with outcome targets on L_global) over a
    batch of frozen features."""

    def __init__(self, config: AlignTrainConfig) -> None:
        super().__init__()
        variant = get_variant(config.variant)
        self.local = variant.local_loss
        self.soft = variant.soft_targets
        self.loss = AlignmentLoss(config.loss)

    def forward(self, conditioner: TextConditioner, feats: list[BehaviorFeatures]) -> dict[str, torch.Tensor]:
        c_tau, Z, z_mask, spec_ids = _batch(feats)
        cfg = self.loss.config
        targets = outcome_targets(torch.stack([f.outcome for f in feats]), cfg.outcome_sigma_m) if self.soft else None
        text = conditioner.encoder.encode([f.instruction for f in feats])
        if self.local:
            out = self.loss(c_tau, text.pooled_proj, Z, z_mask, text.tokens_proj, text.mask, spec_ids=spec_ids, targets=targets)
            return {"total": out.total, "global": out.global_loss, "local": out.local_loss}
        g = global_infonce(c_tau, text.pooled_proj, self.loss.temperature, spec_ids, min_temperature=cfg.min_temperature,
                           max_temperature=cfg.max_temperature, targets=targets)
        return {"total": g, "global": g}


def train_align(*, dataset: DemoDataset, behavior: str | Path, out: str | Path, config: AlignTrainConfig, resume: bool = False,
                progress: bool = True) -> StageResult:
    """Run stage II for ``config.variant`` (metric ``score``: the validation loss, or the training loss where nothing
    is held back; lower is better). ``extra``: ``variant``, ``fingerprint`` of the best text checkpoint, the
    first/final training loss and the loss log's paths.

    Under ``torchrun`` only rank 0 trains (stage II is small: 20 instructions), as a single process; the other
    ranks wait for it at a barrier and return a result without a best metric, so no two processes write the same files."""
    t0 = time.perf_counter()
    ctx = distributed.setup(config.device)
    out = Path(out)
    if not ctx.is_main:
        ctx.barrier()
        return StageResult(stage="align", best=out / "best", last=None if not get_variant(config.variant).trains_text else out / "last",
                           metric=METRIC, best_metric=None, best_step=None, steps=config.steps, seconds=time.perf_counter() - t0,
                           rank=ctx.rank, extra={"variant": config.variant})
    try:
        return _train_align_main(dataset=dataset, behavior=behavior, out=out, config=config, resume=resume, progress=progress, t0=t0)
    finally:
        ctx.barrier()


def _train_align_main(*, dataset: DemoDataset, behavior: str | Path, out: Path, config: AlignTrainConfig, resume: bool,
                      progress: bool, t0: float) -> StageResult:
    out.mkdir(parents=True, exist_ok=True)
    save_config(config, out / "config.yaml")
    seed_everything(config.seed)
    variant = get_variant(config.variant)
    conditioner = build_conditioner(variant.name, config.text, task=dataset.episodes[dataset.episode_indices(split="train")[0]].task
                                    if variant.reads_spec else None)
    if variant.reads_outcome:
        return _fit_outcome_readout(dataset=dataset, conditioner=conditioner, out=out, t0=t0)
    if not variant.trains_text:
        conditioner.save(out / "best")
        return StageResult(stage="align", best=out / "best", last=None, metric=METRIC, best_metric=None, best_step=None, steps=0,
                           seconds=time.perf_counter() - t0, extra={"variant": variant.name, "fingerprint": conditioner.fingerprint})

    train_eps, val_eps = split_validation(dataset.episode_indices(split="train"), fraction=config.val_fraction, seed=config.seed)
    train_feats = encode_demonstrations(dataset, train_eps, behavior, progress=progress)
    val_feats = encode_demonstrations(dataset, val_eps, behavior) if len(val_eps) >= 2 else []
    objective = AlignmentObjective(config)
    params = list(conditioner.encoder.trainable_parameters()) + list(objective.parameters())
    optimizer = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    batch_size = min(config.batch_size, len(train_feats))

    def step(rng: np.random.Generator) -> dict[str, float]:
        conditioner.encoder.train()
        idx = rng.choice(len(train_feats), size=batch_size, replace=False)
        losses = objective(conditioner, [train_feats[i] for i in idx])
        optimizer.zero_grad(set_to_none=True)
        losses["total"].backward()
        optimizer.step()
        return {k: v.item() for k, v in losses.items()}

    def evaluate(_step: int, train: Mapping[str, float]) -> Evaluation:
        conditioner.encoder.eval()
        with torch.no_grad():
            val = objective(conditioner, val_feats)["total"].item() if val_feats else None
        return Evaluation(metric=val if val is not None else train["total"],
                          row={"train": train["total"], "train_global": train["global"], "train_local": train.get("local"), "val": val})

    def save_best(directory: Path, _step: int, _evaluation: Evaluation) -> None:
        conditioner.save(directory)

    def save_last(directory: Path, at: int, extra: dict) -> None:
        conditioner.save(directory)
        save_file({k: v.detach().cpu().contiguous() for k, v in objective.state_dict().items()}, str(directory / "objective.safetensors"))
        save_trainer_state(directory, optimizer=optimizer, scheduler=None, step=at, extra=extra)

    def load_last(directory: Path) -> tuple[int, dict]:
        conditioner.encoder.load_text_state_dict(load_file(str(directory / "text.safetensors")))
        objective.load_state_dict(load_file(str(directory / "objective.safetensors")))
        return load_trainer_state(directory, optimizer=optimizer, scheduler=None)

    loop = LoopConfig(steps=config.steps, eval_every=config.eval_every, metric=METRIC, columns=("train", "train_global", "train_local", "val"),
                      rng_seed=lambda start: [config.seed, start], desc=f"stage II ({variant.name})",
                      plot_title=f"stage II: alignment ({variant.name})")
    # only this rank trains (see train_align): its loop is a single process's
    outcome = run_loop(out=out, config=loop, hooks=StageHooks(step=step, evaluate=evaluate, save_best=save_best, save_last=save_last,
                                                              load_last=load_last), ctx=distributed.DistContext(), resume=resume,
                       progress=progress)
    return StageResult(stage="align", best=out / "best", last=out / "last", metric=METRIC, best_metric=outcome.best_metric,
                       best_step=outcome.best_step, steps=outcome.steps, seconds=time.perf_counter() - t0,
                       extra={"variant": variant.name, "fingerprint": TextConditioner.load(out / "best").fingerprint, **outcome.log_summary()})
