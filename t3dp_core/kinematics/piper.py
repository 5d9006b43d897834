"""AgileX PiPer kinematics: the URDF table as data, forward kinematics, the tool Jacobian and a DLS IK.

Numpy only (no mujoco, no rclpy). The tables below are the single source of truth for both this module and
the MuJoCo twin (:mod:`t3dp_sim.piper_mjcf`). Numbers from ``shared/piper/kinematics.md`` (AgileX
``piper_description.urdf``).

Frames and units
----------------
* Every pose is a 4x4 homogeneous transform of a link frame expressed in ``base_link`` [m]. ``base_link``
  sits on the table top: its origin is on the table surface (z = 0 is the table top).
* Joint vectors are in t3dp order (:data:`t3dp_core.robot.JOINT_NAMES`): joint1..joint6 [rad], then the
  gripper opening [m] (0 .. 0.07). Each finger moves half the opening: ``joint7 = opening / 2`` and
  ``joint8 = -opening / 2`` (URDF prismatic joints, 0 .. 0.035 m and -0.035 .. 0 m).
* URDF ``rpy`` convention: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``; a joint's origin is the parent->child
  transform at zero motion and the joint axis is expressed in the child frame.

Tool point
----------
``"tool"`` is the midpoint of the two fingertip pads, with the ``gripper_base`` orientation. A pad is the
distal :data:`PAD_LENGTH` (20 mm) of a finger's inner face (the finger boxes of the link extents table:
finger link frame x -0.028..0.028, y -0.076..0 with the tip at y = 0, inner face z = 0). The pad centre is
at finger-frame ``(0, -0.010, 0)``; both pad centres lie at gripper_base z = 0.1358 - 0.010 and their
midpoint does not move with the opening: :data:`TOOL_OFFSET` = (0, 0, 0.1258) m in the ``gripper_base``
frame (within 1e-7 m; computed from the table). The tool z axis is the approach direction (from the
gripper base out between the fingers); the fingers close along the tool y axis.

Top-down reachability (computed with :func:`top_down_reachability`, yaw free, joint limits enforced)
-----------------------------------------------------------------------------------------------------
With the tool z axis along -z of ``base_link`` ("straight down") the arm reaches, within 1 mm:

* tool height z = 0.02 m (grasping the centre of a 4 cm object on the table): x 0.20 .. 0.40 m for
  |y| <= 0.20 m wherever the horizontal radius sqrt(x^2 + y^2) lies in about 0.19 .. 0.42 m;
* tool heights 0.02 .. 0.25 m: every grid point of x 0.20..0.40, |y| <= 0.20 (step 0.05 m) is reachable
  except a few far corners (radius > ~0.42 m at the lower heights, see the test) - the regional table
  printed by ``python -m t3dp_core.kinematics.piper`` is the authoritative one.

Joint 5 (|q5| <= 1.22 rad) is what limits low, near targets; joint 2 >= 0 and joint 3 <= 0 limit far ones.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from t3dp_core.robot import JOINT_NAMES, POSITION_LOWER, POSITION_UPPER

__all__ = [
    "JointSpec",
    "LinkInertial",
    "LinkExtent",
    "PIPER_JOINTS",
    "PIPER_INERTIALS",
    "PIPER_EXTENTS",
    "LINK_NAMES",
    "ARM_JOINTS",
    "FINGER_JOINTS",
    "PAD_LENGTH",
    "TOOL_OFFSET",
    "TOOL_FRAME",
    "IKResult",
    "KinematicsError",
    "rpy_to_matrix",
    "matrix_to_quat",
    "forward_kinematics",
    "tool_pose",
    "tool_position",
    "tool_jacobian",
    "top_down_rotation",
    "solve_ik",
    "top_down_reachability",
]

Vec3 = tuple[float, float, float]


class KinematicsError(ValueError):
    """A joint vector, target or option handed to the PiPer kinematics is malformed."""


# ----------------------------------------------------------------------------------------------------------
# The robot description as data
# ----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class JointSpec:
    """One URDF joint: parent->child transform ``origin`` (xyz [m], rpy [rad]) and motion along ``axis``.

    ``axis`` is expressed in the child frame; ``lower``/``upper`` are [rad] (revolute) or [m] (prismatic) and
    ``None`` for the fixed joint; ``max_velocity`` is [rad/s] or [m/s].
    """

    name: str
    type: Literal["revolute", "prismatic", "fixed"]
    parent: str
    child: str
    origin_xyz: Vec3
    origin_rpy: Vec3
    axis: Vec3 = (0.0, 0.0, 1.0)
    lower: float | None = None
    upper: float | None = None
    max_velocity: float | None = None


@dataclass(frozen=True)
class LinkInertial:
    """Mass [kg], centre of mass [m] and principal inertia [kg m^2] in the link frame (axes = link axes)."""

    link: str
    mass: float
    com: Vec3
    diag_inertia: Vec3


@dataclass(frozen=True)
class LinkExtent:
    """Axis-aligned bounding box of a link's visual mesh in the link frame [m]."""

    link: str
    lower: Vec3
    upper: Vec3

    @property
    def center(self) -> np.ndarray:
        return (np.asarray(self.lower) + np.asarray(self.upper)) / 2.0

    @property
    def half_size(self) -> np.ndarray:
        return (np.asarray(self.upper) - np.asarray(self.lower)) / 2.0


