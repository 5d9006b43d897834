"""A tiny synthetic demonstration set whose behaviour depends on the instruction's target (for training tests)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from t3dp_core.data import DemoDataset, DemoWriter, Episode, EpisodeMeta
from t3dp_core.tasks import get_task


def write_toy_dataset(path: Path, *, episodes: int = 12, length: int = 24, seed: int = 0, control_period_s: float = 0.1) -> DemoDataset:
    """joint1 and joint2 move from 0 toward the target (x, y) [m]; reward = -distance; clouds carry a blob at the arm."""
    task = get_task("move_pill_bottle")
    rng = np.random.default_rng(seed)
    specs = task.splits()["train"][:episodes]
    with DemoWriter(path) as w:
        for e, spec in enumerate(specs):
            s = np.linspace(0, 1, length)[:, None]
            state = np.zeros((length, 7), np.float32)
            state[:, :2] = (s * spec[None, :] * 3).astype(np.float32)
            action = np.concatenate([state[1:], state[-1:]])
            reward = -np.linalg.norm(state[:, :2] - spec * 3, axis=1)
            cloud = rng.normal(0, 0.01, (length, 512, 3)).astype(np.float32) + np.array([0.25, 0.0, 0.05], np.float32)
            cloud[:, :64, :2] += state[:, None, :2] * 0.05
            w.add(Episode(point_cloud=cloud, state=state, action=action, reward=reward,
                          meta=EpisodeMeta(task=task.name, spec=tuple(spec), instruction=task.format_instruction(spec), spec_id=e,
                                            control_period_s=control_period_s)))
    return DemoDataset(path)
