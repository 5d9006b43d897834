"""One YAML file per camera mount: the extrinsic ``base_link <- camera_depth_optical_frame`` and the workspace box.

    parent_frame: base_link
    child_frame: camera_depth_optical_frame
    translation: [0.62, 0.0, 0.55]          # [m], camera origin in base_link
    rotation_xyzw: [..., ..., ..., ...]      # unit quaternion (x, y, z, w: scalar last), camera -> base rotation
    workspace: {min: [0.12, -0.25, 0.008], max: [0.45, 0.25, 0.30]}   # [m], crop box in base_link
    provenance: {date: "2026-12-13", method: ground_truth, num_poses: 0, residual_rms_m: 0.0}

``load_calibration(path)`` checks every number is finite, the quaternion is unit (within 1e-3, then
normalised) and the box is non-empty, raising :class:`CalibrationError` naming the field otherwise.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from t3dp_core.robot import BASE_FRAME, CAMERA_FRAME

QUATERNION_TOLERANCE = 1e-3


class CalibrationError(ValueError):
    """A calibration file is missing a field or holds an invalid value."""


@dataclass(frozen=True)
class Workspace:
    """Axis-aligned crop box in ``base_link`` [m]; points on the boundary are kept."""

    min: tuple[float, float, float]
    max: tuple[float, float, float]

    def as_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.min, np.float32), np.asarray(self.max, np.float32)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Boolean mask (N,) of the points (N, 3) [m, base_link] inside the box (NaN is never inside)."""
        lo, hi = self.as_arrays()
        return np.all((points >= lo) & (points <= hi), axis=1)

    def corners(self) -> np.ndarray:
        """The 8 corners (8, 3) [m, base_link]."""
        lo, hi = np.asarray(self.min), np.asarray(self.max)
        return np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])


@dataclass(frozen=True)
class Provenance:
    """How a calibration was made."""

    date: str = ""
    method: str = "manual"
    num_poses: int = 0
    residual_rms_m: float = 0.0
    notes: str = ""


@dataclass(frozen=True)
class Calibration:
    """Extrinsic of the depth camera in the robot base plus the workspace crop box.

    ``translation`` [m] and ``rotation_xyzw`` (unit quaternion, scalar last: x, y, z, w, as everywhere in t3dp)
    map camera-frame points into ``parent_frame``: p_base = R p_camera + t.
    """

    translation: tuple[float, float, float]
    rotation_xyzw: tuple[float, float, float, float]
    workspace: Workspace
    parent_frame: str = BASE_FRAME
    child_frame: str = CAMERA_FRAME
    provenance: Provenance = field(default_factory=Provenance)

    @property
    def rotation(self) -> np.ndarray:
        """3x3 rotation camera -> base."""
        return quat_xyzw_to_matrix(self.rotation_xyzw)

    @property
    def T_base_camera(self) -> np.ndarray:  # noqa: N802 (robotics naming)
        """4x4 homogeneous transform camera -> base (float64)."""
        T = np.eye(4)
        T[:3, :3] = self.rotation
        T[:3, 3] = self.translation
        return T

    @classmethod
    def from_matrix(cls, T: np.ndarray, *, workspace: Workspace, provenance: Provenance | None = None) -> Calibration:
        """Build from a 4x4 camera -> base transform."""
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise CalibrationError(f"transform must be a finite 4x4 matrix, got shape {T.shape}")
        return cls(
            translation=tuple(float(v) for v in T[:3, 3]),
            rotation_xyzw=tuple(float(v) for v in matrix_to_quat_xyzw(T[:3, :3])),
            workspace=workspace,
            provenance=provenance or Provenance(),
        )

    def to_dict(self) -> dict[str, Any]:
        p = self.provenance
        return {
            "parent_frame": self.parent_frame,
            "child_frame": self.child_frame,
            "translation": [float(v) for v in self.translation],
            "rotation_xyzw": [float(v) for v in self.rotation_xyzw],
            "workspace": {"min": [float(v) for v in self.workspace.min], "max": [float(v) for v in self.workspace.max]},
            "provenance": {
                "date": p.date,
                "method": p.method,
                "num_poses": int(p.num_poses),
                "residual_rms_m": float(p.residual_rms_m),
                "notes": p.notes,
            },
        }


