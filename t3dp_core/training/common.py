"""What every training stage shares: seeding, the validation split, loss logs (CSV + PNG), resumable state.

Resumable state is safetensors + JSON like every checkpoint: the optimiser's tensors go to
``optimizer.safetensors`` and its scalars/param groups to ``trainer.json``.
"""

from __future__ import annotations

import csv
import json
import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file


def seed_everything(seed: int) -> torch.Generator:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    return torch.Generator().manual_seed(seed)


def split_validation(episodes: list[int], *, fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Hold back ``fraction`` of the TRAINING episodes (at least one when there are >= 2) for validation."""
    if not episodes:
        raise ValueError("no training episodes")
    order = list(np.random.default_rng(seed).permutation(episodes))
    n_val = int(round(fraction * len(order)))
    if fraction > 0 and len(order) >= 2:
        n_val = max(1, min(n_val, len(order) - 1))
    else:
        n_val = 0
    val, train = sorted(int(e) for e in order[:n_val]), sorted(int(e) for e in order[n_val:])
    return train, val


def read_loss_csv(path: str | os.PathLike, *, columns: tuple[str, ...]) -> dict[str, list[tuple[int, float]]]:
    """``(step, value)`` per column of a :class:`LossLog` csv, skipping empty cells; reads only, never creates."""
    series: dict[str, list[tuple[int, float]]] = {c: [] for c in columns}
    with Path(path).open() as f:
        for row in csv.DictReader(f):
            for c in series:
                if row.get(c):
                    series[c].append((int(row["step"]), float(row[c])))
    return series


class LossLog:
    """Appends rows to ``loss.csv`` and redraws ``loss.png`` (one line per column other than step)."""

    def __init__(self, directory: str | os.PathLike, *, columns: tuple[str, ...], resume: bool = False) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.csv_path = self.directory / "loss.csv"
        self.png_path = self.directory / "loss.png"
        self.columns = ("step",) + tuple(columns)
        if not (resume and self.csv_path.is_file()):
            with self.csv_path.open("w", newline="") as f:
                csv.writer(f).writerow(self.columns)

    def write(self, step: int, **values: float | None) -> None:
        with self.csv_path.open("a", newline="") as f:
            csv.writer(f).writerow([step] + ["" if values.get(c) is None else f"{values[c]:.6g}" for c in self.columns[1:]])

    def read(self) -> dict[str, list[tuple[int, float]]]:
        return read_loss_csv(self.csv_path, columns=self.columns[1:])

    def plot(self, title: str = "") -> Path:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
        for name, points in self.read().items():
            if points:
                steps, vals = zip(*points)
                ax.plot(steps, vals, label=name, marker="o" if len(points) < 30 else None)
        ax.set_xlabel("step")
        ax.set_ylabel("loss")
        ax.set_yscale("log")
        ax.set_title(title)
        ax.legend()
        fig.tight_layout()
        fig.savefig(self.png_path)
        plt.close(fig)
        return self.png_path


def save_trainer_state(directory: str | os.PathLike, *, optimizer: torch.optim.Optimizer, scheduler: Any | None, step: int, extra: dict[str, Any]) -> None:
    """Optimiser tensors -> optimizer.safetensors; step, param groups, scheduler and ``extra`` -> trainer.json."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    sd = optimizer.state_dict()
    tensors, scalars = {}, {}
    for pid, state in sd["state"].items():
        for name, value in state.items():
            if torch.is_tensor(value):
                tensors[f"{pid}.{name}"] = value.detach().cpu().contiguous()
            else:
                scalars[f"{pid}.{name}"] = value
    save_file(tensors, str(directory / "optimizer.safetensors"))
    payload = {
        "step": step,
        "param_groups": sd["param_groups"],
        "scalars": scalars,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "extra": extra,
    }
    (directory / "trainer.json").write_text(json.dumps(payload, default=float))


def load_trainer_state(directory: str | os.PathLike, *, optimizer: torch.optim.Optimizer, scheduler: Any | None) -> tuple[int, dict[str, Any]]:
    """Restore what :func:`save_trainer_state` wrote; returns (step, extra)."""
    directory = Path(directory)
    payload = json.loads((directory / "trainer.json").read_text())
    tensors = load_file(str(directory / "optimizer.safetensors"))
    state: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = value
    for key, value in payload["scalars"].items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": payload["param_groups"]})
    if scheduler is not None and payload.get("scheduler") is not None:
        scheduler.load_state_dict(payload["scheduler"])
    return int(payload["step"]), payload.get("extra", {})
