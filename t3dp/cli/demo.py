"""``t3dp demo``: what the stack can show on a machine with no robot (``make demo`` runs it).

Today: the twin's D435i geometry renders an analytic tabletop scene as a realsense-ros cloud
(640x480 points, point_step 20), the deployed preprocessing turns it into the policy's 512 points in
base_link, a small demonstration dataset of those observations is written and read back, and everything is
recorded to a Rerun file. Each step prints what it did; any failure exits non-zero with the reason.

    t3dp demo [--out outputs/demo]
    rerun outputs/demo/demo.rrd
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the embedded demo (no robot needed)")
    p.add_argument("--out", default="outputs/demo", help="output folder")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from t3dp_core.calibration.defaults import TWIN_CALIBRATION_FILE, twin_calibration
    from t3dp_core.pointcloud import CloudPreprocessor, xyz_view
    from t3dp_core.pointcloud.bench import ARM_PROXY, bench_preprocess
    from t3dp_core.pointcloud.synthetic import DEFAULT_OBJECTS, scene_cloud
    from t3dp_core.viz import RerunRecorder

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    calib = twin_calibration()
    print(f"[1/4] calibration {TWIN_CALIBRATION_FILE.name}: camera at {np.round(calib.translation, 3).tolist()} m in base_link")

    cloud = scene_cloud(calib, objects=DEFAULT_OBJECTS + ARM_PROXY)
    pre = CloudPreprocessor(calibration=calib)
    obs = pre(cloud, seed=0)
    print(f"[2/4] realsense-layout cloud: {cloud.num_points} points -> {obs.num_cropped} in the workspace -> {obs.points.shape[0]} policy points (padded={obs.padded})")

    dataset = _write_dataset(out / "observations.zarr", pre, calib)
    print(f"[3/4] dataset {dataset.path}: {len(dataset)} episode, {dataset.num_frames} frames; inspect with: t3dp data info {dataset.path}")

    rrd = out / "demo.rrd"
    with RerunRecorder("t3dp_demo", rrd_path=rrd) as rec:
        rec.workspace(calib.workspace.min, calib.workspace.max)
        rec.raw_cloud(np.asarray(xyz_view(cloud)), calib.T_base_camera, stamp_ns=0)
        rec.policy_points(obs.points, stamp_ns=0)
    print(f"[4/4] rerun recording: {rrd} (open with: rerun {rrd})")

    result = bench_preprocess(calibration=calib, iters=100, baseline_iters=5)
    print("preprocess benchmark (this machine, unpinned):", json.dumps({k: result[k] for k in ("p50_ms", "p99_ms", "baseline_p50_ms")}))
    print("Not in the demo yet: the MuJoCo twin, trained models and the ROS 2 graph (see README, 'Status').")
    return 0


def _write_dataset(path: Path, pre, calib):
    """One short episode of preprocessed observations of the analytic scene as the bottle slides in +x."""
    from t3dp_core.data import DemoDataset, DemoWriter, Episode, EpisodeMeta
    from t3dp_core.pointcloud.bench import ARM_PROXY
    from t3dp_core.pointcloud.synthetic import DEFAULT_OBJECTS, Cylinder, scene_cloud
    from t3dp_core.robot import STATE_DIM

    frames = []
    for k in range(4):
        bottle = Cylinder(x=0.26 + 0.02 * k, y=0.08, radius=0.02, height=0.08)
        frames.append(pre(scene_cloud(calib, objects=(bottle,) + DEFAULT_OBJECTS[1:] + ARM_PROXY), seed=k).points)
    T = len(frames)
    episode = Episode(
        point_cloud=np.stack(frames),
        state=np.zeros((T, STATE_DIM), np.float32),
        action=np.zeros((T, STATE_DIM), np.float32),
        reward=np.zeros(T, np.float32),
        meta=EpisodeMeta(task="demo_scene", spec=(0.32, 0.08), instruction="(analytic scene, no robot motion)", source="synthetic"),
    )
    with DemoWriter(path, overwrite=True) as w:
        w.add(episode)
    return DemoDataset(path)