def quat_xyzw_to_matrix(q: tuple[float, float, float, float] | np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (x, y, z, w) (scalar last); see :mod:`t3dp_core.kinematics.rotation`."""
    from t3dp_core.kinematics.rotation import quat_xyzw_to_matrix as convert  # scipy on first use, not on import

    return convert(q)


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) (scalar last), w >= 0, of a rotation matrix."""
    from t3dp_core.kinematics.rotation import matrix_to_quat_xyzw as convert

    return convert(R)


def _vector(data: dict[str, Any], key: str, n: int, where: str) -> tuple[float, ...]:
    if key not in data:
        raise CalibrationError(f"{where}: missing field '{key}'")
    value = data[key]
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise CalibrationError(f"{where}: '{key}' must be a list of {n} numbers, got {value!r}")
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise CalibrationError(f"{where}: '{key}' must hold numbers, got {value!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise CalibrationError(f"{where}: '{key}' holds a non-finite value: {value!r}")
    return out


#: The keys of a calibration file (and of its workspace and provenance sections).
CALIBRATION_KEYS = ("translation", "rotation_xyzw", "workspace", "parent_frame", "child_frame", "provenance")
PROVENANCE_KEYS = ("date", "method", "num_poses", "residual_rms_m", "notes")


def calibration_from_dict(data: dict[str, Any], *, where: str = "calibration") -> Calibration:
    """Validate and build a :class:`Calibration` from a parsed YAML mapping."""
    if not isinstance(data, dict):
        raise CalibrationError(f"{where}: expected a mapping, got {type(data).__name__}")
    from t3dp_core.config import unknown_keys

    problems = unknown_keys(data, CALIBRATION_KEYS)
    for section, keys in (("workspace", ("min", "max")), ("provenance", PROVENANCE_KEYS)):
        if isinstance(data.get(section), dict):
            problems += [f"{section}: {p}" for p in unknown_keys(data[section], keys)]
    if problems:
        raise CalibrationError(f"{where}: " + "; ".join(problems))
    translation = _vector(data, "translation", 3, where)
    quat = np.asarray(_vector(data, "rotation_xyzw", 4, where))
    norm = float(np.linalg.norm(quat))
    if abs(norm - 1.0) > QUATERNION_TOLERANCE:
        raise CalibrationError(
            f"{where}: 'rotation_xyzw' is not a unit quaternion (norm {norm:.6f}; tolerance {QUATERNION_TOLERANCE})"
        )
    quat = quat / norm
    ws = data.get("workspace")
    if not isinstance(ws, dict):
        raise CalibrationError(f"{where}: missing field 'workspace' (a mapping with 'min' and 'max')")
    lo = _vector(ws, "min", 3, f"{where}: workspace")
    hi = _vector(ws, "max", 3, f"{where}: workspace")
    empty = [axis for axis, a, b in zip("xyz", lo, hi) if not a < b]
    if empty:
        raise CalibrationError(f"{where}: workspace box is empty along {', '.join(empty)} (min must be < max)")
    parent = str(data.get("parent_frame", BASE_FRAME))
    if parent != BASE_FRAME:  # the one rule: every reader (perception, to-dataset, calib show) refuses the same files
        raise CalibrationError(f"{where}: parent_frame is {parent!r}; t3dp calibrates the camera in {BASE_FRAME!r} (the "
                               "arm's base, where the policy's points and the FK live)")
    child = str(data.get("child_frame", CAMERA_FRAME))
    prov = data.get("provenance") or {}
    if not isinstance(prov, dict):
        raise CalibrationError(f"{where}: 'provenance' must be a mapping")
    try:
        provenance = Provenance(
            date=str(prov.get("date", "")),
            method=str(prov.get("method", "manual")),
            num_poses=int(prov.get("num_poses", 0)),
            residual_rms_m=float(prov.get("residual_rms_m", 0.0)),
            notes=str(prov.get("notes", "")),
        )
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{where}: invalid provenance: {exc}") from None
    return Calibration(
        translation=translation,
        rotation_xyzw=tuple(float(v) for v in quat),
        workspace=Workspace(min=lo, max=hi),
        parent_frame=parent,
        child_frame=child,
        provenance=provenance,
    )


def load_calibration(path: str | os.PathLike) -> Calibration:
    """Read and validate a calibration YAML file."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"calibration file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise CalibrationError(f"{path}: not valid YAML: {exc}") from None
    return calibration_from_dict(data, where=str(path))


def save_calibration(calibration: Calibration, path: str | os.PathLike, *, header: str = "") -> Path:
    """Write ``calibration`` as YAML (with an optional comment header)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = yaml.safe_dump(calibration.to_dict(), sort_keys=False)
    if header:
        text = "".join(f"# {line}\n" for line in header.splitlines()) + text
    path.write_text(text)
    return path


def today() -> str:
    return _dt.date.today().isoformat()
