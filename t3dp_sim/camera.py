"""The twin's D435i: metric depth rendered by MuJoCo, back-projected to a realsense-ros point cloud.

    with DepthCamera(model, data) as cam:
        cloud = cam.capture()            # CloudBuffer, frame camera_depth_optical_frame, point_step 20

Pipeline per frame: ``mujoco.Renderer`` with depth rendering (metric z along the optical axis [m]; pixels
that see nothing read the far clip) -> optional :class:`DepthNoise` (stereo noise growing with depth^2 and
random dropout) -> pixels at the far clip or with z <= 0 dropped (realsense-ros drops z <= 0) -> back-projection
with the pinhole intrinsics ``x = (u - cx) z / fx, y = (v - cy) z / fy`` in ``camera_depth_optical_frame``
(x right, y down, z forward [m]) -> :func:`t3dp_core.pointcloud.encode_realsense_cloud` (x, y, z float32 at
0, 4, 8, rgb at 16, point_step 20, unorganised, row-major pixel order).

Off-screen GL: set ``MUJOCO_GL=egl`` (or ``osmesa``) before mujoco is first imported; this module sets
``egl`` as the default when nothing else is set. Both run on Mesa llvmpipe without a display.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from t3dp_core.pointcloud.layout import REALSENSE_FRAME, CloudBuffer, encode_realsense_cloud  # noqa: E402
from t3dp_core.pointcloud.synthetic import Intrinsics  # noqa: E402
from t3dp_sim.scene import CAMERA_NAME  # noqa: E402

__all__ = ["DepthNoise", "DepthCamera", "CameraError", "gl_backend", "camera_intrinsics"]


class CameraError(RuntimeError):
    """The depth camera cannot be created or used (no GL backend, unknown camera, closed camera)."""


def gl_backend() -> str:
    """The GL backend MuJoCo actually uses in this process: ``egl``, ``osmesa``, ``glfw`` or ``disabled``.

    MuJoCo picks it from ``MUJOCO_GL`` when it is first imported; changing the variable later has no effect,
    so this reads the chosen context class rather than the environment.
    """
    from mujoco import gl_context

    cls = getattr(gl_context, "GLContext", None)
    if cls is None:
        return "disabled"
    return str(cls.__module__).rsplit(".", 1)[-1]


@dataclass(frozen=True)
class DepthNoise:
    """Stereo-camera depth noise.

    ``sigma_z = stereo_coefficient * z^2`` [m] (z [m]): the D435i's RMS error is about
    ``z^2 * subpixel / (fx * baseline)`` = 0.08 / (385 px * 0.050 m) = 0.0042 / m, i.e. ~2 mm at 0.7 m.
    ``dropout``: fraction of the valid pixels, drawn uniformly at random per frame, that return no depth
    (z = 0, hence dropped). ``offset_m``: constant depth bias [m] (0 by default).
    """

    stereo_coefficient: float = 0.0042
    dropout: float = 0.01
    offset_m: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.stereo_coefficient) and self.stereo_coefficient >= 0.0):
            raise ValueError(f"stereo_coefficient must be >= 0 [1/m], got {self.stereo_coefficient}")
        if not (math.isfinite(self.dropout) and 0.0 <= self.dropout < 1.0):
            raise ValueError(f"dropout must be a fraction in [0, 1), got {self.dropout}")
        if not math.isfinite(self.offset_m):
            raise ValueError(f"offset_m must be finite [m], got {self.offset_m}")

    def apply(self, depth: np.ndarray, valid: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Noisy depth (same shape) and the updated validity mask; ``depth`` [m] is modified in place."""
        z = depth[valid]
        if self.stereo_coefficient > 0.0:
            z = z + self.stereo_coefficient * z * z * rng.standard_normal(z.shape, dtype=np.float32)
        z = z + np.float32(self.offset_m)
        depth[valid] = z
        valid &= depth > 0.0
        if self.dropout > 0.0:
            valid &= rng.random(depth.shape, dtype=np.float32) >= self.dropout
        return depth, valid


