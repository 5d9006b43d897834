"""Sphere target calibration end to end: sphere fit on a depth cap, pair collection from a stream and from an
MCAP bag, solve, check (with a Rerun recording), all in the analytic twin scene."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from t3dp.cli import main as cli
from t3dp_core.calibration import Calibration, load_calibration, save_calibration
from t3dp_core.calibration.check import check_pairs, format_report, log_check_rerun
from t3dp_core.calibration.collect import (
    CalibrationTarget,
    JointSample,
    StillnessOptions,
    collect_from_bag,
    collect_from_stream,
    joint_positions_by_name,
    save_collected_pairs,
)
from t3dp_core.calibration.defaults import TWIN_CALIBRATION_FILE, twin_ground_truth
from t3dp_core.calibration.solve import load_pairs, solve_extrinsic
from t3dp_core.calibration.sphere import SphereNotFoundError, fit_sphere
from t3dp_core.kinematics.piper import TOOL_FRAME, forward_kinematics
from t3dp_core.pointcloud.layout import encode_realsense_cloud
from t3dp_core.pointcloud.synthetic import DEFAULT_OBJECTS, Intrinsics, Sphere, render_points
from t3dp_core.robot import POSITION_LOWER, POSITION_UPPER

TARGET = CalibrationTarget()  # 25 mm radius, centre 40 mm beyond the tool point
GT = twin_ground_truth()
HALF_RES = Intrinsics(width=320, height=240, fx=192.5, fy=192.5, cx=160.0, cy=120.0)


def to_camera(p_base: np.ndarray) -> np.ndarray:
    T = GT.T_base_camera
    return (np.asarray(p_base) - T[:3, 3]) @ T[:3, :3]


@lru_cache(maxsize=1)
def workspace_poses(n: int = 12) -> np.ndarray:
    """(n, 7) random in-limit joint vectors whose sphere is inside the workspace, in view (60 px margin), faces
    the camera (tool z towards it: the gripper is behind the ball) and has every link above the table; picked
    spread out (farthest-point order over the sphere centres)."""
    rng = np.random.default_rng(7)
    q = rng.uniform(POSITION_LOWER, POSITION_UPPER, (20000, 7))
    q[:, 6] = 0.03
    fk = forward_kinematics(q)
    c = TARGET.center_in_base(q)
    cam = to_camera(c)
    K = Intrinsics()
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = K.fx * cam[:, 0] / cam[:, 2] + K.cx, K.fy * cam[:, 1] / cam[:, 2] + K.cy
    ok = (cam[:, 2] > 0.2) & (u > 60) & (u < K.width - 60) & (v > 60) & (v < K.height - 60)
    ok &= np.all((c >= [0.15, -0.20, 0.05]) & (c <= [0.42, 0.20, 0.28]), axis=1)
    to_cam = np.asarray(GT.translation) - c
    ok &= np.einsum("ij,ij->i", fk[TOOL_FRAME][:, :3, 2], to_cam / np.linalg.norm(to_cam, axis=1, keepdims=True)) > 0.2
    ok &= np.stack([fk[k][:, 2, 3] for k in fk if k != "base_link"], axis=1).min(axis=1) > 0.02
    idx = np.flatnonzero(ok)
    assert idx.size >= n
    chosen = [idx[0]]
    d = np.linalg.norm(c[idx] - c[idx[0]], axis=1)
    for _ in range(n - 1):
        chosen.append(idx[int(np.argmax(d))])
        d = np.minimum(d, np.linalg.norm(c[idx] - c[chosen[-1]], axis=1))
    return q[chosen]


def scene_points(q: np.ndarray, *, intrinsics: Intrinsics = Intrinsics()) -> np.ndarray:
    """Noise-free camera-frame points of the twin table scene with the target sphere at the arm's pose, plus a
    ball for the gripper body and one per fingertip (occluders and distractors near the target)."""
    fk = forward_kinematics(q)
    tool = fk[TOOL_FRAME]
    objects = DEFAULT_OBJECTS + (
        Sphere(tuple(TARGET.center_in_base(q)), TARGET.radius_m),
        Sphere(tuple(fk["gripper_base"][:3, 3] + 0.04 * tool[:3, 2]), 0.035),
        Sphere(tuple(tool[:3, 3] + 0.02 * tool[:3, 1]), 0.008),
        Sphere(tuple(tool[:3, 3] - 0.02 * tool[:3, 1]), 0.008),
    )
    return render_points(GT, intrinsics=intrinsics, objects=objects)


def realsense_noise(points: np.ndarray, rng: np.random.Generator, *, dropout: float = 0.015) -> np.ndarray:
    """Depth noise along each pixel's ray, sigma = 1 mm * (z / 0.5 m)^2, and ``dropout`` of the points lost
    (realsense drops no-depth pixels from the unorganised cloud)."""
    z = points[:, 2].astype(np.float64)
    sigma = 0.001 * z**2 / 0.5**2
    noisy = points * ((z + rng.normal(size=z.shape) * sigma) / z)[:, None]
    return noisy[rng.random(z.shape) > dropout].astype(np.float32)


def rough_prior() -> Calibration:
    """The ground truth off by 2-3 cm and 2-3 degrees: a hand-measured mount."""
    D = np.eye(4)
    D[:3, :3] = Rotation.from_euler("xyz", [1.5, -1.0, 2.0], degrees=True).as_matrix()
    D[:3, 3] = [0.02, -0.015, 0.01]
    return Calibration.from_matrix(GT.T_base_camera @ D, workspace=GT.workspace)


def pose_errors(T: np.ndarray) -> tuple[float, float]:
    Tg = GT.T_base_camera
    return float(np.linalg.norm(T[:3, 3] - Tg[:3, 3])), float(np.degrees(Rotation.from_matrix(Tg[:3, :3].T @ T[:3, :3]).magnitude()))


# ------------------------------------------------------------------------------------------------------------
# Sphere fit
# ------------------------------------------------------------------------------------------------------------


def cap_points(center: np.ndarray, radius: float) -> np.ndarray:
    """The visible cap of a sphere (camera frame) through the D435i's pixel rays, noise-free."""
    rays = Intrinsics().rays()
    oc = -center
    b = 2.0 * rays @ oc
    a = np.einsum("ij,ij->i", rays, rays)
    disc = b * b - 4 * a * (oc @ oc - radius**2)
    hit = disc >= 0
    t = (-b[hit] - np.sqrt(disc[hit])) / (2 * a[hit])
    return rays[hit] * t[:, None]


