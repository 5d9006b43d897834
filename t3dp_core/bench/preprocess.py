"""Preprocessing benchmark: a realsense-layout 640x480 cloud (307,200 points, point_step 20) through the
full pipeline, against the naive baseline (the same crop, then open3d FPS over the whole cropped cloud).

    t3dp bench preprocess --json
"""

from __future__ import annotations

import os
import time
from typing import Callable

import numpy as np

from t3dp_core.calibration import Calibration
from t3dp_core.pointcloud.layout import xyz_view
from t3dp_core.pointcloud.preprocess import CloudPreprocessor, PreprocessConfig
from t3dp_core.pointcloud.synthetic import ARM_PROXY, DEFAULT_OBJECTS, scene_cloud


def percentiles_ms(samples_s: list[float]) -> dict[str, float]:
    a = np.asarray(samples_s) * 1000.0
    return {"p50_ms": round(float(np.percentile(a, 50)), 3), "p99_ms": round(float(np.percentile(a, 99)), 3), "mean_ms": round(float(a.mean()), 3)}


def time_calls(fn: Callable[[int], object], iters: int, *, warmup: int = 3, progress: bool = False, desc: str = "") -> list[float]:
    """Wall-clock seconds of ``fn(i)`` for ``iters`` calls after ``warmup`` untimed ones."""
    from tqdm import tqdm

    for i in range(warmup):
        fn(i)
    out = []
    for i in tqdm(range(iters), desc=desc, disable=not progress, leave=False):
        t0 = time.perf_counter()
        fn(i)
        out.append(time.perf_counter() - t0)
    return out


def pin_to_one_core() -> str:
    """Pin this process to one CPU (and one BLAS thread); returns a description for the report."""
    try:
        cpu = sorted(os.sched_getaffinity(0))[0]
        os.sched_setaffinity(0, {cpu})
        where = f"cpu{cpu}"
    except (AttributeError, OSError):
        where = "unpinned"
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    return where


def bench_preprocess(*, calibration: Calibration, iters: int = 200, baseline_iters: int = 20, progress: bool = False) -> dict:
    cloud = scene_cloud(calibration, objects=DEFAULT_OBJECTS + ARM_PROXY)
    pre = CloudPreprocessor(calibration=calibration, config=PreprocessConfig())
    times = time_calls(lambda i: pre(cloud, seed=i), iters, progress=progress, desc="preprocess")
    out = pre(cloud, seed=0)

    import open3d as o3d

    def baseline(i: int) -> np.ndarray:
        cropped = pre.crop_camera_points(xyz_view(cloud))
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cropped.astype(np.float64)))
        return np.asarray(pcd.farthest_point_down_sample(pre.config.num_points).points, np.float32)

    base_times = time_calls(baseline, baseline_iters, warmup=1, progress=progress, desc="baseline (open3d FPS)")
    base = percentiles_ms(base_times)
    return {
        "benchmark": "preprocess",
        **percentiles_ms(times),
        "iters": iters,
        "points_in": cloud.num_points,
        "point_step": cloud.point_step,
        "points_cropped": out.num_cropped,
        "points_out": int(out.points.shape[0]),
        "voxel_size_m": pre.config.voxel_size,
        "fps_backend": pre.config.fps_backend,
        "baseline": "same crop, open3d farthest_point_down_sample over the whole cropped cloud",
        "baseline_p50_ms": base["p50_ms"],
        "baseline_p99_ms": base["p99_ms"],
        "baseline_iters": baseline_iters,
        "target_p99_ms": 5.0,
        "meets_target": bool(percentiles_ms(times)["p99_ms"] <= 5.0),
    }
