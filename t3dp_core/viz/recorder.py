"""One Rerun layout for the whole stack.

    rec = RerunRecorder("t3dp", rrd_path="run.rrd")          # or spawn=True / connect=True for a live viewer
    rec.raw_cloud(cloud_xyz_camera, T_base_camera, stamp_ns=t)  # decimated
    rec.policy_points(points_512, stamp_ns=t)
    rec.chunk(actions_16x7, stamp_ns=t, period_s=0.1)           # joint curves + end-effector path (FK)
    rec.instruction("Pick up ...", stamp_ns=t)
    rec.latency("policy_ms", 23.0, stamp_ns=t)
    rec.close()

Entities: ``world/camera/raw_points`` (camera frame under ``world/camera``'s transform), ``world/policy_points``,
``world/chunk/ee_path`` ([m, base_link]), ``chunk/<joint>`` (2-D curves: x = time from the observation [s],
y = target [rad] / [m]), ``commands/<joint>`` and ``latency/<name>`` (time series), ``instruction`` (text log).
Time lines: ``stamp`` (sensor time, seconds).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from t3dp_core.robot import JOINT_NAMES


def default_blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="scene (base_link)"),
            rrb.Vertical(
                rrb.Spatial2DView(origin="chunk", name="predicted chunk: joint targets vs time [s]"),
                rrb.TimeSeriesView(origin="commands", name="first action per chunk"),
                rrb.TimeSeriesView(origin="latency", name="latency [ms]"),
                rrb.TextLogView(origin="instruction", name="instructions"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


class RerunRecorder:
    """A Rerun recording stream with t3dp's entity layout; to a .rrd file and/or a live viewer."""

    def __init__(self, app_id: str = "t3dp", *, rrd_path: str | os.PathLike | None = None, spawn: bool = False,
                 connect_url: str | None = None, raw_decimation: int = 8) -> None:
        if rrd_path is None and not spawn and connect_url is None:
            raise ValueError("RerunRecorder needs rrd_path, spawn=True or connect_url")
        self.stream = rr.RecordingStream(app_id)
        self.raw_decimation = max(1, int(raw_decimation))
        self.rrd_path = Path(rrd_path) if rrd_path is not None else None
        if self.rrd_path is not None:
            self.rrd_path.parent.mkdir(parents=True, exist_ok=True)
            self.stream.save(str(self.rrd_path), default_blueprint=default_blueprint())
        if spawn:
            self.stream.spawn(default_blueprint=default_blueprint())
        elif connect_url is not None:
            self.stream.connect_grpc(connect_url, default_blueprint=default_blueprint())
        self.stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._camera_pose: tuple | None = None

    def _at(self, stamp_ns: int) -> None:
        self.stream.set_time("stamp", duration=stamp_ns / 1e9)

    def raw_cloud(self, xyz_camera: np.ndarray, T_base_camera: np.ndarray, *, stamp_ns: int) -> None:  # noqa: N803
        """The raw cloud [m, camera optical frame], every ``raw_decimation``-th point."""
        self._at(stamp_ns)
        pose = (tuple(np.round(T_base_camera[:3, 3], 9)), tuple(np.round(T_base_camera[:3, :3].ravel(), 9)))
        if pose != self._camera_pose:
            self.stream.log("world/camera", rr.Transform3D(translation=T_base_camera[:3, 3], mat3x3=T_base_camera[:3, :3]), static=True)
            self._camera_pose = pose
        pts = np.asarray(xyz_camera)[:: self.raw_decimation]
        pts = pts[np.isfinite(pts).all(axis=1)]
        self.stream.log("world/camera/raw_points", rr.Points3D(pts, colors=(150, 150, 150), radii=0.0015))

    def policy_points(self, points: np.ndarray, *, stamp_ns: int) -> None:
        """The policy's 512 points [m, base_link]."""
        self._at(stamp_ns)
        self.stream.log("world/policy_points", rr.Points3D(points, colors=(255, 120, 0), radii=0.004))

    def workspace(self, lo, hi) -> None:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        self.stream.log("world/workspace", rr.Boxes3D(mins=[lo], sizes=[hi - lo], colors=(80, 160, 255)), static=True)

    def target(self, xyz, *, stamp_ns: int, label: str = "target") -> None:
        self._at(stamp_ns)
        self.stream.log("world/target", rr.Points3D([xyz], colors=(0, 200, 0), radii=0.01, labels=[label]))

    def chunk(self, actions: np.ndarray, *, stamp_ns: int, period_s: float, executed: int = 8) -> None:
        """A predicted chunk (H, 7): joint curves over the horizon and the FK end-effector path."""
        from t3dp_core.kinematics.piper import tool_position

        actions = np.asarray(actions, float)
        self._at(stamp_ns)
        t = np.arange(actions.shape[0]) * period_s
        for j, name in enumerate(JOINT_NAMES):
            self.stream.log(f"chunk/{name}", rr.LineStrips2D([np.stack([t, actions[:, j]], axis=1)], labels=[name]))
            self.stream.log(f"commands/{name}", rr.Scalars(actions[0, j]))
        path = tool_position(actions).reshape(-1, 3)
        self.stream.log("world/chunk/ee_path", rr.LineStrips3D([path], colors=(0, 180, 255), radii=0.002))
        self.stream.log("world/chunk/ee_executed", rr.Points3D(path[:executed], colors=(0, 90, 255), radii=0.004))

    def instruction(self, text: str, *, stamp_ns: int, level: str = "INFO") -> None:
        self._at(stamp_ns)
        self.stream.log("instruction", rr.TextLog(text, level=level))

    def latency(self, name: str, value_ms: float, *, stamp_ns: int) -> None:
        self._at(stamp_ns)
        self.stream.log(f"latency/{name}", rr.Scalars(float(value_ms)))

    def close(self) -> None:
        self.stream.flush()
        self.stream.disconnect()

    def __enter__(self) -> RerunRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
