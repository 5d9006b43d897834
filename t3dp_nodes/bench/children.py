"""The child processes of the DDS benches (``t3dp bench discovery``, ``t3dp bench clouds``): their environment
and their end."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

__all__ = ["child_env", "bench_domain", "stop_child"]


def bench_domain() -> int:
    """A ROS domain for this bench run and the next one up: 101 .. 229 from the pid, above the tests' 1 .. 100 and
    within DDS's 232."""
    return 101 + 2 * (os.getpid() % 64)


def child_env(profile: Path, domain: int) -> dict[str, str]:
    """The environment of a bench child process: Fast DDS ``profile``, ``ROS_DOMAIN_ID`` ``domain``, localhost only."""
    env = {k: v for k, v in os.environ.items() if k not in ("FASTDDS_DEFAULT_PROFILES_FILE",)}
    return {**env, "FASTRTPS_DEFAULT_PROFILES_FILE": str(profile), "ROS_DOMAIN_ID": str(domain),
            "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}


def stop_child(proc: subprocess.Popen, *, timeout_s: float = 10.0) -> None:
    """SIGTERM, then SIGKILL after ``timeout_s`` [s]; returns once the process is gone."""
    proc.terminate()
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
