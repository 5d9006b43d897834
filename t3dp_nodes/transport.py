"""The DDS transport t3dp configures for itself (no rclpy import: it must run before the first context)."""

from __future__ import annotations

import os


def use_shm_profile() -> str:
    """Point Fast DDS at ``config/fastdds_shm.xml`` (:data:`t3dp_core.paths.FASTDDS_PROFILE`: a shared-memory
    segment large enough for 640x480 clouds; UDP on localhost only) unless a profile is already set; returns the
    one in use. Must run before the first rclpy context is initialised in this process; the camera's process
    needs the same profile (``docs/robot.md``)."""
    from t3dp_core.paths import FASTDDS_PROFILE

    os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(FASTDDS_PROFILE))
    return os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"]


__all__ = ["use_shm_profile"]
