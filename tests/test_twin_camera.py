"""The twin's D435i (t3dp_sim.scene camera + t3dp_sim.camera): placement, geometry, layout, noise, bench."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from t3dp_core.calibration import load_calibration
from t3dp_core.calibration.defaults import TWIN_CALIBRATION_FILE, twin_ground_truth
from t3dp_core.kinematics.piper import READY_Q
from t3dp_core.kinematics.rotation import from_mujoco_quat, yaw_quat_xyzw
from t3dp_core.pointcloud import CloudPreprocessor, decode_xyz
from t3dp_core.pointcloud.layout import FLOAT32
from t3dp_sim.bench import bench_sim
from t3dp_sim.camera import CameraError, DepthCamera, DepthNoise, gl_backend
from t3dp_sim.scene import (
    CAMERA_NAME,
    OBJECT_BODY,
    STAPLER,
    SceneError,
    build_scene,
    camera_axes,
    camera_fovy_deg,
    get_object_pose,
    set_object_pose,
)

BOX_X, BOX_Y, BOX_YAW = 0.32, 0.10, 0.4


@pytest.fixture(scope="module")
def calibration():
    return load_calibration(TWIN_CALIBRATION_FILE)


@pytest.fixture(scope="module")
def box_scene():
    """Stapler scene (a 12 x 3.5 x 4 cm box) with the box resting at a known pose, arm at the ready pose."""
    model = build_scene("move_stapler")
    data = mujoco.MjData(model)
    data.qpos[:6] = READY_Q[:6]
    data.ctrl[:6] = READY_Q[:6]
    set_object_pose(model, data, BOX_X, BOX_Y, BOX_YAW, obj=STAPLER)
    mujoco.mj_forward(model, data)
    for _ in range(100):
        mujoco.mj_step(model, data)
    return model, data


@pytest.fixture(scope="module")
def box_cloud(box_scene):
    model, data = box_scene
    with DepthCamera(model, data) as cam:
        return cam.capture()


def test_camera_sits_at_the_twin_extrinsic(box_scene, calibration) -> None:
    model, data = box_scene
    cid = model.camera(CAMERA_NAME).id
    shipped = calibration.T_base_camera
    assert np.allclose(shipped, twin_ground_truth().T_base_camera, atol=1e-9)
    assert np.allclose(data.cam_xpos[cid], shipped[:3, 3], atol=1e-9)
    # MuJoCo camera frame (x right, y up, looks along -z) = optical frame turned by pi about x
    r_optical = data.cam_xmat[cid].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
    assert np.allclose(r_optical, shipped[:3, :3], atol=1e-6)
    pos, xax, yax = camera_axes(shipped)
    assert np.allclose(yax, -shipped[:3, 1]) and np.allclose(xax, shipped[:3, 0]) and np.allclose(pos, [0.62, 0, 0.6])
    assert camera_fovy_deg() == pytest.approx(math.degrees(2 * math.atan(240 / 385)))
    with DepthCamera(model, data) as cam:
        k = cam.intrinsics
    assert (k.width, k.height) == (640, 480)
    assert k.fx == pytest.approx(385.0, abs=1e-4) and k.fy == pytest.approx(385.0, abs=1e-4)
    assert k.cx == pytest.approx(320.0, abs=1e-4) and k.cy == pytest.approx(240.0, abs=1e-4)
    with pytest.raises(SceneError):
        camera_axes(np.eye(3))


def test_cloud_has_the_realsense_layout(box_scene, box_cloud) -> None:
    model, data = box_scene
    c = box_cloud
    assert c.frame_id == "camera_depth_optical_frame"
    assert c.point_step == 20 and c.height == 1 and c.row_step == 20 * c.width and not c.is_bigendian
    assert [(f.name, f.offset, f.datatype, f.count) for f in c.fields] == [
        ("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, FLOAT32, 1), ("rgb", 16, FLOAT32, 1)]
    assert len(bytes(c.data)) == 20 * c.num_points
    assert c.stamp_ns == int(round(data.time * 1e9)) > 0
    xyz = decode_xyz(c)
    assert np.all(np.isfinite(xyz)) and np.all(xyz[:, 2] > 0)
    # everything in view is within a few metres (the floor below the table); nothing at the 10 m far clip
    assert xyz[:, 2].max() < 3.0
    assert 0.9 * 640 * 480 <= c.num_points <= 640 * 480


def test_box_top_and_table_land_where_they_are(box_cloud, calibration) -> None:
    """The shipped calibration maps the rendered cloud onto the scene geometry within ~3 mm."""
    pre = CloudPreprocessor(calibration=calibration)
    xyz = decode_xyz(box_cloud)
    base = xyz.astype(np.float64) @ calibration.rotation.T + np.asarray(calibration.translation)
    # box frame: long axis along (cos yaw, sin yaw); top face at z = 0.04
    c, s = math.cos(BOX_YAW), math.sin(BOX_YAW)
    rel = base[:, :2] - (BOX_X, BOX_Y)
    u, v = rel @ (c, s), rel @ (-s, c)
    hx, hy = STAPLER.half_size[0], STAPLER.half_size[1]
    # every point seen strictly inside the footprint (2 mm margin: no side faces) below the arm is on the top
    inside = (np.abs(u) < hx - 0.002) & (np.abs(v) < hy - 0.002) & (base[:, 2] > 0.01) & (base[:, 2] < 0.1)
    assert inside.sum() > 300
    assert np.abs(base[inside, 2] - STAPLER.top_height).max() < 0.003
    assert np.abs(np.median(base[inside, 2]) - STAPLER.top_height) < 5e-4
    # and the top face's points fill exactly the footprint: extent and centre in the box frame within 3 mm
    top = (np.abs(u) < hx + 0.02) & (np.abs(v) < hy + 0.02) & (np.abs(base[:, 2] - STAPLER.top_height) < 0.0015)
    assert np.abs(u[top]).max() == pytest.approx(hx, abs=0.003)
    assert np.abs(v[top]).max() == pytest.approx(hy, abs=0.003)
    assert abs((u[top].max() + u[top].min()) / 2) < 0.003 and abs((v[top].max() + v[top].min()) / 2) < 0.003
    # the table top (away from the box and the arm) is at z = 0
    table = (base[:, 0] > 0.30) & (base[:, 0] < 0.5) & (base[:, 1] < -0.05) & (np.abs(base[:, 2]) < 0.01)
    assert table.sum() > 5000
    assert np.abs(np.median(base[table, 2])) < 5e-4
    assert np.abs(base[table, 2]).max() < 0.003
    # the preprocessor's crop (same shipped file) keeps the box top and drops the table (z >= 8 mm)
    cropped = pre.crop_camera_points(xyz)
    assert cropped[:, 2].min() >= 0.008 - 1e-6
    assert np.sum(np.abs(cropped[:, 2] - STAPLER.top_height) < 0.003) >= int(inside.sum())
    assert pre(box_cloud, seed=0).points.shape == (512, 3)


def test_depth_noise_grows_with_depth_and_is_seeded(box_scene) -> None:
    model, data = box_scene
    noise = DepthNoise(stereo_coefficient=0.0042, dropout=0.05)
    with DepthCamera(model, data) as clean_cam:
        clean, clean_idx = clean_cam.points()
    with DepthCamera(model, data, noise=noise, seed=3) as cam:
        a, a_idx = cam.points()
        b, _ = cam.points()
        cam.reseed(3)
        a2, a2_idx = cam.points()
    assert np.array_equal(a, a2) and np.array_equal(a_idx, a2_idx)
    assert not np.array_equal(a, b)
    assert a.shape[0] == pytest.approx(0.95 * clean.shape[0], rel=0.01)
    common, ia, ic = np.intersect1d(a_idx, clean_idx, return_indices=True)
    dz = a[ia, 2] - clean[ic, 2]
    z = clean[ic, 2]
    for lo, hi in ((0.55, 0.75), (2.0, 2.4)):  # table top, floor beyond it
        band = (z >= lo) & (z < hi)
        assert band.sum() > 1000
        expected = 0.0042 * np.sqrt(np.mean(z[band] ** 2 * z[band] ** 2))
        assert np.std(dz[band]) == pytest.approx(expected, rel=0.1)
    # back-projection follows the noisy depth: the ray direction is unchanged
    assert np.allclose(a[ia, :2] / a[ia, 2:3], clean[ic, :2] / clean[ic, 2:3], atol=1e-5)
    with pytest.raises(ValueError):
        DepthNoise(dropout=1.0)
    with pytest.raises(ValueError):
        DepthNoise(stereo_coefficient=-1.0)


def test_camera_errors_and_close(box_scene) -> None:
    model, data = box_scene
    with pytest.raises(CameraError, match="no camera"):
        DepthCamera(model, data, camera="nope")
    with pytest.raises(CameraError, match="framebuffer"):
        DepthCamera(model, data, width=1280, height=720)
    cam = DepthCamera(model, data)
    cam.close()
    cam.close()
    with pytest.raises(CameraError, match="closed"):
        cam.capture()


def test_bench_reports_timings() -> None:
    out = bench_sim(frames=3, physics_steps=500, control_steps=3)
    assert out["backend"] == gl_backend() in ("egl", "osmesa")
    assert out["render_ms"]["p50"] > 0 and out["render_ms"]["p99"] < 2000
    assert out["physics_steps_per_s"] > 1000 and out["control_steps_per_s"] > 5
    assert out["points_per_frame"] > 0.9 * 640 * 480
    print(out)


def test_object_pose_round_trip() -> None:
    model = build_scene("move_pill_bottle")
    data = mujoco.MjData(model)
    set_object_pose(model, data, 0.3, -0.1, 0.5)
    pose = get_object_pose(model, data)
    assert np.allclose(pose[:3], [0.3, -0.1, 0.04])
    assert 2 * math.atan2(pose[6], pose[3]) == pytest.approx(0.5)  # free-joint qpos: MuJoCo (w, x, y, z)
    assert np.allclose(from_mujoco_quat(pose[3:]), yaw_quat_xyzw(0.5), atol=1e-12)  # t3dp (x, y, z, w)
    mjcf_quat = model.body_quat[model.body(OBJECT_BODY).id]  # object_mjcf's quat= at yaw 0, (w, x, y, z)
    assert np.allclose(from_mujoco_quat(mjcf_quat), yaw_quat_xyzw(0.0), atol=1e-12)
    with pytest.raises(SceneError):
        set_object_pose(model, data, float("nan"), 0.0)
    with pytest.raises(SceneError, match="no object"):
        get_object_pose(build_scene("reach"), data)
    with pytest.raises(SceneError, match="unknown task"):
        build_scene("juggle")
