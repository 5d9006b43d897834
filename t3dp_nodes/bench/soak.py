"""``t3dp bench soak``: the twin graph, as ``t3dp up --twin`` runs it, for N minutes: memory growth, errors, latency.

    t3dp bench soak --minutes 30 --json               # the issue's run: 30 min, shipped bundle, move_pill_bottle
    t3dp bench soak --minutes 1 --sample-s 5 --bundle runs/pill/policy_fine/bundle

What runs
    :func:`t3dp_nodes.graph.run_graph` with the twin, i.e. ``t3dp up --twin TASK --bundle B --episodes 0``: the
    shipped params file, a supervised process per node (perception, language unless the bundle has no text side,
    policy, bridge, twin; :class:`t3dp_nodes.supervisor.Supervisor`), the task's instruction (the twin's target)
    published, the bridge enabled, and the twin evaluating episodes back to back for the whole run (``episodes``
    0: at the end of each episode, every ``DEFAULT_MAX_STEPS`` x 0.1 s of sim time -- 24 s for move_pill_bottle --
    the twin resets the scene and starts the next; its time line continues). A node that dies is restarted as
    ``t3dp up`` restarts it (and counted). The bundle defaults to the shipped one (``bundles/move_pill_bottle_slots``).
    The run lasts ``minutes`` of wall time from the moment the bridge is enabled (the bring-up is not counted);
    then the graph is stopped as ``t3dp up`` stops it. This process also holds a probe node (an rclpy context of
    its own) that only listens: ``/clock``, ``/t3dp/action_chunk``, ``/joint_ctrl_single``, ``/t3dp/status``.

Measured (one JSON object)
    ``processes``: per process -- each node process, and ``supervisor``, this process (t3dp up's supervisor and
    helper node, and the probe) -- VmRSS of ``/proc/<pid>/status`` [MiB, reported as ``_mb``] sampled every
    ``sample_s`` s from the start of the run and once at its end (pids from the supervisor's ``started NODE (pid
    N, ...)`` lines, each checked against the process's command line): ``start_mb`` = the first sample at or
    after ``warmup_s`` (default min(60 s, 10 % of the run): model loading, the allocators' first growth and the
    first episodes are over), ``end_mb`` = the last sample, ``rss_growth_pct`` = 100 (end - start) / start,
    ``peak_mb``, ``cpu_percent`` (psutil; 100 = one core). A node restarted during the run is measured on its
    last process (``pids`` lists them all). ``rss_growth_pct`` / ``rss_growth_worst_process``: the worst process.
    ``samples``: ``t_s`` [s from the start of the run] and, per process, ``rss_mb`` and ``pid`` at each (null
    where the process was not running).
    ``commands``: ``/joint_ctrl_single`` messages during the run (``count``, ``per_s``; the bridge commands at
    ``control_rate_hz``, 10 Hz, while it has a chunk).
    ``status``: ``/t3dp/status`` lines (``<node>: <level>: <reason>``) counted per node and level during the run
    (``errors`` / ``warnings`` / ``by_node``), also during the bring-up and the shutdown (``bringup`` /
    ``shutdown``: the bridge reports nodes that leave as errors, so the shutdown's do not count), ``suppressed``
    (repeats the reporters' throttle folded into the lines), and ``examples`` (the first line of each kind of
    warning / error, with its count).
    ``process_deaths`` / ``deaths`` (node, exit, when) and ``restarts`` (t3dp up's records: back in the loop after).
    ``latency``: camera stamp -> chunk [ms]: the chunk's DDS reception here minus the moment the twin's sim time
    reached the chunk's header stamp (= the stamp of the cloud it was planned from), read off ``/clock`` (its DDS
    source timestamps, interpolated): cloud rendered -> chunk out of the policy, both DDS hops, the rendering of
    that frame included (the twin publishes ``/clock`` for a tick, then renders). Wall time throughout, so a
    twin running slower than real time on a loaded machine does not shrink it. ``p50_ms`` / ``p99_ms`` /
    ``mean_ms`` / ``max_ms`` / ``trend_ms`` (second half's median - the first's) over the run, and ``windows``:
    per ``window_s`` (60 s) the chunks, their p50 / p99 / max and the commands. ``policy``: the policy's own
    figures (its exit report: inference and sim-clock graph latency).
    ``targets`` (the issue's, plus ``process_deaths``): ``rss_growth_pct`` < 5 for every process, ``errors`` == 0
    during the run, no process death; each with ``value`` and ``passed``. ``passed``: all of them, and the run
    lasted its ``minutes`` (``completed``; ``stop_reason``).

The issue wants the figure from a 30-minute run on an otherwise idle machine: RSS and latency move with the load.
"""

