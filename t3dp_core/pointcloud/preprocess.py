"""The one point-cloud preprocessing function of t3dp: used to build training data and by the perception node.

    cloud bytes (PointCloud2 layout, camera frame)
      -> x, y, z decoded with numpy (any offsets / point_step, organised or not, endianness honoured)
      -> NaN / inf / zero-depth points dropped
      -> camera -> base_link with the calibration's 4x4
      -> cropped to the workspace box (base_link, boundary inclusive)
      -> voxel pre-filter, then farthest point sampling to exactly ``num_points`` (512)

Fewer than ``num_points`` points in the box but at least ``min_points``: the FPS ordering of all of them is
repeated cyclically up to ``num_points`` and the result is flagged ``padded=True`` (``num_valid`` tells how
many distinct points there are). Fewer than ``min_points``: :class:`TooFewPointsError`.

    >>> from t3dp_core.calibration.defaults import twin_calibration
    >>> from t3dp_core.pointcloud.synthetic import scene_cloud
    >>> pre = CloudPreprocessor(calibration=twin_calibration())
    >>> out = pre(scene_cloud(), seed=0)
    >>> out.points.shape
    (512, 3)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from t3dp_core.calibration import Calibration
from t3dp_core.pointcloud.errors import FrameMismatchError, NoValidPointsError, TooFewPointsError
from t3dp_core.pointcloud.layout import CloudBuffer, xyz_view
from t3dp_core.pointcloud.sampling import VoxelGrid, farthest_point_indices


@dataclass
class PreprocessConfig:
    """Options of :class:`CloudPreprocessor`."""

    num_points: int = 512
    #: Edge of the voxel pre-filter [m]; 0 disables it.
    voxel_size: float = 0.004
    #: Fewer points than this inside the workspace is an error rather than a padded observation.
    min_points: int = 64
    fps_backend: str = "fpsample"
    #: Refuse clouds whose frame_id differs from the calibration's child frame (an empty frame_id is accepted).
    check_frame: bool = True

    def __post_init__(self) -> None:
        if self.num_points <= 0:
            raise ValueError(f"num_points must be > 0, got {self.num_points}")
        if self.voxel_size < 0:
            raise ValueError(f"voxel_size must be >= 0 [m], got {self.voxel_size}")
        if not 1 <= self.min_points <= self.num_points:
            raise ValueError(f"min_points must be in 1..num_points ({self.num_points}), got {self.min_points}")
        if self.fps_backend not in ("fpsample", "open3d", "numpy"):
            raise ValueError(f"fps_backend must be fpsample, open3d or numpy, got {self.fps_backend!r}")


@dataclass(frozen=True)
class ProcessedCloud:
    """A policy observation cloud: ``points`` (num_points, 3) float32 [m, base_link]."""

    points: np.ndarray
    #: Points inside the workspace box before subsampling.
    num_cropped: int
    #: Distinct points in ``points`` (== num_points unless padded).
    num_valid: int
    padded: bool
    #: Points in the raw cloud.
    num_input: int


class CloudPreprocessor:
    """Stateful only for speed (a reusable voxel grid); every call is independent and deterministic per seed."""

    def __init__(self, *, calibration: Calibration, config: PreprocessConfig | None = None) -> None:
        self.calibration = calibration
        self.config = config or PreprocessConfig()
        self._R = calibration.rotation.astype(np.float32)
        self._t = np.asarray(calibration.translation, np.float32)
        self._lo, self._hi = calibration.workspace.as_arrays()
        self._voxels = (
            VoxelGrid(lo=self._lo, hi=self._hi, voxel_size=self.config.voxel_size) if self.config.voxel_size > 0 else None
        )

    def crop_camera_points(self, xyz_camera: np.ndarray) -> np.ndarray:
        """Points of ``xyz_camera`` (N, 3) [m, camera frame] inside the workspace, as (M, 3) float32 [m, base_link].

        Invalid points (NaN, inf, z <= 0) never survive. The box test runs axis by axis in base_link (height
        first, the most selective in a tabletop scene) so that only survivors are fully transformed.
        """
        R, t, lo, hi = self._R, self._t, self._lo, self._hi
        z_base = xyz_camera @ R[2]
        keep = np.flatnonzero((z_base >= lo[2] - t[2]) & (z_base <= hi[2] - t[2]))
        sub = xyz_camera[keep]
        sub = sub[sub[:, 2] > 0]  # zero/negative depth: realsense's "no data"
        base = sub @ R.T
        base += t
        inside = (
            (base[:, 0] >= lo[0]) & (base[:, 0] <= hi[0])
            & (base[:, 1] >= lo[1]) & (base[:, 1] <= hi[1])
            & (base[:, 2] >= lo[2]) & (base[:, 2] <= hi[2])
        )  # fmt: skip
        return base[inside]

    def __call__(self, cloud: CloudBuffer, *, seed: int = 0) -> ProcessedCloud:
        """Preprocess one cloud; raises a ``CloudError`` subclass naming the problem for bad input."""
        if self.config.check_frame and cloud.frame_id and cloud.frame_id != self.calibration.child_frame:
            raise FrameMismatchError(
                f"cloud is in frame {cloud.frame_id!r} but the calibration maps {self.calibration.child_frame!r}"
            )
        return self.process_camera_points(xyz_view(cloud), seed=seed)

    def process_camera_points(self, xyz_camera: np.ndarray, *, seed: int = 0) -> ProcessedCloud:
        """Same as calling on a cloud, from (N, 3) camera-frame points [m]."""
        n_in = int(xyz_camera.shape[0])
        cropped = self.crop_camera_points(xyz_camera)
        n_crop = int(cropped.shape[0])
        if n_crop < self.config.min_points:
            self._raise_too_few(xyz_camera, n_crop)
        return self.subsample(cropped, seed=seed, num_input=n_in)

    def subsample(self, base_points: np.ndarray, *, seed: int = 0, num_input: int | None = None) -> ProcessedCloud:
        """Voxel pre-filter + FPS of already cropped base-frame points (M, 3) to ``num_points``."""
        k = self.config.num_points
        n_crop = int(base_points.shape[0])
        candidates = base_points
        if self._voxels is not None and n_crop > k:
            voxel_idx = self._voxels.select(base_points)
            if voxel_idx.size >= k:
                candidates = base_points[voxel_idx]
        rng = np.random.default_rng(seed)
        n = candidates.shape[0]
        start = int(rng.integers(n))
        if n >= k:
            idx = farthest_point_indices(candidates, k, start=start, backend=self.config.fps_backend)  # type: ignore[arg-type]
            return ProcessedCloud(candidates[idx].astype(np.float32, copy=False), n_crop, k, False, num_input or n_crop)
        order = farthest_point_indices(candidates, n, start=start, backend="numpy")
        idx = np.resize(order, k)  # cyclic repeat of the FPS ordering
        return ProcessedCloud(candidates[idx].astype(np.float32, copy=False), n_crop, n, True, num_input or n_crop)

    def _raise_too_few(self, xyz_camera: np.ndarray, n_crop: int) -> None:
        valid = np.isfinite(xyz_camera).all(axis=1) & (xyz_camera[:, 2] > 0)
        n_valid = int(valid.sum())
        if n_valid == 0:
            raise NoValidPointsError(f"all {xyz_camera.shape[0]} points are NaN/inf or at zero depth")
        lo, hi = self.calibration.workspace.min, self.calibration.workspace.max
        raise TooFewPointsError(
            f"{n_crop} of {n_valid} valid points lie inside the workspace box min={list(lo)} max={list(hi)} "
            f"[m, base_link]; at least {self.config.min_points} are needed"
        )
