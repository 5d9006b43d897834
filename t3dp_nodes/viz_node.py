"""Visualisation: the graph's topics into Rerun (node ``viz``) with :class:`t3dp_core.viz.RerunRecorder`'s layout.

Subscribes (all best effort or matching the publisher; the node never publishes anything but status)
    ``/camera/camera/depth/color/points`` (raw cloud, camera optical frame): every ``raw_every``-th cloud,
    decimated by ``raw_decimation``, placed with the calibration in ``calibration_file``
    (``world/camera/raw_points``).
    ``/t3dp/points`` (512 points, ``base_link``): ``world/policy_points``.
    ``/t3dp/action_chunk``: joint curves (``chunk/<joint>``), first action (``commands/<joint>``) and the FK
    end-effector path (``world/chunk/ee_path``).
    ``/t3dp/instruction``: the text log (``instruction``).
    ``/t3dp/policy_latency_ms``, ``/t3dp/graph_latency_ms``: ``latency/policy_ms``, ``latency/graph_ms``.

Output: ``rrd`` (a ``.rrd`` file path) and/or a live viewer (``spawn``: start one; ``connect_url``: an
existing viewer, e.g. ``rerun+http://127.0.0.1:9876/proxy``), with the recorder's default blueprint. The
Rerun time line ``stamp`` is the message header stamp (sensor / sim time); latency values are logged at the
node clock. At least one output must be set, else construction raises :class:`VizNodeError`.

Run: ``t3dp viz --live [--save run.rrd | --spawn | --connect URL]`` (:func:`run_live`), or
``python -m t3dp_nodes.viz_node --ros-args -p rrd:=run.rrd``. A recorded bag in the same layout: ``t3dp viz --bag``
(:mod:`t3dp_core.viz.bag`).
"""

from __future__ import annotations

import functools
import sys
import threading
from typing import Any

from rclpy.node import Node
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float32, String
from trajectory_msgs.msg import JointTrajectory

from t3dp_core import graph
from t3dp_core.calibration import load_calibration
from t3dp_core.calibration.defaults import TWIN_CALIBRATION_FILE
from t3dp_core.pointcloud import CloudError, decode_xyz
from t3dp_core.viz.messages import LATENCY_SERIES, chunk_rows
from t3dp_nodes import qos
from t3dp_nodes.runner import run_node
from t3dp_nodes.codecs import cloud_from_msg, stamp_to_ns
from t3dp_nodes.params import ParamSpec, as_bool, as_int, check_values, declare_parameters, existing_file

NODE_NAME = "viz"


class VizNodeError(ValueError):
    """No Rerun output is configured, or the calibration cannot be read."""


PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("rrd", "", "write the recording to this .rrd file (empty: no file)"),
    ParamSpec("spawn", False, "spawn a live Rerun viewer", check=as_bool()),
    ParamSpec("connect_url", "", "stream to a running viewer at this gRPC URL (empty: no)"),
    ParamSpec("calibration_file", str(TWIN_CALIBRATION_FILE), "calibration YAML (camera -> base_link) for the raw cloud",
              check=existing_file()),
    ParamSpec("raw_every", 3, "log every n-th raw cloud (they are large)", check=as_int(lo=1, hi=1000)),
    ParamSpec("raw_decimation", 8, "keep every n-th point of a logged raw cloud", check=as_int(lo=1, hi=1000)),
    ParamSpec("cloud_topic", graph.CLOUD, "raw cloud in"),
)


