"""The PiPer over CAN through AgileX's ``piper_sdk`` (on python-can), without the ``piper_ros`` driver.

:class:`PiperCanArm` is what the bridge's ``piper_sdk`` backend (:mod:`t3dp_nodes.bridge_node`) drives; it knows
no ROS. ``piper_sdk`` is imported only when :meth:`PiperCanArm.connect` runs (``pip install -e '.[piper]'``).

Units (``piper_sdk`` 0.6.2, ``interface/piper_interface_v2.py``)
    ``JointCtrl(joint_1..joint_6)`` and ``GetArmJointMsgs().joint_state.joint_1..joint_6``: int, 0.001 deg.
    ``GripperCtrl(gripper_angle, gripper_effort, gripper_code, set_zero)``: ``gripper_angle`` int in 0.001 mm,
    ``gripper_effort`` in 0.001 N m (0..5000), code 0x01 = enable; ``GetArmGripperMsgs().gripper_state
    .grippers_angle``: int, 0.001 mm. On this side: JOINT_NAMES order, rad x6 then the gripper opening in m.

The gripper value is the full opening, not half of it
    ``GripperCtrl``'s ``gripper_angle`` and the feedback's ``grippers_angle`` are the same quantity ("the stroke of
    the gripper", one value for both fingers, 0.001 mm): the SDK's own demo ``demo/V2/piper_ctrl_gripper.py`` sends
    ``0.05 * 1000 * 1000  # 0.05m = 50mm``, ``demo/V2/piper_ctrl_joint.py`` sends ``position[6]*1000*1000``, its
    ``piper_param/piper_param_manager.py`` gives the range ``[0.0, 0.07]`` m (two fingers of 0.035 m travel each,
    the URDF's joint7/joint8), and ``piper_ros`` (``piper_ctrl_single_node.py``) converts both ways with a plain
    1e6 (no factor 2) between the CAN value and the ``gripper`` it publishes and takes. So 1 m of opening is
    1 000 000 on the bus, both ways.

Angles use the exact degree (180/pi). ``piper_ros`` uses 3.14 instead of pi in both directions (57324.84 per rad
out, 0.017444 per degree in), which is self-consistent but scales every angle by 1.0005; this backend does not.

Feedback freshness
    The SDK's reader thread keeps the newest joint (0x2A5..0x2A7) and gripper (0x2A8) frames with the frame's
    receive time (``time_stamp``, epoch seconds). :meth:`PiperCanArm.read_feedback` returns nothing when either is
    older than ``feedback_timeout_s`` or when the SDK's ``isOk()`` is False (no frame for about 0.25 s).

Enable, disable
    :meth:`enable` repeats ``EnablePiper()`` (which sends "enable all motors", 0x471) until the arm reports all six
    drivers enabled (low-speed feedback 0x261..0x266, bit 6), or raises :class:`PiperEnableError`. Enabling sends
    no position, so nothing moves; the gripper is enabled by the first command (``GripperCtrl`` code 0x01).
    :meth:`disable` de-energises the six joint motors (``DisablePiper()``): an arm in the air then sinks. The bridge
    never calls it. :meth:`close` closes the bus and leaves the motors as they are (enabled ones hold their last
    target).

``C_PiperInterface_V2`` is one object per CAN port name in a process (the SDK caches it); :meth:`close` lets a
later :meth:`connect` on the same port open the bus again.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import numpy as np

from t3dp_core.robot import JOINT_NAMES, POSITION_LOWER, POSITION_UPPER

#: 0.001 deg per rad (the SDK's joint unit).
MDEG_PER_RAD = 180_000.0 / math.pi
#: 0.001 mm per m (the SDK's gripper unit).
UM_PER_M = 1_000_000.0
#: The PiPer's CAN bit rate [bit/s].
BITRATE = 1_000_000
#: ``MotionCtrl_2`` arguments: CAN command mode, MOVE J, (speed), position-velocity mode (not MIT).
CTRL_MODE_CAN = 0x01
MOVE_MODE_JOINT = 0x01
MIT_MODE_OFF = 0x00
#: ``GripperCtrl`` code: enable the gripper.
GRIPPER_ENABLE = 0x01

_INSTALL_HINT = "piper_sdk is not installed: pip install -e '.[piper]' (piper_sdk==0.6.2, python-can<5)"
_BRING_UP = "sudo ip link set {port} up type can bitrate 1000000"


class PiperCanError(RuntimeError):
    """The CAN backend cannot do what was asked (the message says why)."""


class PiperCanUnavailableError(PiperCanError):
    """``piper_sdk`` (or python-can) is not installed."""


class PiperConnectError(PiperCanError):
    """The CAN port could not be opened, or the arm sends nothing on it."""


class PiperEnableError(PiperCanError):
    """The arm did not report its motors enabled (or disabled) in time."""


class PiperCanConfigError(ValueError):
    """A :class:`PiperCanConfig` value is out of range."""


@dataclass(frozen=True, kw_only=True)
class PiperCanConfig:
    """Settings of :class:`PiperCanArm`; checked on construction.

    can_port: the CAN interface (``can0``; for tests a python-can ``virtual`` channel name).
    bustype: python-can interface: ``socketcan`` (Linux, the AgileX USB adapter), ``virtual`` (tests), or another
        one python-can knows (``slcan`` for serial adapters).
    speed_percent: ``MotionCtrl_2``'s speed percentage sent with every command [1..100] (piper_ros's default: 100).
    gripper_effort_mNm: gripper torque sent with every command [0.001 N m, 0..5000] (piper_ros's default: 1000).
    enable_timeout_s: :meth:`PiperCanArm.enable` / ``disable`` give up after this long [s].
    feedback_timeout_s: joint or gripper feedback older than this is stale [s].
    connect_timeout_s: :meth:`PiperCanArm.connect` waits this long for the arm's first feedback [s].
    """

    can_port: str = "can0"
    bustype: str = "socketcan"
    speed_percent: int = 100
    gripper_effort_mNm: int = 1000
    enable_timeout_s: float = 3.0
    feedback_timeout_s: float = 0.1
    connect_timeout_s: float = 2.0

    def __post_init__(self) -> None:
        problems = []
        if not isinstance(self.can_port, str) or not self.can_port.strip() or "/" in self.can_port:
            problems.append(f"can_port must be an interface name like can0, got {self.can_port!r}")
        if not isinstance(self.bustype, str) or not self.bustype:
            problems.append(f"bustype must be a python-can interface name, got {self.bustype!r}")
        for name, lo, hi in (("speed_percent", 1, 100), ("gripper_effort_mNm", 0, 5000)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                problems.append(f"{name} must be an integer in [{lo}, {hi}], got {v!r}")
        for name in ("enable_timeout_s", "feedback_timeout_s", "connect_timeout_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not 0 < v <= 60:
                problems.append(f"{name} must be in (0, 60] s, got {v!r}")
        if problems:
            raise PiperCanConfigError("; ".join(problems))


@dataclass(frozen=True, eq=False)
class Feedback:
    """One reading: ``positions`` (7,) in JOINT_NAMES order [rad x6, m]; ``age_s``: age of its older part [s]."""

    positions: np.ndarray
    age_s: float


def to_sdk_units(positions: np.ndarray) -> tuple[tuple[int, ...], int]:
    """(joint1..joint6 in 0.001 deg, gripper opening in 0.001 mm) of ``positions`` (7,) [rad x6, m], rounded."""
    q = np.asarray(positions, dtype=np.float64).reshape(-1)
    if q.size != len(JOINT_NAMES):
        raise ValueError(f"expected {len(JOINT_NAMES)} positions (JOINT_NAMES order), got {q.size}")
    if not np.all(np.isfinite(q)):
        raise ValueError("refusing to send NaN/inf positions to the arm")
    joints = tuple(int(round(float(v) * MDEG_PER_RAD)) for v in q[:6])
    return joints, int(round(float(q[6]) * UM_PER_M))


def from_sdk_units(joints_mdeg: tuple[int, ...] | list[int], gripper_um: int) -> np.ndarray:
    """Positions (7,) [rad x6, m] from the SDK's 0.001 deg joints and 0.001 mm gripper opening."""
    out = np.empty(len(JOINT_NAMES), dtype=np.float64)
    out[:6] = np.asarray(joints_mdeg, dtype=np.float64) / MDEG_PER_RAD
    out[6] = float(gripper_um) / UM_PER_M
    return out


def _import_sdk() -> Any:
    try:
        import piper_sdk
    except ImportError as exc:
        raise PiperCanUnavailableError(_INSTALL_HINT) from exc
    return piper_sdk


class PiperCanArm:
    """The PiPer on one CAN port: connect, enable, read the state, send joint targets, close.

    ``with PiperCanArm(PiperCanConfig(can_port="can0")) as arm: arm.enable(); arm.send(q)``. Not thread-safe
    by itself: call it from one thread (the bridge node's executor) at a time.
    """

    def __init__(self, config: PiperCanConfig | None = None) -> None:
        self.config = config if config is not None else PiperCanConfig()
        self._sdk: Any = None
        self._enabled = False

    # connection -----------------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self._sdk is not None

    @property
    def enabled(self) -> bool:
        """True between a successful :meth:`enable` and :meth:`disable` / :meth:`close`."""
        return self._enabled

    def connect(self) -> None:
        """Open the port, start the SDK's reader and wait for the arm's first feedback (raises
        :class:`PiperConnectError` with the reason, :class:`PiperCanUnavailableError` without piper_sdk)."""
        if self._sdk is not None:
            return
        cfg = self.config
        port = cfg.can_port
        sdk_module = _import_sdk()
        if cfg.bustype == "socketcan":
            state_file = f"/sys/class/net/{port}/operstate"
            if not os.path.exists(state_file):
                raise PiperConnectError(f"no CAN interface {port!r} (is the USB-CAN adapter plugged in?); then: "
                                        + _BRING_UP.format(port=port))
            with open(state_file, encoding="ascii") as f:
                if f.read().strip() == "down":
                    raise PiperConnectError(f"CAN interface {port!r} is down: " + _BRING_UP.format(port=port))
        sdk = sdk_module.C_PiperInterface_V2(can_name=port, judge_flag=False, can_auto_init=False)
        try:
            sdk.CreateCanBus(port, bustype=cfg.bustype, expected_bitrate=BITRATE, judge_flag=False)
        except ConnectionError as exc:
            raise PiperConnectError(f"cannot open CAN port {port!r} ({cfg.bustype}): {exc}") from exc
        bus = sdk.GetCanBus()
        # CreateCanBus swallows a failed open; Init() on an open bus answers INIT_CAN_BUS_IS_EXIST, else retries.
        if bus.Init() != bus.CAN_STATUS.INIT_CAN_BUS_IS_EXIST:
            raise PiperConnectError(f"cannot open CAN port {port!r} ({cfg.bustype}): python-can refused it")
        sdk.ConnectPort()
        self._sdk = sdk
        deadline = time.monotonic() + cfg.connect_timeout_s
        while self.read_feedback() is None:
            if time.monotonic() > deadline:
                self.close()
                raise PiperConnectError(f"no joint and gripper feedback from the arm on {port!r} within "
                                        f"{cfg.connect_timeout_s:g} s: is it powered and on this port (1 Mbit/s)?")
            time.sleep(0.01)

    def close(self) -> None:
        """Close the port (idempotent). The motors are left as they are: enabled ones hold their last target."""
        sdk, self._sdk = self._sdk, None
        self._enabled = False
        if sdk is not None:
            sdk.DisconnectPort()

    def __enter__(self) -> PiperCanArm:
        self.connect()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def _need_sdk(self) -> Any:
        if self._sdk is None:
            raise PiperCanError(f"the CAN port {self.config.can_port!r} is not connected (call connect() first)")
        return self._sdk

    # motors ---------------------------------------------------------------------------------------
    def enable(self, timeout_s: float | None = None) -> None:
        """Energise the six joint motors: ``EnablePiper()`` until it reports all enabled; nothing moves.
        Raises :class:`PiperEnableError` (naming the port) after ``timeout_s`` (default ``enable_timeout_s``)."""
        sdk = self._need_sdk()
        timeout = self.config.enable_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout
        while not sdk.EnablePiper():
            if time.monotonic() > deadline:
                raise PiperEnableError(f"the arm on {self.config.can_port!r} did not report its six motors enabled "
                                       f"within {timeout:g} s (EnablePiper); check the arm's power and e-stop button")
            time.sleep(0.01)
        self._enabled = True

    def disable(self, timeout_s: float | None = None) -> None:
        """De-energise the six joint motors (``DisablePiper()`` until none reports enabled): an arm in the air
        sinks. Commands are refused afterwards until :meth:`enable`."""
        sdk = self._need_sdk()
        self._enabled = False
        timeout = self.config.enable_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout
        while sdk.DisablePiper():
            if time.monotonic() > deadline:
                raise PiperEnableError(f"the arm on {self.config.can_port!r} still reports motors enabled after "
                                       f"{timeout:g} s (DisablePiper)")
            time.sleep(0.01)

    # state and commands ---------------------------------------------------------------------------
    def read_feedback(self) -> Feedback | None:
        """The newest joint + gripper reading and its age, or None when there is none younger than
        ``feedback_timeout_s`` (or the SDK's ``isOk()`` is False: no frame for ~0.25 s)."""
        sdk = self._need_sdk()
        if not sdk.isOk():
            return None
        joint_msgs = sdk.GetArmJointMsgs()
        gripper_msgs = sdk.GetArmGripperMsgs()
        stamp = min(float(joint_msgs.time_stamp), float(gripper_msgs.time_stamp))  # 0 until the first frame
        if stamp <= 0.0:
            return None
        age = max(0.0, time.time() - stamp)  # frame receive times are epoch seconds (python-can, socketcan)
        if age > self.config.feedback_timeout_s:
            return None
        js = joint_msgs.joint_state
        joints = (js.joint_1, js.joint_2, js.joint_3, js.joint_4, js.joint_5, js.joint_6)
        return Feedback(from_sdk_units(joints, gripper_msgs.gripper_state.grippers_angle), age)

    def read_state(self) -> np.ndarray | None:
        """Positions (7,) in JOINT_NAMES order [rad x6, m], or None when the feedback is stale (see
        :meth:`read_feedback`)."""
        fb = self.read_feedback()
        return None if fb is None else fb.positions

    def send(self, positions: np.ndarray) -> None:
        """Command joint targets (7,) [rad x6, m]: ``MotionCtrl_2`` (CAN mode, MOVE J, ``speed_percent``), then
        ``JointCtrl`` and ``GripperCtrl`` (``gripper_effort_mNm``, enable). Raises ``ValueError`` for NaN/inf or a
        target outside the PiPer's position limits, :class:`PiperCanError` when not connected and enabled."""
        q = np.asarray(positions, dtype=np.float64).reshape(-1)
        joints, gripper = to_sdk_units(q)  # refuses a wrong size and NaN/inf
        bad = [n for n, v, lo, hi in zip(JOINT_NAMES, q, POSITION_LOWER, POSITION_UPPER) if not lo - 1e-9 <= v <= hi + 1e-9]
        if bad:
            raise ValueError(f"refusing targets outside the position limits for {', '.join(bad)}")
        sdk = self._need_sdk()
        if not self._enabled:
            raise PiperCanError(f"the arm on {self.config.can_port!r} is not enabled (call enable() first)")
        cfg = self.config
        sdk.MotionCtrl_2(CTRL_MODE_CAN, MOVE_MODE_JOINT, cfg.speed_percent, MIT_MODE_OFF)
        sdk.JointCtrl(*joints)
        sdk.GripperCtrl(gripper, cfg.gripper_effort_mNm, GRIPPER_ENABLE, 0)


__all__ = [
    "BITRATE",
    "Feedback",
    "MDEG_PER_RAD",
    "PiperCanArm",
    "PiperCanConfig",
    "PiperCanConfigError",
    "PiperCanError",
    "PiperCanUnavailableError",
    "PiperConnectError",
    "PiperEnableError",
    "UM_PER_M",
    "from_sdk_units",
    "to_sdk_units",
]
