"""Every ROS 2 message codec of the graph: ROS messages <-> t3dp_core types. The only module that knows both.

Codecs (encode / decode):

* stamp, builtin_interfaces/Time: :func:`ns_to_stamp` / :func:`stamp_to_ns`
* duration (``time_from_start``), builtin_interfaces/Duration: :func:`ns_to_duration` / :func:`duration_to_ns`,
  :func:`duration_to_s`
* std_msgs/Header: :func:`header_msg` / :func:`stamp_to_ns` of ``.stamp``
* rosgraph_msgs/Clock (``/clock``): :func:`clock_msg` / :func:`stamp_to_ns` of ``.clock``
* the header stamp inside serialised CDR bytes (bag replay): :func:`restamp_cdr` / :func:`cdr_stamp_ns`
* sensor_msgs/PointCloud2: :func:`cloud_to_msg` (any layout: the twin's realsense one), :func:`points_to_msg`
  (``/t3dp/points``) / :func:`cloud_from_msg`
* sensor_msgs/JointState: :func:`joint_state_msg` / :func:`joint_positions_from_msg`
* trajectory_msgs/JointTrajectory (``/t3dp/action_chunk``): :func:`chunk_to_msg` / :func:`chunk_from_msg`
* ``/t3dp/observation``: :func:`observation_to_msg` / :func:`observation_from_msg`
* ``/t3dp/instruction_embedding``: :func:`embedding_to_msg`, :func:`rejection_to_msg` / :func:`embedding_from_msg`,
  :func:`rejection_from_msg`
* ``key=value`` layout labels of both: :func:`metadata_dims` / :func:`read_metadata`

Times are integer nanoseconds on the clock of the message (the sensor's, or sim time with the twin). Encoders
refuse what a message cannot hold with an error naming it (a negative or non-integer time, more than int32
seconds, a wrongly sized array, NaN/inf positions); decoders raise the error type of the core type they build
(:class:`JointStateError`, :class:`ChunkRejectedError`, :class:`ObservationMessageError`,
:class:`EmbeddingMessageError`, the :class:`t3dp_core.pointcloud.CloudError` family).

    buf = cloud_from_msg(msg)                          # PointCloud2 -> CloudBuffer (no copy of the data)
    q = joint_positions_from_msg(js)                   # (7,) in JOINT_NAMES order, matched by name

Observation encoding (``/t3dp/observation``, std_msgs/Float32MultiArray; :func:`observation_to_msg`)::

    data               N*3 point coordinates, row-major (x0, y0, z0, x1, ...) [m, base_link],
                       then the 7 state values joint1..joint6 [rad], gripper [m]       (float32)
    layout.dim[0]      label "observation", size N*3 + 7, stride N*3 + 7
    layout.dim[1..]    size-1 metadata labels (metadata_dims):
                       "points=<N>x3", "state=joint1,joint2,...,gripper",
                       "frame_id=base_link", "stamp_ns=<cloud stamp, int ns>",
                       "state_stamp_ns=<paired joint state stamp, int ns>"

Embedding encoding (``/t3dp/instruction_embedding``, std_msgs/Float32MultiArray, reliable, transient local,
depth 1; language node -> policy; :func:`embedding_to_msg`)::

    data                  D float32 values: the projected instruction embedding c_l (D = 256 for the paper)
    layout.data_offset    0
    layout.dim[0]         label "embedding",              size D, stride D
    layout.dim[1]         label "fingerprint=<hex>",      size 1, stride 1   (TextEncoder.fingerprint())
    layout.dim[2]         label "instruction=<text>",     size 1, stride 1   (the instruction as embedded)

The metadata dimensions have size 1, so the layout still describes the D values exactly (shape D x 1 x 1) and
a generic Float32MultiArray reader sees a valid array. Metadata labels are ``key=value``; the value is
everything after the first ``=`` (an instruction may contain ``=``, ``,`` or any UTF-8 text, never a newline:
the language node flattens whitespace). The policy must compare the fingerprint with its own encoder's and
refuse an embedding from a different encoder. A withdrawn instruction (:func:`rejection_to_msg`) is an
``embedding`` dimension of size 0 with ``rejected=<reason>`` and ``instruction=<text>`` labels.
"""

from __future__ import annotations

import math
import numbers
import struct
from typing import Mapping

