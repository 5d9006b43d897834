"""Check a calibration against sphere-centre pairs: per-pose residuals, and a Rerun recording to look at.

    t3dp calib check calibration/my_mount.yaml --pairs pairs.yaml --rrd outputs/calib_check.rrd
    t3dp calib check calibration/my_mount.yaml --bag bags/calib_2026_12_14 --rrd outputs/calib_check.rrd

The residual of a pair is ``R camera + t - base`` [m, base_link]: where the calibration puts the sphere seen by
the camera minus where forward kinematics puts it. On a D435i about 0.6 m from the target, a good calibration
has an RMS of 1-2 mm and no pose above ~4 mm; a pattern in the residual vectors (all pointing one way, growing
with height) says the target offset or the kinematics is off rather than the camera.

Rerun entities (``rr.save`` file, timeline ``pose``): ``world/workspace`` (box), ``world/camera`` (the
extrinsic), ``world/targets/fk`` and ``world/targets/camera`` (all centres), ``world/targets/residuals``
(segments, green < 2 mm, orange < 5 mm, red beyond), and per pose ``world/robot/links`` (a line strip through the
link origins from forward kinematics), ``world/robot/target`` and ``world/cloud`` (that pose's cloud, in
base_link, when a bag was given).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from t3dp_core.calibration.file import Calibration, CalibrationError

__all__ = ["CheckReport", "check_pairs", "format_report", "link_chains", "log_check_rerun"]

GOOD_M = 0.002
FAIR_M = 0.005


@dataclass(frozen=True)
class CheckReport:
    """Residuals of pairs under a calibration.

    ``predicted`` (N, 3): the camera centres moved into base_link by the calibration [m]; ``base`` (N, 3): the
    centres from forward kinematics [m, base_link]; ``residuals`` (N, 3) = predicted - base [m];
    ``distances`` (N,) their norms [m]; ``rms_m`` and ``max_m`` over all pairs [m].
    """

    predicted: np.ndarray
    base: np.ndarray
    residuals: np.ndarray
    distances: np.ndarray
    rms_m: float
    max_m: float

    @property
    def mean_residual(self) -> np.ndarray:
        """(3,) mean residual vector [m, base_link]: a systematic offset (target offset, camera depth bias)."""
        return self.residuals.mean(axis=0)


def check_pairs(calibration: Calibration, camera: np.ndarray, base: np.ndarray) -> CheckReport:
    """Residuals of ``camera`` (N, 3) [m, camera frame] against ``base`` (N, 3) [m, base_link]."""
    camera, base = np.asarray(camera, np.float64), np.asarray(base, np.float64)
    if camera.shape != base.shape or camera.ndim != 2 or camera.shape[1] != 3 or camera.shape[0] == 0:
        raise CalibrationError(f"pairs must be two non-empty (N, 3) arrays, got {camera.shape} and {base.shape}")
    if not (np.all(np.isfinite(camera)) and np.all(np.isfinite(base))):
        raise CalibrationError("pairs hold NaN or inf")
    predicted = camera @ calibration.rotation.T + np.asarray(calibration.translation)
    residuals = predicted - base
    d = np.linalg.norm(residuals, axis=1)
    return CheckReport(predicted, base, residuals, d, float(np.sqrt(np.mean(d**2))), float(d.max()))


def _grade(d: float) -> str:
    return "good" if d < GOOD_M else ("fair" if d < FAIR_M else "BAD")


def format_report(report: CheckReport) -> str:
    """Human-readable lines: one per pose (residual [mm] and its xyz in base_link), then RMS, max and mean."""
    lines = []
    for i, (r, d) in enumerate(zip(report.residuals, report.distances)):
        lines.append(f"pose {i:2d}: residual {d * 1000:6.2f} mm  (dx {r[0] * 1000:+6.2f}, dy {r[1] * 1000:+6.2f}, "
                     f"dz {r[2] * 1000:+6.2f}) [{_grade(float(d))}]")
    m = report.mean_residual * 1000
    lines.append(f"RMS {report.rms_m * 1000:.2f} mm, max {report.max_m * 1000:.2f} mm over {len(report.distances)} poses; "
                 f"mean residual ({m[0]:+.2f}, {m[1]:+.2f}, {m[2]:+.2f}) mm [base_link]")
    return "\n".join(lines)


def link_chains(q: np.ndarray) -> list[np.ndarray]:
    """Line strips [m, base_link] through the PiPer's link origins for joints ``q`` (7,): the arm from the
    base to the tool point, and one per finger from the gripper base."""
    from t3dp_core.kinematics.piper import TOOL_FRAME, forward_kinematics

    fk = forward_kinematics(np.asarray(q, dtype=np.float64))
    arm = ["base_link", "link1", "link2", "link3", "link4", "link5", "link6", "gripper_base", TOOL_FRAME]
    strips = [np.array([fk[n][:3, 3] for n in arm])]
    for finger in ("link7", "link8"):
        strips.append(np.array([fk["gripper_base"][:3, 3], fk[finger][:3, 3]]))
    return strips


def _colors(d: np.ndarray) -> np.ndarray:
    return np.where((d < GOOD_M)[:, None], [40, 200, 80], np.where((d < FAIR_M)[:, None], [255, 160, 0], [230, 40, 40])).astype(np.uint8)


def log_check_rerun(
    path: str | os.PathLike,
    *,
    calibration: Calibration,
    report: CheckReport,
    joints: np.ndarray | None = None,
    clouds: Sequence[np.ndarray | None] | None = None,
    target_radius_m: float = 0.025,
    application_id: str = "t3dp_calib_check",
) -> Path:
    """Write a Rerun recording (``.rrd``) of the check.

    Args:
        path: output file.
        calibration: the extrinsic under test (camera -> base_link).
        report: from :func:`check_pairs`.
        joints: (N, 7) joint vectors of the poses (draws the robot's links); None skips the robot.
        clouds: per pose an (M, 3) cloud [m, camera frame] or None; drawn in base_link through ``calibration``.
        target_radius_m: drawn radius of the target centres [m].
    """
    import rerun as rr

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(application_id)
    rec.save(str(path))
    R, t = calibration.rotation, np.asarray(calibration.translation)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    lo, hi = calibration.workspace.as_arrays()
    rec.log("world/workspace", rr.Boxes3D(mins=[lo], sizes=[hi - lo], colors=(80, 160, 255)), static=True)
    rec.log("world/camera", rr.Transform3D(translation=t, mat3x3=R), static=True)
    rec.log("world/camera/axes", rr.Arrows3D(vectors=np.eye(3) * 0.05, colors=[(255, 0, 0), (0, 255, 0), (0, 0, 255)]), static=True)
    rec.log("world/targets/fk", rr.Points3D(report.base, radii=target_radius_m / 4, colors=(0, 120, 255),
                                           labels=[str(i) for i in range(len(report.base))]), static=True)
    rec.log("world/targets/camera", rr.Points3D(report.predicted, radii=target_radius_m / 4, colors=(255, 0, 200)), static=True)
    segments = np.stack([report.base, report.predicted], axis=1)
    rec.log("world/targets/residuals", rr.LineStrips3D(segments, colors=_colors(report.distances), radii=0.0015,
                                                      labels=[f"{d * 1000:.1f} mm" for d in report.distances]), static=True)
    n = len(report.base)
    for i in range(n):
        rec.set_time("pose", sequence=i)
        rec.log("world/robot/target", rr.Points3D([report.base[i]], radii=target_radius_m, colors=(0, 120, 255)))
        if joints is not None and i < len(joints):
            rec.log("world/robot/links", rr.LineStrips3D(link_chains(joints[i]), colors=(200, 200, 200), radii=0.006))
        cloud = clouds[i] if clouds is not None and i < len(clouds) else None
        if cloud is not None and len(cloud):
            pts = np.asarray(cloud, np.float64)
            pts = pts[np.all(np.isfinite(pts), axis=1) & (pts[:, 2] > 0)]
            rec.log("world/cloud", rr.Points3D(pts @ R.T + t, radii=0.0015, colors=(150, 150, 150)))
    rec.flush()
    rec.disconnect()
    return path
