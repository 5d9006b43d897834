"""Header stamps of ROS messages as integer nanoseconds: one definition for the core's readers of rclpy and
rosbags messages alike (both are read duck-typed: ``msg.header.stamp.sec`` / ``.nanosec``). The ROS nodes'
codecs (``t3dp_nodes.codecs``) convert rclpy ``Time`` values themselves, with their checks."""

from __future__ import annotations

NS_PER_S = 1_000_000_000


def header_stamp_ns(msg) -> int:
    """``msg.header.stamp`` [ns] (0 for an unstamped message)."""
    stamp = msg.header.stamp
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


__all__ = ["NS_PER_S", "header_stamp_ns"]