@pytest.mark.parametrize("center", [(0.05, -0.02, 0.55), (-0.12, 0.08, 0.75)])
def test_sphere_fit_is_unbiased_on_a_noisy_cap(center, rng):
    c = np.asarray(center)
    cap = cap_points(c, 0.025)
    threshold_mm = 2.5 * 1000 * 0.001 * c[2] ** 2 / 0.5**2  # 2.5 sigma at the ball's depth
    known, free = [], []
    for k in range(15):
        pts = realsense_noise(cap, rng)
        fit = fit_sphere(pts, radius=0.025, prior_center=c + rng.normal(0, 0.01, 3), inlier_threshold_mm=threshold_mm, seed=k)
        assert fit.num_inliers > 0.9 * len(pts) and fit.cap_angle_deg > 60
        known.append(fit.center - c)
        f = fit_sphere(pts, radius=None, prior_center=c, inlier_threshold_mm=threshold_mm, seed=k)
        free.append(np.r_[f.center - c, f.radius - 0.025])
    known, free = np.array(known), np.array(free)
    # Known radius: the mean error (the bias) is well below the 1-2 mm depth noise, and each fit is close.
    assert np.linalg.norm(known.mean(axis=0)) < 0.0002, known.mean(axis=0)
    assert np.abs(known).max() < 0.0005
    # Free radius: centre depth and radius trade off on a cap; still within about a millimetre.
    assert np.linalg.norm(free[:, :3].mean(axis=0)) < 0.0015 and abs(free[:, 3].mean()) < 0.0015


def test_sphere_fit_without_a_prior_and_among_distractors(rng):
    q = workspace_poses()[2]
    pts = realsense_noise(scene_points(q), rng)
    truth = to_camera(TARGET.center_in_base(q))
    fit = fit_sphere(pts, radius=TARGET.radius_m, prior_center=None, seed=3)  # the whole 640x480 cloud
    assert np.linalg.norm(fit.center - truth) < 0.001
    assert fit.rms_m < 0.002


def test_no_sphere_raises_a_specific_error(rng):
    pts = realsense_noise(render_points(GT), rng)  # table, floor, a cylinder and a box: no ball
    for above_table in ([0.25, -0.05, 0.04], [0.35, 0.10, 0.03]):  # only the table within the search radius
        for threshold_mm in (3.0, 5.0):
            with pytest.raises(SphereNotFoundError, match="found no sphere of radius 25.0 mm with >= 80 inliers"):
                fit_sphere(pts, radius=0.025, prior_center=to_camera(above_table), inlier_threshold_mm=threshold_mm)
    with pytest.raises(SphereNotFoundError, match="only 0 valid points"):
        fit_sphere(pts, radius=0.025, prior_center=[5.0, 5.0, 5.0])


