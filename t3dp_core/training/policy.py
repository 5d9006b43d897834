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
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from t3dp_core.bundle import write_bundle
from safetensors.torch import load_file, save_file

from t3dp_core.checkpoint import load_weights, read_checkpoint, save_checkpoint
from t3dp_core.config import save_config
from t3dp_core.data import DemoDataset, MinMaxNormalizer, SequenceSampler
from t3dp_core.kinematics.piper import tool_position
from t3dp_core.models.condition import TextConditioner, get_variant
from t3dp_core.models.dp3 import (DP3Config, DP3Policy, PolicyTrainConfig, build_ema, build_lr_scheduler, build_optimizer, make_config,
                                  point_features)
from t3dp_core.precision import autocast, resolve_precision
from t3dp_core.runtime import tune_allocator
from t3dp_core.training import distributed
from t3dp_core.training.common import load_trainer_state, save_trainer_state, seed_everything, split_validation
from t3dp_core.robot import STATE_DIM
from t3dp_core.training.loop import Evaluation, LoopConfig, StageHooks, StageResult, run_loop


@dataclass
class PolicyStageConfig:
    """Stage III options (paper: 300-600 epochs, batch 128-512, horizon 16, 2 obs, 8 executed)."""

    variant: str = "fine"
    preset: str = "cpu"
    #: Override the preset's U-Net widths (empty: the preset's).
    down_dims: tuple[int, ...] = ()
    #: Override the preset's observation stride [control periods] (None: the preset's; see DP3Config.obs_stride).
    obs_stride: int | None = None
    #: Override the preset's point frame (None: the preset's; see DP3Config.point_frame).
    point_frame: str | None = None
    #: Standardise the language condition on the training instructions' (:attr:`DP3Config.cond_standardize`).
    cond_standardize: bool = False
    batch_size: int = 128
    steps: int = 3000
    val_fraction: float = 0.15
    eval_every: int = 100
    seed: int = 0
    device: str = "cpu"
    #: The control period the bundle executes at [s]: None (default) = the training episodes' own period (every
    #: episode must agree); a value must equal it (a policy replayed at another rate than its demonstrations
    #: moves at another speed than it learned).
    control_period_s: float | None = None
    #: Arithmetic of the forward/backward pass: ``auto`` = bf16 autocast where the device computes bf16
    #: natively (AMX / AVX512-BF16 CPUs, bf16 GPUs), fp32 elsewhere (t3dp_core.precision).
    precision: str = "auto"
    #: The action normaliser's range is widened by this fraction of itself on each side, so targets at the
    #: edge of the training range stay reachable under the sampler's [-1, 1] clip (0: the bare min-max).
    action_margin: float = 0.1
    #: The state normaliser spans at least this range per dimension [rad x6, m] around each one's midpoint, so
    #: a joint the demonstrations never moved (its range only the sensor's jitter) does not map its jitter onto
    #: all of [-1, 1] (:class:`MinMaxNormalizer`); () = the bare min-max (bundles before session 15).
    state_min_range: tuple[float, ...] = (0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.01)
    #: Also write the EMA policy as a bundle at these steps (``OUT/snapshots/step<k>/bundle``): the
    #: success-against-training-length curve from one run.
    snapshot_steps: tuple[int, ...] = ()
    #: Gaussian noise on the condition of every training sample, its expected norm this fraction of the median
    #: distance between a training instruction's condition and its nearest other one (0: none). With 1 the
    #: policy sees each instruction blurred as far as its neighbours, so a condition between training
    #: instructions (a held-out one) is one it was trained near, and what does not depend on the instruction
    #: (the grasp) cannot be keyed on it. Scale-free across text sides (:func:`condition_noise_std`).
    cond_noise: float = 0.0
    optim: PolicyTrainConfig = field(default_factory=PolicyTrainConfig)

    def __post_init__(self) -> None:
        from t3dp_core.precision import PRECISIONS

        if self.precision not in PRECISIONS:
            raise ValueError(f"PolicyStageConfig.precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if not (0.0 <= self.action_margin <= 1.0):
            raise ValueError(f"PolicyStageConfig.action_margin must be in [0, 1], got {self.action_margin}")
        if len(self.state_min_range) not in (0, STATE_DIM) or any(not (0.0 <= v <= 10.0) for v in self.state_min_range):
            raise ValueError(f"PolicyStageConfig.state_min_range must be () or {STATE_DIM} values in [0, 10] [rad x6, m], "
                             f"got {self.state_min_range}")
        if not (0.0 <= self.cond_noise <= 10.0):
            raise ValueError(f"PolicyStageConfig.cond_noise must be in [0, 10], got {self.cond_noise}")
        if any(not 1 <= k <= self.steps for k in self.snapshot_steps):
            raise ValueError(f"PolicyStageConfig.snapshot_steps must lie in 1..steps={self.steps}, got {self.snapshot_steps}")


class ControlPeriodError(ValueError):
    """The training episodes disagree on their control period, or the config names another one."""


def dataset_control_period(dataset: DemoDataset, episodes: list[int], *, configured: float | None = None) -> float:
    """The control period [s] the ``episodes`` of ``dataset`` were recorded at (the bundle's ``control_period_s``).

    Raises :class:`ControlPeriodError` when they disagree (by more than 1 us) or ``configured`` differs from it."""
    periods = sorted({round(float(dataset.episodes[e].control_period_s), 6) for e in episodes})
    if len(periods) != 1:
        raise ControlPeriodError(f"{dataset.path}: the training episodes were recorded at different control periods {periods} s; "
                                 "train on episodes of one rate")
    period = periods[0]
    if configured is not None and abs(configured - period) > 1e-6:
        raise ControlPeriodError(f"policy.control_period_s is {configured} s but {dataset.path}'s episodes were recorded at "
                                 f"{period} s: leave it unset (the dataset's period is used)")
    return period


def condition_noise_std(conditions: list[np.ndarray], fraction: float) -> float:
    """Per-dimension std of :attr:`PolicyStageConfig.cond_noise`: ``fraction`` x the median nearest-neighbour
    distance between the distinct ``conditions`` / sqrt(cond_dim) (an isotropic Gaussian's expected norm is
    ~ std x sqrt(dim)). 0 when ``fraction`` is 0 or fewer than two distinct conditions exist."""
    unique = np.unique(np.stack([np.asarray(c, np.float64).reshape(-1) for c in conditions]), axis=0) if conditions else np.zeros((0, 0))
    if fraction == 0.0 or len(unique) < 2 or unique.shape[1] == 0:
        return 0.0
    dist = np.linalg.norm(unique[:, None] - unique[None], axis=-1)
    np.fill_diagonal(dist, np.inf)
    return float(fraction * np.median(dist.min(axis=1)) / np.sqrt(unique.shape[1]))


def sampler_kwargs(cfg: DP3Config) -> dict[str, int]:
    """The :class:`SequenceSampler` settings of a policy config (horizon, observation steps and stride, actions)."""
    return {"horizon": cfg.horizon, "n_obs_steps": cfg.n_obs_steps, "n_action_steps": cfg.n_action_steps,
            "obs_stride": cfg.obs_stride}


class SequenceBatches:
    """Normalised training batches of whole sequences, gathered with one vectorised index per array.

    ``cloud`` (F, N, 3) [m], ``state`` (F, 7) and ``action`` (F, 7) already normalised, over all F frames;
    ``conditions``: episode -> (cond_dim,) condition (episodes without one are never sampled); ``tool`` (F, 3) [m]:
    each frame's tool point, for ``point_frame="base+tool"`` (:func:`t3dp_core.models.dp3.point_features`).
    """

    def __init__(self, *, episode_ends: np.ndarray, episodes: list[int], cloud: torch.Tensor, state: torch.Tensor, action: torch.Tensor,
                 conditions: dict[int, np.ndarray], sampler_kw: dict, tool: torch.Tensor | None = None) -> None:
        self.sampler = SequenceSampler(episode_ends, episodes=episodes, **sampler_kw)
        self.cloud, self.state, self.action, self.tool = cloud, state, action, tool
        width = next(iter(conditions.values())).size if conditions else 0
        self._cond = torch.zeros(len(episode_ends), width)
        for e, c in conditions.items():
            self._cond[e] = torch.from_numpy(np.asarray(c, np.float32))

    @classmethod
    def from_dataset(cls, dataset: DemoDataset, episodes: list[int], *, sampler_kw: dict, normalizer: MinMaxNormalizer,
                     conditions: dict[int, np.ndarray], point_frame: str = "base") -> SequenceBatches:
        state = dataset.array("state")
        tool = None if point_frame == "base" else torch.from_numpy(tool_position(state).astype(np.float32))
        return cls(episode_ends=dataset.episode_ends, episodes=episodes, cloud=torch.from_numpy(dataset.array("point_cloud")),
                   state=torch.from_numpy(normalizer.normalize("state", state)),
                   action=torch.from_numpy(normalizer.normalize("action", dataset.array("action"))),
                   conditions=conditions, sampler_kw=sampler_kw, tool=tool)

    def batch(self, which: np.ndarray, device: str) -> dict[str, torch.Tensor | None]:
        idx, eps = self.sampler.batch_indices(which)
        obs = torch.from_numpy(self.sampler.batch_obs_indices(which))
        idx, eps = torch.from_numpy(idx), torch.from_numpy(eps)
        points = self.cloud[obs]
        if self.tool is not None:  # point_frame "base+tool": the bundle's own point_features, on the precomputed tool points
            points = torch.from_numpy(point_features(points.numpy(), None, "base+tool", tool=self.tool[obs].numpy()))
        return {
            "point_cloud": points.to(device),
            "state": self.state[obs].to(device),
            "action": self.action[idx].to(device),
            "cond": self._cond[eps].to(device) if self._cond.shape[1] else None,
        }


def train_step(module: torch.nn.Module, batch: dict[str, torch.Tensor | None], *, optimizer: torch.optim.Optimizer, scheduler, ema,
               parameters: list[torch.nn.Parameter], precision: str, device: str) -> float:
    """One optimiser step of stage III: loss under ``precision`` autocast, backward, AdamW, schedule, EMA.

    ``module`` maps a batch to the loss (the policy's ``compute_loss``, possibly DDP-wrapped); returns the loss.
    """
    with autocast(precision, device=device):
        loss = module(batch)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    scheduler.step()
    ema.step(parameters)
    return float(loss.item())


class _LossModule(torch.nn.Module):
    """DDP calls forward: route it to compute_loss."""

    def __init__(self, policy: DP3Policy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, batch):  # type: ignore[override]
        return self.policy.compute_loss(batch)


def train_policy(*, dataset: DemoDataset, text: str | Path | None, out: str | Path, config: PolicyStageConfig, resume: bool = False,
                 progress: bool = True) -> StageResult:
    """Run stage III for ``config.variant`` (metric ``val_loss``: the EMA policy's loss on the validation batch, with
    the same noise every time; lower is better). ``best`` holds the best EMA weights; ``extra``: ``bundle`` (the
    deployable bundle of those), ``snapshots`` (the bundles of ``config.snapshot_steps``, in step order),
    ``variant``, ``fingerprint``, ``params``, ``precision``, the first/final training loss and the loss log's paths."""
    t0 = time.perf_counter()
    out = Path(out)
    tune_allocator()  # reusable heap blocks for the step's large activations (t3dp_core.runtime)
    ctx = distributed.setup(config.device)
    variant = get_variant(config.variant)
    if (variant.uses_text or variant.reads_spec) and text is None:
        raise ValueError(f"variant {variant.name!r} needs --text (a stage II checkpoint)")
    conditioner = TextConditioner.load(text) if text is not None else TextConditioner(variant, None)
    if conditioner.variant.name != variant.name:
        raise ValueError(f"text checkpoint {text} is variant {conditioner.variant.name!r}, not {variant.name!r}")
    if ctx.is_main:
        out.mkdir(parents=True, exist_ok=True)
        save_config(config, out / "config.yaml")
    seed_everything(config.seed)

    train_eps, val_eps = split_validation(dataset.episode_indices(split="train"), fraction=config.val_fraction, seed=config.seed)
    normalizer = MinMaxNormalizer.fit_dataset(dataset, keys=("state", "action"), episodes=train_eps,
                                              margins={"action": config.action_margin},
                                              min_ranges={"state": config.state_min_range} if config.state_min_range else None)
    conditions = {e: conditioner.embed(dataset.episodes[e].instruction) for e in train_eps + val_eps}
    overrides = {"cond_dim": conditioner.cond_dim}
    if config.down_dims:
        overrides["down_dims"] = tuple(config.down_dims)
    if config.obs_stride is not None:
        overrides["obs_stride"] = int(config.obs_stride)
    if config.point_frame is not None:
        overrides["point_frame"] = str(config.point_frame)
    if config.cond_standardize and conditioner.cond_dim > 0:
        overrides["cond_standardize"] = True
    cfg = make_config(config.preset, **overrides)
    sampler_kw = sampler_kwargs(cfg)
    train = SequenceBatches.from_dataset(dataset, train_eps, sampler_kw=sampler_kw, normalizer=normalizer, conditions=conditions,
                                         point_frame=cfg.point_frame)
    val = SequenceBatches.from_dataset(dataset, val_eps or train_eps, sampler_kw=sampler_kw, normalizer=normalizer, conditions=conditions,
                                       point_frame=cfg.point_frame)
    val_rng = np.random.default_rng(config.seed + 1)
    val_batch = val.batch(val_rng.choice(len(val.sampler), size=min(256, len(val.sampler)), replace=False), config.device)

    precision = resolve_precision(config.precision, device=config.device)
    policy = DP3Policy(cfg)
    if cfg.cond_standardize:
        policy.fit_condition_scale(torch.from_numpy(np.stack([conditions[e] for e in train_eps])))
    policy = policy.to(config.device)
    optimizer = build_optimizer(policy, config.optim)
    scheduler = build_lr_scheduler(optimizer, config.optim, total_steps=config.steps)
    ema = build_ema(policy, config.optim)
    ema_policy = copy.deepcopy(policy).eval()
    ddp = ctx.wrap(_LossModule(policy))
    per_rank = max(1, config.batch_size // ctx.world_size)
    parameters = list(policy.parameters())  # the EMA's list, made once (not per step)
    task = dataset.episodes[train_eps[0]].task
    period_s = dataset_control_period(dataset, train_eps + val_eps, configured=config.control_period_s)

    noise_std = condition_noise_std([conditions[e] for e in train_eps], config.cond_noise) if cfg.cond_dim > 0 else 0.0

    def step(rng: np.random.Generator) -> dict[str, float]:
        policy.train()
        batch = train.batch(rng.integers(len(train.sampler), size=per_rank), config.device)
        if noise_std > 0.0:  # torch's global RNG (seeded with the run, its state in the checkpoint; validation forks it)
            batch["cond"] = batch["cond"] + noise_std * torch.randn_like(batch["cond"])
        return {"train": train_step(ddp, batch, optimizer=optimizer, scheduler=scheduler, ema=ema, parameters=parameters,
                                    precision=precision, device=config.device)}

    def snapshot(at: int) -> None:
        ema.copy_to(ema_policy.parameters())
        write_bundle(out / "snapshots" / f"step{at}" / "bundle", conditioner=conditioner, policy=ema_policy, normalizer=normalizer,
                     task=task, control_period_s=period_s,
                     extra={"step": at, "train_episodes": len(train_eps), "seed": config.seed, "snapshot": True})

    def evaluate(_step: int, train_losses: Mapping[str, float]) -> Evaluation:
        ema.copy_to(ema_policy.parameters())
        cuda = [torch.device(config.device)] if torch.device(config.device).type == "cuda" else []
        # the same noise for every validation, on a forked RNG: training's noise sequence goes on undisturbed
        # (reseeding the global RNG here restarted the training's diffusion noise after every evaluation)
        with torch.no_grad(), torch.random.fork_rng(devices=cuda):
            torch.manual_seed(config.seed + 99)
            val_loss = float(ema_policy.compute_loss(val_batch))
        return Evaluation(metric=val_loss, row={"train": train_losses["train"], "val_ema": val_loss})

    def save_best(directory: Path, at: int, evaluation: Evaluation) -> None:
        save_checkpoint(directory, model=ema_policy, config=cfg, normalizer=normalizer,
                        extra={"step": at, "val_loss": evaluation.metric, "variant": variant.name, "fingerprint": conditioner.fingerprint})
        write_bundle(out / "bundle", conditioner=conditioner, policy=ema_policy, normalizer=normalizer, task=task,
                     control_period_s=period_s,
                     extra={"step": at, "val_loss": evaluation.metric, "train_episodes": len(train_eps), "seed": config.seed})

    def save_last(directory: Path, at: int, extra: dict) -> None:
        """Online weights, EMA shadow weights, optimiser and schedule: everything ``--resume`` needs."""
        save_checkpoint(directory, model=policy, config=policy.cfg, normalizer=normalizer, extra={"step": at})
        sd = ema.state_dict()
        save_file({f"shadow.{i}": t.detach().cpu().contiguous() for i, t in enumerate(sd.pop("shadow_params"))}, str(directory / "ema.safetensors"))
        save_trainer_state(directory, optimizer=optimizer, scheduler=scheduler, step=at, extra={**extra, "ema": sd})

    def load_last(directory: Path) -> tuple[int, dict]:
        _, tensors, _, _ = read_checkpoint(directory, DP3Config)
        load_weights(policy, tensors, where=str(directory))
        at, extra = load_trainer_state(directory, optimizer=optimizer, scheduler=scheduler)
        shadow = load_file(str(directory / "ema.safetensors"))
        ema.load_state_dict({**extra["ema"], "shadow_params": [shadow[f"shadow.{i}"] for i in range(len(shadow))]})
        return at, extra

    loop = LoopConfig(steps=config.steps, eval_every=config.eval_every, metric="val_loss", columns=("train", "val_ema"),
                      rng_seed=lambda start: [config.seed, ctx.rank, start], desc=f"stage III ({variant.name})",
                      plot_title=f"stage III: DP3 ({variant.name})", snapshot_steps=frozenset(config.snapshot_steps))
    outcome = run_loop(out=out, config=loop, hooks=StageHooks(step=step, evaluate=evaluate, save_best=save_best, save_last=save_last,
                                                              load_last=load_last, snapshot=snapshot), ctx=ctx, resume=resume, progress=progress)
    extra = {"variant": variant.name, "fingerprint": conditioner.fingerprint, "cond_noise_std": noise_std}
    if ctx.is_main:
        extra.update({"bundle": str(out / "bundle"), "params": sum(p.numel() for p in policy.parameters()), "precision": precision,
                      "snapshots": [str(out / "snapshots" / f"step{k}" / "bundle") for k in sorted(config.snapshot_steps)],
                      **outcome.log_summary()})
    return StageResult(stage="policy", best=out / "best", last=out / "last", metric=loop.metric, best_metric=outcome.best_metric,
                       best_step=outcome.best_step, steps=outcome.steps, seconds=time.perf_counter() - t0, rank=ctx.rank, extra=extra)
