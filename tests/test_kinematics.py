"""PiPer kinematics (t3dp_core.kinematics.piper) and its MuJoCo twin (t3dp_sim.piper_mjcf)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from t3dp_core.kinematics.piper import (
    LINK_NAMES,
    PIPER_JOINTS,
    READY_Q,
    TOOL_FRAME,
    TOOL_OFFSET,
    KinematicsError,
    forward_kinematics,
    rpy_to_matrix,
    solve_ik,
    tool_jacobian,
    tool_pose,
    tool_position,
    top_down_rotation,
)
from t3dp_core.kinematics.piper import _axis_rotation, _rotation_log
from t3dp_core.kinematics.rotation import (
    from_mujoco_quat,
    matrix_to_quat_xyzw,
    quat_xyzw_to_matrix,
    quat_xyzw_to_yaw,
    to_mujoco_quat,
    yaw_matrix,
    yaw_quat_xyzw,
)
from t3dp_core.robot import JOINT_NAMES, POSITION_LOWER, POSITION_UPPER
from t3dp_sim.piper_mjcf import ACTUATOR_NAMES, GRIPPER_TENDON, PAD_SITES, TOOL_SITE, load_piper_model, piper_mjcf


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return load_piper_model()


def _set_qpos(model: mujoco.MjModel, data: mujoco.MjData, q: np.ndarray) -> None:
    for i, name in enumerate(JOINT_NAMES[:6]):
        data.qpos[model.jnt_qposadr[model.joint(name).id]] = q[i]
    data.qpos[model.jnt_qposadr[model.joint("joint7").id]] = q[6] / 2.0
    data.qpos[model.jnt_qposadr[model.joint("joint8").id]] = -q[6] / 2.0


def _arm_qpos(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    return np.array([data.qpos[model.jnt_qposadr[model.joint(n).id]] for n in JOINT_NAMES[:6]])


def _random_q(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform(POSITION_LOWER, POSITION_UPPER, size=(n, 7))


# ------------------------------------------------------------------------------------------------ core FK


def test_table_matches_robot_constants() -> None:
    names = [j.name for j in PIPER_JOINTS]
    assert names[:6] == list(JOINT_NAMES[:6])
    assert names[6:] == ["joint6_to_gripper_base", "joint7", "joint8"]
    assert PIPER_JOINTS[8].axis == (0.0, 0.0, -1.0)
    assert np.allclose([j.lower for j in PIPER_JOINTS[:6]], POSITION_LOWER[:6])
    assert np.allclose([j.upper for j in PIPER_JOINTS[:6]], POSITION_UPPER[:6])
    # URDF rpy: R = Rz(yaw) Ry(pitch) Rx(roll)
    r = rpy_to_matrix((0.3, -0.2, 1.1))
    c, s = np.cos, np.sin
    rx = np.array([[1, 0, 0], [0, c(0.3), -s(0.3)], [0, s(0.3), c(0.3)]])
    ry = np.array([[c(-0.2), 0, s(-0.2)], [0, 1, 0], [-s(-0.2), 0, c(-0.2)]])
    rz = np.array([[c(1.1), -s(1.1), 0], [s(1.1), c(1.1), 0], [0, 0, 1]])
    assert np.allclose(r, rz @ ry @ rx)


def test_quaternion_convention_xyzw_inside_wxyz_at_mujoco() -> None:
    """t3dp quaternions are scalar last (x, y, z, w); MuJoCo's scalar-first order only via the two helpers."""
    s45 = np.sin(np.pi / 4)
    q = yaw_quat_xyzw(np.pi / 2)  # +90 deg about +z
    assert np.allclose(q, [0.0, 0.0, s45, s45], atol=1e-15)
    assert np.allclose(to_mujoco_quat(q), [s45, 0.0, 0.0, s45], atol=1e-15)
    assert np.allclose(quat_xyzw_to_matrix(q), yaw_matrix(np.pi / 2), atol=1e-15)
    assert np.allclose(yaw_matrix(np.pi / 2) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)
    assert np.allclose(matrix_to_quat_xyzw(yaw_matrix(np.pi / 2)), q, atol=1e-15)
    assert np.allclose(matrix_to_quat_xyzw(yaw_matrix(-1.0)), [0.0, 0.0, -np.sin(0.5), np.cos(0.5)], atol=1e-15)
    assert matrix_to_quat_xyzw(-np.diag([1.0, 1.0, -1.0]))[3] >= 0.0  # canonical sign, w >= 0
    rng = np.random.default_rng(0)
    qs = rng.normal(size=(20, 4))
    qs /= np.linalg.norm(qs, axis=1, keepdims=True)
    assert np.array_equal(from_mujoco_quat(to_mujoco_quat(qs)), qs)  # the round trip is the identity
    assert np.array_equal(to_mujoco_quat(from_mujoco_quat(qs)), qs)
    assert np.array_equal(to_mujoco_quat(qs[0]), qs[0, [3, 0, 1, 2]])
    with pytest.raises(ValueError):
        to_mujoco_quat([0.0, 0.0, 1.0])
    # the MJCF bodies carry (w, x, y, z) of the URDF rpy: MuJoCo's compiled body_quat is the same rotation
    model = mujoco.MjModel.from_xml_string(piper_mjcf())
    for joint in PIPER_JOINTS:
        mj = model.body_quat[model.body(joint.child).id]
        assert np.allclose(quat_xyzw_to_matrix(from_mujoco_quat(mj)), rpy_to_matrix(joint.origin_rpy), atol=1e-9)