def test_joint_names_are_matched_by_name():
    q = joint_positions_by_name(["gripper", "joint6", "joint5", "joint4", "joint3", "joint2", "joint1"], [0.03, 6, 5, 4, 3, 2, 1])
    np.testing.assert_allclose(q, [1, 2, 3, 4, 5, 6, 0.03])
    with pytest.raises(ValueError, match="lacks joint3"):
        joint_positions_by_name(["joint1", "joint2"], [0.0, 0.0])


# ------------------------------------------------------------------------------------------------------------
# Collection from a stream: twin scene, extrinsic recovered
# ------------------------------------------------------------------------------------------------------------


def pose_schedule(poses: np.ndarray, *, move_steps: int = 100, hold_steps: int = 100, period_ns: int = 10_000_000):
    """Joint samples at 100 Hz moving (smoothstep) from pose to pose in 1 s and holding each for 1 s; yields
    (stamp_ns, q, pose index, holding)."""
    step = 0
    prev = poses[0]
    for k, q in enumerate(poses):
        for i in range(move_steps):
            s = i / move_steps
            yield step * period_ns, prev + (q - prev) * (3 * s * s - 2 * s**3), k, False
            step += 1
        for _ in range(hold_steps):
            yield step * period_ns, q.copy(), k, True
            step += 1
        prev = q


def stream_events(poses: np.ndarray, rng: np.random.Generator, *, intrinsics: Intrinsics = Intrinsics()):
    """Joint states plus clouds: two per hold (0.6 s and 0.8 s into it) and one mid-move showing the previous
    pose (must be ignored: the arm is moving)."""
    renders = [scene_points(q, intrinsics=intrinsics) for q in poses]
    events: list = []
    phase_start: dict[tuple[int, bool], int] = {}
    for stamp, q, k, holding in pose_schedule(poses):
        events.append(JointSample(stamp, q))
        since = stamp - phase_start.setdefault((k, holding), stamp)
        if holding and since in (600_000_000, 800_000_000):
            events.append(encode_realsense_cloud(realsense_noise(renders[k], rng), stamp_ns=stamp))
        elif not holding and k > 0 and since == 500_000_000:
            events.append(encode_realsense_cloud(realsense_noise(renders[k - 1], rng), stamp_ns=stamp))
    return events


@pytest.mark.slow
def test_twin_extrinsic_recovered_through_sphere_fits(rng):
    poses = workspace_poses()
    result = collect_from_stream(stream_events(poses, rng), target=TARGET, prior=rough_prior(),
                                 still=StillnessOptions(clouds_per_pose=2))
    assert len(result.pairs) == len(poses) and not result.skipped
    assert all(p.num_clouds == 2 for p in result.pairs)
    np.testing.assert_allclose(result.base, TARGET.center_in_base(poses), atol=1e-9)
    solved = solve_extrinsic(result.camera, result.base)
    dt, dr = pose_errors(solved.T_base_camera)
    assert dt < 0.005 and dr < 0.5, (dt, dr)
    assert dt < 0.001 and dr < 0.1, f"expected sub-mm on the noise model, got {dt * 1000:.2f} mm, {dr:.3f} deg"
    assert solved.rms_m < 0.001 and solved.inliers.all()
    report = check_pairs(Calibration.from_matrix(solved.T_base_camera, workspace=GT.workspace), result.camera, result.base)
    assert report.max_m < 0.002 and "RMS" in format_report(report)
    # The rough prior itself is off by centimetres: the check says so.
    assert check_pairs(rough_prior(), result.camera, result.base).rms_m > 0.01


def test_check_writes_a_rerun_recording(tmp_path, rng):
    poses = workspace_poses()[:4]
    camera = to_camera(TARGET.center_in_base(poses)) + rng.normal(0, 0.0005, (4, 3))
    report = check_pairs(GT, camera, TARGET.center_in_base(poses))
    clouds = [scene_points(q, intrinsics=HALF_RES)[::7] for q in poses[:2]] + [None, None]
    out = log_check_rerun(tmp_path / "check.rrd", calibration=GT, report=report, joints=poses, clouds=clouds)
    assert out.is_file() and out.stat().st_size > 10_000


# ------------------------------------------------------------------------------------------------------------
# MCAP bag round trip (rosbags), and the CLI: collect -> solve -> check
# ------------------------------------------------------------------------------------------------------------


