"""Min-max normaliser to [-1, 1], fit on training data only, saved as safetensors + JSON beside checkpoints.

    norm = MinMaxNormalizer.fit({"state": states, "action": actions})
    x = norm.normalize("action", actions); actions == norm.unnormalize("action", x)
    norm.save("ckpt/normalizer.safetensors")

Dimensions whose training range is below ``eps`` (constant) map to 0 and unnormalise to their constant.
``margins`` widen a key's range by a fraction of it on each side, so that values at the edge of the training
range map inside [-1, 1] (a policy whose output is clipped to [-1, 1] can still reach a target just past the
training range): with margin m, the training range maps to [-1/(1+2m), 1/(1+2m)]. ``min_ranges`` widen a key's
dimensions whose range is narrower than a floor to that floor, around their midpoint: a joint the demonstrations
never moved (its range only the sensor's jitter) would otherwise map its jitter onto all of [-1, 1], and a policy
fed it reacts to noise (session 15: joint4's 3.5 mrad made a 0.36 mrad change move a chunk by 0.25 rad).
Works on numpy arrays and torch tensors (last axis = feature axis).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
from safetensors.numpy import load_file, save_file


class NormalizerError(ValueError):
    """A normaliser file or key is missing or inconsistent."""


class MinMaxNormalizer:
    def __init__(self, stats: dict[str, tuple[np.ndarray, np.ndarray]], *, eps: float = 1e-6) -> None:
        self.eps = float(eps)
        self.stats = {k: (np.asarray(lo, np.float32), np.asarray(hi, np.float32)) for k, (lo, hi) in stats.items()}
        for k, (lo, hi) in self.stats.items():
            if lo.shape != hi.shape or not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)) or np.any(hi < lo):
                raise NormalizerError(f"invalid range for {k!r}")

    @classmethod
    def fit(cls, data: dict[str, np.ndarray], *, eps: float = 1e-6, margins: dict[str, float] | None = None,
            min_ranges: dict[str, Any] | None = None) -> MinMaxNormalizer:
        """Per-feature min and max over all leading axes of each array (fit on training data only), each key's
        range widened by ``margins[key]`` times itself on both sides (default 0), then each feature's range
        widened around its midpoint to at least ``min_ranges[key]`` (a scalar or one value per feature, in the
        data's units; default none)."""
        margins = dict(margins or {})
        min_ranges = dict(min_ranges or {})
        unknown = sorted((set(margins) | set(min_ranges)) - set(data))
        if unknown:
            raise NormalizerError(f"margins or min_ranges for keys that are not fitted: {unknown} (fitted: {sorted(data)})")
        stats = {}
        for k, v in data.items():
            v = np.asarray(v, np.float32)
            flat = v.reshape(-1, v.shape[-1]) if v.ndim > 1 else v.reshape(-1, 1)
            if flat.shape[0] == 0:
                raise NormalizerError(f"cannot fit {k!r} on zero samples")
            m = float(margins.get(k, 0.0))
            if not (np.isfinite(m) and m >= 0):
                raise NormalizerError(f"margin for {k!r} must be a finite value >= 0, got {m}")
            lo, hi = flat.min(axis=0), flat.max(axis=0)
            lo, hi = lo - m * (hi - lo), hi + m * (hi - lo)
            if k in min_ranges:
                floor = np.broadcast_to(np.asarray(min_ranges[k], np.float32), lo.shape)
                if not (np.all(np.isfinite(floor)) and np.all(floor >= 0)):
                    raise NormalizerError(f"min_ranges for {k!r} must be finite values >= 0")
                mid, half = (lo + hi) / 2, np.maximum(hi - lo, floor) / 2
                lo, hi = mid - half, mid + half
            stats[k] = (lo, hi)
        return cls(stats, eps=eps)

    @classmethod
    def fit_dataset(cls, dataset: Any, *, keys: tuple[str, ...] = ("state", "action"), split: str = "train", episodes: list[int] | None = None,
                    margins: dict[str, float] | None = None, min_ranges: dict[str, Any] | None = None) -> MinMaxNormalizer:
        """Fit on the frames of ``dataset``'s ``split`` episodes (or the given episode indices) only."""
        chosen = dataset.episode_indices(split=split) if episodes is None else list(episodes)
        if not chosen:
            raise NormalizerError(f"no {split!r} episodes to fit the normaliser on")
        starts, ends = dataset.episode_starts, dataset.episode_ends
        frames = np.concatenate([np.arange(starts[i], ends[i]) for i in chosen])
        data = {k: dataset.array(k)[frames] for k in keys}
        return cls.fit({k: (v[:, None] if v.ndim == 1 else v) for k, v in data.items()}, margins=margins, min_ranges=min_ranges)

    def keys(self) -> list[str]:
        return list(self.stats)

    def _scale_offset(self, key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if key not in self.stats:
            raise NormalizerError(f"normaliser has no statistics for {key!r} (has {sorted(self.stats)})")
        lo, hi = self.stats[key]
        rng = hi - lo
        const = rng < self.eps
        scale = np.where(const, 0.0, 2.0 / np.where(const, 1.0, rng)).astype(np.float32)
        offset = np.where(const, 0.0, -1.0 - lo * scale).astype(np.float32)
        return scale, offset, const

    def normalize(self, key: str, x: Any) -> Any:
        scale, offset, _ = self._scale_offset(key)
        return x * _like(scale, x) + _like(offset, x)

    def unnormalize(self, key: str, x: Any) -> Any:
        scale, offset, const = self._scale_offset(key)
        lo = self.stats[key][0]
        inv = np.where(const, 0.0, 1.0 / np.where(const, 1.0, scale)).astype(np.float32)
        base = np.where(const, lo, -offset * inv).astype(np.float32)
        return x * _like(inv, x) + _like(base, x)

    def to_tensors(self) -> dict[str, np.ndarray]:
        out = {}
        for k, (lo, hi) in self.stats.items():
            out[f"{k}.min"] = lo
            out[f"{k}.max"] = hi
        return out

    def save(self, path: str | os.PathLike) -> Path:
        """Write ``path`` (safetensors) and ``path`` with suffix .json (keys, eps, shapes)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        save_file(self.to_tensors(), str(path), metadata={"format": "t3dp-minmax", "eps": repr(self.eps)})
        path.with_suffix(".json").write_text(
            json.dumps({"format": "t3dp-minmax", "eps": self.eps, "keys": {k: list(v[0].shape) for k, v in self.stats.items()}}, indent=2)
        )
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> MinMaxNormalizer:
        path = Path(path)
        if not path.is_file():
            raise NormalizerError(f"normaliser file not found: {path}")
        try:
            tensors = load_file(str(path))
            meta_path = path.with_suffix(".json")
            eps = json.loads(meta_path.read_text())["eps"] if meta_path.is_file() else 1e-6
        except Exception as exc:  # safetensors raises its own error types for damaged files
            raise NormalizerError(f"{path}: not a readable normaliser ({type(exc).__name__}: {exc})") from None
        keys = sorted({k.rsplit(".", 1)[0] for k in tensors})
        missing = [k for k in keys if f"{k}.min" not in tensors or f"{k}.max" not in tensors]
        if missing:
            raise NormalizerError(f"{path}: missing min/max for {missing}")
        return cls({k: (tensors[f"{k}.min"], tensors[f"{k}.max"]) for k in keys}, eps=eps)


def _like(a: np.ndarray, x: Any) -> Any:
    """``a`` as the same array type / device / dtype as ``x``."""
    if hasattr(x, "device") and hasattr(x, "dtype") and not isinstance(x, np.ndarray):
        import torch

        return torch.as_tensor(a, dtype=x.dtype, device=x.device)
    return a.astype(np.asarray(x).dtype if np.asarray(x).dtype.kind == "f" else np.float32, copy=False)
