"""The AgileX PiPer as t3dp sees it: driver joint names, units and limits.

Facts from the PiPer robot description (``piper_description.urdf``) and the ``piper_ros`` driver: the driver
publishes ``/joint_states_single`` with names joint1..joint6 [rad] and the gripper opening [m], and takes the same
layout on ``/joint_ctrl_single`` (``docs/graph.md``). The proprioceptive state and the action of every t3dp dataset and
policy use this order and these units: joint1..joint6 [rad], then the gripper opening [m] (0 .. 0.07).
"""

from __future__ import annotations

import numpy as np

#: Names the AgileX driver uses on ``/joint_states_single`` and ``/joint_ctrl_single``, in t3dp order.
JOINT_NAMES: tuple[str, ...] = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "gripper")
ARM_JOINT_NAMES: tuple[str, ...] = JOINT_NAMES[:6]

#: The names each driver version uses for JOINT_NAMES, entry by entry (``driver_joint_names`` of the bridge and
#: perception nodes). ``piper_ros``: the current node (joint1..joint6 + gripper); ``piper_ros_2024``: the 2024
#: humble/foxy branches (joint0..joint5 + the gripper as joint6). Messages are always matched by name.
DRIVER_JOINT_NAMES: dict[str, tuple[str, ...]] = {
    "piper_ros": JOINT_NAMES,
    "piper_ros_2024": ("joint0", "joint1", "joint2", "joint3", "joint4", "joint5", "joint6"),
}

#: Dimensions of the proprioceptive state and of one action (6 joint positions + gripper opening).
STATE_DIM = 7
ACTION_DIM = 7

#: Position limits, lower and upper, per entry of JOINT_NAMES [rad, rad, ..., m].
POSITION_LOWER = np.array([-2.618, 0.0, -2.967, -1.745, -1.22, -2.0944, 0.0], dtype=np.float64)
POSITION_UPPER = np.array([2.618, 3.14, 0.0, 1.745, 1.22, 2.0944, 0.07], dtype=np.float64)

#: Velocity limits per entry of JOINT_NAMES [rad/s, ..., m/s] (the gripper opening moves two fingers at 1 m/s each).
VELOCITY_LIMIT = np.array([5.0, 5.0, 5.0, 5.0, 5.0, 3.0, 2.0], dtype=np.float64)

#: Gripper opening range reported by the driver [m].
GRIPPER_MAX_OPENING = 0.07

#: Frame names shared by calibration, perception and the twin.
BASE_FRAME = "base_link"
CAMERA_FRAME = "camera_depth_optical_frame"


class JointStateError(ValueError):
    """A joint state lacks a joint t3dp needs, has too few positions, or holds a non-finite position."""


def joint_vector(names, positions, *, wanted: tuple[str, ...] = JOINT_NAMES, optional: tuple[str, ...] = ()) -> np.ndarray:
    """Positions of ``wanted`` matched by name (never by index) from a JointState's ``name`` / ``position``.

    Works on rclpy and rosbags messages alike. Joints in ``optional`` read as 0 when absent.
    """
    index = {str(n): i for i, n in enumerate(names)}
    pos = np.asarray(positions, dtype=np.float64).reshape(-1)
    if pos.size < len(index):
        raise JointStateError(f"joint state has {len(index)} names but {pos.size} positions")
    missing = [n for n in wanted if n not in index and n not in optional]
    if missing:
        raise JointStateError(f"joint state lacks {', '.join(missing)} (has {', '.join(map(str, names)) or 'no names'})")
    q = np.array([pos[index[n]] if n in index else 0.0 for n in wanted], dtype=np.float64)
    if not np.all(np.isfinite(q)):
        bad = [n for n, v in zip(wanted, q) if not np.isfinite(v)]
        raise JointStateError(f"joint state has non-finite positions for {', '.join(bad)}")
    return q
