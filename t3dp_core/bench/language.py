"""Language benchmark: one instruction through the text encoder (tokenise + encode + project + pool).

    t3dp bench language --json
"""

from __future__ import annotations

import numpy as np
import torch

from t3dp_core.bench.preprocess import percentiles_ms, time_calls

#: Issue "Speed where users feel it": a new instruction's embedding on one core (a repeated one is cached by the
#: language node, ~0 ms).
TARGET_P50_MS = 10.0
INSTRUCTION = "Pick up the pill bottle and place it at x 31 cm, y -4 cm."


def bench_language(*, model: str = "minilm", iters: int = 100, threads: int = 1, lora: bool = True) -> dict:
    from t3dp_core.models.text_encoder import TextEncoder, TextEncoderConfig

    torch.set_num_threads(threads)
    enc = TextEncoder.from_config(TextEncoderConfig(model=model))
    if lora:
        enc.add_lora()  # the deployed (aligned) encoder carries LoRA adapters, merged for inference
        enc.merge_lora()
    rng = np.random.default_rng(0)
    texts = [f"Pick up the pill bottle and place it at x {rng.integers(20, 41)} cm, y {rng.integers(-18, 19)} cm." for _ in range(iters + 5)]
    times = time_calls(lambda i: enc.embed([texts[i]]), iters, warmup=5)
    return {
        "benchmark": "language",
        **percentiles_ms(times),
        "iters": iters,
        "threads": threads,
        "model": model,
        "lora": lora,
        "embedding_dim": int(enc.embed([INSTRUCTION]).shape[-1]),
        "fingerprint": enc.fingerprint(),
        "target_p50_ms": TARGET_P50_MS,
        "meets_target": bool(percentiles_ms(times)["p50_ms"] <= TARGET_P50_MS),
    }