import numpy as np
from builtin_interfaces.msg import Duration, Time
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState, PointCloud2
from sensor_msgs.msg import PointField as PointFieldMsg
from std_msgs.msg import Float32MultiArray, Header, MultiArrayDimension, MultiArrayLayout
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from t3dp_core.deploy.bridge import ActionChunk, ChunkRejectedError
from t3dp_core.deploy.embedding import EmbeddingError, InstructionEmbedding
from t3dp_core.observation import Observation, ObservationError
from t3dp_core.pointcloud import CloudBuffer, CloudLayoutError, PointField, cloud_from_message
from t3dp_core.pointcloud.layout import FLOAT32
from t3dp_core.robot import BASE_FRAME, JOINT_NAMES, STATE_DIM, JointStateError, joint_vector

NS_PER_S = 1_000_000_000
#: The latest time a builtin_interfaces/Time or Duration holds (``sec`` is int32) [ns].
MAX_TIME_NS = (2**31 - 1) * NS_PER_S + (NS_PER_S - 1)


# ------------------------------------------------------------------------------------------------ stamps
class StampError(ValueError):
    """A time [ns] a builtin_interfaces/Time or Duration cannot hold (negative, not an integer, more than int32
    seconds), or CDR bytes too short to hold a header stamp."""


def _sec_nanosec(ns: int, *, what: str) -> tuple[int, int]:
    """``ns`` [ns] as (sec, nanosec) with 0 <= nanosec < 1e9; raises :class:`StampError` naming ``what``."""
    if isinstance(ns, bool) or not isinstance(ns, (int, np.integer)):
        raise StampError(f"{what} must be an integer number of ns, got {ns!r} ({type(ns).__name__})")
    ns = int(ns)
    if ns < 0:
        raise StampError(f"{what} must be >= 0 ns, got {ns}")
    if ns > MAX_TIME_NS:
        raise StampError(f"{what} {ns} ns is beyond the int32 seconds of builtin_interfaces (at most {MAX_TIME_NS} ns)")
    sec, nanosec = divmod(ns, NS_PER_S)
    return int(sec), int(nanosec)


def ns_to_stamp(ns: int) -> Time:
    """A builtin_interfaces/Time for ``ns`` [ns since the clock's epoch] (0 <= ``ns`` <= :data:`MAX_TIME_NS`,
    an integer); raises :class:`StampError`."""
    sec, nanosec = _sec_nanosec(ns, what="stamp")
    return Time(sec=sec, nanosec=nanosec)


