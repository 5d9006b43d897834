"""The demonstration dataset on disk: one zarr group, the same for simulated and real recordings.

Why zarr: it is what DP3 and Diffusion Policy store demonstrations in (so their users know it), it is chunked
and compressed (512x3 float32 clouds compress ~3x), appendable episode by episode, and readable without t3dp.

    DIR.zarr/
      data/point_cloud  (N, 512, 3) float32   [m, base_link]
      data/state        (N, 7)      float32   joint1..joint6 [rad], gripper opening [m]
      data/action       (N, 7)      float32   commanded joint targets, same order and units
      data/reward       (N,)        float32   dense, specification-dependent
      data/timestamp    (N,)        float64   [s] since the episode start
      meta/episode_ends (E,)        int64     exclusive end frame of each episode
      attrs: format, version, state_names, action_names, episodes: [EpisodeMeta as dict, ...]

    t3dp data info DIR.zarr
"""

from __future__ import annotations

import os
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterator, Literal

import numpy as np
import zarr

from t3dp_core.robot import ACTION_DIM, JOINT_NAMES, STATE_DIM

FORMAT_NAME = "t3dp-demonstrations"
FORMAT_VERSION = 1
NUM_POINTS = 512
FRAME_KEYS = ("point_cloud", "state", "action", "reward", "timestamp")
Split = Literal["train", "heldout"]
SPLITS: tuple[str, ...] = ("train", "heldout")


class DatasetError(ValueError):
    """A dataset on disk or an episode being written is malformed."""


