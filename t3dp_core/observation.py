"""The policy's observation: the same type in training-time evaluation, the twin and the ROS graph."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from t3dp_core.robot import BASE_FRAME, STATE_DIM


class ObservationError(ValueError):
    """An observation has the wrong shape or holds NaN/inf."""


@dataclass(frozen=True)
class Observation:
    """What the policy consumes.

    points: (N, 3) float32 [m, base_link] (N = 512), the preprocessed cloud.
    state: (7,) joint1..joint6 [rad], gripper opening [m].
    stamp_ns: the cloud's header stamp [ns] (an action chunk's header.stamp repeats it).
    state_stamp_ns: header stamp of the paired joint state [ns].
    """

    points: np.ndarray
    state: np.ndarray
    stamp_ns: int = 0
    state_stamp_ns: int = 0
    frame_id: str = BASE_FRAME

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float32)
        st = np.asarray(self.state, dtype=np.float32).reshape(-1)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
            raise ObservationError(f"points must be (N, 3) with N > 0, got {pts.shape}")
        if st.size != STATE_DIM:
            raise ObservationError(f"state must have {STATE_DIM} values, got {st.size}")
        if not (np.all(np.isfinite(pts)) and np.all(np.isfinite(st))):
            raise ObservationError("observation holds NaN/inf values")
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "state", st)
