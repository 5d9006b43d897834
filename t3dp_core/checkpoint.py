"""Checkpoints: safetensors weights + a JSON config (+ the normaliser), never pickle.

    save_checkpoint("runs/policy/best", model=policy, config=cfg, normalizer=norm, extra={"step": 1200})
    cfg, tensors, norm, extra = read_checkpoint("runs/policy/best", DP3Config)
    load_weights(policy, tensors)   # a tensor of another shape: CheckpointError naming the field

Layout of a checkpoint folder: ``model.safetensors``, ``config.json`` ({"class": ..., "config": {...},
"extra": {...}}), and optionally ``normalizer.safetensors`` + ``normalizer.json``.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, TypeVar

import torch
from safetensors.torch import load_file, save_file

from t3dp_core.config import config_to_dict, load_config
from t3dp_core.data.normalizer import MinMaxNormalizer

T = TypeVar("T")

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
NORMALIZER_FILE = "normalizer.safetensors"


class CheckpointError(ValueError):
    """A checkpoint is missing, incomplete, or does not fit the model it is loaded into."""


def save_checkpoint(
    directory: str | os.PathLike,
    *,
    model: torch.nn.Module | dict[str, torch.Tensor],
    config: Any,
    normalizer: MinMaxNormalizer | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write ``model``'s state (or a flat tensor dict) and ``config`` (a dataclass) to ``directory``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tensors = model.state_dict() if isinstance(model, torch.nn.Module) else model
    tensors = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}
    tmp = directory / (WEIGHTS_FILE + ".tmp")
    save_file(tensors, str(tmp), metadata={"format": "t3dp"})
    os.replace(tmp, directory / WEIGHTS_FILE)
    payload = {
        "class": type(config).__name__,
        "config": config_to_dict(config) if dataclasses.is_dataclass(config) else dict(config),
        "extra": extra or {},
    }
    (directory / CONFIG_FILE).write_text(json.dumps(payload, indent=2))
    if normalizer is not None:
        normalizer.save(directory / NORMALIZER_FILE)
    return directory


def read_checkpoint(directory: str | os.PathLike, config_cls: type[T]) -> tuple[T, dict[str, torch.Tensor], MinMaxNormalizer | None, dict[str, Any]]:
    """Read a checkpoint folder; the config is rebuilt as ``config_cls`` with strict type checks."""
    directory = Path(directory)
    for name in (WEIGHTS_FILE, CONFIG_FILE):
        if not (directory / name).is_file():
            raise CheckpointError(f"{directory}: missing {name}")
    payload = read_json(directory / CONFIG_FILE, what="checkpoint config")
    if payload.get("class") != config_cls.__name__:
        raise CheckpointError(f"{directory}: holds a {payload.get('class')} config, expected {config_cls.__name__}")
    config = load_config(config_cls, payload["config"])
    tensors = read_safetensors(directory / WEIGHTS_FILE)
    norm_path = directory / NORMALIZER_FILE
    normalizer = MinMaxNormalizer.load(norm_path) if norm_path.is_file() else None
    return config, tensors, normalizer, payload.get("extra", {})


def read_safetensors(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """The tensors of a ``.safetensors`` file; a missing, truncated or garbage file is one
    :class:`CheckpointError` naming the file (not the library's traceback)."""
    from safetensors import SafetensorError

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: missing")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: not a readable safetensors file ({type(exc).__name__}: {exc}); "
                              "the file is damaged or truncated: copy it again or retrain") from None


def read_json(path: str | os.PathLike, *, what: str = "file") -> dict:
    """A JSON object from ``path``; a missing file, a syntax error or a non-object is one :class:`CheckpointError`."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{path}: missing ({what})") from None
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: not valid JSON ({what}): {exc}") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: expected a JSON object ({what}), got {type(data).__name__}")
    return data


def load_weights(module: torch.nn.Module, tensors: dict[str, torch.Tensor], *, strict: bool = True, where: str = "checkpoint") -> None:
    """Load ``tensors`` into ``module``; a shape mismatch or a missing/unexpected tensor names the field."""
    own = module.state_dict()
    for name, value in sorted(tensors.items(), key=lambda kv: list(own).index(kv[0]) if kv[0] in own else len(own)):
        if name in own and tuple(own[name].shape) != tuple(value.shape):
            raise CheckpointError(
                f"{where}: tensor '{name}' has shape {tuple(value.shape)} but the model expects {tuple(own[name].shape)} "
                "(was the checkpoint made with another config?)"
            )
    if strict:
        missing = sorted(set(own) - set(tensors))
        unexpected = sorted(set(tensors) - set(own))
        if missing or unexpected:
            raise CheckpointError(f"{where}: missing tensors {missing[:5]}{'...' if len(missing) > 5 else ''}, unexpected {unexpected[:5]}")
    module.load_state_dict(tensors, strict=strict)
