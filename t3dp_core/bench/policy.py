"""Latency of one policy inference (a full ``num_inference_steps`` DDIM sample on batch 1): the optimised
path the robot runs against DP3's plain one, in the same run.

    >>> from t3dp_core.bench.policy import bench_policy
    >>> bench_policy(preset="cpu", iters=20)  # doctest: +SKIP
    {'preset': 'cpu', 'p50_ms': ..., 'baseline_p50_ms': ..., 'speedup': ..., ...}

* **baseline**: :func:`t3dp_core.models.inference.sample_reference`, DP3's loop as the official code runs it
  (eager modules, FiLM linears inside every step), fp32.
* **optimised**: :meth:`DP3Policy.sample` with the denoiser ``PolicyBundle.predict`` uses by default
  (FiLM for all steps in one batched pass, the step in ONNX Runtime; see :mod:`t3dp_core.models.inference`),
  fp32. ``traced_p50_ms``: the same with the step as a TorchScript trace (the default before session 20).

The three alternate call by call (so load on the machine hits them alike) on the same inputs and noise; the
largest difference of the optimised path's actions from the baseline's (normalised units, [-1, 1]) is reported
as ``max_abs_diff``. The network
is randomly initialised (latency does not depend on the weights); the point cloud has the preset's
``num_points`` points. Timing runs under ``torch.inference_mode`` with ``torch.set_num_threads(threads)``
(restored afterwards) on the CPU.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from t3dp_core.models.dp3 import DP3Policy, make_config
from t3dp_core.models.inference import DEFAULT_BACKEND, TracedDenoiser, make_denoiser, sample_reference

__all__ = ["bench_policy"]


def bench_policy(*, preset: str, iters: int = 50, warmup: int = 3, threads: int = 1, cond_dim: int = 256) -> dict[str, Any]:
    """Time the optimised and the baseline sample (batch 1, all DDIM steps) of a preset of
    :data:`t3dp_core.models.dp3.PRESETS`, alternating.

    Returns a dict: preset; p50_ms / p99_ms / mean_ms of the optimised path and baseline_p50_ms /
    baseline_p99_ms of the baseline [ms per full sample call]; speedup (baseline p50 / optimised p50);
    max_abs_diff of their actions; traced_p50_ms (the TorchScript trace's p50); trace_s (the optimised path's
    one-off cost [s], its export, paid on the first chunk); matmul_convs (of the trace); params (parameter count); threads, horizon, inference_steps, iters.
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
        point_cloud = torch.rand(1, cfg.n_obs_steps, cfg.num_points, cfg.point_channels, generator=gen) - 0.5
        state = torch.rand(1, cfg.n_obs_steps, cfg.state_dim, generator=gen) * 2 - 1
        cond = torch.randn(1, cfg.cond_dim, generator=gen) if cfg.cond_dim > 0 else None
        denoiser = make_denoiser(policy.model, DEFAULT_BACKEND)
        traced = TracedDenoiser(policy.model)
        fast_ms: list[float] = []
        traced_ms: list[float] = []
        base_ms: list[float] = []
        max_diff = 0.0
        with torch.inference_mode():
            t0 = time.perf_counter()
            policy.sample(point_cloud, state, cond, generator=torch.Generator().manual_seed(0), denoiser=denoiser)
            trace_s = time.perf_counter() - t0
            policy.sample(point_cloud, state, cond, generator=torch.Generator().manual_seed(0), denoiser=traced)
            for i in range(warmup + iters):
                t0 = time.perf_counter()
                fast = policy.sample(point_cloud, state, cond, generator=torch.Generator().manual_seed(i), denoiser=denoiser)
                t1 = time.perf_counter()
                policy.sample(point_cloud, state, cond, generator=torch.Generator().manual_seed(i), denoiser=traced)
                t2 = time.perf_counter()
                base = sample_reference(policy, point_cloud, state, cond, generator=torch.Generator().manual_seed(i))
                t3 = time.perf_counter()
                if i >= warmup:
                    fast_ms.append((t1 - t0) * 1e3)
                    traced_ms.append((t2 - t1) * 1e3)
                    base_ms.append((t3 - t2) * 1e3)
                max_diff = max(max_diff, float((fast - base).abs().max()))
    finally:
        torch.set_num_threads(prev_threads)

    fast_arr, base_arr = np.asarray(fast_ms), np.asarray(base_ms)
    p50, base_p50 = float(np.percentile(fast_arr, 50)), float(np.percentile(base_arr, 50))
    return {
        "preset": preset,
        "p50_ms": p50,
        "p99_ms": float(np.percentile(fast_arr, 99)),
        "mean_ms": float(fast_arr.mean()),
        "traced_p50_ms": float(np.percentile(traced_ms, 50)),
        "baseline_p50_ms": base_p50,
        "baseline_p99_ms": float(np.percentile(base_arr, 99)),
        "speedup": base_p50 / p50,
        "max_abs_diff": max_diff,
        "trace_s": trace_s,
        "inference": DEFAULT_BACKEND,
        "matmul_convs": traced.matmul_convs,
        "params": int(sum(p.numel() for p in policy.parameters())),
        "threads": threads,
        "horizon": cfg.horizon,
        "inference_steps": cfg.num_inference_steps,
        "iters": iters,
    }
