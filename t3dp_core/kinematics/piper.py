"""AgileX PiPer kinematics: the URDF table as data, forward kinematics, the tool Jacobian and a DLS IK.

Numpy and scipy (no mujoco, no rclpy). The tables below are the single source of truth for both this module and
the MuJoCo twin (:mod:`t3dp_sim.piper_mjcf`). Numbers from AgileX's
``piper_description.urdf`` (joint origins, axes and limits as listed in the tables).

Frames and units
----------------
* Every pose is a 4x4 homogeneous transform of a link frame expressed in ``base_link`` [m]. ``base_link``
  sits on the table top: its origin is on the table surface (z = 0 is the table top).
* Joint vectors are in t3dp order (:data:`t3dp_core.robot.JOINT_NAMES`): joint1..joint6 [rad], then the
  gripper opening [m] (0 .. 0.07). Each finger moves half the opening: ``joint7 = opening / 2`` and
  ``joint8 = -opening / 2`` (URDF prismatic joints, 0 .. 0.035 m and -0.035 .. 0 m).
* URDF ``rpy`` convention: fixed axes X, then Y, then Z, ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` =
  ``Rotation.from_euler("xyz", rpy)`` (:func:`t3dp_core.kinematics.rotation.rpy_to_matrix`); a joint's origin
  is the parent->child transform at zero motion and the joint axis is expressed in the child frame.
* Rotation conversions live in :mod:`t3dp_core.kinematics.rotation` (scipy; quaternions are (x, y, z, w)).

Tool point
----------
``"tool"`` is the midpoint of the two fingertip pads, with the ``gripper_base`` orientation. A pad is the
distal :data:`PAD_LENGTH` (20 mm) of a finger's inner face (the finger boxes of the link extents table:
finger link frame x -0.028..0.028, y -0.076..0 with the tip at y = 0, inner face z = 0). The pad centre is
at finger-frame ``(0, -0.010, 0)``; both pad centres lie at gripper_base z = 0.1358 - 0.010 and their
midpoint does not move with the opening: :data:`TOOL_OFFSET` = (0, 0, 0.1258) m in the ``gripper_base``
frame (within 1e-7 m; computed from the table). The tool z axis is the approach direction (from the
gripper base out between the fingers); the fingers close along the tool y axis.

Zero pose
---------
At q = 0 the arm is folded (that is what the URDF table gives; it does not "stand upright"): link2 points
backwards (link3 origin at x = -0.282, z = 0.162 m), the forearm comes forward over it and the tool sits at (0.1815, 0, 0.2241) m pointing forward
(tool z ~ +x). Working poses have joint2 ~ 1.3 .. 1.9 and joint3 ~ -0.9 .. -1.3 rad.

Top-down reachability (computed with :func:`top_down_reachability`; IK within 1e-5 m / 1e-4 rad, joint limits
enforced, collisions not checked)
--------------------------------------------------------------------------------------------------------
Joint 1 turns the whole arm about the base z axis, so reachability depends on the horizontal radius
r = sqrt(x^2 + y^2) and the tool height z only. Straight down (tool z along -z of base_link), rotation about the
vertical free, the tool point reaches:

    =========  ==================
    tool z     radius r [m]
    =========  ==================
    0.00-0.01  0.05 .. 0.47
    0.02       0.05 .. 0.46
    0.05       0.05 .. 0.43
    0.08       0.09 .. 0.39
    0.10       0.13 .. 0.36
    0.12       0.19 .. 0.29
    >= 0.13    nowhere
    =========  ==================

So the region x 0.20-0.40 m, |y| <= 0.20 m is fully reachable straight-down for tool heights 0.00 .. 0.05 m
except the far corners (r > 0.43 .. 0.46 m, e.g. (0.40, 0.20)); at 0.08 m for r <= 0.39, at 0.10 m for r <= 0.36;
higher than about 0.125 m the gripper cannot point straight down at all: joint 5 (|q5| <= 1.22 rad) saturates -
the wrist must bend further the higher the wrist is carried. Lift/transfer above that height with a tilted
gripper, or keep pre-grasp heights <= 0.10 m. Within the region every grasp yaw is reachable once a yaw and
its pi-flip are both allowed (joint 6 spans 240 degrees; ``gripper_flip=True`` in :func:`solve_ik`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from t3dp_core.kinematics.rotation import matrix_to_rotvec, rpy_to_matrix, yaw_matrix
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
    "READY_Q",
    "IKResult",
    "KinematicsError",
    "rpy_to_matrix",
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


def _origin_transform(joint: JointSpec) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rpy_to_matrix(joint.origin_rpy)
    t[:3, 3] = joint.origin_xyz
    return t


# Hand-written on purpose (not scipy): the FK (per joint) and every IK iteration (6 joints + 1 log) call these
# two, and scipy's ``Rotation.from_rotvec(...).as_matrix()`` / ``Rotation.from_matrix(...).as_rotvec()`` are
# slower on such small inputs (object construction and checks dominate). Measured on the 2-core dev machine
# (timeit, a few hundred calls, min of rounds): Rodrigues 31-44 us vs scipy 52-67 us per call, log 134-168 us
# vs 267-307 us; FK of one q 1.2-2.3x and a 4-target IK 1.1-1.6x slower with scipy's rotation.
# tests/test_kinematics.py checks both against scipy.
def _axis_rotation(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues: (N,) angles about a unit axis -> (N,3,3) (= ``Rotation.from_rotvec(angle * axis).as_matrix()``)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    s = np.sin(angle)[:, None, None]
    c = np.cos(angle)[:, None, None]
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


def _rotation_log(rot: np.ndarray) -> np.ndarray:
    """(N,3,3) rotations -> (N,3) rotation vectors [rad] (axis * angle; = ``Rotation.from_matrix(rot).as_rotvec()``)."""
    cos = np.clip((np.trace(rot, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    vee = np.stack([rot[:, 2, 1] - rot[:, 1, 2], rot[:, 0, 2] - rot[:, 2, 0], rot[:, 1, 0] - rot[:, 0, 1]], -1)
    out = np.empty_like(vee)
    small = angle < 1e-6
    out[small] = 0.5 * vee[small]
    big = ~small & (angle < np.pi - 1e-4)
    out[big] = (angle[big] / (2.0 * np.sin(angle[big])))[:, None] * vee[big]
    near_pi = ~small & ~big
    if np.any(near_pi):  # within 1e-4 rad of a half turn (rare): scipy, exact there (the hand-written axis from
        out[near_pi] = matrix_to_rotvec(rot[near_pi])  # (R + I) / 2 was off by up to ~1e-5); speed is moot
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


def _as_batch(q: np.ndarray, *, what: str = "q") -> tuple[np.ndarray, bool]:
    """(7,)/(6,)/(N,7)/(N,6) -> ((N, 7) float array, whether the input was a single vector)."""
    arr = np.asarray(q, dtype=np.float64)
    single = arr.ndim == 1
    if single:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] not in (6, 7):
        raise KinematicsError(f"{what} must have shape (7,) or (N, 7) (joint1..joint6 [rad], gripper opening [m]), "
                              f"or (6,) / (N, 6) for the arm only; got shape {np.shape(q)}")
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


#: Straight-down tool orientation at joint1 = joint6 = 0 (columns = tool axes in base_link): tool x along base
#: -x, the fingers closing along base +y, tool z (approach) along base -z.
_TOP_DOWN_0 = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])


def top_down_rotation(yaw: float = 0.0) -> np.ndarray:
    """Tool orientation pointing straight down (tool z along -z of base_link), as a 3x3 rotation.

    ``yaw`` [rad] turns the gripper about the vertical: ``Rz(yaw) @ R0`` where ``R0`` is the natural top-down
    orientation in front of the base (joint1 = joint6 = 0): tool x along base -x, fingers closing along base
    +y. A parallel grasp at ``yaw`` equals one at ``yaw + pi`` (see ``gripper_flip`` in :func:`solve_ik`).
    """
    return yaw_matrix(yaw) @ _TOP_DOWN_0


@dataclass(frozen=True)
class IKResult:
    """Outcome of :func:`solve_ik`.

    ``q`` (7,) is within the joint limits (the gripper opening is carried over from ``q0``);
    ``position_error`` [m] is the distance from the reached tool point to the target, ``orientation_error``
    [rad] the angle between the reached and the target orientation (between the tool z axes only with
    ``free_yaw``; 0 without a target rotation). ``residual = position_error + rot_weight * orientation_error``
    [m]. ``converged`` is True only when both errors are within the tolerances. ``target_rot`` is the
    orientation actually solved for (the flipped one when ``gripper_flip`` chose it; ``None`` without one).
    """

    q: np.ndarray
    position_error: float
    orientation_error: float
    residual: float
    converged: bool
    iterations: int
    attempts: int
    target_rot: np.ndarray | None


_ARM_CHAIN = tuple((_ORIGINS[j.name][:3, :3].copy(), _ORIGINS[j.name][:3, 3].copy(), np.asarray(j.axis, dtype=float))
                   for j in ARM_JOINTS)
_GRIPPER_IN_LINK6 = _ORIGINS[PIPER_JOINTS[6].name]
_FLIP = np.diag([-1.0, -1.0, 1.0])  # rotation by pi about the tool z axis


def _arm_pose_jacobian(q6: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Single-configuration fast path: tool rotation (3,3), tool point (3,), Jacobian (6,6) in base_link."""
    rot = np.eye(3)
    pos = np.zeros(3)
    axes = np.empty((6, 3))
    origins = np.empty((6, 3))
    for i, (r_o, t_o, axis) in enumerate(_ARM_CHAIN):
        pos = pos + rot @ t_o
        rot = rot @ r_o
        axes[i] = rot @ axis
        origins[i] = pos
        rot = rot @ _axis_rotation(axis, np.array([q6[i]]))[0]
    pos = pos + rot @ _GRIPPER_IN_LINK6[:3, 3]
    rot = rot @ _GRIPPER_IN_LINK6[:3, :3]
    tool = pos + rot @ TOOL_OFFSET
    jac = np.concatenate([np.cross(axes, tool - origins).T, axes.T])
    return rot, tool, jac


