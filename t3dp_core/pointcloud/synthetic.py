"""Analytic depth scenes in the D435i's geometry, for benchmarks and tests that must not need MuJoCo.

A pinhole camera (640x480, fx = fy = 385, cx = 320, cy = 240 by default) posed by a :class:`Calibration`
looks at a table top (z = 0 in base_link), the floor beyond it and a few primitive objects (upright cylinders,
axis-aligned boxes, spheres). Every pixel hits
something, so a frame is exactly width * height points, as a realsense cloud of that size would be.

    python -c "from t3dp_core.pointcloud.synthetic import *; print(scene_cloud().num_points)"
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from t3dp_core.calibration import Calibration
from t3dp_core.pointcloud.layout import CloudBuffer, encode_realsense_cloud


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the depth stream [px]."""

    width: int = 640
    height: int = 480
    fx: float = 385.0
    fy: float = 385.0
    cx: float = 320.0
    cy: float = 240.0

    def rays(self) -> np.ndarray:
        """(H*W, 3) camera-frame ray directions with z = 1, row-major over pixels."""
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        d = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u, dtype=float)], axis=-1)
        return d.reshape(-1, 3)


#: D435i depth stream profiles: name -> intrinsics [px] of the depth image the cloud is deprojected from
#: (realsense-ros ``depth_module.depth_profile:=WxHx30``; "212x120" is 424x240 through the decimation filter of
#: magnitude 2). The twin renders any of them (``t3dp sim demos/eval --camera``); 640x480 is the default.
DEPTH_PROFILES: dict[str, Intrinsics] = {
    "640x480": Intrinsics(),
    "424x240": Intrinsics(width=424, height=240, fx=213.0, fy=213.0, cx=211.5, cy=119.5),
    "212x120": Intrinsics(width=212, height=120, fx=106.5, fy=106.5, cx=105.5, cy=59.5),
}
#: The profile the robot's camera runs with (docs/robot.md's launch line, ``t3dp bench graph``'s default): the
#: D435i's native 424x240 mode, 2.0 MB per cloud against 6.1 MB at 640x480. Session 20, on a 2-core machine: the
#: graph's p99 within 100 ms in 13 of 15 runs (57.0-218.9; all 5 with the ONNX Runtime denoiser) against none of 5 (138.7-326.3),
#: and a bundle trained on 640x480 clouds kept its dev-split
#: success (90.0 against 93.3 %, paired -3.3 [-10.0, +0.0]): after the crop, the 4 mm voxel filter and the
#: 512-point sampling the policy sees nearly the same points (docs/deployment.md, "Latency").
ROBOT_DEPTH_PROFILE = "424x240"


@dataclass(frozen=True)
class Cylinder:
    """Upright cylinder standing on the table: centre (x, y) [m, base_link], radius and height [m]."""

    x: float
    y: float
    radius: float
    height: float


