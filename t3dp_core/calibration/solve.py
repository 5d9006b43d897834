"""Rigid camera -> base extrinsic from point pairs (Kabsch/Umeyama without scale, with outlier rejection).

Each pair is the calibration sphere's centre seen twice: in base_link from forward kinematics of the arm
(``base``) and in the camera's optical frame from a sphere fit in the depth cloud (``camera``).

    t3dp calib solve pairs.yaml --out calibration/my_mount.yaml --workspace-from calibration/twin_d435i.yaml

Pairs file (YAML): ``pairs: [{base: [x, y, z], camera: [x, y, z]}, ...]`` [m].
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from t3dp_core.calibration.file import CalibrationError

MIN_PAIRS = 4
#: Pose sets whose second principal extent is below this [m] are treated as collinear.
MIN_SPREAD_M = 0.02


@dataclass(frozen=True)
class SolveResult:
    T_base_camera: np.ndarray  # 4x4
    residuals_m: np.ndarray  # (N,) per pair, all pairs (inliers and outliers)
    inliers: np.ndarray  # (N,) bool
    rms_m: float  # over inliers


def kabsch(camera: np.ndarray, base: np.ndarray) -> np.ndarray:
    """4x4 rigid transform T minimising sum |R camera_i + t - base_i|^2 (no scale)."""
    cc, cb = camera.mean(0), base.mean(0)
    H = (camera - cc).T @ (base - cb)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cb - R @ cc
    return T


def check_pose_set(base: np.ndarray) -> None:
    """Refuse too few or (nearly) collinear pose sets with a message saying what to add."""
    n = base.shape[0]
    if n < MIN_PAIRS:
        raise CalibrationError(f"only {n} pose pairs; at least {MIN_PAIRS} non-collinear poses are needed")
    s = np.linalg.svd(base - base.mean(0), compute_uv=False) / np.sqrt(n)
    if s[1] < MIN_SPREAD_M:
        raise CalibrationError(
            f"the poses are (nearly) collinear: spread {s[0]:.3f} m along the main axis but {s[1]:.3f} m across it "
            f"(need >= {MIN_SPREAD_M} m); move the target sideways and in height too"
        )


def solve_extrinsic(camera: np.ndarray, base: np.ndarray, *, outlier_threshold_m: float = 0.01, max_outlier_fraction: float = 0.25) -> SolveResult:
    """Fit, then repeatedly drop the worst pair while its residual exceeds the threshold (at most 25 %)."""
    camera, base = np.asarray(camera, np.float64), np.asarray(base, np.float64)
    if camera.shape != base.shape or camera.ndim != 2 or camera.shape[1] != 3:
        raise CalibrationError(f"pairs must be two (N, 3) arrays, got {camera.shape} and {base.shape}")
    if not (np.all(np.isfinite(camera)) and np.all(np.isfinite(base))):
        raise CalibrationError("pairs hold NaN or inf")
    check_pose_set(base)
    inliers = np.ones(len(base), bool)
    max_drop = int(max_outlier_fraction * len(base))
    while True:
        check_pose_set(base[inliers])
        T = kabsch(camera[inliers], base[inliers])
        residuals = np.linalg.norm(camera @ T[:3, :3].T + T[:3, 3] - base, axis=1)
        worst = int(np.argmax(np.where(inliers, residuals, -1)))
        if residuals[worst] <= outlier_threshold_m or (~inliers).sum() >= max_drop:
            break
        inliers[worst] = False
    rms = float(np.sqrt(np.mean(residuals[inliers] ** 2)))
    return SolveResult(T, residuals, inliers, rms)


def load_pairs(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(camera (N, 3), base (N, 3)) [m] from a pairs YAML file."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"pairs file not found: {path}")
    data = yaml.safe_load(path.read_text()) or {}
    pairs = data.get("pairs") if isinstance(data, dict) else None
    if not isinstance(pairs, list):
        raise CalibrationError(f"{path}: expected a top-level 'pairs' list")
    try:
        camera = np.array([p["camera"] for p in pairs], np.float64).reshape(-1, 3)
        base = np.array([p["base"] for p in pairs], np.float64).reshape(-1, 3)
    except (KeyError, TypeError, ValueError) as exc:
        raise CalibrationError(f"{path}: every pair needs 'camera' and 'base' as 3 numbers ({exc})") from None
    return camera, base


def save_pairs(path: str | os.PathLike, camera: np.ndarray, base: np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    pairs = [{"camera": [float(v) for v in c], "base": [float(v) for v in b]} for c, b in zip(camera, base)]
    path.write_text(yaml.safe_dump({"pairs": pairs}, sort_keys=False))
    return path
