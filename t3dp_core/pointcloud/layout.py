"""PointCloud2 byte layout <-> numpy, without ROS.

A :class:`CloudBuffer` carries exactly the PointCloud2 fields that matter for decoding (``data``, ``width``,
``height``, ``point_step``, ``row_step``, ``fields``, ``is_bigendian``, ``frame_id``), so the same code
decodes a live ``sensor_msgs/PointCloud2``, a message read from a bag with rosbags, or a twin frame.

    >>> buf = encode_realsense_cloud(np.zeros((3, 3), np.float32) + 1.0)
    >>> decode_xyz(buf).shape
    (3, 3)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from t3dp_core.stamps import header_stamp_ns
from t3dp_core.pointcloud.errors import (
    CloudLayoutError,
    EmptyCloudError,
    FieldTypeError,
    MissingFieldError,
)

# sensor_msgs/PointField datatype constants -> numpy scalar type.
POINTFIELD_DTYPES: dict[int, type] = {
    1: np.int8,
    2: np.uint8,
    3: np.int16,
    4: np.uint16,
    5: np.int32,
    6: np.uint32,
    7: np.float32,
    8: np.float64,
}
FLOAT32 = 7
FLOAT64 = 8

#: What realsense-ros publishes on /camera/camera/depth/color/points (see docs/preprocessing.md).
REALSENSE_POINT_STEP = 20
REALSENSE_FRAME = "camera_depth_optical_frame"


@dataclass(frozen=True)
class PointField:
    """One field of a PointCloud2 (``sensor_msgs/PointField``)."""

    name: str
    offset: int
    datatype: int
    count: int = 1


REALSENSE_FIELDS: tuple[PointField, ...] = (
    PointField("x", 0, FLOAT32),
    PointField("y", 4, FLOAT32),
    PointField("z", 8, FLOAT32),
    PointField("rgb", 16, FLOAT32),
)


@dataclass(frozen=True)
class CloudBuffer:
    """The decoding-relevant part of a ``sensor_msgs/PointCloud2``.

    ``data`` is anything exposing the buffer protocol (bytes, bytearray, memoryview, uint8 array).
    ``stamp_ns`` is the header stamp [ns] and travels with the cloud for latency bookkeeping.
    """

    data: bytes | bytearray | memoryview | np.ndarray
    width: int
    height: int
    point_step: int
    row_step: int
    fields: tuple[PointField, ...]
    is_bigendian: bool = False
    frame_id: str = ""
    stamp_ns: int = 0
    extras: dict = field(default_factory=dict, compare=False)

    @property
    def num_points(self) -> int:
        return int(self.width) * int(self.height)


def _field_map(fields: tuple[PointField, ...]) -> dict[str, PointField]:
    return {f.name: f for f in fields}


def xyz_view(cloud: CloudBuffer) -> np.ndarray:
    """A (N, 3) float view (no copy where the layout allows) of the x, y, z fields of ``cloud``.

    Raises a :class:`CloudError` subclass naming the problem for every malformed layout.
    """
    if cloud.width < 0 or cloud.height < 0:
        raise CloudLayoutError(f"negative cloud size: width={cloud.width}, height={cloud.height}")
    n = cloud.num_points
    if n == 0:
        raise EmptyCloudError("cloud is empty (width * height == 0)")
    fmap = _field_map(tuple(cloud.fields))
    missing = [c for c in "xyz" if c not in fmap]
    if missing:
        have = ", ".join(sorted(fmap)) or "none"
        raise MissingFieldError(f"cloud has no {'/'.join(missing)} field (fields: {have})")
    xyz_fields = [fmap[c] for c in "xyz"]
    datatypes = {f.datatype for f in xyz_fields}
    for f in xyz_fields:
        if f.datatype not in (FLOAT32, FLOAT64):
            raise FieldTypeError(f"field {f.name!r} has datatype {f.datatype}; expected FLOAT32 (7) or FLOAT64 (8)")
        if f.count != 1:
            raise FieldTypeError(f"field {f.name!r} has count {f.count}; expected 1")
    if len(datatypes) != 1:
        raise FieldTypeError("x, y and z fields have different datatypes")
    scalar = np.dtype(POINTFIELD_DTYPES[datatypes.pop()]).newbyteorder(">" if cloud.is_bigendian else "<")
    step = int(cloud.point_step)
    if step <= 0:
        raise CloudLayoutError(f"point_step must be positive, got {step}")
    for f in xyz_fields:
        if f.offset < 0 or f.offset + scalar.itemsize > step:
            raise CloudLayoutError(
                f"field {f.name!r} at offset {f.offset} ({scalar.itemsize} B) does not fit in point_step {step}"
            )
    row_bytes = int(cloud.width) * step
    row_step = int(cloud.row_step)
    if row_step < row_bytes:
        raise CloudLayoutError(f"row_step {row_step} < width {cloud.width} * point_step {step}")
    raw = np.frombuffer(cloud.data, dtype=np.uint8) if not isinstance(cloud.data, np.ndarray) else cloud.data.view(np.uint8).reshape(-1)
    expected = row_step * (int(cloud.height) - 1) + row_bytes
    if raw.size < expected:
        raise CloudLayoutError(
            f"data holds {raw.size} B but width={cloud.width}, height={cloud.height}, "
            f"point_step={step}, row_step={row_step} need {expected} B"
        )
    offsets = [f.offset for f in xyz_fields]
    if cloud.height > 1 and row_step != row_bytes:
        # Organised cloud with row padding: drop the padding first (one copy of the used bytes).
        rows = np.lib.stride_tricks.as_strided(raw, shape=(int(cloud.height), row_bytes), strides=(row_step, 1))
        raw = np.ascontiguousarray(rows).reshape(-1)
    sz = scalar.itemsize
    if offsets == [offsets[0], offsets[0] + sz, offsets[0] + 2 * sz]:
        # x, y, z adjacent (the realsense case): one strided (N, 3) view, no copy.
        return np.ndarray(shape=(n, 3), dtype=scalar, buffer=raw, offset=offsets[0], strides=(step, sz))
    cols = [np.ndarray(shape=(n,), dtype=scalar, buffer=raw, offset=o, strides=(step,)) for o in offsets]
    return np.stack(cols, axis=1)


def decode_xyz(cloud: CloudBuffer) -> np.ndarray:
    """Contiguous (N, 3) float32 copy of the x, y, z fields in native byte order (no filtering)."""
    return np.ascontiguousarray(xyz_view(cloud), dtype=np.float32)


def cloud_from_message(msg, *, fallback_stamp_ns: int = 0) -> CloudBuffer:
    """A :class:`CloudBuffer` over a ``sensor_msgs/PointCloud2`` of an rclpy or a rosbags message (duck-typed; no copy where
    the data already is a buffer). A zero header stamp reads as ``fallback_stamp_ns`` [ns]."""
    data = msg.data
    if not isinstance(data, (bytes, bytearray, memoryview, np.ndarray)):
        data = bytes(data)
    stamp_ns = header_stamp_ns(msg)
    return CloudBuffer(
        data=data,
        width=int(msg.width),
        height=int(msg.height),
        point_step=int(msg.point_step),
        row_step=int(msg.row_step),
        fields=tuple(PointField(str(f.name), int(f.offset), int(f.datatype), int(f.count)) for f in msg.fields),
        is_bigendian=bool(msg.is_bigendian),
        frame_id=str(msg.header.frame_id),
        stamp_ns=stamp_ns if stamp_ns > 0 else int(fallback_stamp_ns),
    )


def encode_realsense_cloud(
    xyz: np.ndarray,
    *,
    rgb: np.ndarray | None = None,
    frame_id: str = REALSENSE_FRAME,
    stamp_ns: int = 0,
) -> CloudBuffer:
    """Pack (N, 3) points [m] into realsense-ros's layout: x,y,z float32 at 0,4,8, rgb at 16, point_step 20.

    ``rgb`` is (N, 3) uint8 (R, G, B); stored as bytes B, G, R at offsets 16, 17, 18 as realsense-ros does.
    The cloud is unorganised (height 1), little-endian.
    """
    xyz = np.asarray(xyz, dtype=np.float32)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz must be (N, 3), got {xyz.shape}")
    n = xyz.shape[0]
    buf = np.zeros((n, REALSENSE_POINT_STEP), dtype=np.uint8)
    buf[:, 0:12] = xyz.astype("<f4").view(np.uint8).reshape(n, 12)
    if rgb is not None:
        rgb = np.asarray(rgb, dtype=np.uint8).reshape(n, 3)
        buf[:, 16] = rgb[:, 2]
        buf[:, 17] = rgb[:, 1]
        buf[:, 18] = rgb[:, 0]
    return CloudBuffer(
        data=buf.reshape(-1).tobytes(),
        width=n,
        height=1,
        point_step=REALSENSE_POINT_STEP,
        row_step=REALSENSE_POINT_STEP * n,
        fields=REALSENSE_FIELDS,
        is_bigendian=False,
        frame_id=frame_id,
        stamp_ns=stamp_ns,
    )
