"""Calibration file format: validation errors name the field; the shipped twin file is consistent."""

from __future__ import annotations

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