from __future__ import annotations

from t3dp_core import graph

import ast
import bisect
import collections
import math
import os
import re
import sys
import threading
import time
from array import array
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from t3dp_core.paths import PARAMS_FILE, SHIPPED_BUNDLE
from t3dp_nodes.bench.graph import latency_stats, process_cpu_s, process_handle, trend_ms
from t3dp_nodes.status import StatusFormatError, default_key, parse_status
from t3dp_nodes.transport import use_shm_profile

#: The issue's targets: RSS growth of every process below this [%], no status error during the run.
TARGET_RSS_GROWTH_PCT = 5.0
TARGET_ERRORS = 0
#: Warm-up: the start RSS is the first sample at or after min(WARMUP_MAX_S, WARMUP_FRACTION x run) [s].
WARMUP_MAX_S = 60.0
WARMUP_FRACTION = 0.1
#: This process's name in ``processes`` (t3dp up's supervisor + helper node, and the probe).
SUPERVISOR = "supervisor"
#: Supervisor log lines (:class:`t3dp_nodes.supervisor.Supervisor`, :func:`t3dp_nodes.graph.run_graph`).
_PID_LINE = re.compile(r"^(?:started|restarted) (?P<node>\w+) \(pid (?P<pid>\d+)\b")
_DIED_LINE = re.compile(r"^(?P<node>\w+) died \((?P<exit>.*?)\) after ")
_SUPPRESSED = re.compile(r"\((?P<n>\d+) similar suppressed\)$")
_PHASES = ("bringup", "run", "shutdown")
_LEVELS = ("error", "warn", "info")


class BenchSoakError(RuntimeError):
    """The soak could not run (bad options; the graph did not come up)."""


# ------------------------------------------------------------------------------------------------ /proc
def read_rss_kb(pid: int) -> int | None:
    """VmRSS of ``pid`` [kB] (``/proc/<pid>/status``), None when the process is gone (or a zombie)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def supervised_node(pid: int) -> str | None:
    """NODE of a ``python -m t3dp_nodes.supervisor NODE ...`` process, None for any other (or a gone) process."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    try:
        i = argv.index(b"t3dp_nodes.supervisor")
    except ValueError:
        return None
    return argv[i + 1].decode() if i + 1 < len(argv) and argv[i - 1] == b"-m" else None


# ------------------------------------------------------------------------------------------------ pure parts
def pid_from_line(line: str) -> tuple[str, int] | None:
    """(node, pid) of the supervisor's ``started NODE (pid N, log ...)`` / ``restarted NODE (pid N, ...)``."""
    m = _PID_LINE.match(line)
    return (m["node"], int(m["pid"])) if m else None


def death_from_line(line: str) -> tuple[str, str] | None:
    """(node, exit) of t3dp up's ``NODE died (exit code -9 (SIGKILL)) after 12.3 s: ...``."""
    m = _DIED_LINE.match(line)
    return (m["node"], m["exit"]) if m else None


def default_warmup_s(run_s: float) -> float:
    """min(60 s, 10 % of the run)."""
    return min(WARMUP_MAX_S, WARMUP_FRACTION * float(run_s))