def write_bag(path: Path, events: list) -> None:
    """An MCAP bag with realsense-layout PointCloud2 and driver-style JointState (names shuffled, gripper)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    names = ["gripper", "joint3", "joint1", "joint2", "joint6", "joint4", "joint5"]
    order = [6, 2, 0, 1, 5, 3, 4]  # t3dp index of each name
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        jc = w.add_connection("/joint_states_single", "sensor_msgs/msg/JointState", typestore=ts)
        cc = w.add_connection("/camera/camera/depth/color/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        for ev in events:
            if isinstance(ev, JointSample):
                stamp = ev.stamp_ns
                msg = T["sensor_msgs/msg/JointState"](
                    header=Header(stamp=Time(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id=""),
                    name=names, position=ev.q[order].astype(np.float64), velocity=np.zeros(0), effort=np.zeros(0))
                w.write(jc, stamp + 2_000_000, ts.serialize_cdr(msg, "sensor_msgs/msg/JointState"))
            else:
                stamp = ev.stamp_ns
                fields = [T["sensor_msgs/msg/PointField"](name=f.name, offset=f.offset, datatype=f.datatype, count=f.count) for f in ev.fields]
                msg = T["sensor_msgs/msg/PointCloud2"](
                    header=Header(stamp=Time(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id=ev.frame_id),
                    height=ev.height, width=ev.width, fields=fields, is_bigendian=False, point_step=ev.point_step,
                    row_step=ev.row_step, data=np.frombuffer(ev.data, np.uint8), is_dense=True)
                w.write(cc, stamp + 40_000_000, ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))  # 40 ms latency


@pytest.fixture(scope="module")
def calib_bag(tmp_path_factory) -> Path:
    poses = workspace_poses()[[0, 1, 2, 3, 5, 8]]
    events = stream_events(poses, np.random.default_rng(3), intrinsics=HALF_RES)
    path = tmp_path_factory.mktemp("bags") / "calib"
    write_bag(path, events)
    return path


def test_bag_round_trip_collects_one_pair_per_still_pose(calib_bag, tmp_path):
    poses = workspace_poses()[[0, 1, 2, 3, 5, 8]]
    result = collect_from_bag(calib_bag, target=TARGET, prior=rough_prior(), still=StillnessOptions(clouds_per_pose=2))
    assert result.num_clouds == 2 * 6 + 5 and result.num_joint_states == 6 * 200
    assert len(result.pairs) == 6 and all(p.num_clouds == 2 for p in result.pairs)
    np.testing.assert_allclose(np.array([p.q for p in result.pairs]), poses, atol=1e-12)
    truth = to_camera(TARGET.center_in_base(poses))
    assert np.abs(result.camera - truth).max() < 0.0015
    out = save_collected_pairs(tmp_path / "pairs.yaml", result, source=str(calib_bag))
    camera, base = load_pairs(out)  # what `t3dp calib solve` reads
    np.testing.assert_allclose(camera, result.camera, atol=1e-6)
    np.testing.assert_allclose(base, result.base, atol=1e-6)


def test_cli_collect_solve_check(calib_bag, tmp_path, capsys):
    prior = save_calibration(rough_prior(), tmp_path / "rough.yaml")
    pairs, mount, rrd = tmp_path / "pairs.yaml", tmp_path / "mount.yaml", tmp_path / "check.rrd"
    assert cli(["calib", "collect", "--bag", str(calib_bag), "--prior", str(prior), "--out", str(pairs), "--clouds-per-pose", "2"]) == 0
    assert "6 pairs from 17 clouds" in capsys.readouterr().out
    assert cli(["calib", "solve", str(pairs), "--out", str(mount), "--workspace-from", str(TWIN_CALIBRATION_FILE)]) == 0
    dt, dr = pose_errors(load_calibration(mount).T_base_camera)
    assert dt < 0.005 and dr < 0.5, (dt, dr)
    capsys.readouterr()
    assert cli(["calib", "check", str(mount), "--pairs", str(pairs), "--bag", str(calib_bag), "--rrd", str(rrd)]) == 0
    out = capsys.readouterr().out
    assert "pose  5: residual" in out and "RMS" in out and rrd.is_file() and rrd.stat().st_size > 10_000
    # The rough prior fails the check (centimetres off) with a non-zero exit.
    assert cli(["calib", "check", str(prior), "--pairs", str(pairs)]) == 1
    assert "exceeds --max-rms-mm" in capsys.readouterr().err