#: The URDF joint table, parents before children.
PIPER_JOINTS: tuple[JointSpec, ...] = (
    JointSpec("joint1", "revolute", "base_link", "link1", (0.0, 0.0, 0.123), (0.0, 0.0, 0.0),
              (0.0, 0.0, 1.0), -2.618, 2.618, 5.0),
    JointSpec("joint2", "revolute", "link1", "link2", (0.0, 0.0, 0.0), (1.5708, -0.1359, -3.1416),
              (0.0, 0.0, 1.0), 0.0, 3.14, 5.0),
    JointSpec("joint3", "revolute", "link2", "link3", (0.28503, 0.0, 0.0), (0.0, 0.0, -1.7939),
              (0.0, 0.0, 1.0), -2.967, 0.0, 5.0),
    JointSpec("joint4", "revolute", "link3", "link4", (-0.021984, -0.25075, 0.0), (1.5708, 0.0, 0.0),
              (0.0, 0.0, 1.0), -1.745, 1.745, 5.0),
    JointSpec("joint5", "revolute", "link4", "link5", (0.0, 0.0, 0.0), (-1.5708, 0.0, 0.0),
              (0.0, 0.0, 1.0), -1.22, 1.22, 5.0),
    JointSpec("joint6", "revolute", "link5", "link6", (8.8259e-05, -0.091, 0.0), (1.5708, 0.0, 0.0),
              (0.0, 0.0, 1.0), -2.0944, 2.0944, 3.0),
    JointSpec("joint6_to_gripper_base", "fixed", "link6", "gripper_base", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    JointSpec("joint7", "prismatic", "gripper_base", "link7", (0.0, 0.0, 0.1358), (1.5708, 0.0, 0.0),
              (0.0, 0.0, 1.0), 0.0, 0.035, 1.0),
    JointSpec("joint8", "prismatic", "gripper_base", "link8", (0.0, 0.0, 0.1358), (1.5708, 0.0, -3.1416),
              (0.0, 0.0, -1.0), -0.035, 0.0, 1.0),
)

#: Inertial data per link (link frame).
PIPER_INERTIALS: tuple[LinkInertial, ...] = (
    LinkInertial("base_link", 1.02, (-0.0047, 0.0, 0.0415), (0.00267, 0.00283, 0.000896)),
    LinkInertial("link1", 0.71, (0.0001, 0.0001, -0.0044), (0.000489, 0.000405, 0.00044)),
    LinkInertial("link2", 1.17, (0.1987, -0.0109, 0.0014), (0.00117, 0.0679, 0.0677)),
    LinkInertial("link3", 0.5, (-0.0203, -0.1339, -0.0005), (0.0136, 0.00045, 0.0138)),
    LinkInertial("link4", 0.38, (-0.0001, 0.0009, -0.0050), (0.000185, 0.00019, 0.000155)),
    LinkInertial("link5", 0.383, (0.0, -0.0566, -0.0037), (0.00166, 0.000185, 0.00164)),
    LinkInertial("link6", 0.007, (-0.0001, 0.0, -0.0020), (5.73e-07, 5.73e-07, 1.07e-06)),
    LinkInertial("gripper_base", 0.45, (-0.0002, 0.0001, 0.0321), (0.000929, 0.000714, 0.000394)),
    LinkInertial("link7", 0.025, (0.0007, -0.0492, 0.0097), (7.37e-05, 7.81e-06, 7.47e-05)),
    LinkInertial("link8", 0.025, (0.0007, -0.0492, 0.0097), (7.37e-05, 7.81e-06, 7.47e-05)),
)

#: Link extents (bounding boxes of the visual meshes, link frame).
PIPER_EXTENTS: tuple[LinkExtent, ...] = (
    LinkExtent("base_link", (-0.058, -0.040, 0.000), (0.040, 0.040, 0.086)),
    LinkExtent("link1", (-0.036, -0.037, -0.043), (0.036, 0.041, 0.030)),
    LinkExtent("link2", (-0.031, -0.065, -0.049), (0.317, 0.032, 0.049)),
    LinkExtent("link3", (-0.056, -0.215, -0.040), (0.030, 0.030, 0.041)),
    LinkExtent("link4", (-0.033, -0.028, -0.036), (0.030, 0.033, 0.028)),
    LinkExtent("link5", (-0.030, -0.090, -0.032), (0.030, 0.023, 0.029)),
    LinkExtent("link6", (-0.018, -0.017, -0.004), (0.017, 0.017, 0.000)),
    LinkExtent("gripper_base", (-0.040, -0.072, 0.000), (0.031, 0.072, 0.063)),
    LinkExtent("link7", (-0.028, -0.076, 0.000), (0.028, 0.000, 0.026)),
    LinkExtent("link8", (-0.028, -0.076, 0.000), (0.028, 0.000, 0.026)),
)

#: Every link, base first, in table order.
LINK_NAMES: tuple[str, ...] = ("base_link",) + tuple(j.child for j in PIPER_JOINTS)
#: The six arm joints (revolute), in t3dp order.
ARM_JOINTS: tuple[JointSpec, ...] = PIPER_JOINTS[:6]
#: The two finger joints (joint7, joint8 = -joint7).
FINGER_JOINTS: tuple[JointSpec, ...] = PIPER_JOINTS[7:9]
#: Name of the tool frame in :func:`forward_kinematics` (and of the MuJoCo site).
TOOL_FRAME = "tool"
#: Length of the distal part of each finger's inner face that counts as the pad [m].
PAD_LENGTH = 0.020

_JOINT_BY_CHILD = {j.child: j for j in PIPER_JOINTS}
assert tuple(j.name for j in ARM_JOINTS) == JOINT_NAMES[:6]
assert np.allclose([j.lower for j in ARM_JOINTS], POSITION_LOWER[:6])
assert np.allclose([j.upper for j in ARM_JOINTS], POSITION_UPPER[:6])

# ----------------------------------------------------------------------------------------------------------
# Rotation helpers
# ----------------------------------------------------------------------------------------------------------


def rpy_to_matrix(rpy: Vec3 | np.ndarray) -> np.ndarray:
    """URDF roll-pitch-yaw [rad] to a 3x3 rotation: ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    """3x3 rotation to a unit quaternion (w, x, y, z) with w >= 0 (MuJoCo convention)."""
    m = np.asarray(rot, dtype=np.float64)
    if m.shape != (3, 3):
        raise KinematicsError(f"matrix_to_quat expects a 3x3 matrix, got shape {m.shape}")
    tr = np.trace(m)
    if tr > 0.0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array([(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s])
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array([(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array([(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0.0 else -q


def _origin_transform(joint: JointSpec) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rpy_to_matrix(joint.origin_rpy)
    t[:3, 3] = joint.origin_xyz
    return t


def _axis_rotation(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues: (N,) angles about a unit axis -> (N,3,3)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    s = np.sin(angle)[:, None, None]
    c = np.cos(angle)[:, None, None]
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


def _rotation_log(rot: np.ndarray) -> np.ndarray:
    """(N,3,3) rotations -> (N,3) rotation vectors [rad] (axis * angle)."""
    cos = np.clip((np.trace(rot, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    vee = np.stack([rot[:, 2, 1] - rot[:, 1, 2], rot[:, 0, 2] - rot[:, 2, 0], rot[:, 1, 0] - rot[:, 0, 1]], -1)
    out = np.empty_like(vee)
    small = angle < 1e-6
    out[small] = 0.5 * vee[small]
    big = ~small & (angle < np.pi - 1e-4)
    out[big] = (angle[big] / (2.0 * np.sin(angle[big])))[:, None] * vee[big]
    near_pi = ~small & ~big
    for i in np.flatnonzero(near_pi):  # axis from the symmetric part, sign from the skew part
        b = (rot[i] + np.eye(3)) / 2.0
        col = int(np.argmax(np.diag(b)))
        axis = b[:, col] / np.sqrt(max(b[col, col], 1e-12))
        if np.dot(axis, vee[i]) < 0.0:
            axis = -axis
        out[i] = angle[i] * axis / np.linalg.norm(axis)
    return out


_ORIGINS: dict[str, np.ndarray] = {j.name: _origin_transform(j) for j in PIPER_JOINTS}


def _pad_centre_in_gripper_base(finger: JointSpec) -> np.ndarray:
    extent = next(e for e in PIPER_EXTENTS if e.link == finger.child)
    pad = np.array([extent.center[0], extent.upper[1] - PAD_LENGTH / 2.0, extent.lower[2], 1.0])
    return (_ORIGINS[finger.name] @ pad)[:3]


#: Tool point (midpoint of the two fingertip pad centres) in the gripper_base frame [m]; ~(0, 0, 0.1258).
TOOL_OFFSET: np.ndarray = (_pad_centre_in_gripper_base(FINGER_JOINTS[0])
                           + _pad_centre_in_gripper_base(FINGER_JOINTS[1])) / 2.0
TOOL_OFFSET.setflags(write=False)

# ----------------------------------------------------------------------------------------------------------
# Forward kinematics
# ----------------------------------------------------------------------------------------------------------


def _as_batch(q: np.ndarray, *, width: int = 7, what: str = "q") -> tuple[np.ndarray, bool]:
    arr = np.asarray(q, dtype=np.float64)
    single = arr.ndim == 1
    if single:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] not in (6, 7) or (width == 7 and arr.shape[1] != 7 and arr.shape[1] != 6):
        raise KinematicsError(f"{what} must have shape (7,) or (N, 7) (joint1..joint6 [rad], gripper opening [m]); "
                              f"got {np.shape(q)}")
    if not np.all(np.isfinite(arr)):
        raise KinematicsError(f"{what} contains non-finite values")
    if arr.shape[1] == 6:  # arm only: gripper closed
        arr = np.concatenate([arr, np.zeros((arr.shape[0], 1))], axis=1)
    return arr, single


def _joint_values(q: np.ndarray) -> dict[str, np.ndarray]:
    values = {j.name: q[:, i] for i, j in enumerate(ARM_JOINTS)}
    half = q[:, 6] / 2.0
    values[FINGER_JOINTS[0].name] = half
    values[FINGER_JOINTS[1].name] = -half
    return values


def forward_kinematics(q: np.ndarray) -> dict[str, np.ndarray]:
    """Poses of every link and of the tool frame in ``base_link``.

    Args:
        q: (7,) or (N, 7) joint vector in t3dp order: joint1..joint6 [rad], gripper opening [m]. A (6,) /
            (N, 6) arm-only vector is accepted and means a closed gripper. Values are not clamped to limits.

    Returns:
        ``{link_name: T}`` for every name in :data:`LINK_NAMES` plus ``"tool"``; each ``T`` is a 4x4
        homogeneous transform (``(N, 4, 4)`` for batched input) of that frame in ``base_link`` [m].
    """
    qb, single = _as_batch(q)
    n = qb.shape[0]
    values = _joint_values(qb)
    poses: dict[str, np.ndarray] = {"base_link": np.broadcast_to(np.eye(4), (n, 4, 4)).copy()}
    for joint in PIPER_JOINTS:
        motion = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
        axis = np.asarray(joint.axis, dtype=np.float64)
        if joint.type == "revolute":
            motion[:, :3, :3] = _axis_rotation(axis, values[joint.name])
        elif joint.type == "prismatic":
            motion[:, :3, 3] = values[joint.name][:, None] * axis
        poses[joint.child] = poses[joint.parent] @ _ORIGINS[joint.name] @ motion
    tool = poses["gripper_base"].copy()
    tool[:, :3, 3] = poses["gripper_base"][:, :3, 3] + poses["gripper_base"][:, :3, :3] @ TOOL_OFFSET
    poses[TOOL_FRAME] = tool
    if single:
        return {k: v[0] for k, v in poses.items()}
    return poses


def tool_pose(q: np.ndarray) -> np.ndarray:
    """4x4 (or (N,4,4)) pose of the tool frame in ``base_link`` [m]."""
    return forward_kinematics(q)[TOOL_FRAME]


def tool_position(q: np.ndarray) -> np.ndarray:
    """Tool point [m, in base_link]: (N, 3) for any input (a single q gives (1, 3))."""
    qb, _ = _as_batch(q)
    return forward_kinematics(qb)[TOOL_FRAME][:, :3, 3]


def tool_jacobian(q: np.ndarray, *, orientation: bool = True) -> np.ndarray:
    """Analytic geometric Jacobian of the tool frame w.r.t. joint1..joint6, in ``base_link``.

    Built from the joint axes: column i is ``[a_i x (p_tool - p_i); a_i]`` with ``a_i`` the world axis and
    ``p_i`` the origin of joint i. Rows: tool linear velocity [m/s] (3) and, if ``orientation``, angular
    velocity [rad/s] (3), per joint rate [rad/s]. The gripper opening does not move the tool point.

    Returns:
        (6, 6) or (3, 6); batched input gives (N, 6, 6) / (N, 3, 6).
    """
    qb, single = _as_batch(q)
    poses = forward_kinematics(qb)
    p_tool = poses[TOOL_FRAME][:, :3, 3]
    cols = []
    for joint in ARM_JOINTS:
        frame = poses[joint.child]
        a = frame[:, :3, :3] @ np.asarray(joint.axis, dtype=np.float64)
        lin = np.cross(a, p_tool - frame[:, :3, 3])
        cols.append(np.concatenate([lin, a], axis=1) if orientation else lin)
    jac = np.stack(cols, axis=2)
    return jac[0] if single else jac


# ----------------------------------------------------------------------------------------------------------
# Inverse kinematics
# ----------------------------------------------------------------------------------------------------------


def top_down_rotation(yaw: float = 0.0) -> np.ndarray:
    """Tool orientation pointing straight down (tool z = -z of base_link).

    ``yaw`` [rad] is the heading of the tool x axis in the base xy plane (0: tool x along base +x); the fingers
    close along tool y.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    x = np.array([c, s, 0.0])
    z = np.array([0.0, 0.0, -1.0])
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


@dataclass(frozen=True)
class IKResult:
    """Outcome of :func:`solve_ik`.

    ``q`` (7,) is within the joint limits (the gripper opening is carried over from ``q0``);
    ``position_error`` [m] is the distance from the reached tool point to the target, ``orientation_error``
    [rad] the angle between the reached and the target orientation (tool z axes only with ``free_yaw``; 0
    without a target rotation). ``residual = position_error + rot_weight * orientation_error`` [m];
    ``converged`` is True only when both errors are within the tolerances.
    """

    q: np.ndarray
    position_error: float
    orientation_error: float
    residual: float
    converged: bool
    iterations: int
    attempts: int = field(default=1)


def _orientation_error(rot: np.ndarray, target: np.ndarray, free_yaw: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Error rotation vector (world) and the row selector for the angular part; plus the angle [rad]."""
    if free_yaw:
        z, zt = rot[:, 2], target[:, 2]
        axis = np.cross(z, zt)
        sin, cos = np.linalg.norm(axis), float(np.dot(z, zt))
        angle = float(np.arctan2(sin, cos))
        err = axis * (angle / sin) if sin > 1e-12 else (np.zeros(3) if cos > 0 else np.pi * rot[:, 0])
        # rows perpendicular to the current tool z: the rotation about it is left free
        helper = rot[:, 0]
        b1 = helper - np.dot(helper, z) * z
        b1 /= np.linalg.norm(b1)
        select = np.stack([b1, np.cross(z, b1)])
        return err, select, angle
    err = _rotation_log((target @ rot.T)[None])[0]
    return err, np.eye(3), float(np.linalg.norm(err))


def _solve_once(target_pos: np.ndarray, target_rot: np.ndarray | None, q: np.ndarray, *, free_yaw: bool,
                rot_weight: float, damping: float, max_iterations: int, max_step: float,
                tol_pos: float, tol_rot: float, lower: np.ndarray, upper: np.ndarray
                ) -> tuple[np.ndarray, float, float, int]:
    q = np.clip(q.copy(), lower, upper)
    pos_err = rot_err = np.inf
    it = 0
    for it in range(1, max_iterations + 1):
        pose = tool_pose(q)
        e_pos = target_pos - pose[:3, 3]
        pos_err = float(np.linalg.norm(e_pos))
        jac = tool_jacobian(q)
        if target_rot is None:
            rot_err = 0.0
            j, e = jac[:3], e_pos
        else:
            e_rot, select, rot_err = _orientation_error(pose[:3, :3], target_rot, free_yaw)
            j = np.concatenate([jac[:3], rot_weight * (select @ jac[3:])])
            e = np.concatenate([e_pos, rot_weight * (select @ e_rot)])
        if pos_err <= tol_pos and rot_err <= tol_rot:
            break
        # damping scaled down near the solution so the last iterations converge quadratically
        lam2 = damping**2 * min(1.0, float(np.linalg.norm(e)) / 0.01)
        dq = j.T @ np.linalg.solve(j @ j.T + lam2 * np.eye(j.shape[0]), e)
        step = float(np.max(np.abs(dq)))
        if step > max_step:
            dq *= max_step / step
        q_new = np.clip(q[:6] + dq, lower[:6], upper[:6])
        if np.allclose(q_new, q[:6], atol=1e-12, rtol=0.0):
            break  # stuck against the limits
        q[:6] = q_new
    return q, pos_err, rot_err, it


def solve_ik(target_pos: np.ndarray, *, target_rot: np.ndarray | None = None, q0: np.ndarray,
             free_yaw: bool = False, rot_weight: float = 0.2, damping: float = 0.05,
             max_iterations: int = 300, max_step: float = 0.3, tol_pos: float = 1e-4,
             tol_rot: float = 1e-3, restarts: int = 8, seed: int = 0) -> IKResult:
    """Damped-least-squares IK of the tool frame, joint limits enforced by clamping every step.

    Args:
        target_pos: (3,) tool point target [m, in base_link].
        target_rot: optional (3, 3) target orientation of the tool frame in base_link (columns = tool axes);
            e.g. :func:`top_down_rotation`. ``None`` solves for the position only.
        q0: (7,) or (6,) initial joint vector (t3dp order); the gripper opening is carried over unchanged.
        free_yaw: with ``target_rot``, constrain only the tool z axis (rotation about it is free).
        rot_weight: metres per radian weighting the orientation error against the position error.
        damping: DLS damping factor lambda [m].
        max_iterations: iterations per attempt; max_step: largest joint change per iteration [rad].
        tol_pos, tol_rot: convergence tolerances [m], [rad].
        restarts: extra attempts from random in-limit seeds (deterministic, ``seed``) when the first attempt
            from ``q0`` does not converge; the best attempt is returned.

    Returns:
        :class:`IKResult`. An unreachable target returns the closest in-limit configuration found with
        ``converged=False`` and a large residual; it never claims success.

    Raises:
        KinematicsError: on a malformed target, rotation or q0.
    """
    tp = np.asarray(target_pos, dtype=np.float64)
    if tp.shape != (3,) or not np.all(np.isfinite(tp)):
        raise KinematicsError(f"target_pos must be a finite (3,) position [m], got {np.shape(target_pos)}")
    tr: np.ndarray | None = None
    if target_rot is not None:
        tr = np.asarray(target_rot, dtype=np.float64)
        if tr.shape != (3, 3) or not np.allclose(tr @ tr.T, np.eye(3), atol=1e-6) or np.linalg.det(tr) < 0:
            raise KinematicsError("target_rot must be a proper 3x3 rotation matrix")
    elif free_yaw:
        raise KinematicsError("free_yaw needs a target_rot (its z axis is the approach direction)")
    q_init, single = _as_batch(q0, what="q0")
    if not single:
        raise KinematicsError(f"q0 must be a single (7,) joint vector, got {np.shape(q0)}")
    if rot_weight <= 0 or damping < 0 or max_iterations < 1 or max_step <= 0 or restarts < 0:
        raise KinematicsError("rot_weight, max_step > 0; damping >= 0; max_iterations >= 1; restarts >= 0")
    lower = POSITION_LOWER.copy()
    upper = POSITION_UPPER.copy()
    rng = np.random.default_rng(seed)
    best: tuple[float, np.ndarray, float, float, int] | None = None
    attempts = 0
    seeds = [q_init[0]]
    for _ in range(restarts):
        s = q_init[0].copy()
        s[:6] = rng.uniform(lower[:6], upper[:6])
        seeds.append(s)
    for start in seeds:
        attempts += 1
        q, pe, re, it = _solve_once(tp, tr, start, free_yaw=free_yaw, rot_weight=rot_weight, damping=damping,
                                    max_iterations=max_iterations, max_step=max_step, tol_pos=tol_pos,
                                    tol_rot=tol_rot, lower=lower, upper=upper)
        residual = pe + rot_weight * re
        if best is None or residual < best[0]:
            best = (residual, q, pe, re, it)
        if pe <= tol_pos and re <= tol_rot:
            break
    assert best is not None
    residual, q, pe, re, it = best
    return IKResult(q=q, position_error=pe, orientation_error=re, residual=residual,
                    converged=bool(pe <= tol_pos and re <= tol_rot), iterations=it, attempts=attempts)


def top_down_reachability(xs: np.ndarray, ys: np.ndarray, zs: np.ndarray, *, q0: np.ndarray | None = None,
                          free_yaw: bool = True, yaw: float = 0.0, restarts: int = 8) -> np.ndarray:
    """Boolean grid (len(xs), len(ys), len(zs)): is the straight-down tool pose at (x, y, z) reachable?

    Positions [m, in base_link]; the tool z axis points along -z of base; with ``free_yaw`` any rotation about
    it is allowed, otherwise the tool x axis has heading ``yaw`` [rad].
    """
    start = READY_Q if q0 is None else np.asarray(q0, dtype=np.float64)
    out = np.zeros((len(xs), len(ys), len(zs)), dtype=bool)
    rot = top_down_rotation(yaw)
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            for k, z in enumerate(zs):
                res = solve_ik(np.array([x, y, z]), target_rot=rot, q0=start, free_yaw=free_yaw,
                               restarts=restarts)
                out[i, j, k] = res.converged
    return out


#: A configuration with the gripper pointing straight down in front of the base (a good IK seed).
READY_Q: np.ndarray = np.array([0.0, 1.0, -1.0, 0.0, 0.0, 0.0, 0.0])
__all__.append("READY_Q")
