"""Extrinsic solving from sphere-centre pairs: accuracy on the twin's ground truth, outliers, degenerate sets."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from t3dp.cli import main as cli
from t3dp_core.calibration import CalibrationError, load_calibration
from t3dp_core.calibration.defaults import TWIN_CALIBRATION_FILE, twin_ground_truth
from t3dp_core.calibration.solve import save_pairs, solve_extrinsic


def pairs(n: int, *, noise_m: float, rng: np.random.Generator):
    T = twin_ground_truth().T_base_camera
    base = rng.uniform([0.18, -0.18, 0.03], [0.40, 0.18, 0.25], (n, 3))
    camera = (base - T[:3, 3]) @ T[:3, :3]  # inverse transform
    return camera + rng.normal(0, noise_m, camera.shape), base, T


def angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(Ra.T @ Rb).magnitude()))


def test_recovers_ground_truth_with_noise_and_an_outlier(rng):
    camera, base, T = pairs(12, noise_m=0.001, rng=rng)
    camera[4] += [0.05, 0.0, 0.0]  # a bad sphere fit
    result = solve_extrinsic(camera, base)
    assert not result.inliers[4] and result.inliers.sum() == 11
    assert np.linalg.norm(result.T_base_camera[:3, 3] - T[:3, 3]) < 0.002
    assert angle_deg(result.T_base_camera[:3, :3], T[:3, :3]) < 0.2
    assert result.rms_m < 0.002


def test_degenerate_pose_sets_are_refused(rng):
    camera, base, _ = pairs(3, noise_m=0.0, rng=rng)
    with pytest.raises(CalibrationError, match="at least 4"):
        solve_extrinsic(camera, base)
    line = np.linspace([0.2, 0.0, 0.1], [0.4, 0.0, 0.1], 8)
    with pytest.raises(CalibrationError, match="collinear"):
        solve_extrinsic(line, line)


def test_calib_solve_cli_writes_a_loadable_file(rng, tmp_path, capsys):
    camera, base, T = pairs(10, noise_m=0.0005, rng=rng)
    p = save_pairs(tmp_path / "pairs.yaml", camera, base)
    out = tmp_path / "mount.yaml"
    assert cli(["calib", "solve", str(p), "--out", str(out), "--workspace-from", str(TWIN_CALIBRATION_FILE)]) == 0
    c = load_calibration(out)
    assert c.provenance.method == "kabsch_sphere" and c.provenance.num_poses == 10
    np.testing.assert_allclose(c.T_base_camera, T, atol=2e-3)
    assert "RMS over 10 inliers" in capsys.readouterr().out