def camera_intrinsics(model: mujoco.MjModel, camera: str | int = CAMERA_NAME, *, width: int, height: int) -> Intrinsics:
    """Pinhole intrinsics [px] of a MuJoCo camera rendered at ``width`` x ``height`` (integer-pixel-centre
    convention, as librealsense reports them).

    For a camera with ``sensorsize`` (the intrinsic model of :func:`t3dp_sim.scene.camera_mjcf`) the focal lengths
    and the principal offset scale with the render size; otherwise the focal length follows ``fovy`` and the
    principal point is the image centre ((W-1)/2, (H-1)/2).
    """
    cam = model.camera(camera)
    cid = cam.id
    sensor = np.asarray(model.cam_sensorsize[cid], dtype=np.float64)
    if sensor[0] > 0 and sensor[1] > 0:
        fx_len, fy_len, px_len, py_len = (float(v) for v in model.cam_intrinsic[cid])
        sx, sy = width / sensor[0], height / sensor[1]
        return Intrinsics(width=width, height=height, fx=fx_len * sx, fy=fy_len * sy,
                          cx=(width - 1) / 2.0 - px_len * sx, cy=(height - 1) / 2.0 + py_len * sy)
    fy = (height / 2.0) / math.tan(math.radians(float(model.cam_fovy[cid])) / 2.0)
    return Intrinsics(width=width, height=height, fx=fy, fy=fy, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0)