class VizNode(Node):
    """Logs the graph's topics to Rerun (see the module doc)."""

    def __init__(self, *, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        declare_parameters(self, PARAMS)
        values = check_values({s.name: self.get_parameter(s.name).value for s in PARAMS}, PARAMS)
        if not values["rrd"] and not values["spawn"] and not values["connect_url"]:
            raise VizNodeError("viz needs an output: set rrd, spawn or connect_url")
        from t3dp_core.viz.recorder import RerunRecorder  # rerun: ~1 s to import

        self.values = values
        self.calibration = load_calibration(values["calibration_file"])
        self.recorder = RerunRecorder("t3dp", rrd_path=values["rrd"] or None, spawn=values["spawn"],
                                      connect_url=values["connect_url"] or None,
                                      raw_decimation=values["raw_decimation"])
        lo, hi = self.calibration.workspace.as_arrays()
        self.recorder.workspace(lo, hi)
        self._lock = threading.Lock()
        self._raw_seen = 0
        self.logged: dict[str, int] = {"raw": 0, "points": 0, "chunk": 0, "instruction": 0, "latency": 0}
        self._period_s = 0.1
        self._closed = False
        # raw=True: a 640x480 cloud (~6 MB) is only deserialised when it is logged (every raw_every-th)
        self.create_subscription(PointCloud2, values["cloud_topic"], self._on_raw, qos.SENSOR_DATA, raw=True)
        self.create_subscription(PointCloud2, graph.POINTS, self._on_points, qos.SENSOR_DATA)
        self.create_subscription(JointTrajectory, graph.ACTION_CHUNK, self._on_chunk, qos.ACTION_CHUNK)
        self.create_subscription(String, graph.INSTRUCTION, self._on_instruction, qos.LATCHED)
        for topic, name in LATENCY_SERIES.items():
            self.create_subscription(Float32, topic, lambda m, n=name: self._on_latency(n, m), 10)

    def _now_ns(self) -> int:
        return int(self.get_clock().now().nanoseconds)

    def _log(self, kind: str, fn, *args, **kw) -> None:
        with self._lock:
            if self._closed:
                return
            fn(*args, **kw)
            self.logged[kind] += 1

    def _on_raw(self, raw: bytes) -> None:
        self._raw_seen += 1
        if (self._raw_seen - 1) % self.values["raw_every"]:
            return
        msg = deserialize_message(bytes(raw), PointCloud2)
        try:
            xyz = decode_xyz(cloud_from_msg(msg))
        except CloudError as exc:
            self.get_logger().warning(f"raw cloud not logged: {exc}", throttle_duration_sec=5.0)
            return
        self._log("raw", self.recorder.raw_cloud, xyz, self.calibration.T_base_camera, stamp_ns=stamp_to_ns(msg.header.stamp))

    def _on_points(self, msg: PointCloud2) -> None:
        try:
            pts = decode_xyz(cloud_from_msg(msg))
        except CloudError:
            return
        self._log("points", self.recorder.policy_points, pts, stamp_ns=stamp_to_ns(msg.header.stamp))

    def _on_chunk(self, msg: JointTrajectory) -> None:
        parsed = chunk_rows(msg)
        if parsed is None:
            return
        rows, period_s = parsed
        if period_s is not None:
            self._period_s = period_s
        self._log("chunk", self.recorder.chunk, rows, stamp_ns=stamp_to_ns(msg.header.stamp), period_s=self._period_s)

    def _on_instruction(self, msg: String) -> None:
        self._log("instruction", self.recorder.instruction, msg.data, stamp_ns=self._now_ns())

    def _on_latency(self, name: str, msg: Float32) -> None:
        self._log("latency", self.recorder.latency, name, float(msg.data), stamp_ns=self._now_ns())

    def close(self) -> None:
        """Flush and close the recording (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            from t3dp_core.viz.recorder import RecordingError

            try:
                self.recorder.close()
            except RecordingError as exc:  # a viewer that went away: the .rrd file, if any, is complete
                self.get_logger().warning(str(exc))

    def destroy_node(self) -> None:
        self.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Run the viz node until Ctrl-C; exit 1 when no output is configured."""
    return run_node(VizNode, name="viz", args=args, threads=1, lifecycle=False, startup_errors=(VizNodeError, ValueError, OSError))


def run_live(*, rrd: str | None = None, spawn: bool = False, connect_url: str | None = None, calibration_file: str | None = None,
             raw_every: int | None = None, raw_decimation: int | None = None, use_sim_time: bool = False) -> int:
    """``t3dp viz --live``: the viz node with these parameters (None: the node's default) until Ctrl-C (exit 0);
    exit 1 with one line when it cannot start (no output, an unreadable calibration, an unwritable ``rrd``)."""
    from rclpy.parameter import Parameter

    values = {"rrd": rrd or "", "spawn": bool(spawn), "connect_url": connect_url or "", "calibration_file": calibration_file,
              "raw_every": raw_every, "raw_decimation": raw_decimation, "use_sim_time": bool(use_sim_time)}
    overrides = [Parameter(name, value=value) for name, value in values.items() if value is not None]
    return run_node(functools.partial(VizNode, parameter_overrides=overrides), name="viz", args=[], threads=1, lifecycle=False,
                    startup_errors=(VizNodeError, ValueError, OSError))


__all__ = ["VizNode", "VizNodeError", "main", "run_live"]

if __name__ == "__main__":
    sys.exit(main())
