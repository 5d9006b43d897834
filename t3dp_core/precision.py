"""Numeric precision of the compute-heavy paths (stage III training; later, inference), chosen per CPU.

    precision = resolve_precision("auto")     # "bf16" where the CPU has bf16 arithmetic, else "fp32"
    with autocast(precision, device="cpu"): loss = policy.compute_loss(batch)

bf16 autocast only pays where the CPU executes bf16 natively: AMX tiles (Sapphire Rapids and later) or
AVX512-BF16 (Cooper Lake and later). Elsewhere oneDNN emulates it and it is *slower* than fp32 (measured on an
AVX-512 Xeon without either: 31 vs 50 samples/s for stage III), so ``auto`` picks fp32 there. On CUDA, ``auto``
picks bf16 where the GPU supports it. Parameters, optimiser state and the loss stay fp32 in every case.
"""

from __future__ import annotations

import contextlib
from typing import Literal

import torch

Precision = Literal["auto", "fp32", "bf16"]
PRECISIONS: tuple[str, ...] = ("auto", "fp32", "bf16")


def cpu_bf16_native() -> bool:
    """True when this CPU executes bf16 matrix arithmetic natively (AMX tiles or AVX512-BF16)."""
    probes = (getattr(torch.cpu, "_is_amx_tile_supported", None), getattr(torch.cpu, "_is_avx512_bf16_supported", None))
    if any(p is not None for p in probes):
        return any(bool(p()) for p in probes if p is not None)
    try:  # older torch without the probes: the kernel's CPU flags
        flags = open("/proc/cpuinfo").read()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_precision(precision: str, *, device: str = "cpu") -> Literal["fp32", "bf16"]:
    """``auto`` -> ``bf16`` where the device computes it natively, else ``fp32``; ``fp32``/``bf16`` as given."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision != "auto":
        return precision  # type: ignore[return-value]
    if str(device).startswith("cuda"):
        return "bf16" if torch.cuda.is_available() and torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if cpu_bf16_native() else "fp32"


def autocast(precision: Literal["fp32", "bf16"], *, device: str = "cpu") -> contextlib.AbstractContextManager:
    """bf16 autocast on ``device`` for ``bf16``; a no-op context for ``fp32``."""
    if precision == "bf16":
        return torch.autocast(device_type="cuda" if str(device).startswith("cuda") else "cpu", dtype=torch.bfloat16)
    if precision != "fp32":
        raise ValueError(f"autocast: precision must be fp32 or bf16 (resolve 'auto' first), got {precision!r}")
    return contextlib.nullcontext()
