"""The calibration as a static TF transform, so RViz / Foxglove draw the camera's cloud in ``base_link``.

realsense-ros publishes its own frames under ``camera_link`` (x forward, y left, z up, at the depth module):
``camera_link -> camera_depth_frame`` (identity) ``-> camera_depth_optical_frame`` (for ``camera_name`` camera) (the optical rotation, x right,
y down, z forward). A calibration maps ``camera_depth_optical_frame`` into ``base_link``. Publishing that
transform directly would give the optical frame a second parent, which TF refuses; the transform to publish is
``base_link -> camera_link`` = T(base <- optical) * T(camera_link <- optical)^-1::

    t3dp calib tf calibration/my_mount.yaml            # the static_transform_publisher command line
    ros2 launch t3dp_ros t3dp.launch.py camera_tf:=true  # the launch file starts it from perception's calibration

``child="optical"`` gives the transform to the optical frame itself, for a setup whose camera driver publishes
no TF (``publish_tf:=false`` in realsense-ros).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from t3dp_core.calibration.file import Calibration
from t3dp_core.kinematics.rotation import matrix_to_quat_xyzw, quat_xyzw_to_matrix

__all__ = ["DEPTH_OPTICAL_SUFFIX", "OPTICAL_IN_LINK_XYZW", "StaticTransform", "camera_static_transform"]
#: Rotation of ``camera_depth_optical_frame`` in ``camera_link`` (x, y, z, w): the ROS optical convention
#: (REP 103), with no translation (the depth frame is realsense-ros's reference).
OPTICAL_IN_LINK_XYZW = (-0.5, 0.5, -0.5, 0.5)


@dataclass(frozen=True)
class StaticTransform:
    """``child`` in ``parent``: p_parent = R(rotation_xyzw) p_child + translation [m]."""

    parent: str
    child: str
    translation: tuple[float, float, float]
    rotation_xyzw: tuple[float, float, float, float]

    def matrix(self) -> np.ndarray:
        """4x4 homogeneous transform parent <- child."""
        T = np.eye(4)
        T[:3, :3] = quat_xyzw_to_matrix(self.rotation_xyzw)
        T[:3, 3] = self.translation
        return T

    def publisher_arguments(self) -> list[str]:
        """Arguments of ``ros2 run tf2_ros static_transform_publisher`` (the named-flag form of Jazzy)."""
        x, y, z = (f"{v + 0.0:.6f}".replace("-0.000000", "0.000000") for v in self.translation)
        qx, qy, qz, qw = (f"{v + 0.0:.8f}".replace("-0.00000000", "0.00000000") for v in self.rotation_xyzw)
        return ["--x", x, "--y", y, "--z", z, "--qx", qx, "--qy", qy, "--qz", qz, "--qw", qw,
                "--frame-id", self.parent, "--child-frame-id", self.child]


#: The frame a calibration's ``child_frame`` must be for ``child="camera_link"``: realsense-ros's depth optical
#: frame, ``<camera_name>_depth_optical_frame`` (its ``<camera_name>_link`` is the root published).
DEPTH_OPTICAL_SUFFIX = "_depth_optical_frame"


def camera_static_transform(calibration: Calibration, *, child: Literal["camera_link", "optical"] = "camera_link",
                            camera_link: str | None = None) -> StaticTransform:
    """The static transform that puts the calibrated camera into the calibration's parent frame (see module).

    ``child="camera_link"`` needs the calibration to be of realsense-ros's depth optical frame
    (``<name>_depth_optical_frame``; the colour optical frame sits elsewhere in its tree); ``camera_link``
    defaults to ``<name>_link``. Raises ``ValueError`` for another frame."""
    T_base_optical = calibration.T_base_camera
    if child == "optical":
        T, name = T_base_optical, calibration.child_frame
    elif child == "camera_link":
        if not calibration.child_frame.endswith(DEPTH_OPTICAL_SUFFIX):
            raise ValueError(f"calibration child_frame is {calibration.child_frame!r}: base_link -> camera_link needs a "
                             f"calibration of realsense-ros's depth optical frame (*{DEPTH_OPTICAL_SUFFIX}); use "
                             "child='optical' to publish that frame itself")
        name = camera_link or calibration.child_frame.removesuffix(DEPTH_OPTICAL_SUFFIX) + "_link"
        T_link_optical = np.eye(4)
        T_link_optical[:3, :3] = quat_xyzw_to_matrix(OPTICAL_IN_LINK_XYZW)
        T = T_base_optical @ np.linalg.inv(T_link_optical)
    else:
        raise ValueError(f"child must be 'camera_link' or 'optical', got {child!r}")
    q = matrix_to_quat_xyzw(T[:3, :3])
    return StaticTransform(parent=calibration.parent_frame, child=name,
                           translation=tuple(float(v) for v in T[:3, 3]),  # type: ignore[arg-type]
                           rotation_xyzw=tuple(float(v) for v in q))  # type: ignore[arg-type]