def test_hand_written_rotations_match_scipy() -> None:
    """The per-joint Rodrigues and the IK's rotation log stay by hand (speed); they equal scipy's."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1)
    angles = rng.uniform(-np.pi, np.pi, 50)
    for axis in (np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0]), np.array([0.6, 0.0, 0.8])):
        expect = Rotation.from_rotvec(angles[:, None] * axis).as_matrix()
        assert np.allclose(_axis_rotation(axis, angles), expect, atol=1e-12)
    rots = Rotation.random(200, rng=rng)
    small = Rotation.from_rotvec([[1e-8, 0.0, 0.0], [0.0, 1e-5, 2e-5]])
    near_pi = Rotation.from_rotvec(np.array([[0.3, -0.5, 0.8], [0.0, 0.0, 1.0]]) / np.linalg.norm(
        [[0.3, -0.5, 0.8], [0.0, 0.0, 1.0]], axis=1, keepdims=True) * (np.pi - 1e-5))
    for r in (rots, small, near_pi):
        assert np.allclose(_rotation_log(r.as_matrix()), r.as_rotvec(), atol=1e-9)
    # URDF rpy = extrinsic X-Y-Z (lowercase "xyz" in scipy)
    rpy = rng.uniform(-np.pi, np.pi, (20, 3))
    assert np.allclose(rpy_to_matrix(rpy), Rotation.from_euler("xyz", rpy).as_matrix(), atol=1e-15)


def test_zero_pose_hand_computed() -> None:
    fk = forward_kinematics(np.zeros(7))
    assert set(fk) == set(LINK_NAMES) | {TOOL_FRAME}
    assert np.allclose(fk["base_link"], np.eye(4))
    assert np.allclose(fk["link1"][:3, 3], [0.0, 0.0, 0.123])
    assert np.allclose(fk["link2"][:3, 3], [0.0, 0.0, 0.123])
    # link2's x axis = Rz(-3.1416) Ry(-0.1359) Rx(1.5708) e_x = (cos(0.1359) cos(3.1416), ~0, sin(0.1359))
    expect3 = [0.28503 * np.cos(0.1359) * np.cos(3.1416), 0.28503 * np.cos(0.1359) * np.sin(-3.1416),
               0.123 + 0.28503 * np.sin(0.1359)]
    assert np.allclose(fk["link3"][:3, 3], expect3, atol=1e-9)
    assert fk["link3"][0, 3] == pytest.approx(-0.28240, abs=1e-4)
    assert fk["link3"][2, 3] == pytest.approx(0.16162, abs=1e-4)
    # joint4/5 share an origin; link6 origin is 0.091 from link5 along -y of link5
    assert np.allclose(fk["link4"][:3, 3], fk["link5"][:3, 3])
    d56 = fk["link6"][:3, 3] - fk["link5"][:3, 3]
    assert np.linalg.norm(d56) == pytest.approx(np.hypot(0.091, 8.8259e-05), abs=1e-12)
    # gripper_base is welded to link6, the fingers sit 0.1358 out along its z axis
    assert np.allclose(fk["gripper_base"], fk["link6"])
    gb = fk["gripper_base"]
    assert np.allclose(fk["link7"][:3, 3], gb[:3, 3] + 0.1358 * gb[:3, 2])
    assert np.allclose(fk["link8"][:3, 3], gb[:3, 3] + 0.1358 * gb[:3, 2])
    # tool point = midpoint of the two pad centres: (0, 0, 0.1358 - 0.010) in gripper_base
    assert np.allclose(TOOL_OFFSET, [0.0, 0.0, 0.1258], atol=1e-7)
    assert np.allclose(fk["tool"][:3, 3], gb[:3, 3] + gb[:3, :3] @ TOOL_OFFSET)
    assert np.allclose(fk["tool"][:3, :3], gb[:3, :3])
    assert np.allclose(fk["tool"][:3, 3], [0.1815, 0.0, 0.2241], atol=1e-3)


def test_fingers_move_half_the_opening_each() -> None:
    q = np.array([0.2, 1.4, -1.0, 0.3, 0.5, -0.4, 0.0])
    closed = forward_kinematics(q)
    q[6] = 0.06
    opened = forward_kinematics(q)
    d7 = opened["link7"][:3, 3] - closed["link7"][:3, 3]
    d8 = opened["link8"][:3, 3] - closed["link8"][:3, 3]
    y = closed["gripper_base"][:3, 1]
    assert np.linalg.norm(d7) == pytest.approx(0.03, abs=1e-9)
    assert np.linalg.norm(d8) == pytest.approx(0.03, abs=1e-9)
    assert np.dot(d7, y) == pytest.approx(-0.03, abs=1e-6)  # link7 moves along -y of gripper_base
    assert np.dot(d8, y) == pytest.approx(0.03, abs=1e-6)
    assert np.allclose(opened["tool"], closed["tool"])


def test_batched_fk_and_shapes() -> None:
    q = _random_q(np.random.default_rng(1), 5)
    batch = forward_kinematics(q)
    assert batch["tool"].shape == (5, 4, 4)
    for i in range(5):
        single = forward_kinematics(q[i])
        for name in single:
            assert np.allclose(single[name], batch[name][i])
    assert tool_position(q).shape == (5, 3)
    assert tool_position(q[0]).shape == (1, 3)
    assert tool_jacobian(q).shape == (5, 6, 6)
    assert tool_jacobian(q[0], orientation=False).shape == (3, 6)
    assert np.allclose(forward_kinematics(q[0, :6])["tool"], tool_pose(np.r_[q[0, :6], 0.0]))
    with pytest.raises(KinematicsError, match="shape"):
        forward_kinematics(np.zeros(5))
    with pytest.raises(KinematicsError, match="non-finite"):
        forward_kinematics(np.full(7, np.nan))


def test_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(2)
    eps = 1e-6
    for q in _random_q(rng, 5):
        jac = tool_jacobian(q)
        rot0 = tool_pose(q)[:3, :3]
        for i in range(6):
            dq = np.zeros(7)
            dq[i] = eps
            lin = (tool_position(q + dq)[0] - tool_position(q - dq)[0]) / (2 * eps)
            assert np.allclose(jac[:3, i], lin, atol=1e-7)
            drot = (tool_pose(q + dq)[:3, :3] - tool_pose(q - dq)[:3, :3]) / (2 * eps) @ rot0.T
            omega = np.array([drot[2, 1], drot[0, 2], drot[1, 0]])
            assert np.allclose(jac[3:, i], omega, atol=1e-7)


# ------------------------------------------------------------------------------------------------ twin


def test_fk_matches_mujoco(model: mujoco.MjModel) -> None:
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    max_pos = max_rot = 0.0
    tool_site = model.site(TOOL_SITE).id
    for q in _random_q(rng, 50):
        _set_qpos(model, data, q)
        mujoco.mj_forward(model, data)
        fk = forward_kinematics(q)
        for name in LINK_NAMES:
            b = model.body(name).id
            max_pos = max(max_pos, float(np.linalg.norm(data.xpos[b] - fk[name][:3, 3])))
            max_rot = max(max_rot, float(np.abs(data.xmat[b].reshape(3, 3) - fk[name][:3, :3]).max()))
        max_pos = max(max_pos, float(np.linalg.norm(data.site_xpos[tool_site] - fk["tool"][:3, 3])))
        max_rot = max(max_rot, float(np.abs(data.site_xmat[tool_site].reshape(3, 3) - fk["tool"][:3, :3]).max()))
    print(f"FK vs MuJoCo over 50 configurations: max position error {max_pos:.3e} m, "
          f"max rotation-matrix entry error {max_rot:.3e}")
    assert max_pos < 1e-3
    assert max_pos < 1e-9  # same table, so it agrees to round-off
    assert max_rot < 1e-9


def test_mjcf_ranges_actuators_and_options(model: mujoco.MjModel) -> None:
    for i, name in enumerate(JOINT_NAMES[:6]):
        j = model.joint(name)
        assert j.type[0] == mujoco.mjtJoint.mjJNT_HINGE
        assert bool(model.jnt_limited[j.id])
        assert np.allclose(model.jnt_range[j.id], [POSITION_LOWER[i], POSITION_UPPER[i]])
    assert np.allclose(model.jnt_range[model.joint("joint7").id], [0.0, 0.035])
    assert np.allclose(model.jnt_range[model.joint("joint8").id], [-0.035, 0.0])
    names = tuple(model.actuator(i).name for i in range(model.nu))
    assert names == ACTUATOR_NAMES == ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "gripper")
    kp = [model.actuator_gainprm[model.actuator(n).id, 0] for n in names[:6]]
    assert np.allclose(kp, [80, 80, 80, 40, 10, 10])
    assert np.allclose(model.actuator_ctrlrange[model.actuator("gripper").id], [0.0, 0.07])
    assert model.actuator_trntype[model.actuator("gripper").id] == mujoco.mjtTrn.mjTRN_TENDON
    assert model.actuator_trnid[model.actuator("gripper").id, 0] == model.tendon(GRIPPER_TENDON).id
    assert model.opt.timestep == pytest.approx(0.002)
    for name in LINK_NAMES[1:]:
        assert model.body_gravcomp[model.body(name).id] == pytest.approx(1.0)
    assert model.body_mass[model.body("link2").id] == pytest.approx(1.17)
    # robot geoms: no self-collision, but collide with default-contact geoms (table, objects)
    table = model.geom("table").id
    assert model.geom_contype[table] == 1 and model.geom_conaffinity[table] == 1
    for g in range(model.ngeom):
        if model.geom_bodyid[g] != 0:
            ct, ca = int(model.geom_contype[g]), int(model.geom_conaffinity[g])
            assert ct & ca == 0 and (ct & 1 or ca & 1)
    no_table = load_piper_model(include_table=False, include_floor=False)
    assert no_table.ngeom == model.ngeom - 2
    assert "<body" in piper_mjcf(extra_worldbody='<body name="cube" pos="0.3 0 0.02"><freejoint/>'
                                 '<geom type="box" size="0.02 0.02 0.02"/></body>')


def test_servos_hold_poses_under_gravity(model: mujoco.MjModel) -> None:
    targets = [
        READY_Q[:6],
        solve_ik(np.array([0.32, 0.12, 0.04]), target_rot=top_down_rotation(0.3), q0=READY_Q,
                 gripper_flip=True).q[:6],
        np.array([0.6, 1.2, -1.5, 0.8, -0.9, 1.0]),
        np.array([-0.8, 0.4, -2.2, -1.0, 1.0, -1.5]),
    ]
    data = mujoco.MjData(model)
    for target in targets:
        mujoco.mj_resetData(model, data)
        data.ctrl[:6] = target
        data.ctrl[6] = 0.03
        for _ in range(1000):  # 2 s
            mujoco.mj_step(model, data)
        err = np.abs(_arm_qpos(model, data) - target)
        assert err.max() < 0.01, f"servo error {err} for target {target}"
        assert np.abs(data.qvel).max() < 0.05


def _opening(model: mujoco.MjModel, data: mujoco.MjData) -> float:
    a, b = (data.site_xpos[model.site(s).id] for s in PAD_SITES)
    return float(np.linalg.norm(a - b))


def test_gripper_ctrl_is_the_opening(model: mujoco.MjModel) -> None:
    data = mujoco.MjData(model)
    data.qpos[:6] = READY_Q[:6]
    data.ctrl[:6] = READY_Q[:6]
    for ctrl in (0.07, 0.0, 0.035, 0.07):
        data.ctrl[6] = ctrl
        for _ in range(500):
            mujoco.mj_step(model, data)
        j7 = data.qpos[model.jnt_qposadr[model.joint("joint7").id]]
        j8 = data.qpos[model.jnt_qposadr[model.joint("joint8").id]]
        assert j8 == pytest.approx(-j7, abs=1e-4)
        assert _opening(model, data) == pytest.approx(ctrl, abs=1e-3)
        assert data.ten_length[model.tendon(GRIPPER_TENDON).id] == pytest.approx(ctrl, abs=1e-3)


def test_fingers_hold_a_4cm_box() -> None:
    """Top-down pose, box between the open pads; closing holds it against gravity (friction check)."""
    target = np.array([0.30, 0.0, 0.10])
    ik = solve_ik(target, target_rot=top_down_rotation(0.0), q0=READY_Q)
    assert ik.converged
    cube = (f'<body name="cube" pos="{target[0]} {target[1]} {target[2]}"><freejoint/>'
            '<geom name="cube" type="box" size="0.02 0.02 0.02" mass="0.05" rgba="0.9 0.2 0.2 1"/></body>')
    model = load_piper_model(include_table=False, include_floor=False, extra_worldbody=cube)
    data = mujoco.MjData(model)
    _set_qpos(model, data, np.r_[ik.q[:6], 0.07])
    data.ctrl[:6] = ik.q[:6]
    data.ctrl[6] = 0.07
    model.opt.gravity[:] = 0.0  # let the fingers close on the box first
    for _ in range(50):
        mujoco.mj_step(model, data)
    data.ctrl[6] = 0.0
    for _ in range(250):
        mujoco.mj_step(model, data)
    model.opt.gravity[:] = (0.0, 0.0, -9.81)
    for _ in range(1000):  # 2 s under gravity
        mujoco.mj_step(model, data)
    cube_pos = data.xpos[model.body("cube").id]
    assert _opening(model, data) == pytest.approx(0.04, abs=0.003)
    assert np.linalg.norm(cube_pos - target) < 0.005, f"cube slipped to {cube_pos}"


# ------------------------------------------------------------------------------------------------ IK


# (x, y, z) inside the computed top-down region (see the piper module docstring table)
_TOP_DOWN_TARGETS = [(x, y, z) for z in (0.02, 0.05, 0.08, 0.10) for x in (0.20, 0.30, 0.40)
                     for y in (-0.20, 0.0, 0.20)
                     if np.hypot(x, y) <= {0.02: 0.45, 0.05: 0.42, 0.08: 0.38, 0.10: 0.35}[z]]


def test_ik_round_trip_top_down() -> None:
    assert len(_TOP_DOWN_TARGETS) >= 25
    rng = np.random.default_rng(4)
    for target in _TOP_DOWN_TARGETS:
        yaw = float(rng.uniform(-np.pi / 2, np.pi / 2))
        rot = top_down_rotation(yaw)
        res = solve_ik(np.array(target), target_rot=rot, q0=READY_Q, gripper_flip=True)
        assert res.converged, f"{target} yaw {yaw:.2f}: {res}"
        assert np.all(res.q >= POSITION_LOWER) and np.all(res.q <= POSITION_UPPER)
        pose = tool_pose(res.q)
        assert np.linalg.norm(pose[:3, 3] - np.array(target)) < 1e-3
        assert pose[:3, 2] @ np.array([0.0, 0.0, -1.0]) > np.cos(1e-3)  # pointing straight down
        assert res.target_rot is not None
        assert np.allclose(pose[:3, :3], res.target_rot, atol=1e-3)
        # the grasp axis (tool y) matches the requested one up to the pi-flip
        assert abs(pose[:3, 1] @ rot[:, 1]) > np.cos(1e-3)


def test_ik_free_yaw_and_position_only() -> None:
    res = solve_ik(np.array([0.25, -0.1, 0.02]), target_rot=top_down_rotation(), q0=READY_Q, free_yaw=True)
    assert res.converged and tool_pose(res.q)[2, 2] < -0.9999
    rng = np.random.default_rng(5)
    for q in _random_q(rng, 10):
        target = tool_position(q)[0]
        res = solve_ik(target, q0=READY_Q)
        assert res.converged
        assert np.linalg.norm(tool_position(res.q)[0] - target) < 1e-3
        assert res.q[6] == READY_Q[6]


def test_ik_unreachable_targets_report_large_residuals() -> None:
    too_far = solve_ik(np.array([1.00, 0.0, 0.10]), q0=READY_Q, restarts=2)
    assert not too_far.converged
    assert too_far.position_error > 0.2  # the arm reaches ~0.75 m from the shoulder
    assert np.all(too_far.q >= POSITION_LOWER) and np.all(too_far.q <= POSITION_UPPER)
    # straight down higher than ~0.125 m is beyond joint5's 1.22 rad
    too_high = solve_ik(np.array([0.30, 0.0, 0.20]), target_rot=top_down_rotation(), q0=READY_Q,
                        free_yaw=True, restarts=4)
    assert not too_high.converged
    assert too_high.residual > 0.01
    assert abs(too_high.q[4]) == pytest.approx(1.22, abs=1e-6)
    # ... while the same point with a tilted gripper is fine
    assert solve_ik(np.array([0.30, 0.0, 0.20]), q0=READY_Q).converged


def test_ik_rejects_malformed_input() -> None:
    with pytest.raises(KinematicsError, match="target_pos"):
        solve_ik(np.zeros(2), q0=READY_Q)
    with pytest.raises(KinematicsError, match="rotation"):
        solve_ik(np.array([0.3, 0.0, 0.1]), target_rot=2 * np.eye(3), q0=READY_Q)
    with pytest.raises(KinematicsError, match="free_yaw"):
        solve_ik(np.array([0.3, 0.0, 0.1]), q0=READY_Q, free_yaw=True)
    with pytest.raises(KinematicsError, match="q0"):
        solve_ik(np.array([0.3, 0.0, 0.1]), q0=np.zeros((2, 7)))


def test_the_heading_of_a_tilted_object_is_its_rotation_about_z() -> None:
    """The experts grasp a box across its heading: yaw first, then a tilt about the object's own x and y."""
    from scipy.spatial.transform import Rotation

    for yaw in (0.0, 0.7, -2.5, np.pi - 1e-6):
        tilted = Rotation.from_euler("ZYX", [yaw, 0.1, -0.05]).as_quat()
        assert quat_xyzw_to_yaw(tilted) == pytest.approx(yaw, abs=1e-9)
        assert quat_xyzw_to_yaw(from_mujoco_quat(to_mujoco_quat(-tilted))) == pytest.approx(yaw, abs=1e-9)  # -q: same
    assert np.allclose(quat_xyzw_to_yaw(np.stack([yaw_quat_xyzw(0.1), yaw_quat_xyzw(-2.0)])), [0.1, -2.0])
