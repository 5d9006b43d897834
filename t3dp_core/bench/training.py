"""Stage III (and stage I) training throughput: today's optimised step against the plain one, in the same run.

    t3dp bench train --json          # {"samples_per_s", "baseline_samples_per_s", "speedup", "precision", ...,
                                     #  "stage1": {"windows_per_s", "baseline_windows_per_s", "speedup", ...}}

Both paths train the same network (preset widths, cond_dim 256) on the same synthetic sequences (random
clouds of ``num_points`` points in a 0.4 m cube, 20 episodes of 150 frames). The speed depends on the values
only through the number of points that win a channel of the point encoder's max-pool (the optimised backward
runs over those): up to ~70 of 512 per cloud on these random clouds, 35-50 on move_pill_bottle's camera clouds
at initialisation and after training, so the figure is not flattered by the synthetic data.

* **baseline** - the step as it was: fp32 eager, batch 32, the batch gathered sample by sample in Python,
  the EMA updated parameter by parameter, AdamW as a loop over the parameters, the point encoder's max-pool
  backpropagated through every point;
* **optimised** - :func:`t3dp_core.training.policy.train_step` as ``train_policy`` runs it: the precision
  ``auto`` resolves to (bf16 autocast only where the CPU computes bf16 natively, see
  :mod:`t3dp_core.precision`), one vectorised gather per batch, the fused (``foreach``) EMA, the fused AdamW,
  the point encoder's backward over each cloud's winning points only (:mod:`t3dp_core.models.pointpool`: the
  same gradients), at ``batch_size``; and the process runs with :func:`t3dp_core.runtime.tune_allocator`.

``stage1``: stage I's step (the default behaviour encoder and reward decoder, 16 windows of 8 frames and a query
each), baseline the dense point backward and the AdamW loop, optimised the winning points and the fused AdamW.

The two alternate in rounds (baseline block, optimised block, ...), each block in a fresh process, so that drift
in the machine's speed hits both; each figure is the median over rounds of samples per second. Threads: ``torch.set_num_threads(threads)``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from typing import Any

import numpy as np
import torch

from t3dp_core.models.dp3 import DP3PointEncoder, DP3Policy, PolicyTrainConfig, build_ema, build_lr_scheduler, build_optimizer, make_config
from t3dp_core.precision import cpu_bf16_native, resolve_precision
from t3dp_core.runtime import tune_allocator
from t3dp_core.training.budgets import get_budget
from t3dp_core.training.policy import SequenceBatches, sampler_kwargs, train_step

__all__ = ["bench_train"]

BASELINE_BATCH = 32
#: Stage I's settings the stage I block trains with (batch 16 windows of 8 frames, its learning rate): the recipe's.
STAGE1 = get_budget("recipe").behavior


def _synthetic(cfg, *, episodes: int = 20, frames: int = 150, seed: int = 0) -> SequenceBatches:
    g = torch.Generator().manual_seed(seed)
    n = episodes * frames
    return SequenceBatches(
        episode_ends=np.arange(1, episodes + 1) * frames, episodes=list(range(episodes)),
        cloud=torch.rand(n, cfg.num_points, 3, generator=g) * 0.4, state=torch.rand(n, cfg.state_dim, generator=g) * 2 - 1,
        action=torch.rand(n, cfg.action_dim, generator=g) * 2 - 1,
        conditions={e: np.random.default_rng(e).standard_normal(cfg.cond_dim).astype(np.float32) for e in range(episodes)},
        sampler_kw=sampler_kwargs(cfg))


def _loop_batch(data: SequenceBatches, which: np.ndarray) -> dict[str, torch.Tensor]:
    """The gather as stage III did it before: one sampler call per sample."""
    idx = torch.from_numpy(np.stack([data.sampler.indices(int(i)) for i in which]))
    eps = [data.sampler.episode_of(int(i)) for i in which]
    obs = torch.from_numpy(np.stack([data.sampler.obs_indices(int(i)) for i in which]))
    return {"point_cloud": data.cloud[obs], "state": data.state[obs], "action": data.action[idx],
            "cond": torch.stack([data._cond[e] for e in eps])}


def _prepare(model: torch.nn.Module, *, path: str, threads: int) -> torch.nn.Module:
    """One block's process settings and ``model`` in training mode with its point encoders' backward of ``path``
    (the optimised path: winning points and :func:`tune_allocator`; the baseline: every point, glibc defaults)."""
    from t3dp_core.models.behavior import PointNetEncoder

    if path == "optimised":
        tune_allocator()
    torch.set_num_threads(threads)
    for module in model.modules():
        if isinstance(module, (DP3PointEncoder, PointNetEncoder)):
            module.sparse_backward = path == "optimised"
    return model.train()


def _measure(*, path: str, preset: str, batch_size: int, steps: int, warmup: int, threads: int, precision: str, seed: int) -> float:
    """Samples per second of one path in this process (run in a fresh child per block by :func:`bench_train`)."""
    torch.manual_seed(seed)
    cfg = make_config(preset, cond_dim=256)
    data = _synthetic(cfg)
    rng = np.random.default_rng(seed)
    optim_cfg = PolicyTrainConfig()
    policy = _prepare(DP3Policy(cfg), path=path, threads=threads)
    optimizer = build_optimizer(policy, optim_cfg, fused=path == "optimised")
    scheduler = build_lr_scheduler(optimizer, optim_cfg, total_steps=10**6)
    ema = build_ema(policy, optim_cfg)
    ema.foreach = path == "optimised"
    batch, prec = (BASELINE_BATCH, "fp32") if path == "baseline" else (batch_size, resolve_precision(precision))
    gather = (lambda w: _loop_batch(data, w)) if path == "baseline" else (lambda w: data.batch(w, "cpu"))
    params = list(policy.parameters())
    for i in range(warmup + steps):
        if i == warmup:
            t0 = time.perf_counter()
        train_step(policy.compute_loss, gather(rng.integers(len(data.sampler), size=batch)), optimizer=optimizer,
                   scheduler=scheduler, ema=ema, parameters=params, precision=prec, device="cpu")
    return steps * batch / (time.perf_counter() - t0)


def _measure_behavior(*, path: str, steps: int, warmup: int, threads: int, seed: int) -> float:
    """Windows per second of one stage I step: the default encoder and decoder at :data:`STAGE1`'s batch, window
    and optimiser settings."""
    from t3dp_core.models.behavior import BehaviorModel

    torch.manual_seed(seed)
    model = _prepare(BehaviorModel(), path=path, threads=threads)
    optimizer = torch.optim.AdamW(model.parameters(), lr=STAGE1.lr, weight_decay=STAGE1.weight_decay, fused=path == "optimised")
    cfg, g = model.encoder.config, torch.Generator().manual_seed(seed)

    def batch() -> dict[str, torch.Tensor]:
        b, w = STAGE1.batch_size, STAGE1.window
        return {"window_point_cloud": torch.rand(b, w, cfg.num_points, 3, generator=g) * 0.4,
                "window_state": torch.rand(b, w, cfg.state_dim, generator=g), "window_action": torch.rand(b, w, cfg.action_dim, generator=g),
                "window_reward": torch.rand(b, w, generator=g), "query_point_cloud": torch.rand(b, cfg.num_points, 3, generator=g) * 0.4,
                "query_state": torch.rand(b, cfg.state_dim, generator=g), "query_action": torch.rand(b, cfg.action_dim, generator=g),
                "query_reward": torch.rand(b, generator=g)}

    for i in range(warmup + steps):
        if i == warmup:
            t0 = time.perf_counter()
        loss = model(batch())
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    return steps * STAGE1.batch_size / (time.perf_counter() - t0)


def _block(kw: dict[str, Any], *, threads: int) -> float:
    """The rate one timed block prints, run in a fresh process (see :func:`bench_train`)."""
    out = subprocess.run([sys.executable, "-m", "t3dp_core.bench.training", json.dumps(kw)], check=True,
                         capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": str(threads)})
    return float(out.stdout.strip().splitlines()[-1])


def bench_train(*, preset: str = "cpu", batch_size: int = 32, steps: int = 10, rounds: int = 3, warmup: int = 2,
                threads: int = 1, precision: str = "auto") -> dict[str, Any]:
    """Samples per second of the baseline and optimised stage III steps (see the module docstring).

    Each block runs in a fresh Python process, so the baseline sees the default allocator and the optimised
    path its :func:`t3dp_core.runtime.tune_allocator` settings.
    """
    if steps < 1 or rounds < 1 or warmup < 0 or threads < 1 or batch_size < 1:
        raise ValueError("bench_train: steps, rounds, threads and batch_size must be >= 1 and warmup >= 0")
    resolved = resolve_precision(precision)
    rates: dict[str, list[float]] = {"baseline": [], "optimised": []}
    stage1: dict[str, list[float]] = {"baseline": [], "optimised": []}
    for r in range(rounds):
        for path in rates:
            common = {"path": path, "steps": steps, "warmup": warmup, "threads": threads, "seed": r}
            rates[path].append(_block({**common, "preset": preset, "batch_size": batch_size, "precision": precision},
                                      threads=threads))
            stage1[path].append(_block({**common, "stage": "behavior"}, threads=threads))
    base, opt = float(np.median(rates["baseline"])), float(np.median(rates["optimised"]))
    base1, opt1 = float(np.median(stage1["baseline"])), float(np.median(stage1["optimised"]))
    cfg = make_config(preset, cond_dim=256)
    return {
        "preset": preset,
        "params": int(sum(p.numel() for p in DP3Policy(cfg).parameters())),
        "baseline_samples_per_s": round(base, 1),
        "baseline": {"precision": "fp32", "batch_size": BASELINE_BATCH, "gather": "per-sample loop", "ema": "per-parameter",
                     "allocator": "glibc defaults", "adamw": "loop", "point_backward": "every point"},
        "samples_per_s": round(opt, 1),
        "optimised": {"precision": resolved, "batch_size": batch_size, "gather": "vectorised", "ema": "foreach",
                      "allocator": "tune_allocator", "adamw": "fused", "point_backward": "winning points"},
        "speedup": round(opt / base, 3),
        "bf16_native": cpu_bf16_native(),
        "threads": threads,
        "steps_per_block": steps,
        "rounds": rounds,
        "rates": {k: [round(v, 1) for v in vs] for k, vs in rates.items()},
        "stage1": {"batch_size": STAGE1.batch_size, "baseline_windows_per_s": round(base1, 1), "windows_per_s": round(opt1, 1),
                   "speedup": round(opt1 / base1, 3), "rates": {k: [round(v, 1) for v in vs] for k, vs in stage1.items()}},
    }


if __name__ == "__main__":  # one timed block (see bench_train)
    _kw = json.loads(sys.argv[1])
    print(_measure_behavior(**_kw) if _kw.pop("stage", "policy") == "behavior" else _measure(**_kw))
