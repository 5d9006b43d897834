"""Checkpoints are safetensors + JSON, round-trip exactly, and refuse models of other shapes by name."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch

from t3dp_core.checkpoint import CheckpointError, load_weights, read_checkpoint, save_checkpoint
from t3dp_core.data import MinMaxNormalizer


@dataclass
class TinyConfig:
    width: int = 4
    name: str = "tiny"


def tiny(width: int) -> torch.nn.Module:
    return torch.nn.Sequential(torch.nn.Linear(3, width), torch.nn.ReLU(), torch.nn.Linear(width, 2))


def test_round_trip_with_normalizer(tmp_path):
    model = tiny(4)
    norm = MinMaxNormalizer.fit({"action": np.arange(14, dtype=np.float32).reshape(2, 7)})
    save_checkpoint(tmp_path / "ck", model=model, config=TinyConfig(), normalizer=norm, extra={"step": 7})
    assert not list((tmp_path / "ck").glob("*.pt")) and not list((tmp_path / "ck").glob("*.pkl"))
    cfg, tensors, norm2, extra = read_checkpoint(tmp_path / "ck", TinyConfig)
    fresh = tiny(cfg.width)
    load_weights(fresh, tensors)
    x = torch.randn(5, 3)
    torch.testing.assert_close(fresh(x), model(x))
    assert extra == {"step": 7} and norm2.stats["action"][1].tolist() == list(range(7, 14))


def test_shape_mismatch_names_the_tensor(tmp_path):
    save_checkpoint(tmp_path / "ck", model=tiny(4), config=TinyConfig())
    _, tensors, _, _ = read_checkpoint(tmp_path / "ck", TinyConfig)
    with pytest.raises(CheckpointError, match=r"tensor '0.weight' has shape \(4, 3\) but the model expects \(8, 3\)"):
        load_weights(tiny(8), tensors)


def test_wrong_config_class_and_missing_files(tmp_path):
    @dataclass
    class Other:
        width: int = 1

    save_checkpoint(tmp_path / "ck", model=tiny(4), config=TinyConfig())
    with pytest.raises(CheckpointError, match="expected Other"):
        read_checkpoint(tmp_path / "ck", Other)
    with pytest.raises(CheckpointError, match="missing model.safetensors"):
        read_checkpoint(tmp_path / "nothing", TinyConfig)