@dataclass
class EpisodeMeta:
    """Per-episode metadata.

    ``spec`` is the specification vector (e.g. the target location [m, base_link] of a placement task);
    ``source`` says where the episode came from ("sim", "real", or a path such as a bag).
    """

    task: str
    spec: tuple[float, ...]
    instruction: str
    split: str = "train"
    source: str = "sim"
    spec_id: int = -1
    seed: int = -1
    control_period_s: float = 0.1
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise DatasetError(f"episode split must be one of {SPLITS}, got {self.split!r}")
        self.spec = tuple(float(v) for v in self.spec)
        if not all(np.isfinite(self.spec)):
            raise DatasetError(f"episode spec holds a non-finite value: {self.spec}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["spec"] = list(self.spec)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EpisodeMeta:
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        return cls(**known)


@dataclass
class Episode:
    """One episode's frames (T frames) plus its metadata."""

    point_cloud: np.ndarray  # (T, 512, 3) float32 [m, base_link]
    state: np.ndarray  # (T, 7)
    action: np.ndarray  # (T, 7)
    reward: np.ndarray  # (T,)
    meta: EpisodeMeta
    timestamp: np.ndarray | None = None  # (T,) [s]

    def __post_init__(self) -> None:
        self.point_cloud = np.asarray(self.point_cloud, np.float32)
        self.state = np.asarray(self.state, np.float32)
        self.action = np.asarray(self.action, np.float32)
        self.reward = np.asarray(self.reward, np.float32).reshape(-1)
        T = self.state.shape[0] if self.state.ndim == 2 else -1
        if self.timestamp is None:
            self.timestamp = np.arange(max(T, 0), dtype=np.float64) * self.meta.control_period_s
        self.timestamp = np.asarray(self.timestamp, np.float64).reshape(-1)
        expected = {
            "point_cloud": (T, NUM_POINTS, 3),
            "state": (T, STATE_DIM),
            "action": (T, ACTION_DIM),
            "reward": (T,),
            "timestamp": (T,),
        }
        if T <= 0:
            raise DatasetError(f"episode must have >= 1 frame with state of shape (T, {STATE_DIM}), got {self.state.shape}")
        for key, shape in expected.items():
            arr = getattr(self, key)
            if arr.shape != shape:
                raise DatasetError(f"episode {key} has shape {arr.shape}, expected {shape}")
            if not np.all(np.isfinite(arr)):
                raise DatasetError(f"episode {key} holds NaN or inf")

    def __len__(self) -> int:
        return int(self.state.shape[0])


class DemoWriter:
    """Appends episodes to a new dataset. Use as a context manager.

        with DemoWriter("demos.zarr") as w:
            w.add(episode)

    Atomic: the episodes go to a temporary sibling folder (``.<name>.partial-<pid>``) that replaces ``path`` only
    when the writer closes without an error. A failure inside the ``with`` block (a bad bag, Ctrl-C) removes the
    temporary folder and leaves ``path`` as it was: no half-written dataset, and an ``overwrite`` never loses the
    old dataset to a failed run.
    """

    def __init__(self, path: str | os.PathLike, *, overwrite: bool = False, chunk_frames: int = 64) -> None:
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise DatasetError(f"{self.path} exists; replace it with --overwrite (overwrite=True) or choose another path")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.partial-{os.getpid()}")
        if self._tmp.exists():
            shutil.rmtree(self._tmp)  # left by a killed run of this pid's predecessor: never read
        self._closed = False
        self._root = zarr.open_group(str(self._tmp), mode="w")
        data = self._root.create_group("data")
        meta = self._root.create_group("meta")
        self._arrays = {
            "point_cloud": data.create_array("point_cloud", shape=(0, NUM_POINTS, 3), dtype="float32", chunks=(chunk_frames, NUM_POINTS, 3)),
            "state": data.create_array("state", shape=(0, STATE_DIM), dtype="float32", chunks=(1024, STATE_DIM)),
            "action": data.create_array("action", shape=(0, ACTION_DIM), dtype="float32", chunks=(1024, ACTION_DIM)),
            "reward": data.create_array("reward", shape=(0,), dtype="float32", chunks=(4096,)),
            "timestamp": data.create_array("timestamp", shape=(0,), dtype="float64", chunks=(4096,)),
        }
        self._ends = meta.create_array("episode_ends", shape=(0,), dtype="int64", chunks=(1024,))
        self._episodes: list[dict[str, Any]] = []
        self._frames = 0
        self._write_attrs()

    def _write_attrs(self) -> None:
        self._root.attrs.update(
            {
                "format": FORMAT_NAME,
                "version": FORMAT_VERSION,
                "state_names": list(JOINT_NAMES),
                "action_names": list(JOINT_NAMES),
                "episodes": self._episodes,
            }
        )

    def add(self, episode: Episode) -> int:
        """Append one episode; returns its index."""
        for key in FRAME_KEYS:
            self._arrays[key].append(getattr(episode, key), axis=0)
        self._frames += len(episode)
        self._ends.append(np.array([self._frames], np.int64))
        self._episodes.append(episode.meta.to_dict())
        self._write_attrs()
        return len(self._episodes) - 1

    def close(self) -> None:
        """Finish: the dataset appears at ``path`` (replacing what was there)."""
        if self._closed:
            return
        self._write_attrs()
        old = self.path.with_name(f".{self.path.name}.old-{os.getpid()}")
        if self.path.exists():
            self.path.rename(old)
        self._tmp.rename(self.path)
        if old.exists():
            shutil.rmtree(old)
        self._closed = True

    def abort(self) -> None:
        """Drop everything written; ``path`` stays as it was."""
        if not self._closed:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._closed = True

    def __enter__(self) -> DemoWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class DemoDataset:
    """Read access to a dataset written by :class:`DemoWriter`; arrays are loaded into memory on first use."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise DatasetError(f"dataset not found: {self.path}")
        try:
            self._root = zarr.open_group(str(self.path), mode="r")
        except Exception as exc:  # zarr raises several types for a non-zarr folder
            raise DatasetError(f"{self.path} is not a zarr dataset: {exc}") from None
        attrs = dict(self._root.attrs)
        if attrs.get("format") != FORMAT_NAME:
            raise DatasetError(f"{self.path}: not a t3dp dataset (format={attrs.get('format')!r})")
        if int(attrs.get("version", -1)) > FORMAT_VERSION:
            raise DatasetError(f"{self.path}: format version {attrs.get('version')} is newer than {FORMAT_VERSION}")
        try:
            self.episodes: list[EpisodeMeta] = [EpisodeMeta.from_dict(e) for e in attrs.get("episodes", [])]
        except (DatasetError, TypeError, ValueError, KeyError) as exc:
            raise DatasetError(f"{self.path}: an episode record is invalid ({exc})") from None
        self.episode_ends = np.asarray(self._read("meta/episode_ends"), np.int64)
        if len(self.episodes) != self.episode_ends.size:
            raise DatasetError(f"{self.path}: {len(self.episodes)} episode records but {self.episode_ends.size} episode ends")
        if self.episode_ends.size and (np.any(np.diff(self.episode_ends) <= 0) or self.episode_ends[0] <= 0):
            raise DatasetError(f"{self.path}: episode_ends must be strictly increasing and positive")
        self._cache: dict[str, np.ndarray] = {}

    def _read(self, name: str) -> np.ndarray:
        """The whole array ``name``; a missing or damaged one (metadata, chunks) is a :class:`DatasetError` naming it."""
        try:
            return np.asarray(self._root[name][:])
        except KeyError:
            raise DatasetError(f"{self.path}: {name} is missing (a partial or foreign dataset?)") from None
        except Exception as exc:  # zarr and numcodecs raise several types for damaged metadata or chunks
            raise DatasetError(f"{self.path}: {name} is damaged ({type(exc).__name__}: {exc})") from None

    @property
    def num_frames(self) -> int:
        return int(self.episode_ends[-1]) if self.episode_ends.size else 0

    @property
    def episode_starts(self) -> np.ndarray:
        return np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)

    def __len__(self) -> int:
        return len(self.episodes)

    def array(self, key: str) -> np.ndarray:
        """Whole frame array ``key`` (one of FRAME_KEYS), cached in memory."""
        if key not in FRAME_KEYS:
            raise KeyError(f"unknown frame key {key!r}; choose from {FRAME_KEYS}")
        if key not in self._cache:
            arr = self._read(f"data/{key}")
            if arr.shape[0] != self.num_frames:
                raise DatasetError(f"{self.path}: data/{key} has {arr.shape[0]} frames, episode_ends say {self.num_frames}")
            self._cache[key] = arr
        return self._cache[key]

    def episode(self, index: int) -> Episode:
        start, end = int(self.episode_starts[index]), int(self.episode_ends[index])
        return Episode(**{k: self.array(k)[start:end] for k in FRAME_KEYS}, meta=self.episodes[index])

    def __iter__(self) -> Iterator[Episode]:
        for i in range(len(self)):
            yield self.episode(i)

    def episode_indices(self, *, split: str | None = None, task: str | None = None) -> list[int]:
        return [
            i for i, m in enumerate(self.episodes) if (split is None or m.split == split) and (task is None or m.task == task)
        ]

    def summary(self) -> dict[str, Any]:
        """Episodes, frames, tasks and distinct specifications, overall and per split."""
        lengths = np.diff(np.concatenate([[0], self.episode_ends]))
        out: dict[str, Any] = {
            "path": str(self.path),
            "episodes": len(self),
            "frames": self.num_frames,
            "tasks": sorted({m.task for m in self.episodes}),
            "splits": {},
        }
        for split in SPLITS:
            idx = self.episode_indices(split=split)
            if not idx:
                continue
            out["splits"][split] = {
                "episodes": len(idx),
                "frames": int(lengths[idx].sum()),
                "episode_length": {"min": int(lengths[idx].min()), "max": int(lengths[idx].max())},
                "tasks": {
                    task: {
                        "episodes": sum(1 for i in idx if self.episodes[i].task == task),
                        "specifications": len({self.episodes[i].spec for i in idx if self.episodes[i].task == task}),
                    }
                    for task in sorted({self.episodes[i].task for i in idx})
                },
                "sources": sorted({self.episodes[i].source for i in idx}),
            }
        return out
