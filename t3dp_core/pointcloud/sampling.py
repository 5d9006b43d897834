"""Subsampling a cropped cloud to a fixed number of points: voxel pre-filter + farthest point sampling.

Why these choices (docs/preprocessing.md has the measurements):
- FPS is ``fpsample.bucket_fps_kdline_sampling`` (QuickFPS: compiled, KD-tree buckets). It is not
  bit-identical to the O(N k) loop but its covering radius is within a few percent of it (tests check
  <= 10 %) at ~1 ms for 4k -> 512 points, 4x faster than fpsample's exact loop. open3d's
  ``farthest_point_down_sample`` (exact, O(N k), no start index) is the benchmark's baseline.
- The voxel pre-filter keeps the first point of each occupied voxel (a dense integer grid over the workspace
  box, O(N) with two numpy scatter/gathers, no sort), so FPS never sees more than one point per voxel.
  Its effect on coverage is bounded by the voxel diagonal.
- Determinism: the FPS start point is drawn from ``numpy.random.default_rng(seed)``; everything else is
  deterministic, so the same cloud and seed give the same 512 points.
"""

from __future__ import annotations

from typing import Literal

import fpsample
import numpy as np

FpsBackend = Literal["fpsample", "open3d", "numpy"]


#: Above this many voxels (32 MB of int32) the grid is not allocated and np.unique (a sort) is used instead.
MAX_DENSE_VOXELS = 8_000_000


class VoxelGrid:
    """Keeps one point per occupied cubic voxel inside a fixed box [m]; reuses its grid between calls.

    Workspace-sized boxes use a dense index grid (O(N), no sort); huge boxes fall back to ``np.unique``.
    """

    def __init__(self, *, lo: np.ndarray, hi: np.ndarray, voxel_size: float) -> None:
        if voxel_size <= 0:
            raise ValueError(f"voxel_size must be > 0 [m], got {voxel_size}")
        self.lo = np.asarray(lo, np.float32)
        self.voxel_size = float(voxel_size)
        self.dims = np.maximum(np.ceil((np.asarray(hi, np.float64) - self.lo) / voxel_size).astype(np.int64) + 1, 1)
        cells = int(np.prod(self.dims))
        self._grid = np.empty(cells, dtype=np.int32) if cells <= MAX_DENSE_VOXELS else None
        self._strides = np.array([self.dims[1] * self.dims[2], self.dims[2], 1], dtype=np.int64)

    def select(self, points: np.ndarray) -> np.ndarray:
        """Indices (ascending) of one representative point per voxel among ``points`` (N, 3) inside the box."""
        cell = ((points - self.lo) * (1.0 / self.voxel_size)).astype(np.int64)
        np.clip(cell, 0, self.dims - 1, out=cell)
        key = cell @ self._strides
        if self._grid is None:
            return np.sort(np.unique(key, return_index=True)[1])
        order = np.arange(key.size, dtype=np.int32)
        # Scatter in reverse so that the FIRST point of each voxel wins, then keep the points that won.
        self._grid[key[::-1]] = order[::-1]
        return np.flatnonzero(self._grid[key] == order)


def farthest_point_indices(points: np.ndarray, k: int, *, start: int = 0, backend: FpsBackend = "fpsample") -> np.ndarray:
    """Indices of ``k`` farthest-point-sampled points of ``points`` (N, 3), N >= k, starting at ``start``."""
    n = points.shape[0]
    if k > n:
        raise ValueError(f"cannot sample {k} points from {n}")
    if backend == "fpsample":
        if k == n:
            return np.arange(n)
        pts = np.ascontiguousarray(points, dtype=np.float32)
        height = 3 if n < 2000 else 5 if n < 20000 else 7
        return np.asarray(fpsample.bucket_fps_kdline_sampling(pts, k, h=height, start_idx=int(start)), dtype=np.int64)
    if backend == "open3d":
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
        down = np.asarray(pcd.farthest_point_down_sample(k).points)
        # open3d returns points, not indices: map back through exact nearest neighbours.
        from scipy.spatial import cKDTree

        return cKDTree(np.asarray(points, np.float64)).query(down)[1].astype(np.int64)
    if backend == "numpy":
        return _numpy_fps(np.asarray(points, np.float64), k, start)
    raise ValueError(f"unknown FPS backend {backend!r}; choose fpsample, open3d or numpy")


def _numpy_fps(points: np.ndarray, k: int, start: int) -> np.ndarray:
    """Reference O(N k) FPS (used by tests to check the compiled one)."""
    idx = np.empty(k, dtype=np.int64)
    idx[0] = start
    dist = np.linalg.norm(points - points[start], axis=1)
    for i in range(1, k):
        idx[i] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(points - points[idx[i]], axis=1))
    return idx


def coverage_radius(sample: np.ndarray, points: np.ndarray) -> float:
    """Largest distance [m] from any of ``points`` to its nearest point of ``sample`` (lower is better)."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(sample).query(points)
    return float(d.max())
