"""The twin's scenes: the PiPer on its table, the task's object as a free body and the D435i as a fixed camera.

    >>> model = build_scene("move_pill_bottle")
    >>> model.camera(CAMERA_NAME).name
    'd435i'

Frames and units
----------------
* World frame = ``base_link`` [m] (see :mod:`t3dp_sim.piper_mjcf`); the table top is z = 0.
* The task's object is the body :data:`OBJECT_BODY` with a free joint; its geom is :data:`OBJECT_GEOM`. It rests
  with its centre at :attr:`ObjectSpec.rest_height` above the table; its pose is (x, y, yaw) [m, m, rad] in the
  table plane (yaw about base +z; the stapler's long axis is its body x axis).
* The camera :data:`CAMERA_NAME` is placed exactly at the twin's ground-truth extrinsic
  (:func:`t3dp_core.calibration.defaults.twin_ground_truth`, the content of ``calibration/twin_d435i.yaml``).

Camera convention (optical frame vs MuJoCo camera frame)
--------------------------------------------------------
The calibration maps the OPTICAL frame ``camera_depth_optical_frame`` (x right, y down, z forward, as
realsense-ros publishes) into ``base_link``: ``p_base = R p_opt + t``. A MuJoCo camera looks along its own -z
with +y up and +x right, so its frame is the optical frame turned by pi about x::

    R_mujoco = R_opt @ diag(1, -1, -1)     (x_mj = x_opt, y_mj = -y_opt, z_mj = -z_opt)

and the MJCF camera gets ``pos = t`` and ``xyaxes = (x_opt, -y_opt)`` (both in base_link).

Intrinsics: the camera carries the D435i pinhole model (:class:`t3dp_core.pointcloud.synthetic.Intrinsics`,
fx = fy = 385 px, 640 x 480) through MuJoCo's ``focalpixel``/``principalpixel``/``resolution`` attributes, so the
vertical field of view is ``fovy = 2 atan(H / (2 fy))`` = 63.9 deg for fy = 385 at 480 px. MuJoCo puts pixel
centres at half-integers and the principal point at the image centre, i.e. at ((W-1)/2, (H-1)/2) in the
integer-pixel-centre convention librealsense uses; ``principalpixel = ((W-1)/2 - cx, cy - (H-1)/2)`` shifts it
onto (cx, cy) (signs verified by rendering: MuJoCo's image y is up), so back-projecting pixel (u, v) with
``x = (u - cx) z / fx, y = (v - cy) z / fy`` is exact.

Contacts: objects keep MuJoCo's default contact bits (they collide with the table and the finger pads), condim 4
(torsional friction, so a held or resting object does not spin), and ``multiccd`` is enabled so that the
cylinder standing on the table box gets a multi-point contact patch (a single-point cylinder-box contact rocks).
The pads (friction 1.5, priority 1) set the grasp friction: 2 x 1.5 x 20 N of grip against 0.6 / 1.5 N of weight.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Literal

os.environ.setdefault("MUJOCO_GL", "egl")  # before the first mujoco import: off-screen, no display needed

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from t3dp_core.calibration import Calibration  # noqa: E402
from t3dp_core.calibration.defaults import twin_ground_truth  # noqa: E402
from t3dp_core.kinematics.rotation import to_mujoco_quat, yaw_quat_xyzw  # noqa: E402
from t3dp_core.pointcloud.synthetic import Intrinsics  # noqa: E402
from t3dp_core.tasks import TASKS, get_task  # noqa: E402
from t3dp_sim.piper_mjcf import piper_mjcf  # noqa: E402

__all__ = [
    "CAMERA_NAME",
    "OBJECT_BODY",
    "OBJECT_GEOM",
    "D435I_INTRINSICS",
    "ObjectSpec",
    "PILL_BOTTLE",
    "STAPLER",
    "TASK_OBJECTS",
    "SceneError",
    "camera_axes",
    "camera_mjcf",
    "object_mjcf",
    "scene_mjcf",
    "build_scene",
    "camera_fovy_deg",
    "object_qpos_address",
    "set_object_pose",
    "get_object_pose",
]

CAMERA_NAME = "d435i"
OBJECT_BODY = "object"
OBJECT_GEOM = "object"
#: Depth-stream intrinsics of the twin's D435i (640 x 480, fx = fy = 385 px, cx = 320, cy = 240).
D435I_INTRINSICS = Intrinsics()
#: Near clip of the rendered depth [m] (the D435i's minimum range is ~0.1-0.3 m).
NEAR_CLIP_M = 0.05


class SceneError(ValueError):
    """A scene option (task, camera, object pose) is invalid."""


@dataclass(frozen=True)
class ObjectSpec:
    """A task object. Lengths [m], mass [kg].

    ``half_size``: cylinder (radius, half height) or box (half x, half y, half z), MuJoCo ``size`` semantics.
    ``grasp_height``: tool-point height above the table [m, base_link z] at which the expert grasps it.
    ``carry_height``: tool-point height for the approach and the carry [m]; <= 0.10 m so that a straight-down
    gripper reaches the whole placement region (r <= 0.36 m, :mod:`t3dp_core.kinematics.piper`).
    """

    name: str
    kind: Literal["cylinder", "box"]
    half_size: tuple[float, ...]
    mass: float
    rgba: tuple[float, float, float, float]
    grasp_height: float
    carry_height: float

    @property
    def rest_height(self) -> float:
        """Height of the centre above the table when the object rests upright [m]."""
        return float(self.half_size[1] if self.kind == "cylinder" else self.half_size[2])

    @property
    def top_height(self) -> float:
        """Height of the top face above the table when resting [m]."""
        return 2.0 * self.rest_height

    @property
    def grasp_width(self) -> float:
        """Width between the finger pads at a grasp [m] (diameter, or the box's y extent)."""
        return float(2.0 * (self.half_size[0] if self.kind == "cylinder" else self.half_size[1]))


#: Upright cylinder, radius 2 cm, height 8 cm, 60 g; grasped 1 cm above its centre.
PILL_BOTTLE = ObjectSpec("pill_bottle", "cylinder", (0.02, 0.04), 0.060, (0.95, 0.55, 0.10, 1.0),
                         grasp_height=0.050, carry_height=0.095)
#: Box 12 x 3.5 x 4 cm (long axis = body x), 150 g; grasped across its 3.5 cm width.
STAPLER = ObjectSpec("stapler", "box", (0.06, 0.0175, 0.02), 0.150, (0.15, 0.25, 0.75, 1.0),
                     grasp_height=0.024, carry_height=0.080)
#: The object of each placement task (``reach`` has none).
TASK_OBJECTS: dict[str, ObjectSpec] = {"move_pill_bottle": PILL_BOTTLE, "move_stapler": STAPLER}


def _f(values) -> str:
    return " ".join(f"{float(v):.12g}" for v in np.asarray(values, dtype=np.float64).ravel())


def camera_axes(T_base_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MJCF camera placement from an optical-frame extrinsic.

    Args:
        T_base_camera: 4x4 transform ``camera_depth_optical_frame -> base_link`` (x right, y down, z forward).

    Returns:
        ``(pos, x_axis, y_axis)`` [m, base_link]: the MuJoCo camera's position and its ``xyaxes`` (MuJoCo camera
        x = optical x, MuJoCo camera y = -optical y; it then looks along -z_mj = +z_opt).
    """
    T = np.asarray(T_base_camera, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise SceneError(f"T_base_camera must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise SceneError("T_base_camera's rotation is not a proper rotation matrix")
    return T[:3, 3].copy(), R[:, 0].copy(), -R[:, 1].copy()


def camera_mjcf(*, calibration: Calibration | None = None, intrinsics: Intrinsics = D435I_INTRINSICS,
                name: str = CAMERA_NAME) -> str:
    """``<camera>`` element of the D435i depth stream at ``calibration`` (default: the twin ground truth)."""
    cal = calibration if calibration is not None else twin_ground_truth()
    pos, xax, yax = camera_axes(cal.T_base_camera)
    w, h = intrinsics.width, intrinsics.height
    if w <= 0 or h <= 0 or intrinsics.fx <= 0 or intrinsics.fy <= 0:
        raise SceneError(f"intrinsics must have positive size and focal lengths, got {intrinsics}")
    ppx = (w - 1) / 2.0 - intrinsics.cx
    ppy = intrinsics.cy - (h - 1) / 2.0
    # sensorsize only switches MuJoCo to the intrinsic model (it excludes fovy; the implied vertical field of
    # view is 2 atan(h / (2 fy))); focalpixel/principalpixel are in pixels of ``resolution``.
    return (f'<camera name="{name}" mode="fixed" pos="{_f(pos)}" xyaxes="{_f(xax)} {_f(yax)}" '
            f'resolution="{w} {h}" sensorsize="{w * 1e-5:.9g} {h * 1e-5:.9g}" '
            f'focalpixel="{intrinsics.fx:.9g} {intrinsics.fy:.9g}" principalpixel="{ppx:.9g} {ppy:.9g}"/>')


def camera_fovy_deg(intrinsics: Intrinsics = D435I_INTRINSICS) -> float:
    """Vertical field of view [deg] of the pinhole model: ``2 atan(H / (2 fy))`` (63.9 deg for 385 px at 480)."""
    return math.degrees(2.0 * math.atan(intrinsics.height / (2.0 * intrinsics.fy)))


def object_mjcf(obj: ObjectSpec, *, pos: tuple[float, float] = (0.27, -0.15), yaw: float = 0.0) -> str:
    """``<body>`` of a task object resting upright at ``pos`` (x, y) [m, base_link] with ``yaw`` [rad]."""
    z = obj.rest_height
    quat = " ".join(f"{v:.9g}" for v in to_mujoco_quat(yaw_quat_xyzw(yaw)) + 0.0)  # MJCF (w, x, y, z), no "-0"
    contact = 'friction="1.0 0.01 0.0001" condim="4" solref="0.004 1" solimp="0.95 0.99 0.001"'
    return (f'<body name="{OBJECT_BODY}" pos="{pos[0]:.9g} {pos[1]:.9g} {z:.9g}" quat="{quat}">'
            f'<freejoint name="{OBJECT_BODY}_free"/>'
            f'<geom name="{OBJECT_GEOM}" type="{obj.kind}" size="{_f(obj.half_size)}" mass="{obj.mass:.9g}" '
            f'rgba="{_f(obj.rgba)}" {contact}/></body>')


def scene_mjcf(task_name: str, *, calibration: Calibration | None = None,
               intrinsics: Intrinsics = D435I_INTRINSICS) -> str:
    """MJCF of the task's scene: arm + table (:func:`piper_mjcf`), the object (if any) and the camera."""
    if task_name not in TASKS:
        raise SceneError(f"unknown task {task_name!r}; choose from {', '.join(TASKS)}")
    task = get_task(task_name)
    parts = []
    if task.object_name:
        parts.append(object_mjcf(TASK_OBJECTS[task_name], pos=task.nominal_start))
    parts.append(camera_mjcf(calibration=calibration, intrinsics=intrinsics))
    return piper_mjcf(extra_worldbody="\n".join("    " + p for p in parts), model_name=f"t3dp_twin_{task_name}",
                      offscreen_size=(intrinsics.width, intrinsics.height))


def build_scene(task_name: str, *, calibration: Calibration | None = None,
                intrinsics: Intrinsics = D435I_INTRINSICS) -> mujoco.MjModel:
    """Compiled scene of ``task_name`` (see the module docstring for frames, camera and contacts).

    Args:
        task_name: one of :data:`t3dp_core.tasks.TASKS`.
        calibration: camera extrinsic to place the MuJoCo camera at; default the twin's ground truth.
        intrinsics: depth-stream intrinsics [px]; the off-screen buffer is sized to them.

    Raises:
        SceneError: on an unknown task or an invalid camera.
    """
    model = mujoco.MjModel.from_xml_string(scene_mjcf(task_name, calibration=calibration, intrinsics=intrinsics))
    model.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_MULTICCD)
    extent = float(model.stat.extent)
    model.vis.map.znear = NEAR_CLIP_M / extent  # MuJoCo's clip planes are fractions of the model extent
    model.vis.map.zfar = 10.0 / extent  # 10 m: everything beyond reads as "no return"
    return model


