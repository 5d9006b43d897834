"""Index samplers over episode boundaries (no data access: they return frame indices).

- :class:`SequenceSampler` - DP3 / Diffusion Policy sequences: ``horizon`` consecutive frames of one episode,
  starting up to ``n_obs_steps - 1`` frames before the episode start and ending up to ``n_action_steps - 1``
  frames after its end; out-of-episode frames repeat the first/last frame (edge padding). The observations
  conditioning a sequence are its current frame (index ``n_obs_steps - 1``) and the ``n_obs_steps - 1`` frames
  ``obs_stride`` apart before it (stride 1: the sequence's first frames, as in DP3).
- :class:`WindowSampler` - stage I behaviour windows: ``window`` consecutive frames of one episode plus one
  query transition of the same episode outside the window.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _check_ends(episode_ends: np.ndarray) -> np.ndarray:
    ends = np.asarray(episode_ends, np.int64).reshape(-1)
    if ends.size and (ends[0] <= 0 or np.any(np.diff(ends) <= 0)):
        raise ValueError("episode_ends must be strictly increasing and positive")
    return ends


class SequenceSampler:
    """Every valid padded sequence of every selected episode, as frame indices.

    With horizon H, pad_before = n_obs_steps - 1 and pad_after = n_action_steps - 1, an episode of length T
    yields the start offsets s = -pad_before .. T - H + pad_after; sequence i covers frames
    clip(s .. s + H - 1, 0, T - 1) of its episode. Its observations are frames
    clip(c - (n_obs_steps - 1 - j) * obs_stride, 0, T - 1), j = 0 .. n_obs_steps - 1, with c = s + n_obs_steps - 1
    the current frame (equal to the sequence's first ``n_obs_steps`` frames for stride 1).
    """

    def __init__(
        self,
        episode_ends: np.ndarray,
        *,
        horizon: int = 16,
        n_obs_steps: int = 2,
        n_action_steps: int = 8,
        obs_stride: int = 1,
        episodes: list[int] | None = None,
    ) -> None:
        if horizon < 1 or not 1 <= n_obs_steps <= horizon or not 1 <= n_action_steps <= horizon:
            raise ValueError(f"need 1 <= n_obs_steps, n_action_steps <= horizon; got {n_obs_steps}, {n_action_steps}, {horizon}")
        if obs_stride < 1:
            raise ValueError(f"obs_stride must be >= 1, got {obs_stride}")
        self.obs_stride = int(obs_stride)
        ends = _check_ends(episode_ends)
        starts = np.concatenate([[0], ends[:-1]])
        self.horizon, self.n_obs_steps, self.n_action_steps = horizon, n_obs_steps, n_action_steps
        self.pad_before, self.pad_after = n_obs_steps - 1, n_action_steps - 1
        chosen = range(ends.size) if episodes is None else episodes
        rows = []
        for e in chosen:
            start, end = int(starts[e]), int(ends[e])
            T = end - start
            for s in range(-self.pad_before, T - horizon + self.pad_after + 1):
                rows.append((e, start, end, s))
        self._rows = np.array(rows, dtype=np.int64).reshape(-1, 4)

    def __len__(self) -> int:
        return int(self._rows.shape[0])

    def indices(self, i: int) -> np.ndarray:
        """(horizon,) absolute frame indices of sequence ``i`` (edge-padded)."""
        _, start, end, s = self._rows[i]
        return np.clip(np.arange(s, s + self.horizon), 0, end - start - 1) + start

    def episode_of(self, i: int) -> int:
        return int(self._rows[i, 0])

    def batch_indices(self, which: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised :meth:`indices` and :meth:`episode_of` for many sequences: ((B, horizon), (B,)) int64."""
        rows = self._rows[np.asarray(which, np.int64)]
        e, start, end, s = rows.T
        idx = np.clip(s[:, None] + np.arange(self.horizon)[None], 0, (end - start - 1)[:, None]) + start[:, None]
        return idx, e

    def batch_obs_indices(self, which: np.ndarray) -> np.ndarray:
        """(B, n_obs_steps) absolute frame indices of the observations conditioning sequences ``which``."""
        rows = self._rows[np.asarray(which, np.int64)]
        _, start, end, s = rows.T
        last = (end - start - 1)[:, None]
        current = np.clip(s + self.n_obs_steps - 1, 0, end - start - 1)[:, None]
        offsets = (np.arange(self.n_obs_steps) - (self.n_obs_steps - 1)) * self.obs_stride
        return np.clip(current + offsets[None], 0, last) + start[:, None]

    def obs_indices(self, i: int) -> np.ndarray:
        """(n_obs_steps,) frame indices of the observations that condition sequence ``i``."""
        return self.batch_obs_indices(np.array([i]))[0]


@dataclass(frozen=True)
class WindowSample:
    episode: int
    window: np.ndarray  # (L,) absolute frame indices
    query: int  # absolute frame index outside the window, same episode


class WindowSampler:
    """Random behaviour windows of length ``window`` plus one outside query transition per draw.

    Episodes shorter than ``window + 1`` cannot provide both and are skipped (listed in ``skipped``).
    """

    def __init__(self, episode_ends: np.ndarray, *, window: int, episodes: list[int] | None = None) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        ends = _check_ends(episode_ends)
        starts = np.concatenate([[0], ends[:-1]])
        chosen = list(range(ends.size)) if episodes is None else list(episodes)
        self.window = window
        self.usable = [e for e in chosen if ends[e] - starts[e] >= window + 1]
        self.skipped = [e for e in chosen if e not in self.usable]
        if not self.usable:
            raise ValueError(f"no episode is longer than the window ({window} frames)")
        self._starts, self._ends = starts, ends

    def sample(self, rng: np.random.Generator) -> WindowSample:
        e = self.usable[int(rng.integers(len(self.usable)))]
        start, end = int(self._starts[e]), int(self._ends[e])
        T = end - start
        w = int(rng.integers(0, T - self.window + 1))
        outside = T - self.window
        q = int(rng.integers(outside))
        q = q if q < w else q + self.window  # skip over the window
        return WindowSample(e, np.arange(start + w, start + w + self.window), start + q)
