"""``t3dp bench clouds``: the CPU a node spends taking one camera cloud, with the node allocator and without.

    t3dp bench clouds --json
    t3dp bench clouds --seconds 20 --rate-hz 30

What runs
    A publisher process sends the D435i's cloud as realsense-ros publishes it (``docs/robot.md``: 640 x 480 points,
    x, y, z float32 at 0, 4, 8 and rgb at 16, point_step 20: 6.1 MB) at ``rate_hz`` on a sensor-data QoS topic.
    Subscriber processes take it as perception does (one rclpy node, a SingleThreadedExecutor, the sensor-data
    subscription; the callback does nothing else), ``blocks`` times each, alternating: one with the node
    allocator settings every t3dp node runs with (:data:`t3dp_core.runtime.NODE`, applied by
    :func:`t3dp_nodes.runner.run_node`, with its periodic release of free memory) and, as the baseline, one with
    glibc's defaults. Each subscriber reports its process CPU time per cloud over ``seconds`` after its first
    ``warmup`` clouds. Every process runs with the
    shipped Fast DDS profile, ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a domain of its own (as
    ``t3dp bench discovery``).

Measured (one JSON object)
    ``cpu_ms_per_cloud`` / ``baseline_cpu_ms_per_cloud``: the median over blocks [ms of CPU per cloud taken];
    ``cpu_percent`` / ``baseline_cpu_percent``: of one core at ``rate_hz``; ``speedup`` = baseline / node; the
    worst block of each (``max_cpu_ms_per_cloud``, ``baseline_max_cpu_ms_per_cloud``, ``speedup_max``: glibc's
    default is bimodal, :mod:`t3dp_core.runtime`, so the worst block is what a node may be stuck with); the blocks'
    values and clouds taken. The clouds perception throttles (two of three at 30 Hz) are taken too, so this
    is a cost per camera frame, not per observation.
"""

from __future__ import annotations

import subprocess
import sys
import time
from typing import Any

import numpy as np

from t3dp_core.paths import FASTDDS_PROFILE
from t3dp_nodes.bench.children import bench_domain, child_env, stop_child

TOPIC = "/t3dp/bench/clouds"
WIDTH, HEIGHT, POINT_STEP = 640, 480, 20  # the D435i's unorganised XYZRGB cloud (docs/robot.md)


class BenchCloudsError(RuntimeError):
    """A publisher or subscriber process of the bench failed."""


def _publish(rate_hz: float) -> None:
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from sensor_msgs.msg import PointCloud2, PointField

    from t3dp_nodes import qos

    rclpy.init()
    node = rclpy.create_node("bench_clouds_pub")
    msg = PointCloud2()
    msg.header.frame_id = "camera_depth_optical_frame"
    msg.height, msg.width = 1, WIDTH * HEIGHT
    msg.fields = [PointField(name=n, offset=o, datatype=PointField.FLOAT32, count=1)
                  for n, o in (("x", 0), ("y", 4), ("z", 8), ("rgb", 16))]
    msg.point_step, msg.row_step, msg.is_dense = POINT_STEP, POINT_STEP * WIDTH * HEIGHT, True
    msg.data = np.random.default_rng(0).integers(0, 255, WIDTH * HEIGHT * POINT_STEP, dtype=np.uint8).tobytes()
    pub = node.create_publisher(PointCloud2, TOPIC, qos.SENSOR_DATA)

    def send() -> None:
        msg.header.stamp = node.get_clock().now().to_msg()
        pub.publish(msg)

    node.create_timer(1.0 / rate_hz, send)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):  # SIGINT / SIGTERM end the publisher
        pass


def _subscribe(allocator: str, seconds: float, warmup: int, timeout_s: float) -> None:
    from t3dp_core.runtime import NODE, tune_allocator

    if allocator == "node" and not tune_allocator(NODE):
        raise SystemExit("the node allocator settings did not apply (not glibc?)")
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import PointCloud2

    from t3dp_nodes import qos

    rclpy.init()
    node = rclpy.create_node(f"bench_clouds_sub_{allocator}")
    taken = [0]
    node.create_subscription(PointCloud2, TOPIC, lambda _msg: taken.__setitem__(0, taken[0] + 1), qos.SENSOR_DATA)
    if allocator == "node":
        from t3dp_nodes.runner import release_memory_periodically

        release_memory_periodically(node)  # as run_node does
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    t0 = time.monotonic()
    while taken[0] < warmup:
        if time.monotonic() - t0 > timeout_s:
            raise SystemExit(f"timeout: {taken[0]} of {warmup} warm-up clouds in {timeout_s:g} s")
        executor.spin_once(timeout_sec=0.05)
    n0, cpu0, end = taken[0], time.process_time(), time.monotonic() + seconds
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)
    n, cpu = taken[0] - n0, time.process_time() - cpu0
    print(f"{n} {cpu:.6f}", flush=True)


