"""What the viz reads out of the graph's messages: shared by the live node (rclpy messages) and ``t3dp viz --bag``
(rosbags messages); both are read duck-typed, field by field.
"""

from __future__ import annotations

import numpy as np

from t3dp_core import graph
from t3dp_core.robot import JOINT_NAMES

#: The latency topics and the ``latency/<name>`` series each one becomes [ms].
LATENCY_SERIES: dict[str, str] = {graph.POLICY_LATENCY: "policy_ms", graph.GRAPH_LATENCY: "graph_ms"}


def chunk_rows(msg) -> tuple[np.ndarray, float | None] | None:
    """A ``trajectory_msgs/JointTrajectory`` action chunk as (H, 7) targets in JOINT_NAMES order ([rad], gripper [m])
    and its period [s] (point 1's ``time_from_start`` - point 0's; None with one point or a period <= 0).

    None when it cannot be shown: a joint of JOINT_NAMES missing (joints are matched by name), no points, or a
    non-finite target."""
    index = {str(n): i for i, n in enumerate(msg.joint_names)}
    if any(n not in index for n in JOINT_NAMES) or not len(msg.points):
        return None
    rows = np.array([[p.positions[index[n]] for n in JOINT_NAMES] for p in msg.points], dtype=np.float64)
    if not np.all(np.isfinite(rows)):
        return None
    period = None
    if len(msg.points) > 1:
        t0, t1 = msg.points[0].time_from_start, msg.points[1].time_from_start
        dt = (int(t1.sec) - int(t0.sec)) + (int(t1.nanosec) - int(t0.nanosec)) * 1e-9
        period = dt if dt > 0 else None
    return rows, period


__all__ = ["LATENCY_SERIES", "chunk_rows"]
