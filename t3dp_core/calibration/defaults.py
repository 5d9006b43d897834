"""The calibration files that ship with t3dp (``calibration/*.yaml``) and how the twin's was made.

    python -m t3dp_core.calibration.defaults   # rewrites calibration/twin_d435i.yaml
"""

from __future__ import annotations


import numpy as np

from t3dp_core.calibration.file import Calibration, Provenance, Workspace, load_calibration, save_calibration

from t3dp_core.paths import TWIN_CALIBRATION_FILE

#: The twin's D435i: in front of the arm, above the table, looking back down at the workspace [m, base_link].
TWIN_CAMERA_POSITION = (0.62, 0.0, 0.60)
TWIN_CAMERA_TARGET = (0.28, 0.0, 0.0)
#: Crop box [m, base_link]: the placement region and the arm above it; z starts 8 mm above the table top.
TWIN_WORKSPACE = Workspace(min=(0.10, -0.28, 0.008), max=(0.48, 0.28, 0.32))


def look_at(position, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """4x4 camera -> base transform of an optical frame (z forward, x right, y down) at ``position``
    looking at ``target`` [m, base_link]."""
    p, t, up = (np.asarray(v, dtype=np.float64) for v in (position, target, up))
    z = t - p
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: view direction is parallel to 'up'")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = p
    return T


def twin_ground_truth() -> Calibration:
    """The twin camera's exact extrinsic (what the MuJoCo camera is placed with)."""
    return Calibration.from_matrix(
        look_at(TWIN_CAMERA_POSITION, TWIN_CAMERA_TARGET),
        workspace=TWIN_WORKSPACE,
        provenance=Provenance(date="2026-12-13", method="ground_truth", notes="t3dp twin camera, exact"),
    )


def twin_calibration() -> Calibration:
    """The shipped twin calibration file, loaded and validated."""
    return load_calibration(TWIN_CALIBRATION_FILE)


if __name__ == "__main__":
    save_calibration(twin_ground_truth(), TWIN_CALIBRATION_FILE, header="Twin D435i mount (ground truth).\nMade by: python -m t3dp_core.calibration.defaults")
    print(TWIN_CALIBRATION_FILE)
