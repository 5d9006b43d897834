"""Rotation conversions on :class:`scipy.spatial.transform.Rotation` and the one quaternion convention of t3dp.

Quaternion convention
---------------------
Inside t3dp every quaternion is a unit quaternion in scipy's **scalar-last** order ``(x, y, z, w)``; where we
produce one its sign is canonical (``w >= 0``). This is the order of the calibration files
(``rotation_xyzw``) and of ROS ``geometry_msgs/Quaternion``.

MuJoCo is scalar-first ``(w, x, y, z)`` (MJCF ``quat=`` attributes, ``model.body_quat``/``cam_quat`` and the
``qpos`` of free joints). That order exists only at the MuJoCo boundary and is converted there with
:func:`to_mujoco_quat` / :func:`from_mujoco_quat`, nowhere else.

Euler angles
------------
URDF ``rpy`` = (roll, pitch, yaw) about the fixed (extrinsic) axes X, then Y, then Z:
``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` = ``Rotation.from_euler("xyz", rpy)`` (lowercase = extrinsic).

scipy is imported on first use, not with this module: ``import scipy.spatial`` takes ~0.6-1 s, and modules
that merely import t3dp_core pieces (calibration files, the CLI) should not pay it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from scipy.spatial.transform import Rotation

__all__ = [
    "rpy_to_matrix",
    "quat_xyzw_to_matrix",
    "matrix_to_quat_xyzw",
    "matrix_to_rotvec",
    "yaw_matrix",
    "yaw_quat_xyzw",
    "quat_xyzw_to_yaw",
    "to_mujoco_quat",
    "from_mujoco_quat",
]


def _scipy_rotation() -> type[Rotation]:
    """``scipy.spatial.transform.Rotation``, imported on first use (see the module docstring)."""
    from scipy.spatial.transform import Rotation

    return Rotation


def rpy_to_matrix(rpy) -> np.ndarray:
    """URDF roll-pitch-yaw [rad] (fixed axes X, then Y, then Z) to a 3x3 rotation ``Rz(y) @ Ry(p) @ Rx(r)``.

    ``rpy`` (3,) or (N, 3); returns (3, 3) or (N, 3, 3).
    """
    return _scipy_rotation().from_euler("xyz", np.asarray(rpy, dtype=np.float64)).as_matrix()


def quat_xyzw_to_matrix(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion ``(x, y, z, w)`` (scalar last); (4,) -> (3, 3), (N, 4) -> (N, 3, 3).

    scipy normalises the quaternion (a unit one is unchanged).
    """
    return _scipy_rotation().from_quat(np.asarray(q, dtype=np.float64)).as_matrix()


def matrix_to_quat_xyzw(rot) -> np.ndarray:
    """Unit quaternion ``(x, y, z, w)`` (scalar last, canonical sign ``w >= 0``) of a 3x3 (or (N, 3, 3)) rotation."""
    return _scipy_rotation().from_matrix(np.asarray(rot, dtype=np.float64)).as_quat(canonical=True)


def matrix_to_rotvec(rot) -> np.ndarray:
    """Rotation vector (axis * angle [rad], angle in [0, pi]) of a 3x3 (or (N, 3, 3)) rotation."""
    return _scipy_rotation().from_matrix(np.asarray(rot, dtype=np.float64)).as_rotvec()


def yaw_matrix(yaw: float) -> np.ndarray:
    """3x3 rotation by ``yaw`` [rad] about +z: ``[[c, -s, 0], [s, c, 0], [0, 0, 1]]``."""
    return _scipy_rotation().from_euler("z", float(yaw)).as_matrix()


def yaw_quat_xyzw(yaw: float) -> np.ndarray:
    """Quaternion ``(x, y, z, w)`` = ``(0, 0, sin(yaw/2), cos(yaw/2))`` of a rotation by ``yaw`` [rad] about +z.

    Not sign-canonicalised: for ``|yaw| > pi`` ``w`` is negative, as ``cos(yaw/2)`` gives it.
    """
    return _scipy_rotation().from_euler("z", float(yaw)).as_quat()


def quat_xyzw_to_yaw(q) -> float | np.ndarray:
    """Heading [rad], in [-pi, pi], of a quaternion ``(x, y, z, w)``: the first angle of its intrinsic z-y'-x''
    Euler angles, i.e. the rotation about +z of an object standing upright. (4,) -> float, (N, 4) -> (N,)."""
    yaw = _scipy_rotation().from_quat(np.asarray(q, dtype=np.float64)).as_euler("ZYX")[..., 0]
    return float(yaw) if np.ndim(yaw) == 0 else yaw


def to_mujoco_quat(q_xyzw) -> np.ndarray:
    """t3dp quaternion ``(x, y, z, w)`` -> MuJoCo order ``(w, x, y, z)``; (4,) or (..., 4). The only way in."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise ValueError(f"a quaternion (x, y, z, w) has 4 components, got shape {q.shape}")
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def from_mujoco_quat(q_wxyz) -> np.ndarray:
    """MuJoCo quaternion ``(w, x, y, z)`` -> t3dp order ``(x, y, z, w)``; (4,) or (..., 4). The only way out."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise ValueError(f"a MuJoCo quaternion (w, x, y, z) has 4 components, got shape {q.shape}")
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)