@dataclass(frozen=True)
class Box:
    """Axis-aligned box: min and max corners [m, base_link]."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]


@dataclass(frozen=True)
class Sphere:
    """Sphere anywhere in the scene (e.g. the calibration target held by the gripper): centre [m, base_link],
    radius [m]."""

    center: tuple[float, float, float]
    radius: float


#: Any primitive :func:`render_points` can intersect.
SceneObject = Cylinder | Box | Sphere

DEFAULT_OBJECTS: tuple[Cylinder | Box, ...] = (
    Cylinder(x=0.30, y=0.08, radius=0.02, height=0.08),
    Box(lo=(0.22, -0.12, 0.0), hi=(0.30, -0.09, 0.03)),
)

#: A coarse arm above the workspace (upper arm, forearm, wrist and gripper boxes) [m, base_link], so the crop
#: holds what it holds on the robot: the objects plus the arm.
ARM_PROXY: tuple[Box, ...] = (
    Box(lo=(0.10, -0.035, 0.20), hi=(0.30, 0.035, 0.26)),
    Box(lo=(0.27, -0.03, 0.12), hi=(0.31, 0.03, 0.22)),
    Box(lo=(0.26, -0.07, 0.06), hi=(0.32, 0.07, 0.12)),
)

TABLE_HALF_EXTENT = (0.2, 0.8, -0.6, 0.6)  # x_min, x_max, y_min, y_max [m] of the table top
FLOOR_Z = -0.75


def _hit_plane(origin: np.ndarray, dirs: np.ndarray, z: float, bounds=None) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (z - origin[2]) / dirs[:, 2]
    t = np.where(t > 0, t, np.inf)
    if bounds is not None:
        p = origin + t[:, None] * dirs
        inside = (p[:, 0] >= bounds[0]) & (p[:, 0] <= bounds[1]) & (p[:, 1] >= bounds[2]) & (p[:, 1] <= bounds[3])
        t = np.where(inside, t, np.inf)
    return t


def _hit_cylinder(origin: np.ndarray, dirs: np.ndarray, c: Cylinder) -> np.ndarray:
    ox, oy = origin[0] - c.x, origin[1] - c.y
    a = dirs[:, 0] ** 2 + dirs[:, 1] ** 2
    b = 2 * (ox * dirs[:, 0] + oy * dirs[:, 1])
    cc = ox * ox + oy * oy - c.radius**2
    disc = b * b - 4 * a * cc
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b - np.sqrt(disc)) / (2 * a)
    z_side = origin[2] + t_side * dirs[:, 2]
    t_side = np.where((disc >= 0) & (t_side > 0) & (z_side >= 0) & (z_side <= c.height), t_side, np.inf)
    t_top = _hit_plane(origin, dirs, c.height)
    p = origin + np.where(np.isfinite(t_top), t_top, 0)[:, None] * dirs
    on_cap = (p[:, 0] - c.x) ** 2 + (p[:, 1] - c.y) ** 2 <= c.radius**2
    t_top = np.where(on_cap, t_top, np.inf)
    return np.minimum(t_side, t_top)


def _hit_box(origin: np.ndarray, dirs: np.ndarray, box: Box) -> np.ndarray:
    lo, hi = np.asarray(box.lo), np.asarray(box.hi)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - origin) / dirs
        t2 = (hi - origin) / dirs
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    return np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf)


def _hit_sphere(origin: np.ndarray, dirs: np.ndarray, s: Sphere) -> np.ndarray:
    """Ray parameter of the first hit of the (outside) sphere surface; inf where a ray misses it."""
    oc = origin - np.asarray(s.center, dtype=np.float64)
    a = np.einsum("ij,ij->i", dirs, dirs)
    b = 2.0 * (dirs @ oc)
    cc = float(oc @ oc) - s.radius**2
    disc = b * b - 4.0 * a * cc
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / (2.0 * a)
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def _hit(origin: np.ndarray, dirs: np.ndarray, obj: SceneObject) -> np.ndarray:
    if isinstance(obj, Cylinder):
        return _hit_cylinder(origin, dirs, obj)
    if isinstance(obj, Sphere):
        return _hit_sphere(origin, dirs, obj)
    if isinstance(obj, Box):
        return _hit_box(origin, dirs, obj)
    raise TypeError(f"render_points: unsupported scene object {type(obj).__name__} (Cylinder, Box or Sphere)")


def render_points(
    calibration: Calibration,
    *,
    intrinsics: Intrinsics = Intrinsics(),
    objects: tuple[SceneObject, ...] = DEFAULT_OBJECTS,
) -> np.ndarray:
    """Camera-frame points (H*W, 3) [m] of the scene, one per pixel (z forward, x right, y down)."""
    R, origin = calibration.rotation, np.asarray(calibration.translation)
    rays_cam = intrinsics.rays()
    dirs = rays_cam @ R.T  # base-frame directions, scaled so that camera z = 1
    t = np.minimum(_hit_plane(origin, dirs, 0.0, TABLE_HALF_EXTENT), _hit_plane(origin, dirs, FLOOR_Z))
    for obj in objects:
        t = np.minimum(t, _hit(origin, dirs, obj))
    t = np.where(np.isfinite(t), t, 10.0)  # rays that see nothing read the far clip
    return (rays_cam * t[:, None]).astype(np.float32)  # camera z of a hit equals its ray parameter


def scene_cloud(
    calibration: Calibration | None = None,
    *,
    intrinsics: Intrinsics = Intrinsics(),
    objects: tuple[SceneObject, ...] = DEFAULT_OBJECTS,
    stamp_ns: int = 0,
) -> CloudBuffer:
    """A realsense-layout cloud (point_step 20, unorganised) of the analytic scene."""
    if calibration is None:
        from t3dp_core.calibration.defaults import twin_calibration

        calibration = twin_calibration()
    pts = render_points(calibration, intrinsics=intrinsics, objects=objects)
    rgb = np.full((pts.shape[0], 3), 128, np.uint8)
    return encode_realsense_cloud(pts, rgb=rgb, stamp_ns=stamp_ns)
