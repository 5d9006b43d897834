"""Calibration file format: validation errors name the field; the shipped twin file is consistent."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import yaml

from t3dp.cli import main as cli
from t3dp_core.calibration import CalibrationError, load_calibration, save_calibration
from t3dp_core.calibration.defaults import TWIN_CALIBRATION_FILE, twin_ground_truth

GOOD = {
    "parent_frame": "base_link",
    "child_frame": "camera_depth_optical_frame",
    "translation": [0.5, 0.0, 0.6],
    "rotation_xyzw": [0.0, 0.0, 0.0, 1.0],
    "workspace": {"min": [0.1, -0.2, 0.0], "max": [0.4, 0.2, 0.3]},
}


def write(tmp_path, data):
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def test_round_trip(tmp_path):
    c = twin_ground_truth()
    back = load_calibration(save_calibration(c, tmp_path / "x.yaml"))
    np.testing.assert_allclose(back.T_base_camera, c.T_base_camera, atol=1e-12)
    assert back.workspace == c.workspace and back.provenance.method == "ground_truth"


def test_shipped_twin_file_matches_ground_truth():
    np.testing.assert_allclose(load_calibration(TWIN_CALIBRATION_FILE).T_base_camera, twin_ground_truth().T_base_camera, atol=1e-9)


def test_near_unit_quaternion_is_normalised(tmp_path):
    c = load_calibration(write(tmp_path, {**GOOD, "rotation_xyzw": [0, 0, 0, 1.0005]}))
    assert np.linalg.norm(c.rotation_xyzw) == pytest.approx(1.0)


@pytest.mark.parametrize(
    "patch, words",
    [
        ({"translation": [0.5, float("nan"), 0.6]}, "'translation' holds a non-finite"),
        ({"translation": [0.5, 0.6]}, "'translation' must be a list of 3"),
        ({"rotation_xyzw": [0, 0, 0, 2]}, "not a unit quaternion"),
        ({"workspace": {"min": [0.1, 0.2, 0.0], "max": [0.4, 0.2, 0.3]}}, "empty along y"),
        ({"workspace": None}, "missing field 'workspace'"),
        ({"translaton": [0.5, 0.0, 0.6]}, "unknown key 'translaton' \\(did you mean 'translation'\\?\\)"),
        ({"workspace": {"min": [0.1, -0.2, 0.0], "max": [0.4, 0.2, 0.3], "maxx": [0.5, 0.2, 0.3]}}, "workspace: unknown key 'maxx'"),
        ({"parent_frame": "world"}, "parent_frame is 'world'"),
    ],
)
def test_invalid_files_name_the_problem(tmp_path, patch, words):
    with pytest.raises(CalibrationError, match=words):
        load_calibration(write(tmp_path, {**GOOD, **patch}))


def test_rotation_xyzw_is_scalar_last(tmp_path):
    """The file's quaternion is (x, y, z, w): +90 deg about base z is (0, 0, sin45, cos45)."""
    s45 = float(np.sin(np.pi / 4))
    c = load_calibration(write(tmp_path, {**GOOD, "rotation_xyzw": [0.0, 0.0, s45, s45]}))
    np.testing.assert_allclose(c.rotation, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    back = c.from_matrix(c.T_base_camera, workspace=c.workspace)
    np.testing.assert_allclose(back.rotation_xyzw, [0.0, 0.0, s45, s45], atol=1e-15)
    x, y, z, w = twin_ground_truth().rotation_xyzw  # the explicit unit-quaternion matrix, scalar last
    expect = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
              [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
              [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    np.testing.assert_allclose(load_calibration(TWIN_CALIBRATION_FILE).rotation, expect, atol=1e-12)


def test_missing_field_and_file(tmp_path):
    data = dict(GOOD)
    del data["rotation_xyzw"]
    with pytest.raises(CalibrationError, match="missing field 'rotation_xyzw'"):
        load_calibration(write(tmp_path, data))
    with pytest.raises(CalibrationError, match="not found"):
        load_calibration(tmp_path / "nope.yaml")


def test_twin_camera_looks_at_the_workspace():
    c = twin_ground_truth()
    view = c.rotation[:, 2]  # optical z axis in base_link
    assert view[2] < -0.5  # looking down
    centre = (np.asarray(c.workspace.min) + np.asarray(c.workspace.max)) / 2
    to_centre = centre - np.asarray(c.translation)
    assert np.dot(view, to_centre / np.linalg.norm(to_centre)) > 0.95


def test_calib_show_cli(capsys):
    assert cli(["calib", "show", str(TWIN_CALIBRATION_FILE)]) == 0
    assert "base_link <- camera_depth_optical_frame" in capsys.readouterr().out


# ------------------------------------------------------------------------------------------- static TF
def _chain(tf_args: list[str]) -> np.ndarray:
    """The 4x4 a static_transform_publisher with these arguments publishes."""
    from t3dp_core.kinematics.rotation import quat_xyzw_to_matrix

    a = dict(zip(tf_args[::2], tf_args[1::2]))
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_matrix([float(a[k]) for k in ("--qx", "--qy", "--qz", "--qw")])
    T[:3, 3] = [float(a[k]) for k in ("--x", "--y", "--z")]
    return T


def test_the_static_tf_under_realsense_frames_reproduces_the_calibration(tmp_path):
    """base_link -> camera_link (ours) then camera_link -> optical (realsense-ros's) = the calibrated transform."""
    from t3dp_core.calibration.tf import OPTICAL_IN_LINK_XYZW, camera_static_transform
    from t3dp_core.kinematics.rotation import quat_xyzw_to_matrix

    calib = load_calibration(TWIN_CALIBRATION_FILE)
    tf = camera_static_transform(calib)
    assert (tf.parent, tf.child) == ("base_link", "camera_link")
    T_link_optical = np.eye(4)
    T_link_optical[:3, :3] = quat_xyzw_to_matrix(OPTICAL_IN_LINK_XYZW)
    np.testing.assert_allclose(_chain(tf.publisher_arguments()) @ T_link_optical, calib.T_base_camera, atol=1e-6)
    # the optical frame of the D435i looks along camera_link's x axis
    np.testing.assert_allclose(T_link_optical[:3, 2], [1, 0, 0], atol=1e-12)
    direct = camera_static_transform(calib, child="optical")
    assert direct.child == "camera_depth_optical_frame"
    np.testing.assert_allclose(_chain(direct.publisher_arguments()), calib.T_base_camera, atol=1e-6)
    with pytest.raises(ValueError, match="camera_link"):
        camera_static_transform(calib, child="world")
    # another camera name follows its frames; a calibration of another frame is refused, not mis-published
    import dataclasses as dc

    other = camera_static_transform(dc.replace(calib, child_frame="wrist_depth_optical_frame"))
    assert other.child == "wrist_link" and other.translation == tf.translation
    with pytest.raises(ValueError, match="depth optical frame"):
        camera_static_transform(dc.replace(calib, child_frame="camera_color_optical_frame"))


def test_the_launch_file_takes_the_tf_from_perceptions_calibration_and_refuses_none(tmp_path):
    pytest.importorskip("rclpy")
    from t3dp_core.paths import PARAMS_FILE
    from t3dp_nodes.perception_node import camera_tf_arguments

    calib = load_calibration(TWIN_CALIBRATION_FILE)
    moved = tmp_path / "mount.yaml"
    save_calibration(dataclasses.replace(calib, translation=(0.5, 0.1, 0.7)), moved)
    params = tmp_path / "params.yaml"
    params.write_text(f"/**/perception:\n  ros__parameters:\n    calibration_file: {moved}\n")
    assert _chain(camera_tf_arguments(params))[:3, 3] == pytest.approx([0.5, 0.1, 0.7])
    assert _chain(camera_tf_arguments(PARAMS_FILE, calibration_file=str(moved)))[:3, 3] == pytest.approx([0.5, 0.1, 0.7])
    assert _chain(camera_tf_arguments(PARAMS_FILE, sim_time=True))[:3, 3] == pytest.approx([0.62, 0.0, 0.6])  # the twin's
    with pytest.raises(ValueError, match="calibration_file is not set"):
        camera_tf_arguments(PARAMS_FILE)  # a robot without a calibration: no made-up transform


def test_calib_tf_prints_the_publisher_command(capsys):
    assert cli(["calib", "tf", str(TWIN_CALIBRATION_FILE)]) == 0
    out = capsys.readouterr().out.strip()
    assert out.startswith("ros2 run tf2_ros static_transform_publisher --x 0.620000") and out.endswith("--child-frame-id camera_link")