def stamp_to_ns(stamp: Time) -> int:
    """``stamp`` (builtin_interfaces/Time, rclpy or rosbags) as integer ns: ``sec * 1e9 + nanosec``, as rclpy's
    ``Time.from_msg`` reads it (a non-normalised ``nanosec`` >= 1e9 is added, not refused)."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def ns_to_duration(ns: int) -> Duration:
    """A builtin_interfaces/Duration of ``ns`` [ns] (0 <= ``ns`` <= :data:`MAX_TIME_NS`); raises :class:`StampError`."""
    sec, nanosec = _sec_nanosec(ns, what="duration")
    return Duration(sec=sec, nanosec=nanosec)


def duration_to_ns(duration: Duration) -> int:
    """``duration`` (builtin_interfaces/Duration) as integer ns."""
    return int(duration.sec) * NS_PER_S + int(duration.nanosec)


def duration_to_s(duration: Duration) -> float:
    """``duration`` (builtin_interfaces/Duration) in seconds [s], ``sec + nanosec * 1e-9`` (float64)."""
    return duration.sec + duration.nanosec * 1e-9


def header_msg(*, stamp_ns: int, frame_id: str = "") -> Header:
    """A std_msgs/Header stamped ``stamp_ns`` [ns] in ``frame_id`` (empty: no frame, as joint states have)."""
    return Header(stamp=ns_to_stamp(stamp_ns), frame_id=frame_id)


def clock_msg(*, stamp_ns: int) -> Clock:
    """A rosgraph_msgs/Clock (``/clock``) at ``stamp_ns`` [ns of sim / bag time]."""
    return Clock(clock=ns_to_stamp(stamp_ns))


#: A CDR message's header stamp ends here: 4 bytes encapsulation header, ``sec`` int32, ``nanosec`` uint32.
_CDR_STAMP_END = 12


def cdr_stamp_ns(raw: bytes | memoryview) -> int:
    """Header stamp [ns] of a serialised message (CDR with encapsulation header) whose first field is a
    std_msgs/Header (``sec`` int32 at byte 4, ``nanosec`` uint32 at byte 8, byte order from the encapsulation
    header); raises :class:`StampError` for fewer than 12 bytes."""
    buf = bytes(raw[:_CDR_STAMP_END])
    if len(buf) < _CDR_STAMP_END:
        raise StampError("CDR message too short to hold a header stamp")
    endian = "<" if buf[1] & 1 else ">"
    sec, nsec = struct.unpack_from(endian + "iI", buf, 4)
    return int(sec) * NS_PER_S + int(nsec)


def restamp_cdr(raw: bytes | memoryview, stamp_ns: int) -> bytes:
    """``raw`` (CDR with encapsulation header, first field a Header) with its header stamp set to ``stamp_ns``
    [ns]; everything else byte for byte. Raises :class:`StampError`."""
    buf = bytearray(raw)
    if len(buf) < _CDR_STAMP_END:
        raise StampError("CDR message too short to hold a header stamp")
    endian = "<" if buf[1] & 1 else ">"
    struct.pack_into(endian + "iI", buf, 4, *_sec_nanosec(stamp_ns, what="stamp"))
    return bytes(buf)


# ------------------------------------------------------------------------------------------------ PointCloud2
#: ``/t3dp/points``: x, y, z float32 at bytes 0, 4, 8, point_step 12.
XYZ_FIELDS: tuple[PointField, ...] = (PointField("x", 0, FLOAT32), PointField("y", 4, FLOAT32), PointField("z", 8, FLOAT32))
XYZ_POINT_STEP = 12


def cloud_to_msg(cloud: CloudBuffer) -> PointCloud2:
    """``cloud`` as a sensor_msgs/PointCloud2, its layout (fields, point_step, row_step, byte order) unchanged,
    stamped ``cloud.stamp_ns`` [ns] in ``cloud.frame_id`` (the twin: realsense layout in
    ``camera_depth_optical_frame`` [m]); ``is_dense`` true. Raises :class:`CloudLayoutError` when the data is not
    ``row_step * height`` bytes or a row does not hold ``width * point_step`` bytes."""
    data = bytes(cloud.data)
    width, height, point_step, row_step = int(cloud.width), int(cloud.height), int(cloud.point_step), int(cloud.row_step)
    if min(width, height, point_step, row_step) < 0:
        raise CloudLayoutError(f"negative cloud layout: width={width}, height={height}, point_step={point_step}, "
                               f"row_step={row_step}")
    if row_step < width * point_step:
        raise CloudLayoutError(f"row_step {row_step} < width {width} * point_step {point_step}")
    if len(data) != row_step * height:
        raise CloudLayoutError(f"data holds {len(data)} B, row_step {row_step} * height {height} = {row_step * height} B")
    msg = PointCloud2()
    msg.header = header_msg(stamp_ns=cloud.stamp_ns, frame_id=cloud.frame_id)
    msg.height, msg.width = height, width
    msg.fields = [PointFieldMsg(name=f.name, offset=int(f.offset), datatype=int(f.datatype), count=int(f.count))
                  for f in cloud.fields]
    msg.is_bigendian = bool(cloud.is_bigendian)
    msg.point_step, msg.row_step = point_step, row_step
    msg.is_dense = True
    msg.data = data
    return msg


def cloud_from_msg(msg: PointCloud2) -> CloudBuffer:
    """A :class:`CloudBuffer` over ``msg.data`` (no copy) with the message's layout, frame and stamp [ns]; the
    decoding and its validation (:func:`t3dp_core.pointcloud.xyz_view`) happen in t3dp_core."""
    return cloud_from_message(msg)


def points_to_msg(points: np.ndarray, *, stamp_ns: int, frame_id: str = BASE_FRAME) -> PointCloud2:
    """(N, 3) points [m, in ``frame_id``, default ``base_link``] as an unorganised PointCloud2 (x, y, z
    little-endian float32 at 0, 4, 8; point_step 12) stamped ``stamp_ns`` [ns]."""
    pts = np.ascontiguousarray(points, dtype="<f4")
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {pts.shape}")
    n = int(pts.shape[0])
    return cloud_to_msg(CloudBuffer(data=pts.tobytes(), width=n, height=1, point_step=XYZ_POINT_STEP,
                                    row_step=XYZ_POINT_STEP * n, fields=XYZ_FIELDS, is_bigendian=False,
                                    frame_id=frame_id, stamp_ns=stamp_ns))


# ------------------------------------------------------------------------------------------------ joint states
def joint_positions_from_msg(msg: JointState, *, names: tuple[str, ...] = JOINT_NAMES) -> np.ndarray:
    """Positions of ``names`` (a driver profile of :data:`t3dp_core.robot.DRIVER_JOINT_NAMES`, default
    joint1..joint6 + gripper) from ``msg``, matched by name (never by index), in the order of ``names``:
    (len(names),) float64 [rad x6, m]. Raises :class:`JointStateError` for a missing joint or NaN/inf."""
    return joint_vector(msg.name, msg.position, wanted=names)


def joint_state_msg(positions: np.ndarray, *, stamp_ns: int, names: tuple[str, ...] = JOINT_NAMES) -> JointState:
    """A sensor_msgs/JointState with ``names`` and ``positions`` [rad x6, m] stamped ``stamp_ns`` [ns] (no
    frame; ``velocity`` / ``effort`` empty). Raises ``ValueError`` for a wrong count or NaN/inf positions."""
    q = np.asarray(positions, dtype=np.float64).reshape(-1)
    if q.size != len(names):
        raise ValueError(f"expected {len(names)} positions, got {q.size}")
    if not np.all(np.isfinite(q)):
        raise ValueError("refusing to build a JointState with NaN/inf positions")
    msg = JointState()
    msg.header = header_msg(stamp_ns=stamp_ns)
    msg.name = list(names)
    msg.position = [float(v) for v in q]
    return msg


# ------------------------------------------------------------------------------------------------ action chunks
def chunk_to_msg(positions: np.ndarray, *, stamp_ns: int, period_s: float, frame_id: str = BASE_FRAME,
                 names: tuple[str, ...] = JOINT_NAMES) -> JointTrajectory:
    """``/t3dp/action_chunk``: a trajectory_msgs/JointTrajectory with one point per row of ``positions``
    (T, len(names)) [rad x6, m], ``time_from_start`` = k * ``period_s`` [s] (rounded to ns; k = 0..T-1),
    ``header.stamp`` = ``stamp_ns`` [ns] (the observation's), ``header.frame_id`` ``frame_id`` (``base_link``).
    Raises ``ValueError`` for a wrong shape, NaN/inf positions or a period that is not finite and > 0."""
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != len(names):
        raise ValueError(f"positions must be (T, {len(names)}), got {pos.shape}")
    if not np.all(np.isfinite(pos)):
        raise ValueError("refusing to build a JointTrajectory with NaN/inf positions")
    if isinstance(period_s, bool) or not isinstance(period_s, numbers.Real) or not (math.isfinite(period_s) and period_s > 0):
        raise ValueError(f"period_s must be a finite number of seconds > 0, got {period_s!r}")
    msg = JointTrajectory()
    msg.header = header_msg(stamp_ns=stamp_ns, frame_id=frame_id)
    msg.joint_names = list(names)
    period_ns = int(round(period_s * NS_PER_S))
    for k, row in enumerate(pos):
        msg.points.append(JointTrajectoryPoint(positions=[float(v) for v in row],
                                               time_from_start=ns_to_duration(k * period_ns)))
    return msg


def chunk_from_msg(msg: JointTrajectory) -> ActionChunk:
    """A JointTrajectory as an :class:`ActionChunk`: columns in the message's joint-name order [rad, m],
    ``time_from_start_s`` [s], ``stamp_ns`` = ``header.stamp`` [ns]. Ragged points raise
    :class:`ChunkRejectedError`; every other check is :class:`t3dp_core.deploy.bridge.BridgeLogic`'s."""
    names = tuple(msg.joint_names)
    rows = []
    for k, point in enumerate(msg.points):
        pos = np.asarray(point.positions, dtype=np.float64)
        if pos.size != len(names):
            raise ChunkRejectedError(f"point {k} has {pos.size} positions for {len(names)} joint names")
        rows.append(pos)
    positions = np.stack(rows) if rows else np.zeros((0, len(names)))
    t = np.array([duration_to_s(p.time_from_start) for p in msg.points], dtype=np.float64)
    return ActionChunk(names=names, positions=positions, time_from_start_s=t, stamp_ns=stamp_to_ns(msg.header.stamp))


# ------------------------------------------------------------------------------------------------ metadata labels
class MetadataError(ValueError):
    """A ``key=value`` layout label is missing or malformed."""


def metadata_dims(items: Mapping[str, object]) -> list[MultiArrayDimension]:
    """One size-1 std_msgs/MultiArrayDimension per item, labelled ``key=value``."""
    dims = []
    for key, value in items.items():
        if not key or "=" in key:
            raise MetadataError(f"metadata key must be non-empty and free of '=', got {key!r}")
        dims.append(MultiArrayDimension(label=f"{key}={value}", size=1, stride=1))
    return dims


def read_metadata(layout: MultiArrayLayout) -> dict[str, str]:
    """``key -> value`` of every ``key=value`` label in ``layout.dim`` (the first dimension is skipped)."""
    out: dict[str, str] = {}
    for dim in list(layout.dim)[1:]:
        key, sep, value = dim.label.partition("=")
        if not sep:
            raise MetadataError(f"layout label {dim.label!r} is not 'key=value'")
        if int(dim.size) != 1:
            raise MetadataError(f"metadata dimension {key!r} must have size 1, got {dim.size}")
        if key in out:
            raise MetadataError(f"metadata key {key!r} appears twice")
        out[key] = value
    return out


# ------------------------------------------------------------------------------------------------ observations
OBSERVATION_LABEL = "observation"


class ObservationMessageError(ObservationError):
    """A Float32MultiArray does not follow the observation encoding."""


def observation_to_msg(obs: Observation) -> Float32MultiArray:
    """``/t3dp/observation``: ``obs`` (points [m, ``obs.frame_id`` = base_link], state [rad x6, m], stamps [ns])
    as a std_msgs/Float32MultiArray (the encoding in the module docstring)."""
    n = int(obs.points.shape[0])
    total = 3 * n + STATE_DIM
    msg = Float32MultiArray()
    msg.layout.data_offset = 0
    msg.layout.dim = [MultiArrayDimension(label=OBSERVATION_LABEL, size=total, stride=total)] + metadata_dims(
        {
            "points": f"{n}x3",
            "state": ",".join(JOINT_NAMES),
            "frame_id": obs.frame_id,
            "stamp_ns": int(obs.stamp_ns),
            "state_stamp_ns": int(obs.state_stamp_ns),
        }
    )
    msg.data = np.concatenate([obs.points.reshape(-1), obs.state]).astype(np.float32).tolist()
    return msg


def observation_from_msg(msg: Float32MultiArray) -> Observation:
    """Decode an :func:`observation_to_msg` message into an :class:`Observation` (points (N, 3) float32 [m],
    state (7,) [rad x6, m], stamps [ns], frame); raises :class:`ObservationMessageError` naming the problem."""
    dims = list(msg.layout.dim)
    if not dims or dims[0].label != OBSERVATION_LABEL:
        raise ObservationMessageError(f"first layout dimension must be labelled {OBSERVATION_LABEL!r}")
    try:
        meta = read_metadata(msg.layout)
    except MetadataError as exc:
        raise ObservationMessageError(str(exc)) from None
    for key in ("points", "state", "frame_id", "stamp_ns", "state_stamp_ns"):
        if key not in meta:
            raise ObservationMessageError(f"layout has no '{key}=...' label")
    if meta["state"] != ",".join(JOINT_NAMES):
        raise ObservationMessageError(f"state order {meta['state']!r} is not {','.join(JOINT_NAMES)!r}")
    count, sep, three = meta["points"].partition("x")
    try:
        n = int(count)
        stamp_ns, state_stamp_ns = int(meta["stamp_ns"]), int(meta["state_stamp_ns"])
    except ValueError:
        raise ObservationMessageError(f"malformed points/stamp labels: {meta}") from None
    if sep != "x" or three != "3" or n <= 0:
        raise ObservationMessageError(f"points label must be '<N>x3', got {meta['points']!r}")
    data = np.asarray(msg.data, dtype=np.float32)
    if data.size != 3 * n + STATE_DIM or int(dims[0].size) != data.size:
        raise ObservationMessageError(f"expected {3 * n + STATE_DIM} values for {n} points + state, got {data.size}")
    return Observation(
        points=data[: 3 * n].reshape(n, 3),
        state=data[3 * n :],
        stamp_ns=stamp_ns,
        state_stamp_ns=state_stamp_ns,
        frame_id=meta["frame_id"],
    )


# ------------------------------------------------------------------------------------------------ embeddings
EMBEDDING_LABEL = "embedding"
#: Label of the message that withdraws the instruction in force (an empty embedding with the reason).
REJECTED_KEY = "rejected"

#: Malformed embeddings and messages raise the core's error (one type for both).
EmbeddingMessageError = EmbeddingError


def embedding_to_msg(vector: np.ndarray, *, fingerprint: str, instruction: str) -> Float32MultiArray:
    """``/t3dp/instruction_embedding``: the (D,) embedding c_l (unitless) with the encoder ``fingerprint`` (hex)
    and the ``instruction`` it embeds (validated by :class:`InstructionEmbedding`; the encoding in the module
    docstring)."""
    emb = InstructionEmbedding(vector=vector, fingerprint=fingerprint, instruction=instruction)
    d = int(emb.vector.size)
    msg = Float32MultiArray()
    msg.layout.data_offset = 0
    msg.layout.dim = [MultiArrayDimension(label=EMBEDDING_LABEL, size=d, stride=d)] + metadata_dims(
        {"fingerprint": emb.fingerprint, "instruction": emb.instruction}
    )
    msg.data = emb.vector.tolist()
    return msg


def embedding_from_msg(msg: Float32MultiArray) -> InstructionEmbedding:
    """Decode an :func:`embedding_to_msg` message: (D,) float32 vector, fingerprint, instruction; raises
    :class:`EmbeddingMessageError` naming the problem."""
    dims = list(msg.layout.dim)
    if not dims or dims[0].label != EMBEDDING_LABEL:
        raise EmbeddingMessageError(f"first layout dimension must be labelled {EMBEDDING_LABEL!r}")
    if int(msg.layout.data_offset) != 0:
        raise EmbeddingMessageError(f"data_offset must be 0, got {msg.layout.data_offset}")
    d = int(dims[0].size)
    data = np.asarray(msg.data, dtype=np.float32)
    if data.size != d:
        raise EmbeddingMessageError(f"layout says {d} values but data holds {data.size}")
    try:
        meta = read_metadata(msg.layout)
    except MetadataError as exc:
        raise EmbeddingMessageError(str(exc)) from None
    for key in ("fingerprint", "instruction"):
        if key not in meta:
            raise EmbeddingMessageError(f"layout has no '{key}=...' label")
    return InstructionEmbedding(vector=data, fingerprint=meta["fingerprint"], instruction=meta["instruction"])


def rejection_to_msg(reason: str, *, instruction: str) -> Float32MultiArray:
    """The language side's "no valid instruction" message: zero values, ``rejected=<reason>`` and the text
    (whitespace flattened). Published on the embedding topic (latched), so a policy that starts later also holds."""
    msg = Float32MultiArray()
    msg.layout.data_offset = 0
    flat = " ".join(str(reason).split())
    msg.layout.dim = [MultiArrayDimension(label=EMBEDDING_LABEL, size=0, stride=0)] + metadata_dims(
        {REJECTED_KEY: flat, "instruction": " ".join(str(instruction).split())})
    return msg


def rejection_from_msg(msg: Float32MultiArray) -> str | None:
    """The reason of a :func:`rejection_to_msg` message, or None for any other message."""
    dims = list(msg.layout.dim)
    if not dims or dims[0].label != EMBEDDING_LABEL or int(dims[0].size) != 0:
        return None
    try:
        return read_metadata(msg.layout).get(REJECTED_KEY)
    except MetadataError:
        return None


__all__ = [
    "EMBEDDING_LABEL",
    "MAX_TIME_NS",
    "NS_PER_S",
    "OBSERVATION_LABEL",
    "REJECTED_KEY",
    "XYZ_FIELDS",
    "XYZ_POINT_STEP",
    "ChunkRejectedError",
    "EmbeddingMessageError",
    "JointStateError",
    "MetadataError",
    "ObservationMessageError",
    "StampError",
    "cdr_stamp_ns",
    "chunk_from_msg",
    "chunk_to_msg",
    "clock_msg",
    "cloud_from_msg",
    "cloud_to_msg",
    "duration_to_ns",
    "duration_to_s",
    "embedding_from_msg",
    "embedding_to_msg",
    "header_msg",
    "joint_positions_from_msg",
    "joint_state_msg",
    "metadata_dims",
    "ns_to_duration",
    "ns_to_stamp",
    "observation_from_msg",
    "observation_to_msg",
    "points_to_msg",
    "read_metadata",
    "rejection_from_msg",
    "rejection_to_msg",
    "restamp_cdr",
    "stamp_to_ns",
]
