"""MJCF of the AgileX PiPer built from the kinematic table in :mod:`t3dp_core.kinematics.piper`.

One source of truth: body poses (URDF origins, rpy -> quaternion), joint axes and ranges, inertials and the
primitive geoms (boxes of the link extents table) all come from the core tables, and the ``tool`` site sits at
:data:`t3dp_core.kinematics.piper.TOOL_OFFSET` in ``gripper_base``, the same point as the core FK.

Model conventions
-----------------
* World frame = ``base_link``. ``base_link`` is welded to the world and stands on the table top: with
  ``include_table`` the table is a box whose top face is at z = 0 (base frame).
* Hinges ``joint1``..``joint6``; finger slides ``joint7`` (link7) and ``joint8`` (link8) coupled by an
  equality ``joint8 = -joint7``; a fixed tendon ``gripper_opening = joint7 - joint8`` is the opening [m].
* Actuators (AgileX driver names): position servos ``joint1``..``joint6`` (kp 80/80/80/40/10/10 with
  velocity gains :data:`ARM_KV`, implicit in the ``implicitfast`` integrator) and ``gripper`` whose ctrl is
  the OPENING [m], 0 .. 0.07, acting on the tendon. Gravity compensation is on (``gravcomp="1"``) for every
  moving body; timestep 0.002 s.
* Collisions: robot geoms have ``contype=2, conaffinity=1`` and world/objects keep MuJoCo's default
  ``contype=conaffinity=1``: the arm's own links never collide with each other, while every link (and in
  particular the finger pads) collides with the table and with objects added with default contact bits.
* Each finger is two boxes from the extents table: the proximal part and the distal 20 mm pad
  (``link7_pad`` / ``link8_pad``, friction 1.5, torsional friction, condim 4). Sites ``pad_left`` /
  ``pad_right`` mark the pad centres on the inner faces; their distance is the measured opening.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from t3dp_core.kinematics.piper import (
    ARM_JOINTS,
    FINGER_JOINTS,
    PAD_LENGTH,
    PIPER_EXTENTS,
    PIPER_INERTIALS,
    PIPER_JOINTS,
    TOOL_FRAME,
    TOOL_OFFSET,
    JointSpec,
    LinkExtent,
)
from t3dp_core.kinematics.rotation import matrix_to_quat_xyzw, rpy_to_matrix, to_mujoco_quat
from t3dp_core.robot import ARM_JOINT_NAMES, GRIPPER_MAX_OPENING

__all__ = [
    "PHYSICS_TIMESTEP_S",
    "ARM_KP",
    "ARM_KV",
    "ARMATURE",
    "GRIPPER_KP",
    "GRIPPER_KV",
    "GRIPPER_FORCE_LIMIT",
    "ACTUATOR_NAMES",
    "GRIPPER_TENDON",
    "TOOL_SITE",
    "PAD_SITES",
    "TABLE_GEOM",
    "MJCFError",
    "piper_mjcf",
    "load_piper_model",
]

#: MuJoCo integration step of the twin [s] (``<option timestep>``).
PHYSICS_TIMESTEP_S = 0.002
#: Position gains of the arm servos joint1..joint6 [N m / rad].
ARM_KP: tuple[float, ...] = (80.0, 80.0, 80.0, 40.0, 10.0, 10.0)
#: Velocity gains of the arm servos [N m s / rad] (about critical damping for the typical working poses).
ARM_KV: tuple[float, ...] = (8.0, 8.0, 7.0, 1.0, 0.8, 0.3)
#: Rotor inertia reflected through the gearboxes, per arm joint [kg m^2] (numerical robustness of the wrist).
ARMATURE: tuple[float, ...] = (0.02, 0.02, 0.02, 0.005, 0.005, 0.002)
#: Gripper servo on the opening [N / m], its damping [N s / m] and the force limit per finger [N].
GRIPPER_KP = 500.0
GRIPPER_KV = 10.0
GRIPPER_FORCE_LIMIT = 20.0
#: Actuator names, as the AgileX driver names the command entries.
ACTUATOR_NAMES: tuple[str, ...] = (*ARM_JOINT_NAMES, "gripper")
GRIPPER_TENDON = "gripper_opening"
TOOL_SITE = TOOL_FRAME
PAD_SITES: tuple[str, str] = ("pad_left", "pad_right")
TABLE_GEOM = "table"

_ROBOT_CONTYPE = 2
_ROBOT_CONAFFINITY = 1
_LINK_RGBA = {
    "base_link": "0.25 0.25 0.28 1", "link1": "0.85 0.85 0.88 1", "link2": "0.85 0.85 0.88 1",
    "link3": "0.85 0.85 0.88 1", "link4": "0.25 0.25 0.28 1", "link5": "0.85 0.85 0.88 1",
    "link6": "0.25 0.25 0.28 1", "gripper_base": "0.2 0.2 0.22 1", "link7": "0.6 0.6 0.62 1",
    "link8": "0.6 0.6 0.62 1",
}


class MJCFError(ValueError):
    """An option of :func:`piper_mjcf` is out of range."""


def _f(values: Sequence[float] | np.ndarray) -> str:
    return " ".join(f"{float(v):.12g}" for v in np.asarray(values, dtype=np.float64).ravel())


def _extent(link: str) -> LinkExtent:
    return next(e for e in PIPER_EXTENTS if e.link == link)


def _box(name: str, lower: np.ndarray, upper: np.ndarray, rgba: str, extra: str = "") -> str:
    centre = (lower + upper) / 2.0
    half = (upper - lower) / 2.0
    return (f'<geom name="{name}" type="box" pos="{_f(centre)}" size="{_f(half)}" rgba="{rgba}" '
            f'contype="{_ROBOT_CONTYPE}" conaffinity="{_ROBOT_CONAFFINITY}"{extra}/>')


def _link_geoms(link: str) -> list[str]:
    ext = _extent(link)
    lower, upper = np.asarray(ext.lower, dtype=np.float64), np.asarray(ext.upper, dtype=np.float64)
    rgba = _LINK_RGBA[link]
    if link not in (FINGER_JOINTS[0].child, FINGER_JOINTS[1].child):
        return [_box(f"{link}_geom", lower, upper, rgba)]
    # fingers: tip at link y = upper[1], inner face at link z = lower[2]; the distal PAD_LENGTH is the pad
    split = upper[1] - PAD_LENGTH
    body_upper = upper.copy()
    body_upper[1] = split
    pad_lower = lower.copy()
    pad_lower[1] = split
    pad = (' friction="1.5 0.02 0.0001" condim="4" priority="1" solref="0.005 1" '
           'solimp="0.95 0.99 0.001"')
    finger_index = [j.child for j in FINGER_JOINTS].index(link)
    pad_centre = np.array([(lower[0] + upper[0]) / 2.0, upper[1] - PAD_LENGTH / 2.0, lower[2]])
    return [
        _box(f"{link}_geom", lower, body_upper, rgba, ' friction="1.0 0.01 0.0001"'),
        _box(f"{link}_pad", pad_lower, upper, "0.15 0.15 0.15 1", pad),
        f'<site name="{PAD_SITES[finger_index]}" pos="{_f(pad_centre)}" size="0.003" rgba="1 0.3 0.3 1" group="4"/>',
    ]


def _joint_xml(joint: JointSpec) -> str:
    if joint.type == "fixed":
        return ""
    if joint.type == "revolute":
        i = [j.name for j in ARM_JOINTS].index(joint.name)
        return (f'<joint name="{joint.name}" type="hinge" axis="{_f(joint.axis)}" '
                f'range="{_f((joint.lower, joint.upper))}" armature="{ARMATURE[i]:.6g}"/>')
    return (f'<joint name="{joint.name}" type="slide" axis="{_f(joint.axis)}" '
            f'range="{_f((joint.lower, joint.upper))}" armature="0.001" damping="0.5"/>')


def _body_xml(link: str, indent: int) -> list[str]:
    pad = "  " * indent
    inertial = next(i for i in PIPER_INERTIALS if i.link == link)
    lines = [f'{pad}  <inertial pos="{_f(inertial.com)}" mass="{inertial.mass:.6g}" '
             f'diaginertia="{_f(inertial.diag_inertia)}"/>']
    lines += [f"{pad}  {g}" for g in _link_geoms(link)]
    if link == "gripper_base":
        lines.append(f'{pad}  <site name="{TOOL_SITE}" pos="{_f(TOOL_OFFSET)}" size="0.005" rgba="0 1 0 1"/>')
    for child_joint in (j for j in PIPER_JOINTS if j.parent == link):
        # MJCF quat= is MuJoCo's (w, x, y, z); "+ 0.0" writes scipy's -0.0 components as "0"
        quat = to_mujoco_quat(matrix_to_quat_xyzw(rpy_to_matrix(child_joint.origin_rpy))) + 0.0
        lines.append(f'{pad}  <body name="{child_joint.child}" pos="{_f(child_joint.origin_xyz)}" '
                     f'quat="{_f(quat)}" gravcomp="1">')
        jx = _joint_xml(child_joint)
        if jx:
            lines.append(f"{pad}    {jx}")
        lines += _body_xml(child_joint.child, indent + 1)
        lines.append(f"{pad}  </body>")
    return lines


def piper_mjcf(*, include_table: bool = True, table_half_extents: tuple[float, float, float] = (0.4, 0.6, 0.02),
               table_center_xy: tuple[float, float] = (0.25, 0.0), include_floor: bool = True,
               extra_worldbody: str = "", extra_assets: str = "", model_name: str = "piper",
               offscreen_size: tuple[int, int] = (640, 480)) -> str:
    """MJCF XML of the PiPer (and optionally the table) built from the core kinematic tables.

    Args:
        include_table: add a box table whose top face is at z = 0 [m, base frame] (base_link stands on it).
        table_half_extents: table half sizes x, y, thickness/2 [m].
        table_center_xy: table centre in the base frame [m].
        include_floor: add a floor plane 0.70 m below the table's underside (at z = 0 without a table).
        extra_worldbody: raw MJCF inserted at the end of ``<worldbody>`` (objects, cameras, lights).
        extra_assets: raw MJCF inserted into ``<asset>``.
        model_name: the ``<mujoco model=...>`` name.
        offscreen_size: offscreen framebuffer (width, height) [px] for rendering.

    Raises:
        MJCFError: on non-positive table extents or framebuffer size.
    """
    if any(v <= 0 for v in table_half_extents):
        raise MJCFError(f"table_half_extents must be positive, got {table_half_extents}")
    if any(v <= 0 for v in offscreen_size):
        raise MJCFError(f"offscreen_size must be positive, got {offscreen_size}")
    lines = [
        f'<mujoco model="{model_name}">',
        '  <compiler angle="radian" autolimits="true"/>',
        f'  <option timestep="{PHYSICS_TIMESTEP_S}" integrator="implicitfast" gravity="0 0 -9.81" cone="elliptic" '
        'impratio="10"/>',
        f'  <visual><global offwidth="{offscreen_size[0]}" offheight="{offscreen_size[1]}"/></visual>',
        '  <asset>',
        '    <texture name="grid" type="2d" builtin="checker" rgb1="0.2 0.3 0.4" rgb2="0.1 0.2 0.3" '
        'width="256" height="256"/>',
        '    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>',
    ]
    if extra_assets:
        lines.append(extra_assets)
    lines += ['  </asset>', '  <worldbody>',
              '    <light name="top" pos="0.3 0 1.5" dir="0 0 -1" directional="false"/>']
    floor_z = 0.0
    if include_table:
        hx, hy, hz = table_half_extents
        cx, cy = table_center_xy
        lines.append(f'    <geom name="{TABLE_GEOM}" type="box" pos="{_f((cx, cy, -hz))}" size="{_f((hx, hy, hz))}" '
                     'rgba="0.55 0.45 0.35 1" friction="0.8 0.005 0.0001"/>')
        floor_z = -2.0 * hz - 0.70
    if include_floor:
        lines.append(f'    <geom name="floor" type="plane" pos="0 0 {floor_z:.6g}" size="2 2 0.05" material="grid"/>')
    lines.append('    <body name="base_link" pos="0 0 0">')
    lines += _body_xml("base_link", 2)
    lines.append('    </body>')
    if extra_worldbody:
        lines.append(extra_worldbody)
    lines.append('  </worldbody>')
    j7, j8 = FINGER_JOINTS
    lines += [
        '  <tendon>',
        f'    <fixed name="{GRIPPER_TENDON}"><joint joint="{j7.name}" coef="1"/><joint joint="{j8.name}" coef="-1"/>'
        '</fixed>',
        '  </tendon>',
        '  <equality>',
        f'    <joint name="finger_coupling" joint1="{j8.name}" joint2="{j7.name}" polycoef="0 -1 0 0 0" '
        'solref="0.005 1"/>',
        '  </equality>',
        '  <actuator>',
    ]
    for joint, kp, kv in zip(ARM_JOINTS, ARM_KP, ARM_KV, strict=True):
        lines.append(f'    <position name="{joint.name}" joint="{joint.name}" kp="{kp:g}" kv="{kv:g}" '
                     f'ctrlrange="{_f((joint.lower, joint.upper))}"/>')
    lines.append(f'    <position name="gripper" tendon="{GRIPPER_TENDON}" kp="{GRIPPER_KP:g}" kv="{GRIPPER_KV:g}" '
                 f'ctrlrange="0 {GRIPPER_MAX_OPENING:g}" '
                 f'forcerange="{-GRIPPER_FORCE_LIMIT:g} {GRIPPER_FORCE_LIMIT:g}"/>')
    lines += ['  </actuator>', '</mujoco>']
    return "\n".join(lines) + "\n"


def load_piper_model(**kwargs: object) -> mujoco.MjModel:
    """Compile :func:`piper_mjcf` (same keyword options) into a ``mujoco.MjModel``."""
    return mujoco.MjModel.from_xml_string(piper_mjcf(**kwargs))  # type: ignore[arg-type]