def bench_clouds(*, seconds: float = 10.0, rate_hz: float = 30.0, blocks: int = 3, warmup: int = 10,
                 timeout_s: float = 30.0) -> dict[str, Any]:
    """See the module doc. Raises :class:`BenchCloudsError`, or ValueError for a bad argument."""
    if seconds <= 0 or not 0 < rate_hz <= 120 or blocks < 1 or warmup < 1:
        raise ValueError(f"need seconds > 0, 0 < rate_hz <= 120, blocks >= 1 and warmup >= 1; got seconds={seconds}, "
                         f"rate_hz={rate_hz}, blocks={blocks}, warmup={warmup}")
    env = child_env(FASTDDS_PROFILE, bench_domain())
    cmd = [sys.executable, "-m", "t3dp_nodes.bench.clouds"]
    pub = subprocess.Popen([*cmd, "publish", str(rate_hz)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                           text=True)
    runs: dict[str, list[tuple[int, float]]] = {"node": [], "default": []}
    try:
        time.sleep(2.0)  # the publisher's own start-up
        if pub.poll() is not None:
            raise BenchCloudsError(f"the publisher exited ({pub.returncode}): {pub.stderr.read()[-500:]}")
        for _ in range(blocks):
            for allocator in runs:
                ran = subprocess.run([*cmd, "subscribe", allocator, str(seconds), str(warmup), str(timeout_s)], env=env,
                                     capture_output=True, text=True, timeout=seconds + timeout_s + 60)
                fields = ran.stdout.split()
                if ran.returncode != 0 or len(fields) != 2 or int(fields[0]) < 1:
                    raise BenchCloudsError(f"a subscriber ({allocator} allocator) failed (exit {ran.returncode}): "
                                           f"{(ran.stderr or ran.stdout)[-500:]}")
                runs[allocator].append((int(fields[0]), float(fields[1])))
    finally:
        stop_child(pub)

    def per_cloud(allocator: str) -> list[float]:
        return [round(cpu * 1e3 / n, 3) for n, cpu in runs[allocator]]

    node_ms, base_ms = float(np.median(per_cloud("node"))), float(np.median(per_cloud("default")))
    node_max, base_max = max(per_cloud("node")), max(per_cloud("default"))
    return {"bench": "clouds", "cloud_bytes": WIDTH * HEIGHT * POINT_STEP, "rate_hz": rate_hz, "seconds": seconds,
            "blocks": blocks, "cpu_ms_per_cloud": round(node_ms, 3), "baseline_cpu_ms_per_cloud": round(base_ms, 3),
            "cpu_percent": round(node_ms * rate_hz / 10, 1), "baseline_cpu_percent": round(base_ms * rate_hz / 10, 1),
            "speedup": round(base_ms / node_ms, 2) if node_ms > 0 else None,
            "max_cpu_ms_per_cloud": node_max, "baseline_max_cpu_ms_per_cloud": base_max,
            "speedup_max": round(base_max / node_max, 2) if node_max > 0 else None,
            "blocks_cpu_ms_per_cloud": per_cloud("node"), "baseline_blocks_cpu_ms_per_cloud": per_cloud("default"),
            "clouds_taken": [n for n, _ in runs["node"]], "baseline_clouds_taken": [n for n, _ in runs["default"]],
            "allocator": "t3dp_core.runtime.NODE", "baseline": "glibc defaults", "fastdds_profile": str(FASTDDS_PROFILE)}


def main(argv: list[str] | None = None) -> int:
    """``python -m t3dp_nodes.bench.clouds publish RATE_HZ | subscribe node|default SECONDS WARMUP TIMEOUT_S``."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) == 2 and argv[0] == "publish":
        _publish(float(argv[1]))
        return 0
    if len(argv) == 5 and argv[0] == "subscribe" and argv[1] in ("node", "default"):
        _subscribe(argv[1], float(argv[2]), int(argv[3]), float(argv[4]))
        return 0
    print("usage: python -m t3dp_nodes.bench.clouds publish RATE_HZ | "
          "subscribe node|default SECONDS WARMUP TIMEOUT_S", file=sys.stderr)
    return 2


__all__ = ["BenchCloudsError", "bench_clouds"]

if __name__ == "__main__":
    sys.exit(main())
