"""Collect calibration pairs: the sphere centre from forward kinematics (base_link) and from the depth cloud
(camera frame), one pair per pose where the arm stood still.

Both sources share :class:`PairCollector`, fed a time-ordered stream of joint states and clouds:

* a bag: :func:`collect_from_bag` (rosbags ``AnyReader`` over an MCAP or sqlite3 bag; no ROS install needed);
* live topics: ``t3dp calib collect --live`` (the rclpy node lives in :mod:`t3dp.cli.calib`; t3dp_core never
  imports rclpy) calls :meth:`PairCollector.add_joint_state` / :meth:`PairCollector.add_cloud` from its callbacks.

Stillness: the velocity between consecutive joint states (max over joint1..joint6, [rad/s]) below
``velocity_threshold`` makes a run of states a *still segment*; a cloud whose stamp lies in a segment at least
``settle_s`` after its start is fitted, up to ``clouds_per_pose`` clouds per segment, and the segment gives one
pair: the component-wise median of those sphere centres and the target centre from forward kinematics of the
mean joint vector.

    result = collect_from_bag("bags/calib_2026_12_14", prior=load_calibration("calibration/rough.yaml"))
    save_collected_pairs("pairs.yaml", result)   # what `t3dp calib solve` reads

The target: a sphere of radius ``radius_m`` whose centre sits at ``offset_m`` in the tool frame of
:func:`t3dp_core.kinematics.piper.forward_kinematics` (the tool point between the fingertip pads; tool z is
the approach direction out between the fingers).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
import bisect
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from t3dp_core import graph
from t3dp_core.calibration.file import Calibration, CalibrationError
from t3dp_core.calibration.sphere import SphereFit, SphereNotFoundError, fit_sphere
from t3dp_core.pointcloud.errors import CloudError
from t3dp_core import robot
from t3dp_core.pointcloud.layout import CloudBuffer, cloud_from_message, xyz_view
from t3dp_core.robot import JOINT_NAMES, joint_vector
from t3dp_core.stamps import header_stamp_ns

__all__ = [
    "CLOUD_TOPIC",
    "JOINT_TOPIC",
    "CalibrationTarget",
    "CollectResult",
    "FitOptions",
    "JointSample",
    "JointStateError",
    "PairCollector",
    "PosePair",
    "SkippedPose",
    "StillnessOptions",
    "collect_from_bag",
    "collect_from_stream",
    "joint_positions_by_name",
    "load_pair_joints",
    "save_collected_pairs",
]

CLOUD_TOPIC = graph.CLOUD
JOINT_TOPIC = graph.JOINT_STATES
#: Default target: a 50 mm ball whose centre is 40 mm beyond the tool point along the approach axis.
DEFAULT_RADIUS_M = 0.025
DEFAULT_OFFSET_M = (0.0, 0.0, 0.040)


class JointStateError(CalibrationError, robot.JointStateError):
    """A joint state lacks a joint t3dp needs or holds a non-finite position."""


@dataclass(frozen=True)
class CalibrationTarget:
    """The sphere held by the gripper: radius [m] and centre in the tool frame [m]."""

    radius_m: float = DEFAULT_RADIUS_M
    offset_m: tuple[float, float, float] = DEFAULT_OFFSET_M

    def __post_init__(self) -> None:
        if not (np.isfinite(self.radius_m) and self.radius_m > 0):
            raise CalibrationError(f"target radius must be a positive number of metres, got {self.radius_m!r}")
        if len(self.offset_m) != 3 or not np.all(np.isfinite(self.offset_m)):
            raise CalibrationError(f"target offset must be 3 finite numbers [m, tool frame], got {self.offset_m!r}")

    def center_in_base(self, q: np.ndarray) -> np.ndarray:
        """Sphere centre [m, base_link] for joint vector(s) ``q`` ((7,) -> (3,), (N, 7) -> (N, 3))."""
        from t3dp_core.kinematics.piper import TOOL_FRAME, forward_kinematics

        T = forward_kinematics(q)[TOOL_FRAME]
        return T[..., :3, :3] @ np.asarray(self.offset_m, dtype=np.float64) + T[..., :3, 3]


@dataclass(frozen=True)
class FitOptions:
    """Sphere-fit options per cloud (see :func:`t3dp_core.calibration.sphere.fit_sphere`).

    ``roi_radius_m`` [m] around the centre predicted through the prior extrinsic (unused without a prior);
    ``free_radius`` fits the radius too instead of using the target's.
    """

    roi_radius_m: float = 0.06
    inlier_threshold_mm: float = 3.0
    min_inliers: int = 80
    min_cap_angle_deg: float = 30.0
    iterations: int | None = None
    free_radius: bool = False


@dataclass(frozen=True)
class StillnessOptions:
    """When a pose counts: velocity [rad/s] between consecutive joint states below ``velocity_threshold``
    (joint1..joint6), for at least ``settle_s`` [s] before the cloud; the joint state nearest the cloud within
    ``max_joint_gap_s`` [s]; ``clouds_per_pose`` clouds fitted per still segment (median centre); at most
    ``max_attempts_per_pose`` fits tried per segment."""

    velocity_threshold: float = 0.02
    settle_s: float = 0.5
    max_joint_gap_s: float = 0.1
    clouds_per_pose: int = 3
    max_attempts_per_pose: int = 6

    def __post_init__(self) -> None:
        if self.velocity_threshold <= 0 or self.settle_s < 0 or self.max_joint_gap_s <= 0:
            raise CalibrationError("need velocity_threshold > 0, settle_s >= 0 and max_joint_gap_s > 0")
        if self.clouds_per_pose < 1 or self.max_attempts_per_pose < self.clouds_per_pose:
            raise CalibrationError("need clouds_per_pose >= 1 and max_attempts_per_pose >= clouds_per_pose")


@dataclass(frozen=True)
class JointSample:
    """One joint state: header stamp [ns] and positions (7,) in t3dp order (joint1..6 [rad], gripper [m])."""

    stamp_ns: int
    q: np.ndarray


@dataclass(frozen=True)
class PosePair:
    """One calibration pair: the sphere centre in base_link (forward kinematics) and in the camera frame (fit).

    ``base`` and ``camera`` [m]; ``q`` (7,) the mean joint vector of the pose; ``stamp_ns`` the first fitted
    cloud's stamp; ``fit_rms_m`` [m] the mean fit RMS; ``num_inliers`` the mean inlier count; ``num_clouds``
    fits combined; ``spread_m`` [m] the largest distance of one fit's centre from their median.
    """

    stamp_ns: int
    q: np.ndarray
    base: np.ndarray
    camera: np.ndarray
    fit_rms_m: float
    num_inliers: int
    num_clouds: int
    spread_m: float
    cloud: np.ndarray | None = None  # (M, 3) float32 [m, camera frame]: the first fitted cloud, subsampled (keep_cloud_stride)


@dataclass(frozen=True)
class SkippedPose:
    """A still segment that gave no pair, and why."""

    stamp_ns: int
    reason: str


@dataclass
class CollectResult:
    """Pairs in collection order plus the still segments that were skipped."""

    pairs: list[PosePair] = field(default_factory=list)
    skipped: list[SkippedPose] = field(default_factory=list)
    target: CalibrationTarget = field(default_factory=CalibrationTarget)
    num_clouds: int = 0
    num_joint_states: int = 0

    @property
    def camera(self) -> np.ndarray:
        """(N, 3) sphere centres [m, camera frame]."""
        return np.array([p.camera for p in self.pairs], dtype=np.float64).reshape(-1, 3)

    @property
    def base(self) -> np.ndarray:
        """(N, 3) sphere centres [m, base_link]."""
        return np.array([p.base for p in self.pairs], dtype=np.float64).reshape(-1, 3)


def joint_positions_by_name(names: Sequence[str], positions: Sequence[float], *, wanted: tuple[str, ...] = JOINT_NAMES) -> np.ndarray:
    """Positions of ``wanted`` matched by name (never by index) from a JointState's ``name`` / ``position``.

    A missing ``gripper`` reads as 0 (closed; it does not move the tool point). Raises :class:`JointStateError`
    for a missing arm joint, too few positions or a non-finite value.
    """
    try:
        return joint_vector(names, positions, wanted=wanted, optional=("gripper",))
    except robot.JointStateError as exc:
        raise JointStateError(str(exc)) from None


def _stamp_ns(msg: Any, fallback_ns: int) -> int:
    """The message's header stamp [ns], or ``fallback_ns`` (the bag's receive time) for an unstamped one."""
    ns = header_stamp_ns(msg) if getattr(msg, "header", None) is not None else 0
    return ns if ns > 0 else int(fallback_ns)


@dataclass
class _Segment:
    start_ns: int
    end_ns: int
    closed: bool = False
    fits: list[tuple[int, np.ndarray, SphereFit]] = field(default_factory=list)  # (stamp, q, fit)
    cloud: np.ndarray | None = None
    attempts: int = 0
    last_error: str = ""
    emitted: bool = False


class PairCollector:
    """Turns a time-ordered stream of joint states and clouds into calibration pairs (one per still pose).

    Joint states must arrive in stamp order; a cloud may arrive after later joint states (sensor latency).
    The predicted sphere centre for the region of interest comes from ``prior`` (a rough extrinsic, e.g. the
    mount's drawing or the last calibration); without one the whole cloud is searched.
    """

    def __init__(
        self,
        *,
        target: CalibrationTarget = CalibrationTarget(),
        prior: Calibration | None = None,
        fit: FitOptions = FitOptions(),
        still: StillnessOptions = StillnessOptions(),
        history_s: float | None = 30.0,
        keep_cloud_stride: int | None = None,
    ) -> None:
        """``history_s`` [s]: how much joint-state history to keep for matching late clouds (None: all, as
        for a bag whose joint states are all fed before its clouds). ``keep_cloud_stride``: keep every k-th
        point of each pose's first fitted cloud in :attr:`PosePair.cloud` (for ``t3dp calib check``)."""
        self.target, self.prior, self.fit, self.still = target, prior, fit, still
        self._keep_stride = keep_cloud_stride
        self._history_ns = None if history_s is None else int(history_s * 1e9)
        self._states: list[JointSample] = []
        self._stamps: list[int] = []
        self._segments: list[_Segment] = []
        self._result = CollectResult(target=target)

    # -- joint states -------------------------------------------------------------------------------------
    def add_joint_state(self, stamp_ns: int, q: np.ndarray) -> PosePair | None:
        """Feed one joint state (stamp [ns], (7,) or (6,) positions in t3dp order). Returns the pair of a still
        segment this state closed (motion started), if it produced one."""
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        if q.size == 6:
            q = np.r_[q, 0.0]
        if q.size != 7 or not np.all(np.isfinite(q)):
            raise JointStateError(f"joint state must be 7 finite positions (joint1..6 [rad], gripper [m]), got {q!r}")
        stamp_ns = int(stamp_ns)
        self._result.num_joint_states += 1
        emitted = None
        if self._states:
            prev = self._states[-1]
            dt = (stamp_ns - prev.stamp_ns) * 1e-9
            if dt <= 0:
                return None  # duplicate or out of order: ignore
            velocity = float(np.max(np.abs(q[:6] - prev.q[:6]))) / dt
            current = self._segments[-1] if self._segments and not self._segments[-1].closed else None
            if velocity <= self.still.velocity_threshold:
                if current is None:
                    self._segments.append(_Segment(start_ns=prev.stamp_ns, end_ns=stamp_ns))
                else:
                    current.end_ns = stamp_ns
            elif current is not None:
                current.closed = True
                if current.fits:  # live: motion resumed before clouds_per_pose fits; use what there is
                    emitted = self._emit(current)
                # without fits the segment stays open to clouds stamped inside it (latency; bags feed clouds last)
        self._states.append(JointSample(stamp_ns, q))
        self._stamps.append(stamp_ns)
        if self._history_ns is not None:
            self._prune(stamp_ns - self._history_ns)
        return emitted

    def _prune(self, horizon_ns: int) -> None:
        keep = bisect.bisect_left(self._stamps, horizon_ns)
        keep = min(keep, len(self._states) - 2)
        if keep > 0:
            del self._states[:keep], self._stamps[:keep]
        for seg in self._segments:
            if seg.closed and seg.end_ns < horizon_ns and not seg.emitted:
                self._emit(seg)
        self._segments = [s for s in self._segments if not (s.emitted and s.end_ns < horizon_ns)]

    def _nearest_state(self, stamp_ns: int) -> JointSample | None:
        i = bisect.bisect_left(self._stamps, stamp_ns)
        best = min((j for j in (i - 1, i) if 0 <= j < len(self._stamps)), key=lambda j: abs(self._stamps[j] - stamp_ns), default=None)
        if best is None or abs(self._stamps[best] - stamp_ns) > self.still.max_joint_gap_s * 1e9:
            return None
        return self._states[best]

    # -- clouds -------------------------------------------------------------------------------------------
    def add_cloud(self, cloud: CloudBuffer) -> PosePair | None:
        """Feed one cloud (``stamp_ns`` set, points in the camera's optical frame). It is fitted when it falls
        in a still segment, ``settle_s`` after its start; returns the pair when this cloud completed one."""
        self._result.num_clouds += 1
        t = int(cloud.stamp_ns)
        gap = int(self.still.max_joint_gap_s * 1e9)  # an open segment may not have the states up to t yet
        seg = next((s for s in self._segments
                    if s.start_ns + self.still.settle_s * 1e9 <= t <= s.end_ns + (0 if s.closed else gap)), None)
        if seg is None or seg.emitted or seg.attempts >= self.still.max_attempts_per_pose:
            return None
        state = self._nearest_state(t)
        if state is None:
            return None
        seg.attempts += 1
        try:
            fit = self.fit_cloud(cloud, state.q)
        except (SphereNotFoundError, CloudError) as exc:
            seg.last_error = str(exc)
            if seg.attempts >= self.still.max_attempts_per_pose and not seg.fits:
                seg.emitted = True
                self._result.skipped.append(SkippedPose(t, seg.last_error))
            return None
        seg.fits.append((t, state.q, fit))
        if self._keep_stride and seg.cloud is None:
            seg.cloud = np.array(xyz_view(cloud)[:: self._keep_stride], dtype=np.float32)
        if len(seg.fits) >= self.still.clouds_per_pose:
            return self._emit(seg)
        return None

    def predicted_camera_center(self, q: np.ndarray) -> np.ndarray | None:
        """Where the prior extrinsic puts the sphere centre [m, camera frame] for joints ``q`` (None without)."""
        if self.prior is None:
            return None
        p_base = self.target.center_in_base(q)
        return self.prior.rotation.T @ (p_base - np.asarray(self.prior.translation))

    def fit_cloud(self, cloud: CloudBuffer, q: np.ndarray) -> SphereFit:
        """Fit the target in one cloud, searching around the centre predicted for joints ``q``."""
        pts = np.asarray(xyz_view(cloud), dtype=np.float64)
        o = self.fit
        return fit_sphere(
            pts,
            radius=None if o.free_radius else self.target.radius_m,
            prior_center=self.predicted_camera_center(q),
            roi_radius=o.roi_radius_m,
            inlier_threshold_mm=o.inlier_threshold_mm,
            min_inliers=o.min_inliers,
            min_cap_angle_deg=o.min_cap_angle_deg,
            iterations=o.iterations,
            seed=int(cloud.stamp_ns % (2**31)),
        )

    def _emit(self, seg: _Segment) -> PosePair | None:
        if seg.emitted:
            return None
        seg.emitted = True
        if not seg.fits:
            if seg.attempts:
                self._result.skipped.append(SkippedPose(seg.start_ns, seg.last_error or "no sphere found"))
            return None
        centres = np.array([f.center for _, _, f in seg.fits])
        median = np.median(centres, axis=0)
        q = np.mean([q for _, q, _ in seg.fits], axis=0)
        pair = PosePair(
            stamp_ns=seg.fits[0][0],
            q=q,
            base=np.asarray(self.target.center_in_base(q), dtype=np.float64).reshape(3),
            camera=median,
            fit_rms_m=float(np.mean([f.rms_m for _, _, f in seg.fits])),
            num_inliers=int(np.mean([f.num_inliers for _, _, f in seg.fits])),
            num_clouds=len(seg.fits),
            spread_m=float(np.max(np.linalg.norm(centres - median, axis=1))),
            cloud=seg.cloud,
        )
        self._result.pairs.append(pair)
        return pair

    def finish(self) -> CollectResult:
        """Close the open segment, emit pairs of segments with fewer than ``clouds_per_pose`` fits, return all."""
        for seg in self._segments:
            if not seg.emitted:
                seg.closed = True
                self._emit(seg)
        self._result.pairs.sort(key=lambda p: p.stamp_ns)
        return self._result

    @property
    def result(self) -> CollectResult:
        """Pairs so far (without flushing open segments)."""
        return self._result


def collect_from_stream(
    events: Iterable[JointSample | CloudBuffer],
    *,
    target: CalibrationTarget = CalibrationTarget(),
    prior: Calibration | None = None,
    fit: FitOptions = FitOptions(),
    still: StillnessOptions = StillnessOptions(),
) -> CollectResult:
    """Pairs from an iterable of :class:`JointSample` and :class:`CloudBuffer` events (joint states in stamp
    order, each cloud after the joint states up to its stamp)."""
    collector = PairCollector(target=target, prior=prior, fit=fit, still=still, history_s=None)
    for ev in events:
        if isinstance(ev, JointSample):
            collector.add_joint_state(ev.stamp_ns, ev.q)
        elif isinstance(ev, CloudBuffer):
            collector.add_cloud(ev)
        else:
            raise CalibrationError(f"collect_from_stream: unexpected event {type(ev).__name__} (JointSample or CloudBuffer)")
    return collector.finish()


def collect_from_bag(
    bag: str | os.PathLike,
    *,
    cloud_topic: str = CLOUD_TOPIC,
    joint_topic: str = JOINT_TOPIC,
    target: CalibrationTarget = CalibrationTarget(),
    prior: Calibration | None = None,
    fit: FitOptions = FitOptions(),
    still: StillnessOptions = StillnessOptions(),
    keep_cloud_stride: int | None = None,
) -> CollectResult:
    """Pairs from a recorded bag (a rosbag2 folder or a single ``.mcap``), read with rosbags' ``AnyReader``.

    Two passes: every joint state on ``joint_topic`` first (they decide the still segments; small), then the
    clouds on ``cloud_topic`` one at a time, each paired with the joint state nearest its header stamp.

    Raises:
        CalibrationError: the bag is missing, unreadable or lacks one of the topics.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path = Path(bag)
    if not path.exists():
        raise CalibrationError(f"bag not found: {path}")
    collector = PairCollector(target=target, prior=prior, fit=fit, still=still, history_s=None,
                              keep_cloud_stride=keep_cloud_stride)
    try:
        reader_cm = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY))
        with reader_cm as reader:
            topics = {c.topic for c in reader.connections}
            for topic in (joint_topic, cloud_topic):
                if topic not in topics:
                    raise CalibrationError(f"{path}: no topic {topic} (has {', '.join(sorted(topics)) or 'none'})")
            jconns = [c for c in reader.connections if c.topic == joint_topic]
            states = []
            for conn, t_ns, raw in reader.messages(connections=jconns):
                msg = reader.deserialize(raw, conn.msgtype)
                states.append((_stamp_ns(msg, t_ns), joint_positions_by_name(msg.name, msg.position)))
            for stamp, q in sorted(states, key=lambda s: s[0]):
                collector.add_joint_state(stamp, q)
            cconns = [c for c in reader.connections if c.topic == cloud_topic]
            for conn, t_ns, raw in reader.messages(connections=cconns):
                collector.add_cloud(cloud_from_message(reader.deserialize(raw, conn.msgtype), fallback_stamp_ns=t_ns))
    except CalibrationError:
        raise
    except Exception as exc:  # rosbags raises its own hierarchy (ReaderError, ...) for unreadable bags
        raise CalibrationError(f"{path}: cannot read bag: {type(exc).__name__}: {exc}") from exc
    return collector.finish()


def save_collected_pairs(path: str | os.PathLike, result: CollectResult, *, source: str = "") -> Path:
    """Write the pairs YAML ``t3dp calib solve`` reads (``pairs: [{camera, base, ...}]``) with per-pose extras
    (stamp, joints, fit quality) and a ``target`` / ``source`` header that :func:`load_pairs` ignores."""
    if not result.pairs:
        raise CalibrationError("no pairs to write: no still pose gave a sphere fit"
                               + (f" ({len(result.skipped)} skipped; first: {result.skipped[0].reason})" if result.skipped else ""))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {
        "target": {"radius_m": float(result.target.radius_m), "offset_m": [float(v) for v in result.target.offset_m], "frame": "tool"},
        "source": source,
        "pairs": [
            {
                "camera": [round(float(v), 6) for v in p.camera],
                "base": [round(float(v), 6) for v in p.base],
                "stamp_ns": int(p.stamp_ns),
                "q": [round(float(v), 6) for v in p.q],
                "fit_rms_mm": round(p.fit_rms_m * 1000, 3),
                "num_inliers": int(p.num_inliers),
                "num_clouds": int(p.num_clouds),
                "spread_mm": round(p.spread_m * 1000, 3),
            }
            for p in result.pairs
        ],
    }
    path.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))
    return path


def load_pair_joints(path: str | os.PathLike) -> np.ndarray | None:
    """(N, 7) joint vectors stored with the pairs by :func:`save_collected_pairs`, or None when any pair lacks
    them (hand-made pairs files)."""
    data = yaml.safe_load(Path(path).read_text()) or {}
    pairs = data.get("pairs") if isinstance(data, dict) else None
    if not isinstance(pairs, list) or not pairs or not all(isinstance(p, dict) and "q" in p for p in pairs):
        return None
    try:
        return np.array([p["q"] for p in pairs], dtype=np.float64).reshape(len(pairs), -1)
    except (TypeError, ValueError):
        return None
