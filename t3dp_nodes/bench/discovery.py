"""``t3dp bench discovery``: how soon a process that joins the graph (a restarted node) hears the running ones.

    t3dp bench discovery --json
    t3dp bench discovery --tries 12 --profile my_fastdds.xml

What runs
    A publisher process (one rclpy node, a ``std_msgs/String`` every 10 ms, as perception publishes at camera
    rate) and, one after the other, ``tries`` fresh subscriber processes. Each subscriber reports the time from
    its ``rclpy.init`` to its first message [s]: discovery (participant and endpoint matching) plus node and
    subscription creation, which is what a restarted node waits before its first input. Every process runs with
    ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` on a domain of its own (``ROS_DOMAIN_ID`` 101-230, from the pid).

    Both profiles run in the same call: ``profile`` (default the shipped ``config/fastdds_shm.xml``) and, as the
    baseline, the same file with its ``<builtin>`` discovery settings removed (the Fast DDS defaults: a
    participant re-announces itself every 3 s). Without the 0.25 s announcement period a joining process often
    waited for the others' next announcement (bimodal: ~0.5 s or ~2 s).

Measured (one JSON object)
    ``join_s`` / ``baseline_join_s``: every try's seconds; ``p50_s``, ``max_s`` and ``baseline_p50_s``,
    ``baseline_max_s``; ``speedup_max`` = baseline max / max (the worst case is what bounds a restart).
"""

from __future__ import annotations

import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from t3dp_core.paths import FASTDDS_PROFILE
from t3dp_nodes.bench.children import bench_domain, child_env, stop_child

TOPIC = "/t3dp/bench/discovery"


class BenchDiscoveryError(RuntimeError):
    """A publisher or subscriber process of the bench failed."""


def _publish() -> None:
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from std_msgs.msg import String

    rclpy.init()
    node = rclpy.create_node("bench_discovery_pub")
    pub = node.create_publisher(String, TOPIC, 10)
    node.create_timer(0.01, lambda: pub.publish(String(data="x")))
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):  # SIGINT / SIGTERM end the publisher
        pass


def _subscribe(timeout_s: float) -> None:
    import rclpy
    from std_msgs.msg import String

    t0 = time.monotonic()
    rclpy.init()
    node = rclpy.create_node("bench_discovery_sub")
    got: list[float] = []
    node.create_subscription(String, TOPIC, lambda _msg: got.append(time.monotonic()), 10)
    while not got and time.monotonic() - t0 < timeout_s:
        rclpy.spin_once(node, timeout_sec=0.005)
    print(f"{got[0] - t0:.4f}" if got else "timeout", flush=True)


def baseline_profile(profile: Path, out: Path) -> Path:
    """``profile`` without its ``<builtin>`` block (Fast DDS's default discovery settings), written to ``out``."""
    text = re.sub(r"\s*<builtin>.*?</builtin>", "", profile.read_text(), flags=re.S)
    out.write_text(text)
    return out


def _join_times(profile: Path, *, tries: int, domain: int, timeout_s: float) -> list[float]:
    env = child_env(profile, domain)
    cmd = [sys.executable, "-m", "t3dp_nodes.bench.discovery"]
    pub = subprocess.Popen([*cmd, "publish"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(3.0)  # the publisher's own start-up
        if pub.poll() is not None:
            raise BenchDiscoveryError(f"the publisher exited ({pub.returncode}): {pub.stderr.read()[-500:]}")
        out = []
        for _ in range(tries):
            ran = subprocess.run([*cmd, "subscribe", str(timeout_s)], env=env, capture_output=True, text=True,
                                 timeout=timeout_s + 60)
            line = ran.stdout.strip().splitlines()[-1] if ran.stdout.strip() else ""
            if ran.returncode != 0 or line == "timeout" or not line:
                raise BenchDiscoveryError(f"a subscriber heard nothing within {timeout_s:g} s "
                                          f"(exit {ran.returncode}): {ran.stderr[-500:]}")
            out.append(float(line))
        return out
    finally:
        stop_child(pub)


def bench_discovery(*, tries: int = 8, profile: str | Path | None = None, timeout_s: float = 20.0) -> dict[str, Any]:
    """See the module doc. Raises :class:`BenchDiscoveryError` or ValueError (``tries`` < 2)."""
    if tries < 2:
        raise ValueError(f"tries must be >= 2, got {tries}")
    profile = Path(profile) if profile is not None else FASTDDS_PROFILE
    if not profile.is_file():
        raise ValueError(f"Fast DDS profile not found: {profile}")
    domain = bench_domain()
    with tempfile.TemporaryDirectory(prefix="t3dp_discovery_") as tmp:
        base = baseline_profile(profile, Path(tmp) / "baseline.xml")
        join = _join_times(profile, tries=tries, domain=domain, timeout_s=timeout_s)
        baseline = _join_times(base, tries=tries, domain=domain + 1, timeout_s=timeout_s)

    def stats(prefix: str, values: list[float]) -> dict[str, float]:
        return {f"{prefix}p50_s": round(float(np.median(values)), 4), f"{prefix}max_s": round(max(values), 4)}

    return {"bench": "discovery", "profile": str(profile), "tries": tries, "join_s": join, "baseline_join_s": baseline,
            **stats("", join), **stats("baseline_", baseline), "speedup_max": round(max(baseline) / max(join), 2)}


def main(argv: list[str] | None = None) -> int:
    """``python -m t3dp_nodes.bench.discovery publish | subscribe TIMEOUT_S``: the bench's child processes."""
    argv = sys.argv[1:] if argv is None else argv
    role = argv[0] if argv else ""
    if role == "publish":
        _publish()
        return 0
    if role == "subscribe" and len(argv) == 2:
        _subscribe(float(argv[1]))
        return 0
    print("usage: python -m t3dp_nodes.bench.discovery publish | subscribe TIMEOUT_S", file=sys.stderr)
    return 2


__all__ = ["BenchDiscoveryError", "baseline_profile", "bench_discovery"]

if __name__ == "__main__":
    sys.exit(main())
