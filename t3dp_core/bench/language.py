"""Language benchmark: one new instruction through the text encoder (tokenise + encode + project + pool).

    t3dp bench language --json

The deployed path (``TextEncoder.inference``'s default: ``onnx``, the transformer in ONNX Runtime, where it is
installed), the TorchScript trace (``traced_p50_ms``) and the plain eager forward (``baseline_p50_ms``)
alternate call by call on the same instructions, so load on the machine hits them alike; ``speedup`` is the
eager p50 over the deployed one, ``max_abs_diff`` the largest difference between their embeddings. With
``onnx`` deployed, ``onnx_encode_p50_ms`` is the same ONNX Runtime forward reached through ``TextEncoder.encode``
(the batch tokenizer and torch's masked pooling, the deployed path before session 20), alternating with the rest.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from t3dp_core.bench.preprocess import percentiles_ms

#: Issue "Speed where users feel it": a new instruction's embedding on one core (a repeated one is cached by the
#: language node, ~0 ms).
TARGET_P50_MS = 10.0
INSTRUCTION = "Pick up the pill bottle and place it at x 31 cm, y -4 cm."
#: The ONNX Runtime forward reached through ``TextEncoder.encode`` (batch tokenizer, torch pooling).
ONNX_ENCODE = "onnx_encode"


def bench_language(*, model: str = "minilm", iters: int = 300, threads: int = 1, lora: bool = True) -> dict:
    from t3dp_core.models.text_encoder import TextEncoder, TextEncoderConfig, default_text_inference

    torch.set_num_threads(threads)
    enc = TextEncoder.from_config(TextEncoderConfig(model=model))
    deployed = default_text_inference()
    if lora:
        enc.add_lora()  # the deployed (aligned) encoder carries LoRA adapters, merged for inference
        enc.merge_lora()
    rng = np.random.default_rng(0)
    texts = [f"Pick up the pill bottle and place it at x {rng.integers(20, 41)} cm, y {rng.integers(-18, 19)} cm." for _ in range(iters + 5)]
    def timed(backend: str, text: str) -> tuple[float, torch.Tensor]:
        if backend == ONNX_ENCODE:
            enc.inference = "onnx"
            t0 = time.perf_counter()
            with torch.inference_mode():
                emb = enc.encode([text]).pooled_proj
            return time.perf_counter() - t0, emb
        enc.inference = backend
        t0 = time.perf_counter()
        emb = enc.embed([text])
        return time.perf_counter() - t0, emb

    backends = tuple(dict.fromkeys((deployed, "traced", *((ONNX_ENCODE,) if deployed == "onnx" else ()), "eager")))
    prepare_s = {}
    for backend in backends[:-1]:  # eager has nothing to prepare
        t0 = time.perf_counter()
        timed(backend, INSTRUCTION)  # exports (onnx) or records the trace (once per encoder)
        prepare_s[backend] = round(time.perf_counter() - t0, 3)
    times: dict[str, list[float]] = {b: [] for b in backends}
    diff = 0.0
    for i in range(-5, iters):  # 5 untimed calls of each first
        order = backends if i % 2 == 0 else backends[::-1]
        runs = {backend: timed(backend, texts[i + 5]) for backend in order}
        diff = max(diff, float((runs[deployed][1] - runs["eager"][1]).abs().max()))
        if i >= 0:
            for backend, (dt, _) in runs.items():
                times[backend].append(dt)
    fast, eager = percentiles_ms(times[deployed]), percentiles_ms(times["eager"])
    return {
        "benchmark": "language",
        "inference": deployed,
        **fast,
        "traced_p50_ms": percentiles_ms(times["traced"])["p50_ms"],
        "onnx_encode_p50_ms": percentiles_ms(times[ONNX_ENCODE])["p50_ms"] if ONNX_ENCODE in times else None,
        "baseline_p50_ms": eager["p50_ms"],
        "baseline_p99_ms": eager["p99_ms"],
        "speedup": round(eager["p50_ms"] / fast["p50_ms"], 3),
        "max_abs_diff": diff,
        "prepare_s": prepare_s,
        "iters": iters,
        "threads": threads,
        "model": model,
        "lora": lora,
        "embedding_dim": int(enc.embed([INSTRUCTION]).shape[-1]),
        "fingerprint": enc.fingerprint(),
        "target_p50_ms": TARGET_P50_MS,
        "meets_target": bool(fast["p50_ms"] <= TARGET_P50_MS),
    }