def process_growth(t_s: Sequence[float], rss_mb: Sequence[float | None], pids: Sequence[int | None], *,
                   warmup_s: float) -> dict[str, Any]:
    """RSS of one process from its samples (aligned lists; None: not running then): measured on the process
    (pid) of the last sample; start = its first sample at or after ``warmup_s``, end = its last sample."""
    seen = [i for i, (v, p) in enumerate(zip(rss_mb, pids)) if v is not None and p is not None]
    all_pids = list(dict.fromkeys(pids[i] for i in seen))
    if not seen:
        return {"pid": None, "pids": [], "start_mb": None, "start_t_s": None, "end_mb": None, "end_t_s": None,
                "peak_mb": None, "rss_growth_pct": None}
    last = seen[-1]
    own = [i for i in seen if pids[i] == pids[last]]
    start = next((i for i in own if t_s[i] >= warmup_s), own[-1])
    s, e = float(rss_mb[start]), float(rss_mb[last])
    return {"pid": pids[last], "pids": all_pids, "start_mb": s, "start_t_s": t_s[start], "end_mb": e,
            "end_t_s": t_s[last], "peak_mb": max(float(rss_mb[i]) for i in own),
            "rss_growth_pct": round(100.0 * (e - s) / s, 2) if s > 0 else None}


def worst_growth(processes: dict[str, dict[str, Any]]) -> tuple[str | None, float | None]:
    """(process, rss_growth_pct) of the process that grew the most (None, None without figures)."""
    grown = [(p["rss_growth_pct"], name) for name, p in processes.items() if p.get("rss_growth_pct") is not None]
    if not grown:
        return None, None
    value, name = max(grown)
    return name, value


