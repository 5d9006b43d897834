"""Speed of the twin: depth frames and physics.

    MUJOCO_GL=egl python -m t3dp_sim.bench --frames 30

``render_ms``: one 640 x 480 depth frame, render + read-back + back-projection to camera-frame points (what
:meth:`DepthCamera.points` does); ``capture_ms`` adds the packing into the realsense layout; ``preprocess_ms``
is the :class:`CloudPreprocessor` pass to 512 points. ``physics_steps_per_s``: ``mj_step`` of the scene with
the arm holding a pose and the object resting (one thread). ``control_steps_per_s``: :meth:`TwinEnv.step`
without rendering (50 physics steps each).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from t3dp_core.calibration.defaults import twin_calibration  # noqa: E402
from t3dp_core.kinematics.piper import READY_Q  # noqa: E402
from t3dp_core.pointcloud import CloudPreprocessor  # noqa: E402
from t3dp_sim.camera import DepthCamera, gl_backend  # noqa: E402
from t3dp_sim.env import TwinEnv  # noqa: E402
from t3dp_sim.scene import build_scene  # noqa: E402

__all__ = ["bench_sim", "main"]


def _stats(samples_s: list[float]) -> dict[str, float]:
    a = np.asarray(samples_s) * 1e3
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "mean": float(a.mean())}


def bench_sim(*, frames: int = 30, task: str = "move_pill_bottle", physics_steps: int = 5000,
              control_steps: int = 20) -> dict[str, Any]:
    """Time the twin's camera and physics.

    Args:
        frames: depth frames timed (after 2 warm-up frames).
        task: scene to time.
        physics_steps: ``mj_step`` calls timed.
        control_steps: :meth:`TwinEnv.step` calls timed (no rendering).

    Returns:
        ``{"backend", "width", "height", "frames", "render_ms": {p50, p99, mean}, "capture_ms": {...},
        "preprocess_ms": {...}, "points_per_frame", "physics_steps_per_s", "control_steps_per_s",
        "context_s", "machine"}``; times in milliseconds / seconds as named.
    """
    if frames < 1 or physics_steps < 1 or control_steps < 1:
        raise ValueError("frames, physics_steps and control_steps must be >= 1")
    model = build_scene(task)
    data = mujoco.MjData(model)
    data.qpos[:6] = READY_Q[:6]
    data.ctrl[:6] = READY_Q[:6]
    mujoco.mj_forward(model, data)
    for _ in range(100):
        mujoco.mj_step(model, data)
    pre = CloudPreprocessor(calibration=twin_calibration())
    t0 = time.perf_counter()
    cam = DepthCamera(model, data)
    context_s = time.perf_counter() - t0
    render, capture, prep = [], [], []
    n_points = 0
    with cam:
        for _ in range(2):
            cam.points()
        for i in range(frames):
            t = time.perf_counter()
            xyz, _ = cam.points()
            render.append(time.perf_counter() - t)
            t = time.perf_counter()
            cloud = cam.capture()
            capture.append(time.perf_counter() - t)
            t = time.perf_counter()
            pre(cloud, seed=i)
            prep.append(time.perf_counter() - t)
            n_points = int(xyz.shape[0])
    t = time.perf_counter()
    for _ in range(physics_steps):
        mujoco.mj_step(model, data)
    physics_s = time.perf_counter() - t
    with TwinEnv(task, render=False) as env:
        spec = env.task.splits()["train"][0]
        env.reset(spec=spec, seed=0)
        action = np.r_[READY_Q[:6], 0.07]
        t = time.perf_counter()
        for _ in range(control_steps):
            env.step(action)
        control_s = time.perf_counter() - t
    return {
        "backend": gl_backend(),
        "task": task,
        "width": cam.intrinsics.width,
        "height": cam.intrinsics.height,
        "frames": frames,
        "render_ms": _stats(render),
        "capture_ms": _stats(capture),
        "preprocess_ms": _stats(prep),
        "points_per_frame": n_points,
        "context_s": context_s,
        "physics_steps_per_s": physics_steps / physics_s,
        "control_steps_per_s": control_steps / control_s,
        "machine": f"{platform.machine()}, {os.cpu_count()} cpus",
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--task", default="move_pill_bottle")
    parser.add_argument("--physics-steps", type=int, default=5000)
    args = parser.parse_args(argv)
    print(json.dumps(bench_sim(frames=args.frames, task=args.task, physics_steps=args.physics_steps), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
