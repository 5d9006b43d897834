"""Specific exceptions for bad point clouds; each message names what is wrong.

All derive from :class:`CloudError` (a ``ValueError``) so callers that only care "was this cloud usable?"
catch one type, while tests and logs see the exact reason.
"""

from __future__ import annotations


class CloudError(ValueError):
    """A point cloud cannot be turned into a policy observation."""


class MissingFieldError(CloudError):
    """The cloud has no x, y or z field."""


class FieldTypeError(CloudError):
    """A coordinate field is not a single float32/float64 value."""


class CloudLayoutError(CloudError):
    """point_step/row_step/width/height/offsets are inconsistent with each other or with the data length."""


class EmptyCloudError(CloudError):
    """The cloud holds no points at all (width * height == 0)."""


class NoValidPointsError(CloudError):
    """Every point is NaN/inf or at zero depth."""


class TooFewPointsError(CloudError):
    """Fewer points than ``min_points`` remain inside the workspace box."""


class FrameMismatchError(CloudError):
    """The cloud's frame_id is not the frame the calibration was made for."""