def latency_windows(chunks: Iterable[tuple[float, float]], commands: Iterable[float], *, run_s: float,
                    window_s: float) -> list[dict[str, Any]]:
    """Per ``window_s`` of the run (the last one may be shorter): chunks, their latency p50 / p99 / max [ms] and
    the commands. ``chunks``: (t [s from the start of the run], latency [ms]); ``commands``: t [s]; anything
    outside [0, run_s] is left out."""
    if run_s <= 0 or window_s <= 0:
        raise ValueError(f"run_s and window_s must be > 0, got {run_s}, {window_s}")
    n = max(1, math.ceil(run_s / window_s - 1e-9))
    lat: list[list[float]] = [[] for _ in range(n)]
    cmds = [0] * n

    def index(t: float) -> int | None:
        if t < 0 or t > run_s:
            return None
        return min(int(t // window_s), n - 1)

    for t, ms in chunks:
        k = index(t)
        if k is not None:
            lat[k].append(ms)
    for t in commands:
        k = index(t)
        if k is not None:
            cmds[k] += 1
    out = []
    for k in range(n):
        t0, t1 = k * window_s, min((k + 1) * window_s, run_s)
        stats = latency_stats(np.asarray(lat[k]))
        out.append({"t0_s": round(t0, 3), "t1_s": round(t1, 3), "chunks": len(lat[k]), "p50_ms": stats["p50_ms"],
                    "p99_ms": stats["p99_ms"], "max_ms": stats["max_ms"], "commands": cmds[k],
                    "commands_per_s": round(cmds[k] / (t1 - t0), 2) if t1 > t0 else None})
    return out


def evaluate_targets(*, rss_growth_pct: float | None, errors: int, process_deaths: int,
                     completed: bool) -> tuple[dict[str, dict[str, Any]], bool]:
    """(targets, passed): the issue's (worst ``rss_growth_pct`` < 5, ``errors`` == 0) and no process death, each
    with ``value`` and ``passed``; passed = all of them and the run ``completed``."""
    targets = {
        "rss_growth_pct": {"target": f"< {TARGET_RSS_GROWTH_PCT:g} (every process)", "value": rss_growth_pct,
                           "passed": rss_growth_pct is not None and rss_growth_pct < TARGET_RSS_GROWTH_PCT},
        "errors": {"target": f"== {TARGET_ERRORS} (/t3dp/status, during the run)", "value": int(errors),
                   "passed": int(errors) == TARGET_ERRORS},
        "process_deaths": {"target": "== 0", "value": int(process_deaths), "passed": int(process_deaths) == 0},
    }
    return targets, bool(completed and all(t["passed"] for t in targets.values()))


class SimWallClock:
    """Sim time -> wall time, from ``/clock`` messages (sim ns, DDS source timestamp ns); the last ``maxlen``."""

    def __init__(self, maxlen: int = 3000) -> None:
        self._points: collections.deque[tuple[int, int]] = collections.deque(maxlen=maxlen)
        self._lock = threading.Lock()

    def add(self, sim_ns: int, wall_ns: int) -> None:
        with self._lock:
            if self._points and sim_ns < self._points[-1][0]:  # a restarted twin: its time line begins again
                self._points.clear()
            self._points.append((int(sim_ns), int(wall_ns)))

    @property
    def latest_sim_ns(self) -> int | None:
        with self._lock:
            return self._points[-1][0] if self._points else None

    def wall_ns(self, sim_ns: int) -> float | None:
        """Wall time at which the sim reached ``sim_ns`` (linear between the two clocks around it), None outside
        what the clock messages kept cover."""
        with self._lock:
            points = list(self._points)
        if not points or sim_ns < points[0][0] or sim_ns > points[-1][0]:
            return None
        sims = [p[0] for p in points]
        i = bisect.bisect_left(sims, sim_ns)
        s1, w1 = points[i]
        if s1 == sim_ns or i == 0:
            return float(w1)
        s0, w0 = points[i - 1]
        return w0 + (sim_ns - s0) * (w1 - w0) / (s1 - s0)


class StatusCounter:
    """``/t3dp/status`` lines counted per phase (bring-up, run, shutdown), node and level; the first line of each
    kind (node, level, reason with its numbers masked) of warning and error kept as an example."""

    def __init__(self, *, max_examples: int = 20) -> None:
        self.phase = "bringup"
        self.max_examples = int(max_examples)
        self._counts: dict[str, dict[str, dict[str, int]]] = {p: {} for p in _PHASES}
        self._suppressed: dict[str, int] = {p: 0 for p in _PHASES}
        self._examples: dict[tuple[str, str, str, str], dict[str, Any]] = {}
        self.unparsed = 0
        self._lock = threading.Lock()

    def set_phase(self, phase: str) -> None:
        if phase not in _PHASES:
            raise ValueError(f"phase must be one of {_PHASES}, got {phase!r}")
        with self._lock:
            self.phase = phase

    def add(self, text: str, *, t_s: float | None = None) -> None:
        try:
            line = parse_status(text)
        except StatusFormatError:
            with self._lock:
                self.unparsed += 1
            return
        level = line.level.value
        m = _SUPPRESSED.search(line.reason)
        with self._lock:
            phase = self.phase
            node = self._counts[phase].setdefault(line.node, {lvl: 0 for lvl in _LEVELS})
            node[level] += 1
            if m is not None:
                self._suppressed[phase] += int(m["n"])
            if level == "info":
                return
            reason = _SUPPRESSED.sub("", line.reason).strip()
            key = (phase, line.node, level, default_key(reason))
            ex = self._examples.get(key)
            if ex is not None:
                ex["count"] += 1
            elif len(self._examples) < self.max_examples:
                self._examples[key] = {"phase": phase, "t_s": None if t_s is None else round(t_s, 2),
                                       "line": text, "count": 1}

    def summary(self) -> dict[str, Any]:
        """``errors`` / ``warnings`` / ``by_node`` of the run, the same for ``bringup`` and ``shutdown``,
        ``suppressed`` (per phase), ``examples``."""
        with self._lock:
            def phase(p: str) -> dict[str, Any]:
                by_node = {n: dict(c) for n, c in sorted(self._counts[p].items())}
                return {"errors": sum(c["error"] for c in by_node.values()),
                        "warnings": sum(c["warn"] for c in by_node.values()), "by_node": by_node}

            run = phase("run")
            return {**run, "bringup": phase("bringup"), "shutdown": phase("shutdown"),
                    "suppressed": dict(self._suppressed), "unparsed": self.unparsed,
                    "examples": [dict(e) for e in self._examples.values()]}


# ------------------------------------------------------------------------------------------------ ROS side
class _Probe:
    """A listening node in an rclpy context of its own: chunk latency (via ``/clock``), commands, status."""

    def __init__(self, status: StatusCounter) -> None:
        import rclpy
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState
        from std_msgs.msg import String
        from trajectory_msgs.msg import JointTrajectory

        from t3dp_nodes import qos
        from t3dp_nodes.codecs import stamp_to_ns
        from t3dp_nodes.runner import make_executor

        self.status = status
        self.clock = SimWallClock()
        self.t0_wall_ns: int | None = None  # the start of the run (wall clock)
        self.t0_mono: float | None = None
        self.chunk_t = array("d")  # s from the start of the run (DDS reception)
        self.chunk_ms = array("d")
        self.command_t = array("d")
        self.chunks_before = self.unmapped = 0
        self._pending: collections.deque[tuple[int, int]] = collections.deque(maxlen=50)  # (stamp, reception)
        self._lock = threading.Lock()
        self._stamp_to_ns = stamp_to_ns
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("bench_soak_probe", context=self.ctx)
        self.node.create_subscription(Clock, graph.CLOCK, self._on_clock, qos.SERIES)
        self.node.create_subscription(JointTrajectory, graph.ACTION_CHUNK, self._on_chunk, qos.ACTION_CHUNK)
        self.node.create_subscription(JointState, graph.JOINT_COMMANDS, self._on_command, qos.JOINT_COMMAND, raw=True)
        self.node.create_subscription(String, graph.STATUS, self._on_status, qos.STATUS)
        self.executor = make_executor(1, context=self.ctx)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, name="bench-soak-probe", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException

        try:
            self.executor.spin()
        except ExternalShutdownException:
            pass

    def start_run(self) -> None:
        with self._lock:
            self.t0_wall_ns, self.t0_mono = time.time_ns(), time.monotonic()

    def t_run_s(self, wall_ns: float) -> float | None:
        return None if self.t0_wall_ns is None else (wall_ns - self.t0_wall_ns) / 1e9

    def _on_clock(self, msg: Any, info: dict) -> None:
        self.clock.add(self._stamp_to_ns(msg.clock), info["source_timestamp"])
        if self._pending:
            with self._lock:
                pending, self._pending = list(self._pending), collections.deque(maxlen=50)
            for stamp, rx in pending:
                self._chunk(stamp, rx)

    def _on_chunk(self, msg: Any, info: dict) -> None:
        self._chunk(self._stamp_to_ns(msg.header.stamp), info["received_timestamp"])

    def _chunk(self, stamp: int, rx_ns: int) -> None:
        latest = self.clock.latest_sim_ns
        if latest is not None and stamp > latest:  # its /clock is still on its way here
            with self._lock:
                self._pending.append((stamp, rx_ns))
            return
        wall = self.clock.wall_ns(stamp)
        with self._lock:
            t = self.t_run_s(rx_ns)
            if t is None:
                self.chunks_before += 1
            elif wall is None:
                self.unmapped += 1
            else:
                self.chunk_t.append(t)
                self.chunk_ms.append((rx_ns - wall) / 1e6)

    def _on_command(self, _raw: Any, info: dict) -> None:
        with self._lock:
            t = self.t_run_s(info["received_timestamp"])
            if t is not None:
                self.command_t.append(t)

    def _on_status(self, msg: Any) -> None:
        t = None if self.t0_mono is None else time.monotonic() - self.t0_mono
        self.status.add(msg.data, t_s=t)

    def counts(self) -> tuple[int, int]:
        """(chunks, commands) measured in the run so far."""
        with self._lock:
            return len(self.chunk_t), len(self.command_t)

    def snapshot(self) -> dict[str, Any]:
        """Copies of what was measured; a chunk whose ``/clock`` never came counts as unmapped."""
        with self._lock:
            return {"chunk_t": list(self.chunk_t), "chunk_ms": list(self.chunk_ms), "command_t": list(self.command_t),
                    "unmapped": self.unmapped + len(self._pending), "before": self.chunks_before}

    def close(self) -> None:
        import rclpy

        self.executor.shutdown(timeout_sec=5.0)
        self._thread.join(timeout=5.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


class _Sampler:
    """RSS (and CPU time) of the node processes and this one every ``sample_s`` s of the run."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.pids: dict[str, int] = {}  # node -> its current process (from the supervisor's lines)
        self.deaths: list[dict[str, Any]] = []
        self.t_s: list[float] = []
        self.rss_mb: dict[str, list[float | None]] = {}
        self.pid: dict[str, list[int | None]] = {}
        self._cpu: dict[int, list[Any]] = {}  # pid -> [handle, t first, cpu first, t last, cpu last]

    def on_line(self, line: str, t_s: float | None) -> None:
        started = pid_from_line(line)
        died = death_from_line(line)
        with self.lock:
            if started is not None:
                self.pids[started[0]] = started[1]
            if died is not None:
                self.deaths.append({"node": died[0], "exit": died[1], "t_s": None if t_s is None else round(t_s, 2)})

    def sample(self, t_s: float) -> dict[str, float | None]:
        with self.lock:
            procs = {**self.pids, SUPERVISOR: os.getpid()}
        now: dict[str, tuple[int | None, float | None]] = {}
        for name, pid in procs.items():
            ok = name == SUPERVISOR or supervised_node(pid) == name  # not a reused pid
            kb = read_rss_kb(pid) if ok else None
            now[name] = (pid, round(kb / 1024.0, 2)) if kb is not None else (None, None)
            if kb is not None:
                rec = self._cpu.get(pid)
                if rec is None:
                    handle = process_handle(pid)
                    if handle is not None:
                        cpu = process_cpu_s(handle)
                        self._cpu[pid] = [handle, t_s, cpu, t_s, cpu]
                else:
                    rec[3], rec[4] = t_s, process_cpu_s(rec[0])
        with self.lock:
            k = len(self.t_s)
            self.t_s.append(round(t_s, 2))
            for name, (pid, mb) in now.items():
                self.rss_mb.setdefault(name, [None] * k).append(mb)
                self.pid.setdefault(name, [None] * k).append(pid)
            for name in self.rss_mb:
                if len(self.rss_mb[name]) == k:
                    self.rss_mb[name].append(None)
                    self.pid[name].append(None)
        return {name: mb for name, (_, mb) in now.items()}

    def cpu_percent(self, pid: int | None) -> float | None:
        rec = self._cpu.get(pid) if pid is not None else None
        if rec is None or rec[3] <= rec[1]:
            return None
        return round(100.0 * (rec[4] - rec[2]) / (rec[3] - rec[1]), 1)


# ------------------------------------------------------------------------------------------------ bench
def bench_soak(*, minutes: float, task: str = "move_pill_bottle", bundle: str | os.PathLike | None = None,
               sample_s: float = 10.0, window_s: float = 60.0, warmup_s: float | None = None,
               config: str | os.PathLike | None = PARAMS_FILE, log_dir: str | os.PathLike | None = None,
               startup_timeout_s: float = 180.0, progress: bool = False) -> dict[str, Any]:
    """Run the soak (see the module doc) and return its figures.

    Args:
        minutes: length of the run [min of wall time] from the bridge's enabling (the issue: 30).
        task: the twin's task (its instruction is published, its episodes run back to back).
        bundle: policy bundle (default: the shipped ``bundles/move_pill_bottle_slots``).
        sample_s: RSS sampling period [s].
        window_s: latency / command window [s].
        warmup_s: start RSS = the first sample at or after this [s from the start of the run]; default
            min(60 s, 10 % of the run).
        config: params file (default: the shipped one, as ``t3dp up``).
        log_dir: the nodes' logs (default: as ``t3dp up``, a new folder under ``~/.ros/log/t3dp_up``).
        startup_timeout_s: longest wait for a node to become active [s].
    """
    from t3dp_core.tasks import TASKS
    from t3dp_nodes.graph import GraphError, GraphOptions, run_graph

    if not minutes > 0 or not sample_s > 0 or not window_s > 0:
        raise BenchSoakError(f"minutes, sample_s and window_s must be > 0, got {minutes}, {sample_s}, {window_s}")
    if task not in TASKS:
        raise BenchSoakError(f"unknown task {task!r}; choose from {', '.join(TASKS)}")
    run_s = 60.0 * float(minutes)
    warm = default_warmup_s(run_s) if warmup_s is None else float(warmup_s)
    if not 0 <= warm < run_s:
        raise BenchSoakError(f"warmup_s must be in [0, {run_s:g}) s, got {warm}")
    bundle_path = Path(bundle if bundle is not None else SHIPPED_BUNDLE).expanduser()
    if not (bundle_path / "bundle.json").is_file():
        raise BenchSoakError(f"not a bundle folder: {bundle_path} (no bundle.json)")
    profile = use_shm_profile()

    def say(text: str) -> None:
        if progress:
            print(f"bench soak: {text}", file=sys.stderr, flush=True)

    status = StatusCounter()
    sampler = _Sampler()
    probe = _Probe(status)
    stop, started, done = threading.Event(), threading.Event(), threading.Event()
    facts: dict[str, Any] = {"instruction": None, "t_end_mono": None}

    def log(line: str) -> None:  # run_graph's lines (the supervisor's included), in its thread
        t = None if probe.t0_mono is None else time.monotonic() - probe.t0_mono
        sampler.on_line(line, t)
        if line.startswith("instruction: "):
            try:
                facts["instruction"] = ast.literal_eval(line[len("instruction: "):])
            except (ValueError, SyntaxError):
                facts["instruction"] = line[len("instruction: "):]
        if line.startswith("bridge enabled") and not started.is_set():
            probe.start_run()
            status.set_phase("run")
            started.set()
        say(line)

    def monitor() -> None:
        while not started.wait(0.2):
            if done.is_set():
                return
        t0 = probe.t0_mono
        next_t = 0.0
        while True:
            t = time.monotonic() - t0
            rss = sampler.sample(t)
            chunks, cmds = probe.counts()
            say(f"{t:.0f}/{run_s:g} s: {chunks} chunks, {cmds} commands; RSS " +
                ", ".join(f"{n} {v:.0f}" for n, v in rss.items() if v is not None) + " MiB")
            if t >= run_s or done.is_set():
                break
            next_t = min(next_t + sample_s, run_s)
            if done.wait(max(0.0, t0 + next_t - time.monotonic())):
                break
        facts["t_end_mono"] = time.monotonic()
        status.set_phase("shutdown")
        stop.set()

    watcher = threading.Thread(target=monitor, name="bench-soak-monitor", daemon=True)
    watcher.start()
    options = GraphOptions(config=config, bundle=bundle_path, twin=task, episodes=0, duration_s=run_s + 120.0,
                           log_dir=log_dir, startup_timeout_s=startup_timeout_s, echo_node_logs=False)
    say(f"{task} twin, bundle {bundle_path}, {minutes:g} min from the bridge's enabling; sampling every {sample_s:g} s")
    try:
        result = run_graph(options, log=log, stop=stop)
    except GraphError as exc:
        raise BenchSoakError(str(exc)) from None
    finally:
        done.set()
        watcher.join(timeout=10.0)
        time.sleep(0.2)  # the last status lines of the shutdown
        probe.close()
    if not started.is_set():
        raise BenchSoakError(f"the run never started (the bridge was not enabled): {result.stop_reason}; "
                             f"{result.error or ''}; logs {result.log_dir}")
    t0 = probe.t0_mono
    ran_s = (facts["t_end_mono"] or time.monotonic()) - t0
    completed = ran_s >= run_s - 1e-3 and result.stop_reason == "stopped" and result.error is None

    with sampler.lock:
        t_s = list(sampler.t_s)
        rss = {n: list(v) for n, v in sampler.rss_mb.items()}
        pids = {n: list(v) for n, v in sampler.pid.items()}
        deaths = list(sampler.deaths)
    processes = {}
    for name in sorted(rss, key=lambda n: (n == SUPERVISOR, n)):
        p = process_growth(t_s, rss[name], pids[name], warmup_s=warm)
        p["cpu_percent"] = sampler.cpu_percent(p["pid"])
        p["restarted"] = len(p["pids"]) > 1
        processes[name] = p
    worst_name, worst = worst_growth(processes)
    got = probe.snapshot()
    chunk_t, chunk_ms, command_t = got["chunk_t"], got["chunk_ms"], got["command_t"]
    unmapped, before = got["unmapped"], got["before"]
    in_run = [(t, ms) for t, ms in zip(chunk_t, chunk_ms) if t <= min(ran_s, run_s)]
    lat = np.asarray([ms for _, ms in in_run])
    n_cmds = sum(1 for t in command_t if 0 <= t <= min(ran_s, run_s))
    st = status.summary()
    targets, passed = evaluate_targets(rss_growth_pct=worst, errors=st["errors"], process_deaths=len(deaths),
                                       completed=completed)
    episodes = [ep for ep in result.episodes if ep.get("complete")]
    pol = result.policy or {}
    return {
        "minutes": float(minutes),
        "run_s": round(ran_s, 2),
        "completed": completed,
        "stop_reason": result.stop_reason,
        "error": result.error,
        "task": task,
        "bundle": str(bundle_path),
        "instruction": facts["instruction"],
        "sample_s": float(sample_s),
        "warmup_s": round(warm, 2),
        "rss_start": f"first sample at or after {warm:g} s of the run (warm-up: min(60 s, 10 % of the run) unless "
                     f"--warmup-s); end: the last sample",
        "processes": processes,
        "rss_growth_pct": worst,
        "rss_growth_worst_process": worst_name,
        "commands": {"count": n_cmds, "per_s": round(n_cmds / min(ran_s, run_s), 2) if ran_s > 0 else None},
        "status": st,
        "process_deaths": len(deaths),
        "deaths": deaths,
        "restarts": result.restarts,
        "latency": {**latency_stats(lat), "chunks": int(lat.size), "trend_ms": round(trend_ms(lat), 2),
                    "unmapped_chunks": unmapped, "chunks_before_run": before, "window_s": float(window_s),
                    "windows": latency_windows(in_run, command_t, run_s=min(max(ran_s, 1e-3), run_s), window_s=window_s)},
        "policy": {k: pol.get(k) for k in ("chunks", "skipped", "stale", "refused_embeddings", "inference_p50_ms",
                                           "inference_p99_ms", "graph_p50_ms", "graph_p99_ms") if k in pol},
        "episodes": {"completed": len(episodes), "successes": sum(1 for ep in episodes if ep.get("success")),
                     "final_error_m": [ep.get("final_error_m") for ep in episodes]},
        "targets": targets,
        "passed": passed,
        "samples": {"t_s": t_s, "rss_mb": rss, "pid": pids},
        "processes_mode": "a supervised process per node, as t3dp up --twin",
        "fastdds_profile": profile,
        "log_dir": result.log_dir,
        "load_average_1min": round(os.getloadavg()[0], 2),
        "cpu_count": os.cpu_count(),
    }


__all__ = ["BenchSoakError", "SimWallClock", "StatusCounter", "bench_soak", "death_from_line", "default_warmup_s",
           "evaluate_targets", "latency_windows", "pid_from_line", "process_growth", "read_rss_kb", "supervised_node",
           "worst_growth"]
