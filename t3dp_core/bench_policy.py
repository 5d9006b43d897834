"""Latency of one policy inference: a full ``num_inference_steps`` DDIM ``sample`` call on batch 1.

    >>> from t3dp_core.bench_policy import bench_policy
    >>> bench_policy(preset="cpu", iters=20)  # doctest: +SKIP
    {'preset': 'cpu', 'p50_ms': ..., ...}

The network is randomly initialised (latency does not depend on the weights); inputs are random, the point
cloud has the preset's ``num_points`` points. Timing runs under ``torch.inference_mode`` with
``torch.set_num_threads(threads)`` (restored afterwards) on the CPU.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from t3dp_core.models.dp3 import DP3Policy, make_config

__all__ = ["bench_policy"]


def bench_policy(*, preset: str, iters: int = 50, warmup: int = 5, threads: int = 1, cond_dim: int = 256) -> dict[str, Any]:
    """Time ``DP3Policy.sample`` (batch 1, all DDIM steps) for a preset of :data:`t3dp_core.models.dp3.PRESETS`.

    Returns a dict: preset, p50_ms / p99_ms / mean_ms [ms per full sample call], params (parameter count),
    threads, horizon, inference_steps, iters.
    """
    if iters < 1:
        raise ValueError(f"bench_policy: iters must be >= 1, got {iters}")
    if warmup < 0:
        raise ValueError(f"bench_policy: warmup must be >= 0, got {warmup}")
    if threads < 1:
        raise ValueError(f"bench_policy: threads must be >= 1, got {threads}")
    cfg = make_config(preset, cond_dim=cond_dim)

    prev_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        torch.manual_seed(0)
        policy = DP3Policy(cfg).eval()
        gen = torch.Generator().manual_seed(0)
        point_cloud = torch.rand(1, cfg.n_obs_steps, cfg.num_points, 3, generator=gen) - 0.5
        state = torch.rand(1, cfg.n_obs_steps, cfg.state_dim, generator=gen) * 2 - 1
        cond = torch.randn(1, cfg.cond_dim, generator=gen) if cfg.cond_dim > 0 else None
        times_ms: list[float] = []
        with torch.inference_mode():
            for i in range(warmup + iters):
                sample_gen = torch.Generator().manual_seed(i)
                t0 = time.perf_counter()
                policy.sample(point_cloud, state, cond, generator=sample_gen)
                dt = (time.perf_counter() - t0) * 1e3
                if i >= warmup:
                    times_ms.append(dt)
    finally:
        torch.set_num_threads(prev_threads)

    arr = np.asarray(times_ms)
    return {
        "preset": preset,
        "p50_ms": float(np.percentile(arr, 50)),
        "p99_ms": float(np.percentile(arr, 99)),
        "mean_ms": float(arr.mean()),
        "params": int(sum(p.numel() for p in policy.parameters())),
        "threads": threads,
        "horizon": cfg.horizon,
        "inference_steps": cfg.num_inference_steps,
        "iters": iters,
    }
