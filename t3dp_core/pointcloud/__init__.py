"""Point-cloud preprocessing shared by training-data construction and the perception node."""

from t3dp_core.pointcloud.errors import (
    CloudError,
    CloudLayoutError,
    EmptyCloudError,
    FieldTypeError,
    FrameMismatchError,
    MissingFieldError,
    NoValidPointsError,
    TooFewPointsError,
)
from t3dp_core.pointcloud.layout import (
    CloudBuffer,
    PointField,
    cloud_from_message,
    decode_xyz,
    encode_realsense_cloud,
    xyz_view,
)
from t3dp_core.pointcloud.preprocess import CloudPreprocessor, PreprocessConfig, ProcessedCloud

__all__ = [
    "CloudBuffer",
    "CloudError",
    "CloudLayoutError",
    "CloudPreprocessor",
    "EmptyCloudError",
    "FieldTypeError",
    "FrameMismatchError",
    "MissingFieldError",
    "NoValidPointsError",
    "PointField",
    "cloud_from_message",
    "PreprocessConfig",
    "ProcessedCloud",
    "TooFewPointsError",
    "decode_xyz",
    "encode_realsense_cloud",
    "xyz_view",
]