class DepthCamera:
    """Renders the fixed camera ``camera`` of ``model`` and returns realsense-layout clouds.

    Args:
        model, data: the MuJoCo model and the data to render (read at each :meth:`capture`).
        width, height: image size [px]; must fit the model's off-screen buffer.
        noise: optional :class:`DepthNoise`; ``None`` renders exact depth.
        seed: seed of the noise generator (see :meth:`reseed`).
        camera: name of the MuJoCo camera.
        color: also render RGB (one extra render pass) into the cloud's ``rgb`` field; otherwise rgb is 0.
        frame_id: the cloud's frame (realsense-ros: ``camera_depth_optical_frame``).

    Raises:
        CameraError: unknown camera, no usable off-screen GL backend, or a size the buffer cannot hold.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, *, width: int = 640, height: int = 480,
                 noise: DepthNoise | None = None, seed: int = 0, camera: str = CAMERA_NAME, color: bool = False,
                 frame_id: str = REALSENSE_FRAME) -> None:
        if width <= 0 or height <= 0:
            raise CameraError(f"image size must be positive, got {width} x {height}")
        try:
            model.camera(camera)
        except KeyError:
            names = [model.camera(i).name for i in range(model.ncam)]
            raise CameraError(f"model has no camera {camera!r} (cameras: {names})") from None
        buf_w, buf_h = int(model.vis.global_.offwidth), int(model.vis.global_.offheight)
        if width > buf_w or height > buf_h:
            raise CameraError(f"{width} x {height} does not fit the model's {buf_w} x {buf_h} off-screen framebuffer "
                              "(<visual><global offwidth/offheight>; build_scene sizes it to the intrinsics)")
        backend = gl_backend()
        if backend == "disabled":
            raise CameraError("MUJOCO_GL disables rendering; set MUJOCO_GL=egl (or osmesa) before importing mujoco")
        if backend == "glfw" and not os.environ.get("DISPLAY"):
            raise CameraError("MuJoCo was imported without MUJOCO_GL and would render through GLFW, but there is no "
                              "display: set MUJOCO_GL=egl (or osmesa) before mujoco is first imported")
        self.model = model
        self.data = data
        self.camera = camera
        self.noise = noise
        self.color = bool(color)
        self.frame_id = frame_id
        self.intrinsics = camera_intrinsics(model, camera, width=width, height=height)
        try:
            self._renderer = mujoco.Renderer(model, height=height, width=width)
        except Exception as exc:  # GL context creation (EGL/OSMesa) failures come as various types
            raise CameraError(f"cannot create an off-screen MuJoCo renderer with MUJOCO_GL={backend}: {exc}; "
                              "try MUJOCO_GL=osmesa (set before mujoco is imported)") from exc
        self._renderer.enable_depth_rendering()
        self._depth = np.empty((height, width), dtype=np.float32)
        self._rgb = np.empty((height, width, 3), dtype=np.uint8) if self.color else None
        k = self.intrinsics
        u = (np.arange(width, dtype=np.float32) - np.float32(k.cx)) / np.float32(k.fx)
        v = (np.arange(height, dtype=np.float32) - np.float32(k.cy)) / np.float32(k.fy)
        self._ray_x = np.broadcast_to(u[None, :], (height, width)).reshape(-1).copy()
        self._ray_y = np.broadcast_to(v[:, None], (height, width)).reshape(-1).copy()
        self._far = float(model.vis.map.zfar * model.stat.extent)
        self._rng = np.random.default_rng(seed)
        self._closed = False

    # ------------------------------------------------------------------------------------------ lifecycle

    def reseed(self, seed: int) -> None:
        """Restart the noise generator (same seed -> same noise sequence)."""
        self._rng = np.random.default_rng(seed)

    def close(self) -> None:
        """Free the GL context (idempotent)."""
        if not self._closed:
            self._renderer.close()
            self._closed = True

    def __enter__(self) -> DepthCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort; close() explicitly
        try:
            self.close()
        except Exception:
            pass

    # ------------------------------------------------------------------------------------------ frames

    @property
    def far_clip_m(self) -> float:
        """Far clip distance [m]: pixels rendered at it saw nothing and are dropped."""
        return self._far

    def render_depth(self) -> np.ndarray:
        """(H, W) float32 depth [m] along the optical axis, exact (no noise); far-clip pixels read ``far_clip_m``.

        The array is reused by the next call: copy it to keep it.
        """
        if self._closed:
            raise CameraError("the camera is closed")
        self._renderer.update_scene(self.data, camera=self.camera)
        self._renderer.render(out=self._depth)
        return self._depth

    def render_rgb(self) -> np.ndarray:
        """(H, W, 3) uint8 colour image of the same view (one extra render pass)."""
        if self._closed:
            raise CameraError("the camera is closed")
        out = self._rgb if self._rgb is not None else np.empty((*self._depth.shape, 3), np.uint8)
        self._renderer.disable_depth_rendering()
        try:
            self._renderer.update_scene(self.data, camera=self.camera)
            self._renderer.render(out=out)
        finally:
            self._renderer.enable_depth_rendering()
        return out

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """Render and back-project: ``(xyz, pixel_index)`` with xyz (N, 3) float32 [m, camera optical frame]
        of the valid pixels (noise applied if configured) and their row-major pixel indices (N,)."""
        depth = self.render_depth()
        valid = (depth > 0.0) & (depth < np.float32(self._far * 0.999))
        if self.noise is not None:
            depth, valid = self.noise.apply(depth, valid, self._rng)
        idx = np.flatnonzero(valid)
        z = depth.reshape(-1)[idx]
        xyz = np.empty((idx.size, 3), dtype=np.float32)
        np.multiply(self._ray_x[idx], z, out=xyz[:, 0])
        np.multiply(self._ray_y[idx], z, out=xyz[:, 1])
        xyz[:, 2] = z
        return xyz, idx

    def capture(self, *, stamp_ns: int | None = None) -> CloudBuffer:
        """One frame as a realsense-ros cloud (see the module docstring).

        Args:
            stamp_ns: header stamp [ns]; default the simulation time ``data.time``.
        """
        xyz, idx = self.points()
        rgb = None
        if self.color:
            rgb = self.render_rgb().reshape(-1, 3)[idx]
        stamp = int(round(self.data.time * 1e9)) if stamp_ns is None else int(stamp_ns)
        cloud = encode_realsense_cloud(xyz, rgb=rgb, frame_id=self.frame_id, stamp_ns=stamp)
        cloud.extras["intrinsics"] = self.intrinsics
        return cloud