def object_qpos_address(model: mujoco.MjModel) -> int:
    """First qpos index of the object's free joint (x, y, z, qw, qx, qy, qz: MuJoCo's scalar-first quaternion);
    SceneError without an object."""
    try:
        body = model.body(OBJECT_BODY)
    except KeyError:
        raise SceneError("this scene has no object (task 'reach'?)") from None
    return int(model.jnt_qposadr[model.body_jntadr[body.id]])


def set_object_pose(model: mujoco.MjModel, data: mujoco.MjData, x: float, y: float, yaw: float = 0.0, *,
                    z: float | None = None, obj: ObjectSpec | None = None) -> None:
    """Place the object upright at (x, y) [m, base_link] with ``yaw`` [rad] and zero velocity.

    ``z`` defaults to the resting centre height of ``obj`` (or of the geom's size when ``obj`` is None).
    Call ``mujoco.mj_forward`` afterwards to update derived quantities.
    """
    if not all(math.isfinite(v) for v in (x, y, yaw)) or (z is not None and not math.isfinite(z)):
        raise SceneError(f"object pose must be finite, got x={x}, y={y}, yaw={yaw}, z={z}")
    adr = object_qpos_address(model)
    if z is None:
        if obj is not None:
            z = obj.rest_height
        else:
            g = model.geom(OBJECT_GEOM)
            z = float(g.size[1] if g.type[0] == mujoco.mjtGeom.mjGEOM_CYLINDER else g.size[2])
    data.qpos[adr:adr + 3] = (x, y, z)
    data.qpos[adr + 3:adr + 7] = to_mujoco_quat(yaw_quat_xyzw(yaw))  # free-joint qpos: MuJoCo (w, x, y, z)
    dof = int(model.jnt_dofadr[model.body_jntadr[model.body(OBJECT_BODY).id]])
    data.qvel[dof:dof + 6] = 0.0


def get_object_pose(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """Object pose (7,): position [m, base_link] and unit quaternion, read from the free joint's qpos as is.

    The quaternion is in MuJoCo's scalar-first order (w, x, y, z), not t3dp's (x, y, z, w): this is the raw
    free-joint state (callers unpack ``w, x, y, z = pose[3:]``); :func:`t3dp_core.kinematics.rotation.from_mujoco_quat`
    ``(pose[3:])`` gives the t3dp order.
    """
    adr = object_qpos_address(model)
    return np.array(data.qpos[adr:adr + 7], dtype=np.float64)
