"""The safety logic between the policy's action chunks and the PiPer driver, without ROS.

:class:`BridgeLogic` receives action chunks (16 absolute joint targets from the policy), the measured joint
state, enable/disable requests and the e-stop, and on every control tick (``control_rate_hz``, 10 Hz) returns
the next command for ``/joint_ctrl_single`` or ``None``. :mod:`t3dp_nodes.bridge_node` only converts
messages and calls it from a timer.

Units and order everywhere: ``JOINT_NAMES`` order, joint1..joint6 [rad] then the gripper opening [m]; times
in integer nanoseconds of the node's clock (``/clock`` when replaying or running the twin).

Execution (``schedule``)
    Point k of a chunk is the target for ``header.stamp + time_from_start[k]`` (the stamp is the observation's).
    ``"timed"`` (the default) executes on each tick the point due now (the nearest to ``now``), so the points
    that fell due while the chunk was computed and sent are skipped, not executed late; within a chunk a point
    is never executed twice. ``"sequential"`` (DP3's original execution, kept for comparison) executes the
    first point on the tick after arrival and one point per tick after it, however late the chunk came. Either
    way only the first ``n_execute`` (8) points are executed, then nothing until the next chunk (a ``"timed"``
    chunk whose executable points are all past is dropped: :attr:`HoldReason.LATE_CHUNK`). A new chunk
    replaces what is left of the previous one; with ``blend_steps`` B > 0 its first B commands are
    cross-faded with the previous chunk's prediction for the same times (weights 1/(B+1) .. B/(B+1) on the new
    one), so a chunk boundary is not a jump. With zero latency and ticks on the observation grid (the twin
    evaluator) both schedules execute the same points. The chunk counts as stale once
    ``now - stamp > chunk_timeout_ms`` (so ``chunk_timeout_ms`` must cover inference latency plus ``n_execute``
    control periods). Two commands are never issued less than half a tick apart, so a burst of timer
    callbacks cannot speed the arm up.

Interpolation (``substeps``)
    With ``substeps`` m > 1 (``"timed"`` only) the bridge ticks m times per control period (10 Hz x 5 = 50 Hz)
    and each tick commands the straight line toward the point due next, so that the point itself is commanded
    at its due time: from the last command c, ``c + (p_k - c) / n`` with n the ticks left until point k is due.
    The arm's own controller then sees small, evenly spaced targets (continuous motion) instead of a 0.1 rad jump
    every 100 ms that it reaches early and waits at. The step limit per tick is ``max_step / m`` (the same speed
    bound). With m = 1 (the default, and what the twin evaluator runs) every tick commands the point due now.

Clamping (every command)
    First to the PiPer position limits (:data:`t3dp_core.robot.POSITION_LOWER` / ``UPPER``), then to at most
    ``max_step_rad`` per joint and ``max_step_gripper_m`` for the gripper away from the *reference*: the last
    commanded target while commanding continuously, otherwise (first command after enable, after any hold of
    the watchdog, or when an arm joint's last command is more than ``max_tracking_rad`` away from the measured
    position, e.g. the arm is blocked) the measured position. Position limits always win: a reference outside
    the limits is brought back to the nearest limit.

Holding = publishing nothing
    When disabled, e-stopped, out of actions, or when the watchdog trips (no joint state, joint state older
    than ``state_timeout_ms``, chunk older than ``chunk_timeout_ms``), :meth:`BridgeLogic.tick` returns ``None``
    and the node publishes nothing. The AgileX driver servos to the last command it received, which is at most
    one step away from where the arm was, so the arm stays where it is; a silent bridge can never move the arm.
    A watchdog trip also drops the current chunk: only a fresh chunk resumes motion.
    ``hold_reason`` tells why the last tick returned ``None``. The state's age is measured on a steady clock the
    node passes (``steady_ns``), so a paused ``/clock`` cannot blind the watchdog.

Impossible states and clock jumps
    A finite joint reading outside the position limits by more than ``state_limit_tolerance_rad`` (0.05 rad;
    0.005 m for the gripper) is refused (:class:`StateRejectedError`) and the bridge holds and drops its chunk
    until a reading within the limits arrives: it never steps toward, or from, an impossible state. A backwards
    jump of the node clock by more than half a period (a restarted twin, a looping ``bag play --clock``) drops the
    motion and the command timing (one tick reports :attr:`HoldReason.CLOCK_JUMPED`); the next fresh chunk
    resumes at once.

    A reading that moved an arm joint further since the previous one than its velocity limit allows in the time
    between them (:data:`t3dp_core.robot.VELOCITY_LIMIT` x dt + ``state_jump_tolerance_rad``, dt the larger of the
    readings' stamp and receipt spacings) is a jump the arm cannot make: a reset twin, a re-homed or restarted
    driver, a second publisher on the joint state topic (a bag replayed beside the driver). It is taken as the new
    measured state, but the motion is dropped (one tick reports :attr:`HoldReason.STATE_JUMPED`) and chunks
    planned from observations before it (stamp earlier than the reading's) are dropped: the pre-jump plan is never
    continued from where the arm now is.

Upstream nodes gone
    :meth:`BridgeLogic.upstream_lost` (the node calls it when a watched node's liveliness is lost: a killed policy
    or perception process) drops the motion at once and holds (:attr:`HoldReason.UPSTREAM_LOST`) while any watched
    node is gone; chunks arriving meanwhile are validated and dropped (a chunk of a dead pipeline is not
    executed). :meth:`BridgeLogic.upstream_back` ends it: the next fresh chunk resumes (from the measured state).
    Enable and the e-stop are unaffected.

Reports (the bridge keeps its steps bounded either way; these tell the operator why nothing moves)
    :meth:`BridgeLogic.follow_problem`: an arm joint got more than ``follow_tolerance_rad`` from the last command
    and has not caught up for ``follow_timeout_ms`` (the driver is not enabled, listens elsewhere, or the arm is
    blocked). :meth:`BridgeLogic.upstream_problem`: no chunk for ``upstream_timeout_ms`` while enabled (a dead
    policy or perception node, no instruction).

Enable and e-stop
    The bridge starts **disabled** (safe default): nothing is commanded until ``set_enabled(True)``
    (service ``/t3dp/enable``). Chunks received while disabled are validated and dropped; enabling also drops
    any pending chunk, so only chunks that arrive after enabling are executed. ``on_estop(True)`` disables at
    once and *latches*: releasing the e-stop (``on_estop(False)``) does not resume; an explicit
    ``set_enabled(True)`` after the release does, and it is refused while the e-stop is pressed.

Rejections (:class:`ChunkRejectedError`, the whole chunk is dropped, nothing of it is executed)
    any NaN/inf position or time, a missing, duplicated or unknown joint name (names are matched by name and
    reordered, never by index), a point count other than ``chunk_length`` (16), points with the wrong number of
    positions, ``time_from_start`` not spaced at the control period (5 % tolerance; the first point at 0 or one
    period), a stamp older than ``chunk_timeout_ms`` or that far in the future.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Literal, Sequence

import numpy as np

from t3dp_core.config import among, bounded, check_fields
from t3dp_core.robot import GRIPPER_MAX_OPENING, JOINT_NAMES, POSITION_LOWER, POSITION_UPPER, VELOCITY_LIMIT

NS_PER_S = 1_000_000_000
NS_PER_MS = 1_000_000

Schedule = Literal["timed", "sequential"]
SCHEDULES: tuple[str, ...] = ("timed", "sequential")


class BridgeConfigError(ValueError):
    """A bridge setting is out of its safe range."""


class ChunkRejectedError(ValueError):
    """An action chunk is invalid; nothing of it is executed."""


class StateRejectedError(ValueError):
    """A measured joint state has the wrong size or holds NaN/inf."""


class HoldReason(str, enum.Enum):
    """Why a tick produced no command."""

    DISABLED = "disabled"
    ESTOP = "e-stop latched"
    NO_CHUNK = "no actions to execute"
    NO_STATE = "no joint state received"
    STALE_STATE = "joint state is stale"
    STALE_CHUNK = "action chunk is stale"
    TOO_EARLY = "less than half a control period since the last command"
    STATE_OUT_OF_LIMITS = "the measured joint state lies outside the joint limits"
    CLOCK_JUMPED = "the clock jumped backwards: motion dropped, waiting for a fresh chunk"
    STATE_JUMPED = "the measured joint state jumped faster than the joints can move: waiting for a chunk planned after it"
    LATE_CHUNK = "the chunk arrived after its executable points were due: dropped (latency above n_execute periods)"
    UPSTREAM_LOST = "an upstream node is gone: waiting for it to come back and send a fresh chunk"


#: Hold reasons that are the watchdog tripping (reported as warnings by the node).
WATCHDOG_REASONS = frozenset({HoldReason.NO_STATE, HoldReason.STALE_STATE, HoldReason.STALE_CHUNK,
                              HoldReason.STATE_OUT_OF_LIMITS, HoldReason.CLOCK_JUMPED, HoldReason.STATE_JUMPED,
                              HoldReason.LATE_CHUNK})


@dataclass(frozen=True, kw_only=True)
class BridgeConfig:
    """Bridge settings; every value is checked against the PiPer's limits on construction.

    control_rate_hz: command rate [Hz]; also the spacing expected of the chunk's ``time_from_start``.
    n_execute: points of each chunk executed (the first ones) [1 .. chunk_length].
    chunk_length: points a chunk must have.
    max_step_rad: largest change of a joint target per command [rad]; ``max_step_rad * control_rate_hz`` may
        not exceed the slowest joint's velocity limit (3 rad/s, joint6).
    max_step_gripper_m: largest change of the gripper opening per command [m]; by default the full stroke
        (:data:`t3dp_core.robot.GRIPPER_MAX_OPENING`, 0.07 m): the gripper's own controller limits its speed and
        force (the driver's effort), and a step limit would keep a gripper blocked on an object from opening
        for several periods while its reading does not move (a policy cannot see such a release start: see
        docs/results.md, session 7).
    chunk_timeout_ms: a chunk older than this (``now - header.stamp``) is not executed [ms]; at least
        ``n_execute`` periods.
    state_timeout_ms: joint states older than this (time of receipt) trip the watchdog [ms].
    max_tracking_rad: when an arm joint's last command is further than this from its measured position, steps
        are taken from the measured position [rad].
    period_tolerance: relative tolerance on the ``time_from_start`` spacing.
    state_limit_tolerance_rad: a measured arm joint further than this outside its position limits (the gripper:
        a tenth of it, in m) is an impossible reading: the bridge holds until a reading within the limits arrives
        [rad].
    state_jump_tolerance_rad: an arm joint whose reading changed by more than its velocity limit allows since the
        previous reading, plus this, jumped (module doc, "Impossible states"): the motion is dropped [rad].
    follow_tolerance_rad, follow_timeout_ms: while enabled, an arm joint that gets further than
        ``follow_tolerance_rad`` from the last command and does not come back within half a max step of it for
        ``follow_timeout_ms`` means the arm does not follow (the driver is not enabled, listens on another
        topic, or the arm is blocked): :meth:`BridgeLogic.follow_problem` says so [rad, ms].
    schedule: which chunk point each tick executes: ``"timed"`` (the point due now) or ``"sequential"`` (one
        after the other from arrival); see the module doc.
    blend_steps: chunk points after a chunk switch that are cross-faded with the previous chunk [0 .. n_execute - 1].
    substeps: commands per control period (see the module doc's "Interpolation"); the node's timer runs at
        ``control_rate_hz * substeps`` (at most 200 Hz) [1 .. 20].
    upstream_timeout_ms: while enabled, no chunk for this long (node clock) means the policy side is silent (a dead policy
        or perception node, no instruction): :meth:`BridgeLogic.upstream_problem` says so [ms]; at least
        ``n_execute`` control periods (the policy's replanning interval).
    """

    # each field's own range is here (bounded / among: the node's parameter checks and descriptors read it);
    # __post_init__ adds the ranges that depend on other fields
    control_rate_hz: float = bounded(10.0, lo=0.5, hi=200.0)
    n_execute: int = bounded(8, lo=1, hi=1024)
    chunk_length: int = bounded(16, lo=1, hi=1024)
    max_step_rad: float = bounded(0.1, lo=0.0, lo_open=True)
    max_step_gripper_m: float = bounded(GRIPPER_MAX_OPENING, lo=0.0, lo_open=True)
    chunk_timeout_ms: float = bounded(1500.0, lo=0.0, lo_open=True)
    state_timeout_ms: float = bounded(100.0, lo=0.0, lo_open=True)
    max_tracking_rad: float = bounded(0.3, lo=0.0, lo_open=True)
    period_tolerance: float = bounded(0.05, lo=0.0, hi=0.5, lo_open=True)
    state_limit_tolerance_rad: float = bounded(0.05, lo=0.0, hi=0.2)
    state_jump_tolerance_rad: float = bounded(0.1, lo=0.0, hi=1.0, lo_open=True)
    follow_tolerance_rad: float = bounded(0.3, lo=0.0, lo_open=True)
    follow_timeout_ms: float = bounded(1000.0, lo=0.0, lo_open=True)
    upstream_timeout_ms: float = bounded(1500.0, lo=0.0, lo_open=True)
    schedule: Schedule = among("timed", SCHEDULES)
    blend_steps: int = bounded(0, lo=0, hi=63)
    substeps: int = bounded(1, lo=1, hi=20)
    joint_names: tuple[str, ...] = JOINT_NAMES

    def __post_init__(self) -> None:
        def bad(msg: str) -> None:
            raise BridgeConfigError(msg)

        check_fields(self, error=BridgeConfigError)
        if not self.n_execute <= self.chunk_length:
            bad(f"n_execute must be in 1 .. chunk_length ({self.chunk_length}), got {self.n_execute}")
        arm_vmax = float(np.min(VELOCITY_LIMIT[:6]))
        if not 0.0 < self.max_step_rad <= arm_vmax / self.control_rate_hz:
            bad(
                f"max_step_rad must be in (0, {arm_vmax / self.control_rate_hz:.4g}] rad "
                f"(velocity limit {arm_vmax} rad/s at {self.control_rate_hz} Hz), got {self.max_step_rad}"
            )
        grip_vmax = float(VELOCITY_LIMIT[6])
        if not 0.0 < self.max_step_gripper_m <= grip_vmax / self.control_rate_hz:
            bad(
                f"max_step_gripper_m must be in (0, {grip_vmax / self.control_rate_hz:.4g}] m "
                f"at {self.control_rate_hz} Hz, got {self.max_step_gripper_m}"
            )
        min_timeout = self.n_execute * 1000.0 / self.control_rate_hz
        if not self.chunk_timeout_ms >= min_timeout:
            bad(
                f"chunk_timeout_ms must be >= n_execute control periods ({min_timeout:.0f} ms), "
                f"got {self.chunk_timeout_ms}"
            )
        if not self.max_tracking_rad >= self.max_step_rad:
            bad(f"max_tracking_rad must be >= max_step_rad ({self.max_step_rad}), got {self.max_tracking_rad}")
        if not self.follow_tolerance_rad >= self.max_step_rad:
            bad(f"follow_tolerance_rad must be >= max_step_rad ({self.max_step_rad}), got {self.follow_tolerance_rad}")
        if not self.upstream_timeout_ms >= min_timeout:
            bad(f"upstream_timeout_ms must be >= n_execute control periods ({min_timeout:.0f} ms), got {self.upstream_timeout_ms}")
        if not self.blend_steps < self.n_execute:
            bad(f"blend_steps must be in 0 .. n_execute - 1 ({self.n_execute - 1}), got {self.blend_steps}")
        if self.control_rate_hz * self.substeps > 200.0:
            bad(f"control_rate_hz x substeps must be <= 200 Hz (the driver's rate), got {self.control_rate_hz * self.substeps:g} Hz")
        if self.substeps > 1 and self.schedule != "timed":
            bad(f"substeps > 1 needs schedule 'timed' (interpolation follows the points' due times), got {self.schedule!r}")
        if tuple(self.joint_names) != JOINT_NAMES:
            bad(f"joint_names must be {JOINT_NAMES} (the limits are defined for them)")

    @property
    def period_ns(self) -> int:
        return int(round(NS_PER_S / self.control_rate_hz))

    @property
    def tick_ns(self) -> int:
        """The command spacing [ns]: one control period / ``substeps``."""
        return int(round(NS_PER_S / (self.control_rate_hz * self.substeps)))

    @property
    def tick_rate_hz(self) -> float:
        """The node's timer rate [Hz]: ``control_rate_hz * substeps``."""
        return self.control_rate_hz * self.substeps

    @property
    def state_tolerance(self) -> np.ndarray:
        """(7,) how far a measured entry may lie outside the position limits [rad x6, m]."""
        t = self.state_limit_tolerance_rad
        return np.array([t] * 6 + [t / 10.0], dtype=np.float64)

    @property
    def max_step(self) -> np.ndarray:
        """(7,) largest change per control period [rad x6, m]; per command it is this / ``substeps``."""
        return np.array([self.max_step_rad] * 6 + [self.max_step_gripper_m], dtype=np.float64)


@dataclass(frozen=True)
class ActionChunk:
    """A policy action chunk as received (ROS-free).

    names: joint names of the columns of ``positions`` (any order).
    positions: (T, len(names)) absolute targets [rad, m].
    time_from_start_s: (T,) time of each point after ``stamp_ns`` [s].
    stamp_ns: ``header.stamp`` = the stamp of the observation the chunk was computed from [ns].
    """

    names: tuple[str, ...]
    positions: np.ndarray
    time_from_start_s: np.ndarray
    stamp_ns: int


@dataclass(frozen=True)
class Command:
    """One command for ``/joint_ctrl_single``: ``positions`` (7,) in JOINT_NAMES order [rad x6, m]."""

    positions: np.ndarray
    #: Index of the chunk point this command executes.
    index: int
    #: Stamp of the chunk (observation) it came from [ns].
    chunk_stamp_ns: int
    #: Entries moved by the position limits.
    limited: np.ndarray
    #: Entries moved by the max-step clamp.
    step_limited: np.ndarray
    #: How far beyond the position limits each entry of the target was before the clamp (7,) [rad x6, m]: a
    #: policy's gripper targets overshoot its end stops by a fraction of a millimetre routinely; a larger excess
    #: (beyond :attr:`BridgeConfig.state_tolerance`) means the policy asked for a pose the arm cannot take.
    limit_excess: np.ndarray = field(default_factory=lambda: np.zeros(7))


def state_jump(previous: np.ndarray, current: np.ndarray, *, dt_s: float, tolerance_rad: float) -> str | None:
    """Why the arm joints' change from ``previous`` to ``current`` (7,) [rad x6, m] in ``dt_s`` [s] is more than
    they can move (:data:`t3dp_core.robot.VELOCITY_LIMIT` x ``dt_s`` + ``tolerance_rad``), or None."""
    moved = np.abs(np.asarray(current, np.float64)[:6] - np.asarray(previous, np.float64)[:6])
    allowed = VELOCITY_LIMIT[:6] * max(float(dt_s), 0.0) + float(tolerance_rad)
    j = int(np.argmax(moved - allowed))
    if moved[j] <= allowed[j]:
        return None
    return (f"{JOINT_NAMES[j]} moved {moved[j]:.3f} rad in {dt_s * 1e3:.0f} ms, more than its {VELOCITY_LIMIT[j]:g} "
            f"rad/s allow ({allowed[j]:.3f} rad with state_jump_tolerance_rad)")


def out_of_limits(q: np.ndarray, *, tolerance: np.ndarray, what: str = "measured at") -> str | None:
    """Why ``q`` (7,) [rad x6, m] lies outside the position limits by more than ``tolerance`` (7,), or None.

    One rule for the bridge (an impossible reading) and the dataset builder (a recording with one)."""
    q = np.asarray(q, dtype=np.float64).reshape(-1)
    outside = (q < POSITION_LOWER - tolerance) | (q > POSITION_UPPER + tolerance)
    if not np.any(outside):
        return None
    j = int(np.argmax(outside))
    unit = "m" if j == 6 else "rad"
    return (f"{JOINT_NAMES[j]} {what} {q[j]:.3f} {unit}, outside its limits "
            f"[{POSITION_LOWER[j]:g}, {POSITION_UPPER[j]:g}] {unit} (tolerance {tolerance[j]:g})")


def clamp_target(
    target: np.ndarray,
    reference: np.ndarray,
    *,
    max_step: np.ndarray,
    lower: np.ndarray = POSITION_LOWER,
    upper: np.ndarray = POSITION_UPPER,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``target`` clamped to [lower, upper] and to ``reference +- max_step``; (clamped, limited, step_limited).

    Where the two intervals do not meet (a reference outside the limits by more than a step) the nearest limit
    is used: position limits always win.
    """
    target = np.asarray(target, dtype=np.float64)
    reference = np.asarray(reference, dtype=np.float64)
    in_limits = np.clip(target, lower, upper)
    lo = np.maximum(lower, reference - max_step)
    hi = np.minimum(upper, reference + max_step)
    empty = lo > hi
    if np.any(empty):
        edge = np.where(reference > upper, upper, lower)
        lo = np.where(empty, edge, lo)
        hi = np.where(empty, edge, hi)
    out = np.clip(in_limits, lo, hi)
    return out, in_limits != target, out != in_limits


@dataclass
class _Active:
    targets: np.ndarray  # (chunk_length, 7) in JOINT_NAMES order; the first n_execute are executed
    stamp_ns: int
    first_ns: int  # when point 0 is due: stamp + time_from_start[0]
    next_index: int = 0
    key_index: int = -1  # the point whose (blended) target is cached in key_target
    key_target: np.ndarray | None = None

    def index_at(self, t_ns: int, period_ns: int, substeps: int = 1) -> int:
        """The point due at ``t_ns`` (the nearest; may be negative or past the end); with ``substeps`` m > 1 the
        first point due at or after ``t_ns`` less half a tick (the one the tick at ``t_ns`` moves toward)."""
        return int(np.floor((int(t_ns) - self.first_ns) / period_ns + 1.0 - 0.5 / substeps))

    def due_ns(self, index: int, period_ns: int) -> int:
        return self.first_ns + int(index) * period_ns


@dataclass
class BridgeLogic:
    """Chunk execution with limits, step clamp, watchdog, enable and latching e-stop (see the module doc)."""

    config: BridgeConfig = field(default_factory=BridgeConfig)

    def __post_init__(self) -> None:
        self._enabled = False
        self._estop_pressed = False
        self._estop_latched = False
        self._chunk: _Active | None = None
        self._blend_from: _Active | None = None  # the chunk the current one took over from (blend_steps > 0)
        self._blend_left = 0
        self._executed: _Active | None = None  # the chunk the last command came from (while continuous)
        self._measured: np.ndarray | None = None
        self._measured_rx_ns: int | None = None  # steady clock
        self._measured_stamp_ns: int | None = None  # the reading's stamp (node clock): with the above, a jump's dt
        self._state_invalid: str | None = None
        self._jump_ns: int | None = None  # node clock: chunks stamped before the last jump are not executed
        self._jumped = False  # a jump since the last tick: that tick reports STATE_JUMPED
        self.ignored: str | None = None  # why the last valid chunk was dropped (on_chunk returned False)
        self._latest_now_ns: int | None = None
        self._last_cmd: np.ndarray | None = None
        self._last_cmd_ns: int | None = None
        self._continuous = False
        self._clock_jumped = False
        self._lag_since_ns: int | None = None  # steady clock: since when the arm is far from the last command
        self._lag: tuple[str, float] | None = None  # (joint, distance [rad]) of the last reading
        self._heard_ns: int | None = None  # node clock: the last chunk, or enabling (what silence counts from)
        self._lost: dict[str, str] = {}  # upstream node -> why it is gone (upstream_lost)
        self.hold_reason: HoldReason | None = HoldReason.DISABLED

    # ------------------------------------------------------------------------------------------- state
    @property
    def enabled(self) -> bool:
        return self._enabled

    @property
    def estop_pressed(self) -> bool:
        return self._estop_pressed

    @property
    def estop_latched(self) -> bool:
        return self._estop_latched

    @property
    def has_chunk(self) -> bool:
        return self._chunk is not None

    @property
    def chunk_stamp_ns(self) -> int | None:
        """The stamp of the chunk being executed (its observation's) [ns], or None."""
        return None if self._chunk is None else self._chunk.stamp_ns

    @property
    def lost_upstream(self) -> dict[str, str]:
        """Upstream nodes known to be gone -> why (:meth:`upstream_lost`); empty when none is."""
        return dict(self._lost)

    @property
    def measured(self) -> np.ndarray | None:
        """The last accepted measured state (7,) [rad x6, m], or None before the first."""
        return None if self._measured is None else self._measured.copy()

    @property
    def last_command(self) -> np.ndarray | None:
        return None if self._last_cmd is None else self._last_cmd.copy()

    def _drop_motion(self) -> None:
        self._chunk = None
        self._executed = None
        self._blend_from = None
        self._blend_left = 0
        self._continuous = False
        self._lag_since_ns = None

    def reset(self) -> None:
        """Back to the start-up state (disabled, no chunk); the e-stop latch is kept."""
        self._enabled = False
        self._drop_motion()
        self._last_cmd_ns = None
        self.hold_reason = HoldReason.DISABLED

    # ------------------------------------------------------------------------------------------- inputs
    def set_enabled(self, enable: bool) -> tuple[bool, str]:
        """Enable or disable; (success, message). Enabling is refused while the e-stop is pressed."""
        if not enable:
            self._enabled = False
            self._drop_motion()
            return True, "disabled"
        if self._estop_pressed:
            return False, "refused: the e-stop is pressed; release it (false on /t3dp/estop) before enabling"
        was_latched = self._estop_latched
        self._estop_latched = False
        self._enabled = True
        self._drop_motion()
        self._heard_ns = None  # silence counts from the first tick after enabling
        return True, "enabled" + (" (e-stop latch cleared)" if was_latched else "")

    def on_estop(self, pressed: bool) -> str:
        """E-stop input (True = pressed). Pressing latches and disables; releasing alone resumes nothing."""
        pressed = bool(pressed)
        self._estop_pressed = pressed
        if pressed:
            self._estop_latched = True
            self._enabled = False
            self._drop_motion()
            return "e-stop pressed: all commands stopped until released and re-enabled via /t3dp/enable"
        if self._estop_latched:
            return "e-stop released: still latched, re-enable via /t3dp/enable"
        return "e-stop released"

    def upstream_lost(self, node: str, reason: str = "") -> None:
        """``node`` (the policy, perception) is gone: drop the motion now and hold until :meth:`upstream_back`."""
        self._lost[str(node)] = reason or f"{node} node is gone"
        self._drop_motion()

    def upstream_back(self, node: str) -> None:
        """``node`` is alive again: once no watched node is gone, the next fresh chunk resumes."""
        self._lost.pop(str(node), None)

    def on_joint_state(self, positions: np.ndarray, now_ns: int, *, steady_ns: int | None = None,
                       stamp_ns: int | None = None) -> str | None:
        """Measured positions (7,) in JOINT_NAMES order [rad x6, m], received at ``now_ns`` (node clock).

        ``steady_ns``: the time of receipt on a clock that never stalls or jumps (``time.monotonic_ns``; default
        ``now_ns``), on which the state watchdog measures, so a paused or rewound ``/clock`` cannot blind it.
        ``stamp_ns``: the reading's header stamp (node clock; default ``now_ns``): readings delivered in a burst are
        judged by the time between their measurements.

        Returns why this reading jumped (faster than the joints can move: the motion is dropped, see the module
        doc), or None.

        Raises :class:`StateRejectedError` for a wrong size or NaN/inf, and for a reading outside the position
        limits by more than ``state_limit_tolerance_rad``: an impossible state, on which the bridge holds (drops
        its motion) until a reading within the limits arrives.
        """
        self._observe_clock(now_ns)
        q = np.asarray(positions, dtype=np.float64).reshape(-1)
        if q.size != len(JOINT_NAMES):
            raise StateRejectedError(f"joint state must have {len(JOINT_NAMES)} positions, got {q.size}")
        if not np.all(np.isfinite(q)):
            raise StateRejectedError("joint state holds NaN/inf positions")
        problem = out_of_limits(q, tolerance=self.config.state_tolerance)
        if problem is not None:
            self._state_invalid = problem
            self._drop_motion()
            raise StateRejectedError(f"impossible joint state, holding: {self._state_invalid}")
        self._state_invalid = None
        stamp = int(now_ns if stamp_ns is None else stamp_ns)
        steady = int(now_ns if steady_ns is None else steady_ns)
        jump = None
        if self._measured is not None and self._measured_rx_ns is not None and self._measured_stamp_ns is not None:
            dt_ns = max(stamp - self._measured_stamp_ns, steady - self._measured_rx_ns, 0)
            jump = state_jump(self._measured, q, dt_s=dt_ns / NS_PER_S, tolerance_rad=self.config.state_jump_tolerance_rad)
        if jump is not None:
            self._drop_motion()
            self._jump_ns, self._jumped = stamp, True
        self._measured = q.copy()
        self._measured_rx_ns, self._measured_stamp_ns = steady, stamp
        self._track_following(q, self._measured_rx_ns)
        return jump

    def _track_following(self, q: np.ndarray, steady_ns: int) -> None:
        if not self._enabled or self._last_cmd is None or not self._continuous:
            self._lag_since_ns = None
            return
        gap = np.abs(self._last_cmd[:6] - q[:6])
        j = int(np.argmax(gap))
        if gap[j] > self.config.follow_tolerance_rad:
            self._lag = (JOINT_NAMES[j], float(gap[j]))
            if self._lag_since_ns is None:
                self._lag_since_ns = steady_ns
        elif gap[j] <= self.config.max_step_rad / 2:
            # Cleared only once the arm has caught up (hysteresis): an arm that does not move sees its commands
            # re-referenced to it (max_tracking_rad), so its gap saw-tooths between one max step and
            # max_tracking_rad + one max step and never falls to half a step.
            self._lag_since_ns = None

    def upstream_problem(self, now_ns: int) -> str | None:
        """Why no chunk comes, or None: while enabled, nothing on the chunk topic for ``upstream_timeout_ms``
        (counted from the last chunk, valid or not, or from the first tick after enabling). ``now_ns``: the node
        clock, on which the policy's replanning runs (a twin at half real time sends a chunk every 1.6 s of wall
        time). The bridge holds meanwhile; this tells the operator why."""
        if not self._enabled or self._heard_ns is None:
            return None
        silent_ms = (int(now_ns) - self._heard_ns) / NS_PER_MS
        if silent_ms < self.config.upstream_timeout_ms:
            return None
        return (f"no action chunk for {silent_ms / 1000:.1f} s while enabled: is the policy node running, with a "
                "valid instruction, and perception publishing observations?")

    def follow_problem(self, steady_ns: int) -> str | None:
        """Why the arm does not follow the commands, or None: while enabled and commanding, an arm joint got more
        than ``follow_tolerance_rad`` from the last command and has not caught up for ``follow_timeout_ms``
        (``steady_ns``: the clock of :meth:`on_joint_state`'s ``steady_ns``). The bridge keeps its steps bounded
        (``max_tracking_rad``); this is the operator's signal that commands do not reach the arm."""
        since = self._lag_since_ns
        if since is None or self._lag is None:
            return None
        lagged_ms = (int(steady_ns) - since) / NS_PER_MS
        if lagged_ms < self.config.follow_timeout_ms:
            return None
        joint, gap = self._lag
        return (f"the arm does not follow the commands: {joint} has stayed {gap:.2f} rad from its command for "
                f"{lagged_ms / 1000:.1f} s (is the driver enabled and listening on the command topic?)")

    @property
    def state_problem(self) -> str | None:
        """Why the last joint reading was refused as impossible (out of limits), or None."""
        return self._state_invalid

    def _observe_clock(self, now_ns: int) -> None:
        """A backwards jump of the node clock (a restarted twin, a looping ``bag play --clock``) drops the motion
        and the command timing, as perception and the policy reset their histories; the next fresh chunk resumes."""
        now_ns = int(now_ns)
        last = self._latest_now_ns
        if last is not None and now_ns < last - self.config.period_ns // 2:
            self._drop_motion()
            self._last_cmd_ns = None
            self._heard_ns = None
            self._jump_ns = None  # stamps start over: a jump's time on the old time line means nothing now
            self._clock_jumped = True
            self._latest_now_ns = now_ns
        elif last is None or now_ns > last:
            self._latest_now_ns = now_ns

    def validate_chunk(self, chunk: ActionChunk, now_ns: int) -> np.ndarray:
        """The chunk's targets (chunk_length, 7) in JOINT_NAMES order, or :class:`ChunkRejectedError`."""
        cfg = self.config
        names = tuple(chunk.names)
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ChunkRejectedError(f"joint names appear more than once: {', '.join(dupes)}")
        missing = [n for n in JOINT_NAMES if n not in names]
        if missing:
            raise ChunkRejectedError(f"chunk lacks {', '.join(missing)} (has {', '.join(names) or 'no names'})")
        unknown = [n for n in names if n not in JOINT_NAMES]
        if unknown:
            raise ChunkRejectedError(f"chunk has unknown joints {', '.join(unknown)}; expected {', '.join(JOINT_NAMES)}")
        try:
            pos = np.asarray(chunk.positions, dtype=np.float64)
        except (TypeError, ValueError):
            raise ChunkRejectedError("chunk points have differing numbers of positions") from None
        if pos.ndim != 2 or pos.shape[0] != cfg.chunk_length:
            n = pos.shape[0] if pos.ndim >= 1 else 0
            raise ChunkRejectedError(f"chunk has {n} points, expected {cfg.chunk_length}")
        if pos.shape[1] != len(names):
            raise ChunkRejectedError(f"chunk points have {pos.shape[1]} positions for {len(names)} joint names")
        bad = ~np.isfinite(pos)
        if np.any(bad):
            i, j = (int(v) for v in np.argwhere(bad)[0])
            raise ChunkRejectedError(
                f"chunk holds {int(bad.sum())} non-finite value(s), first at point {i} for {names[j]}"
            )
        t = np.asarray(chunk.time_from_start_s, dtype=np.float64).reshape(-1)
        if t.size != cfg.chunk_length or not np.all(np.isfinite(t)):
            raise ChunkRejectedError("time_from_start must be finite, one per point")
        period = 1.0 / cfg.control_rate_hz
        tol = cfg.period_tolerance * period
        dt = np.diff(t)
        if dt.size and np.any(np.abs(dt - period) > tol):
            k = int(np.argmax(np.abs(dt - period)))
            raise ChunkRejectedError(
                f"time_from_start must step by the control period {period * 1e3:.0f} ms "
                f"(control_rate_hz {cfg.control_rate_hz:g}); points {k}->{k + 1} step {dt[k] * 1e3:.1f} ms"
            )
        if not (abs(t[0]) <= tol or abs(t[0] - period) <= tol):
            raise ChunkRejectedError(f"the first time_from_start must be 0 or {period * 1e3:.0f} ms, got {t[0] * 1e3:.1f} ms")
        age_ms = (int(now_ns) - int(chunk.stamp_ns)) / NS_PER_MS
        if age_ms > cfg.chunk_timeout_ms:
            raise ChunkRejectedError(f"chunk is stale: stamp is {age_ms:.0f} ms old (chunk_timeout_ms {cfg.chunk_timeout_ms:g})")
        if -age_ms > cfg.chunk_timeout_ms:
            raise ChunkRejectedError(f"chunk stamp lies {-age_ms:.0f} ms in the future (clock mismatch?)")
        order = [names.index(n) for n in JOINT_NAMES]
        return pos[:, order]

    def on_chunk(self, chunk: ActionChunk, now_ns: int) -> bool:
        """Validate ``chunk`` and make it the one executed from the next tick.

        Returns False when it is valid but dropped (:attr:`ignored` says why): the bridge is disabled or e-stopped,
        an upstream node is gone (:meth:`upstream_lost`), or it was planned before the measured state jumped; raises
        :class:`ChunkRejectedError` when invalid (the current chunk, if any, continues).
        """
        self._observe_clock(now_ns)
        self._heard_ns = int(now_ns)
        targets = self.validate_chunk(chunk, now_ns)
        self.ignored = self._ignore_reason(int(chunk.stamp_ns))
        if self.ignored is not None:
            return False
        first_ns = int(chunk.stamp_ns) + int(round(float(np.asarray(chunk.time_from_start_s).reshape(-1)[0]) * NS_PER_S))
        previous = self._executed if self._continuous else None
        self._chunk = _Active(targets=targets.copy(), stamp_ns=int(chunk.stamp_ns), first_ns=first_ns)
        self._blend_from, self._blend_left = (previous, self.config.blend_steps) if previous is not None else (None, 0)
        return True

    def _ignore_reason(self, stamp_ns: int) -> str | None:
        if self._estop_latched:
            return "e-stop latched"
        if not self._enabled:
            return "bridge disabled (call /t3dp/enable)"
        if self._lost:
            return f"holding while {'; '.join(self._lost.values())}"
        if self._jump_ns is not None and stamp_ns < self._jump_ns:
            return "planned before the measured joint state jumped (waiting for a chunk planned after it)"
        return None

    # ------------------------------------------------------------------------------------------- tick
    def _hold(self, reason: HoldReason, *, drop: bool = False) -> None:
        self.hold_reason = reason
        if drop:
            self._drop_motion()
        return None

    def tick(self, now_ns: int, *, steady_ns: int | None = None) -> Command | None:
        """The command for this control period, or None (hold: publish nothing; see ``hold_reason``).

        ``now_ns``: the node clock (chunk stamps live on it); ``steady_ns``: the clock of ``on_joint_state``'s
        ``steady_ns`` (default ``now_ns``)."""
        cfg = self.config
        now_ns = int(now_ns)
        steady = now_ns if steady_ns is None else int(steady_ns)
        self._observe_clock(now_ns)
        if self._enabled and self._heard_ns is None:
            self._heard_ns = now_ns
        if self._clock_jumped:
            self._clock_jumped = False
            return self._hold(HoldReason.CLOCK_JUMPED, drop=True)
        if self._jumped:
            self._jumped = False
            return self._hold(HoldReason.STATE_JUMPED, drop=True)
        if self._estop_latched:
            return self._hold(HoldReason.ESTOP)
        if not self._enabled:
            return self._hold(HoldReason.DISABLED)
        if self._lost:
            return self._hold(HoldReason.UPSTREAM_LOST, drop=True)
        if self._state_invalid is not None:
            return self._hold(HoldReason.STATE_OUT_OF_LIMITS, drop=True)
        if self._chunk is None:
            return self._hold(HoldReason.NO_CHUNK)
        if self._measured is None or self._measured_rx_ns is None:
            return self._hold(HoldReason.NO_STATE, drop=True)
        if steady - self._measured_rx_ns > cfg.state_timeout_ms * NS_PER_MS:
            return self._hold(HoldReason.STALE_STATE, drop=True)
        if now_ns - self._chunk.stamp_ns > cfg.chunk_timeout_ms * NS_PER_MS:
            return self._hold(HoldReason.STALE_CHUNK, drop=True)
        if self._last_cmd_ns is not None and now_ns - self._last_cmd_ns < cfg.tick_ns // 2:
            return self._hold(HoldReason.TOO_EARLY)

        chunk = self._chunk
        index = chunk.next_index
        if cfg.schedule == "timed":
            # skip what fell due meanwhile, never repeat
            index = max(index, chunk.index_at(now_ns, cfg.period_ns, cfg.substeps))
        if index >= cfg.n_execute:
            self._chunk = None
            return self._hold(HoldReason.LATE_CHUNK if chunk.next_index == 0 and chunk.key_index < 0 else HoldReason.NO_CHUNK)
        if chunk.key_index != index:
            chunk.key_index, chunk.key_target = index, self._blended(chunk, index)
        point = chunk.key_target
        # ticks left until the point is due, this one included (1 = due now; always 1 without substeps)
        ticks_left = 1
        if cfg.substeps > 1:
            ticks_left = max(1, int(np.floor((chunk.due_ns(index, cfg.period_ns) - now_ns) / cfg.tick_ns + 0.5)) + 1)
        chunk.next_index = index + 1 if ticks_left == 1 else index
        if chunk.next_index >= cfg.n_execute:
            self._chunk = None

        measured = self._measured
        if self._continuous and self._last_cmd is not None:
            reference = self._last_cmd.copy()
            off = np.abs(reference[:6] - measured[:6]) > cfg.max_tracking_rad
            reference[:6] = np.where(off, measured[:6], reference[:6])
        else:
            reference = measured
        target = point if ticks_left == 1 else reference + (point - reference) / ticks_left
        out, limited, step_limited = clamp_target(target, reference, max_step=cfg.max_step / cfg.substeps)
        if not np.all(np.isfinite(out)):  # unreachable by construction; never forward NaN/inf
            return self._hold(HoldReason.NO_STATE, drop=True)
        self._last_cmd = out.copy()
        self._last_cmd_ns = now_ns
        self._continuous = True
        self._executed = chunk
        self.hold_reason = None
        excess = np.abs(target - np.clip(target, POSITION_LOWER, POSITION_UPPER))
        return Command(
            positions=out, index=index, chunk_stamp_ns=chunk.stamp_ns, limited=limited, step_limited=step_limited,
            limit_excess=excess,
        )


    def _blended(self, chunk: _Active, index: int) -> np.ndarray:
        """Point ``index`` of ``chunk``, cross-faded with the previous chunk's point for the same time during the
        first ``blend_steps`` commands after a switch (where the previous chunk predicted that time)."""
        target = chunk.targets[index]
        prev, left = self._blend_from, self._blend_left
        if prev is None or left <= 0:
            return target
        self._blend_left = left - 1
        if self._blend_left == 0:
            self._blend_from = None
        j = prev.index_at(chunk.first_ns + index * self.config.period_ns, self.config.period_ns)
        if not 0 <= j < prev.targets.shape[0]:
            return target
        w = (self.config.blend_steps - left + 1) / (self.config.blend_steps + 1)
        return w * target + (1.0 - w) * prev.targets[j]


def make_chunk(
    positions: np.ndarray,
    *,
    stamp_ns: int,
    names: Sequence[str] = JOINT_NAMES,
    control_rate_hz: float = 10.0,
    first_at_zero: bool = False,
) -> ActionChunk:
    """An :class:`ActionChunk` with ``time_from_start`` at the control period (k+1 periods, or k with
    ``first_at_zero``); for tests and for the policy side."""
    pos = np.asarray(positions, dtype=np.float64)
    period = 1.0 / control_rate_hz
    t = (np.arange(pos.shape[0]) + (0 if first_at_zero else 1)) * period
    return ActionChunk(names=tuple(names), positions=pos, time_from_start_s=t, stamp_ns=int(stamp_ns))


__all__ = [
    "ActionChunk",
    "BridgeConfig",
    "BridgeConfigError",
    "BridgeLogic",
    "ChunkRejectedError",
    "Command",
    "HoldReason",
    "SCHEDULES",
    "Schedule",
    "StateRejectedError",
    "WATCHDOG_REASONS",
    "clamp_target",
    "make_chunk",
    "out_of_limits",
    "state_jump",
]