def _orientation_error(rot: np.ndarray, target: np.ndarray, free_yaw: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """World-frame error rotation vector, the rows of the angular part that count, and the error angle [rad]."""
    if free_yaw:
        # the shortest-arc rotation vector taking tool z onto the target's, by hand like _rotation_log (per IK
        # iteration; ``Rotation.align_vectors`` is a least-squares solver, far heavier for one vector pair)
        z, zt = rot[:, 2], target[:, 2]
        axis = np.cross(z, zt)
        sin, cos = float(np.linalg.norm(axis)), float(np.dot(z, zt))
        angle = float(np.arctan2(sin, cos))
        if sin > 1e-12:
            err = axis * (angle / sin)
        else:
            err = np.zeros(3) if cos > 0 else np.pi * rot[:, 0]
        # rows perpendicular to the current tool z: the rotation about it is left free
        select = np.stack([rot[:, 0], rot[:, 1]])
        return err, select, angle
    err = _rotation_log((target @ rot.T)[None])[0]
    return err, np.eye(3), float(np.linalg.norm(err))


def _solve_once(target_pos: np.ndarray, target_rot: np.ndarray | None, q: np.ndarray, *, free_yaw: bool,
                rot_weight: float, damping: float, max_iterations: int, max_step: float,
                tol_pos: float, tol_rot: float, lower: np.ndarray, upper: np.ndarray
                ) -> tuple[np.ndarray, float, float, int]:
    """One DLS run from ``q``; returns the best iterate (q, position error, orientation error, iterations)."""
    q = np.clip(q.copy(), lower, upper)
    best = (np.inf, q.copy(), np.inf, np.inf)
    since_improved = 0
    it = 0
    for it in range(1, max_iterations + 1):
        rot, tool, jac = _arm_pose_jacobian(q)
        e_pos = target_pos - tool
        pos_err = float(np.linalg.norm(e_pos))
        if target_rot is None:
            rot_err = 0.0
            j, e = jac[:3], e_pos
        else:
            e_rot, select, rot_err = _orientation_error(rot, target_rot, free_yaw)
            j = np.concatenate([jac[:3], rot_weight * (select @ jac[3:])])
            e = np.concatenate([e_pos, rot_weight * (select @ e_rot)])
        residual = pos_err + rot_weight * rot_err
        if residual < best[0] - 1e-9:
            best = (residual, q.copy(), pos_err, rot_err)
            since_improved = 0
        else:
            since_improved += 1
        if (pos_err <= tol_pos and rot_err <= tol_rot) or since_improved > 40:
            break
        # damping shrinks near the solution so the last iterations converge fast
        lam2 = damping**2 * min(1.0, float(np.linalg.norm(e)) / 0.01)
        dq = j.T @ np.linalg.solve(j @ j.T + lam2 * np.eye(j.shape[0]), e)
        step = float(np.max(np.abs(dq)))
        if step > max_step:
            dq *= max_step / step
        q_new = np.clip(q[:6] + dq, lower[:6], upper[:6])
        if np.allclose(q_new, q[:6], atol=1e-12, rtol=0.0):
            break  # pinned against the limits
        q[:6] = q_new
    _, q_best, pe, re = best
    return q_best, pe, re, it


def solve_ik(target_pos: np.ndarray, *, target_rot: np.ndarray | None = None, q0: np.ndarray,
             free_yaw: bool = False, gripper_flip: bool = False, rot_weight: float = 0.2,
             damping: float = 0.05, max_iterations: int = 300, max_step: float = 0.3, tol_pos: float = 1e-5,
             tol_rot: float = 1e-4, restarts: int = 8, seed: int = 0) -> IKResult:
    """Damped-least-squares IK of the tool frame, joint limits enforced by clamping after every step.

    Uses the analytic Jacobian (:func:`tool_jacobian`); the damping factor shrinks near the solution.

    Args:
        target_pos: (3,) tool point target [m, in base_link].
        target_rot: optional (3, 3) target orientation of the tool frame in base_link (columns = tool axes), e.g.
            :func:`top_down_rotation`. ``None`` solves for the position only.
        q0: (7,) or (6,) initial joint vector (t3dp order); the gripper opening is carried over unchanged.
        free_yaw: with ``target_rot``, constrain only the tool z axis (the rotation about it is free).
        gripper_flip: with ``target_rot``, also accept ``target_rot`` turned by pi about the tool z axis (the
            same parallel grasp); the better of the two is returned (``IKResult.target_rot`` says which).
        rot_weight: metres per radian weighting the orientation error against the position error.
        damping: DLS damping factor lambda [m].
        max_iterations: iterations per attempt; ``max_step``: largest joint change per iteration [rad].
        tol_pos, tol_rot: convergence tolerances [m], [rad].
        restarts: extra attempts from random in-limit seeds (deterministic via ``seed``) when the attempt from
            ``q0`` does not converge; the best attempt is returned.

    Returns:
        :class:`IKResult`. For an unreachable target the closest in-limit configuration found is returned with
        ``converged=False`` and its (large) residual: it never claims success it did not reach.

    Raises:
        KinematicsError: on a malformed target, rotation, q0 or option.
    """
    tp = np.asarray(target_pos, dtype=np.float64)
    if tp.shape != (3,) or not np.all(np.isfinite(tp)):
        raise KinematicsError(f"target_pos must be a finite (3,) position [m], got shape {np.shape(target_pos)}")
    rotations: list[np.ndarray | None] = [None]
    if target_rot is not None:
        tr = np.asarray(target_rot, dtype=np.float64)
        if tr.shape != (3, 3) or not np.allclose(tr @ tr.T, np.eye(3), atol=1e-6) or np.linalg.det(tr) < 0:
            raise KinematicsError("target_rot must be a proper 3x3 rotation matrix (columns = tool axes)")
        rotations = [tr, tr @ _FLIP] if gripper_flip else [tr]
    elif free_yaw or gripper_flip:
        raise KinematicsError("free_yaw and gripper_flip need a target_rot")
    q_init, single = _as_batch(q0, what="q0")
    if not single:
        raise KinematicsError(f"q0 must be a single (7,) or (6,) joint vector, got shape {np.shape(q0)}")
    if rot_weight <= 0 or damping < 0 or max_iterations < 1 or max_step <= 0 or restarts < 0:
        raise KinematicsError("need rot_weight > 0, damping >= 0, max_iterations >= 1, max_step > 0, restarts >= 0")
    lower, upper = POSITION_LOWER.copy(), POSITION_UPPER.copy()
    rng = np.random.default_rng(seed)
    seeds = [q_init[0]]
    for _ in range(restarts):
        s = q_init[0].copy()
        s[:6] = rng.uniform(lower[:6], upper[:6])
        seeds.append(s)
    best: tuple[float, np.ndarray, float, float, int, np.ndarray | None] | None = None
    attempts = 0
    done = False
    for start in seeds:
        for rot in rotations:
            attempts += 1
            q, pe, re, it = _solve_once(tp, rot, start, free_yaw=free_yaw, rot_weight=rot_weight, damping=damping,
                                        max_iterations=max_iterations, max_step=max_step, tol_pos=tol_pos,
                                        tol_rot=tol_rot, lower=lower, upper=upper)
            residual = pe + rot_weight * re
            if best is None or residual < best[0]:
                best = (residual, q, pe, re, it, rot)
            if pe <= tol_pos and re <= tol_rot:
                done = True
                break
        if done:
            break
    assert best is not None
    residual, q, pe, re, it, rot = best
    return IKResult(q=q, position_error=pe, orientation_error=re, residual=residual,
                    converged=bool(pe <= tol_pos and re <= tol_rot), iterations=it, attempts=attempts,
                    target_rot=None if rot is None else rot.copy())


#: A top-down configuration: tool straight down at about (0.25, 0, 0.10) m in base_link, natural yaw (a good
#: IK seed for the grasp region).
READY_Q: np.ndarray = np.array([0.0, 1.4893, -0.9457, 0.0, 1.1149, 0.0, 0.0])
READY_Q.setflags(write=False)


def top_down_reachability(xs: np.ndarray, ys: np.ndarray, zs: np.ndarray, *, yaw: float | None = None,
                          restarts: int = 8) -> np.ndarray:
    """Boolean grid (len(xs), len(ys), len(zs)): is the straight-down tool pose at (x, y, z) reachable?

    Positions [m, in base_link]. The tool z axis points along -z of base; ``yaw=None`` leaves the rotation about
    it free, otherwise :func:`top_down_rotation` ``(yaw)`` or its pi-flip is required. Reachable means the IK
    converged (1e-4 m, 1e-3 rad) within the joint limits; collisions are not checked.
    """
    out = np.zeros((len(xs), len(ys), len(zs)), dtype=bool)
    rot = top_down_rotation(0.0 if yaw is None else yaw)
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            for k, z in enumerate(zs):
                res = solve_ik(np.array([x, y, z], dtype=np.float64), target_rot=rot, q0=READY_Q,
                               free_yaw=yaw is None, gripper_flip=yaw is not None, restarts=restarts)
                out[i, j, k] = res.converged
    return out
