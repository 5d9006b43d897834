"""One OS process per node for ``t3dp up`` (and ``t3dp bench graph``): spawn, log, watch, restart, stop.

Why processes: in one process perception's preprocessing, the policy's inference and the twin's rendering share
one GIL; measured on the 2-core development machine, camera stamp -> chunk p99 was 256-348 ms in one process
against 85-133 ms with a process per node (``docs/deployment.md``). A dead process is also visible (its exit
code), where a dead thread is not.

Child command (what :meth:`Supervisor.start` runs)::

    python -m t3dp_nodes.supervisor NODE --ros-args [--params-file CONFIG ...] --params-file LOG_DIR/params/NODE.yaml

This module's child entry (:func:`child_main`) calls the node module's own ``main()`` -- the same
:func:`t3dp_nodes.runner.run_node` as ``python -m t3dp_nodes.policy_node`` and the ament launch file -- with
``sys.argv`` set as that command would, after two things a bare ``python -m t3dp_nodes.policy_node`` lacks:

* ``PR_SET_PDEATHSIG`` = SIGTERM (Linux): a child whose supervisor dies, even by SIGKILL, gets SIGTERM and shuts
  down (rclpy turns SIGTERM into a clean shutdown): no orphans;
* an exit hook (:data:`t3dp_nodes.runner.EXIT_HOOKS`) that writes the node's **exit report**, a small JSON file
  (:func:`node_report`: the policy's :meth:`~t3dp_nodes.policy_node.PolicyNode.stats`, the twin's episodes) at
  the path in ``T3DP_NODE_REPORT``. Exit reports, not topics, carry the summary because the policy's counters
  (observations skipped while busy, stale ones, refused embeddings) and the twin's running episode exist only
  inside those processes, and a file written after the executor stopped cannot be lost to DDS discovery or QoS
  at shutdown. The live state the supervisor needs while running (episode ends, chunks, the lifecycle state)
  it reads over ROS.

Why ``subprocess`` and not ``multiprocessing`` (spawn): each child is exactly the command a person or the launch
file runs (a fresh interpreter, nothing inherited from the parent's rclpy / DDS state, nothing pickled), it
gets a session of its own (``start_new_session``: a terminal's Ctrl-C reaches only ``t3dp up``, which stops the
children in order instead of racing them), its stdout/stderr is one pipe per node, and its exit code (``-9``
for SIGKILL) comes straight from the OS.

Logs: every line a child writes (stdout and stderr, rclpy's log lines included) goes to ``LOG_DIR/NODE.log``
(appended over restarts, each start marked with a ``--- t3dp up: ...`` line) and, prefixed ``[NODE]``, to
the supervisor's stderr (``echo``).

Stopping (:meth:`Supervisor.stop`): SIGINT to each child's process group, SIGTERM to those still running after
``sigint_grace_s``, SIGKILL after a further ``sigterm_grace_s``; each escalation is one log line. The whole graph
stops downstream first (:data:`STOP_ORDER`): a node that watches its upstream (the bridge, the policy) is gone
before that upstream leaves, so an orderly stop reports no node gone. (``ros2 launch`` signals every node at
once; there the bridge may log that the policy left while it is itself shutting down.)

Restarts: :class:`RestartBudget` allows ``max_restarts`` deaths of one node within ``window_s``; one more and the
caller gives up (``t3dp up`` stops the graph and exits non-zero).

Standby (``standby=True``, ``t3dp up --standby``): what bounds a restart is a fresh interpreter's imports (rclpy,
torch, transformers: seconds) and the node's own loading (the policy's bundle and its trace), not the node. So
``standby_delay_s`` after a node's process started, a **spare** of it is started with ``--standby``
(``python -m t3dp_nodes.supervisor NODE --standby --ros-args ...``): it imports the node's module, calls the
module's ``standby(ros_args)`` hook where there is one (the policy loads and warms up its bundle there), and waits
on its stdin. When the node dies, :meth:`Supervisor.restart` promotes the spare (one line ``go REPORT_PATH`` on
its stdin: it then runs ``main()`` as a cold child does) and a new spare follows ``standby_delay_s`` later; a
spare that exits on its own is reported once and not replaced (restarts are then cold). A spare also joins the
DDS graph before it waits (:func:`join_graph`): its rclpy context and one hidden node without inputs or outputs
(``_t3dp_standby_<node>_<pid>``, shown by ``ros2 node list -a`` only), so that its DDS participant has been
discovered by the running ones and a promoted node's publishers and subscriptions need only endpoint matching
(milliseconds), not participant discovery (~0.5 s p50, ~1 s worst: ``t3dp bench discovery``). The node itself is
made at promotion, under its own name, in that context. A spare costs its imports' memory (the policy's: torch and
the model, ~0.3-0.5 GB) while it waits.
"""

from __future__ import annotations

import collections
import importlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

#: Node name -> module whose ``main()`` runs it.
NODE_MODULES: dict[str, str] = {
    "perception": "t3dp_nodes.perception_node",
    "language": "t3dp_nodes.language_node",
    "policy": "t3dp_nodes.policy_node",
    "bridge": "t3dp_nodes.bridge_node",
    "twin": "t3dp_nodes.twin_node",
    "viz": "t3dp_nodes.viz_node",
}
#: The order :meth:`Supervisor.stop` stops a graph in, downstream first: the bridge (which reports a policy that
#: leaves) and the viewer, then the policy (which reports perception and language leaving), then those two, then
#: the twin (the clock and the arm). A node in no stage stops last.
STOP_ORDER: tuple[tuple[str, ...], ...] = (("bridge", "viz"), ("policy",), ("language", "perception"), ("twin",))
#: The lifecycle nodes (their main configures + activates them when ``autostart`` is true).
LIFECYCLE_NODES: frozenset[str] = frozenset({"perception", "language", "policy", "bridge"})
#: Environment of a child: where its exit report goes, and the supervisor's pid (for the parent-death check).
REPORT_ENV = "T3DP_NODE_REPORT"
PARENT_ENV = "T3DP_SUPERVISOR_PID"


# ------------------------------------------------------------------------------------------------ reports
def episode_dict(result: Any, *, complete: bool) -> dict[str, Any]:
    """A twin :class:`~t3dp_nodes.twin_node.EpisodeResult` as the summary's JSON."""
    return {"index": result.index, "success": result.success, "final_error_m": result.final_error_m,
            "spec": [round(v, 4) for v in result.spec], "duration_s": result.duration_s,
            "commands": result.commands, "complete": complete}


def node_report(node: Any) -> dict[str, Any]:
    """What ``t3dp up``'s summary needs from ``node`` when it ends: ``policy`` (the policy's stats),
    ``perception`` (clouds throttled and replaced) or ``episodes`` + ``finished`` (the twin: finished episodes and
    the running one, ``complete`` false)."""
    report: dict[str, Any] = {}
    stats = getattr(node, "stats", None)
    if callable(stats):
        report["policy"] = stats()
    clouds = getattr(node, "cloud_stats", None)
    if callable(clouds):
        report["perception"] = clouds()
    if hasattr(node, "results") and hasattr(node, "current_result"):
        node.stop()  # the simulation thread ends first (idempotent; destroy_node calls it again)
        episodes = [episode_dict(r, complete=True) for r in node.results]
        running = node.current_result()
        if running is not None and running.duration_s > 0 and not node.finished:
            episodes.append(episode_dict(running, complete=False))
        report["episodes"] = episodes
        report["finished"] = bool(node.finished)
    return report


def write_json_atomic(path: str | os.PathLike, data: dict[str, Any]) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, default=float))
    os.replace(tmp, path)


def read_report(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


# ------------------------------------------------------------------------------------------------ child side
def _die_with_parent() -> None:
    """SIGTERM when the supervisor dies (Linux ``prctl(PR_SET_PDEATHSIG)``); exit if it is already gone."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    parent = os.environ.get(PARENT_ENV)
    if parent and parent.isdigit() and os.getppid() != int(parent):  # died before the prctl took effect
        sys.exit(1)


#: The flag that makes a child a spare (module doc, "Standby").
STANDBY_FLAG = "--standby"


#: The hidden node a spare holds in the graph until it is promoted (:func:`join_graph`); kept referenced here.
_STANDBY_NODES: list[Any] = []


def join_graph(name: str, args: list[str]) -> str:
    """A spare's rclpy context (``rclpy.init`` with the node's ``--ros-args``, which its ``main()`` then reuses:
    :func:`t3dp_nodes.runner.run_node` initialises only a context that is not) and a hidden node
    ``_t3dp_standby_<name>_<pid>`` without parameter services or rosout, which makes the context's DDS participant
    (module doc, "Standby"). Returns its name; raises what rclpy raises (a params file it cannot parse)."""
    import rclpy

    rclpy.init(args=[sys.argv[0], *args])
    node = rclpy.create_node(f"_t3dp_standby_{name}_{os.getpid()}", start_parameter_services=False,
                             enable_rosout=False)
    _STANDBY_NODES.append(node)
    return node.get_name()


def _wait_for_go(module: Any, name: str, args: list[str]) -> str | None:
    """A spare's life before promotion: the module's ``standby(ros_args)`` hook, :func:`join_graph`, then block on
    stdin for ``go REPORT_PATH``. Returns the report path ('' for none), or None when stdin closed (the supervisor
    stops it)."""
    t0 = time.monotonic()
    hook = getattr(module, "standby", None)
    if callable(hook):
        try:
            hook(args)
        except Exception as exc:  # noqa: BLE001 - the promoted node loads for itself; say why here
            print(f"standby: preparing failed ({exc!r}); the node will load at promotion", flush=True)
    try:
        joined = join_graph(name, args)
    except Exception as exc:  # noqa: BLE001 - the promoted node's main() reports it as a cold start would
        import rclpy

        rclpy.try_shutdown()
        print(f"standby: joining the graph failed ({str(exc).splitlines()[0] if str(exc) else repr(exc)}); "
              "the node will join at promotion", flush=True)
    else:
        print(f"standby: in the graph as {joined}", flush=True)
    print(f"standby ready ({time.monotonic() - t0:.1f} s to prepare)", flush=True)
    line = sys.stdin.readline()
    if not line.startswith("go"):
        return None
    return line[2:].strip()


def child_main(argv: list[str] | None = None) -> int:
    """``python -m t3dp_nodes.supervisor NODE [--standby] [--ros-args ...]``: run NODE's ``main()`` (see the module
    doc); with ``--standby`` only once promoted."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in NODE_MODULES:
        print(f"usage: python -m t3dp_nodes.supervisor {{{','.join(NODE_MODULES)}}} [{STANDBY_FLAG}] [--ros-args ...]",
              file=sys.stderr)
        return 2
    name, args = argv[0], argv[1:]
    standby = bool(args) and args[0] == STANDBY_FLAG
    if standby:
        args = args[1:]
    _die_with_parent()
    try:
        from t3dp_nodes import runner

        module = importlib.import_module(NODE_MODULES[name])
        if standby:
            report = _wait_for_go(module, name, args)
            if report is None:
                return 0
            if report:
                os.environ[REPORT_ENV] = report
            print(f"standby promoted [{time.time():.3f}]", flush=True)  # the ROS log lines' clock
        report_path = os.environ.get(REPORT_ENV)
        if report_path:
            def write_report(node: Any, code: int) -> None:
                report: dict[str, Any] = {"node": name, "pid": os.getpid(), "exit_code": code}
                if node is not None:
                    try:
                        report.update(node_report(node))
                    except Exception as exc:  # noqa: BLE001 - the report says why it is short
                        report["report_error"] = repr(exc)
                write_json_atomic(report_path, report)

            runner.EXIT_HOOKS.append(write_report)
        sys.argv = [str(module.__file__), *args]  # what `python -m t3dp_nodes.<node>_node ...` would see
        return int(module.main() or 0)
    except KeyboardInterrupt:  # Ctrl-C before rclpy took over the signal (imports)
        return 130


# ------------------------------------------------------------------------------------------------ parent side
class RestartBudget:
    """At most ``max_restarts`` deaths within ``window_s`` seconds: :meth:`record` says whether to restart."""

    def __init__(self, max_restarts: int = 3, window_s: float = 60.0) -> None:
        if max_restarts < 0 or window_s <= 0:
            raise ValueError(f"max_restarts must be >= 0 and window_s > 0, got {max_restarts}, {window_s}")
        self.max_restarts, self.window_s = int(max_restarts), float(window_s)
        self._deaths: collections.deque[float] = collections.deque()

    def record(self, now_s: float) -> bool:
        """Count a death at ``now_s`` [s, monotonic]; True when a restart is still allowed."""
        self._deaths.append(now_s)
        while self._deaths and now_s - self._deaths[0] > self.window_s:
            self._deaths.popleft()
        return len(self._deaths) <= self.max_restarts

    @property
    def recent(self) -> int:
        """Deaths counted in the current window."""
        return len(self._deaths)


def describe_exit(code: int | None) -> str:
    """``exit code 1`` / ``exit code -9 (SIGKILL)``."""
    if code is None:
        return "running"
    if code < 0:
        try:
            return f"exit code {code} ({signal.Signals(-code).name})"
        except ValueError:
            pass
    return f"exit code {code}"


@dataclass
class NodeProcess:
    """One supervised node: its current process and where its log and reports go."""

    name: str
    params: dict[str, Any]
    log_path: Path
    params_path: Path
    proc: subprocess.Popen | None = None
    incarnation: int = -1  # 0: the first process, 1: after the first restart, ...
    started_s: float = 0.0  # monotonic
    returncode: int | None = None
    report_paths: list[Path] = field(default_factory=list)
    recent: collections.deque = field(default_factory=lambda: collections.deque(maxlen=200))
    reader: threading.Thread | None = None
    #: The waiting spare (standby) and its log reader; ``spare_failed`` once one exited on its own.
    spare: subprocess.Popen | None = None
    spare_reader: threading.Thread | None = None
    spare_failed: bool = False
    spare_recent: collections.deque = field(default_factory=lambda: collections.deque(maxlen=200))
    #: How the current process started: ``cold`` (a new interpreter) or ``standby`` (a promoted spare).
    started_from: str = "cold"

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.returncode is None


class Supervisor:
    """Starts nodes as child processes (see the module doc), polls them, restarts and stops them.

    Everything but the log readers runs in the caller's thread; start and restart children from one long-lived
    thread (``PR_SET_PDEATHSIG`` fires when the *thread* that forked a child ends).

    Args:
        log_dir: per-node logs (``NODE.log``), parameter files (``params/NODE.yaml``) and exit reports.
        params_files: the params files every child reads first, in order (a later one's values win; none: the
            nodes' defaults).
        log: the supervisor's own lines (started, died, escalations).
        echo: also write each child line, prefixed ``[NODE]``, to stderr.
        env: extra environment of every child (``OMP_NUM_THREADS`` defaults to 1).
        standby: keep a spare of every node, promoted on its death (module doc, "Standby").
        standby_delay_s: a spare starts this long after its node's process did (so it does not compete with the
            bring-up for the CPU) [s].
    """

    def __init__(self, log_dir: str | os.PathLike, *, params_files: Sequence[str | os.PathLike] = (),
                 log: Callable[[str], None] = print, echo: bool = True, env: dict[str, str] | None = None,
                 sigint_grace_s: float = 10.0, sigterm_grace_s: float = 5.0, max_restarts: int = 3,
                 window_s: float = 60.0, standby: bool = False, standby_delay_s: float = 10.0) -> None:
        if standby_delay_s < 0:
            raise ValueError(f"standby_delay_s must be >= 0 [s], got {standby_delay_s}")
        self.standby, self.standby_delay_s = bool(standby), float(standby_delay_s)
        self.log_dir = Path(log_dir)
        (self.log_dir / "params").mkdir(parents=True, exist_ok=True)
        self.params_files = tuple(Path(p) for p in params_files)
        self._log, self.echo = log, echo
        self.env = dict(env or {})
        self.sigint_grace_s, self.sigterm_grace_s = float(sigint_grace_s), float(sigterm_grace_s)
        self.max_restarts, self.window_s = int(max_restarts), float(window_s)
        self.nodes: dict[str, NodeProcess] = {}
        self.budgets: dict[str, RestartBudget] = {}
        self._echo_lock = threading.Lock()

    # -------------------------------------------------------------------------------------- start
    def command(self, node: NodeProcess, *, standby: bool = False) -> list[str]:
        cmd = [sys.executable, "-m", "t3dp_nodes.supervisor", node.name, *([STANDBY_FLAG] if standby else []), "--ros-args"]
        for path in self.params_files:
            cmd += ["--params-file", str(path)]
        return cmd + ["--params-file", str(node.params_path)]

    def start(self, name: str, params: dict[str, Any]) -> NodeProcess:
        """Write ``params`` (they win over the params file) and start the node's first process."""
        import yaml

        if name not in NODE_MODULES:
            raise ValueError(f"unknown node {name!r}; choose from {', '.join(NODE_MODULES)}")
        if name in self.nodes and self.nodes[name].alive:
            raise RuntimeError(f"{name} is already running (pid {self.nodes[name].pid})")
        params_path = self.log_dir / "params" / f"{name}.yaml"
        params_path.write_text(yaml.safe_dump({f"/**/{name}": {"ros__parameters": dict(params)}}, sort_keys=False))
        node = NodeProcess(name=name, params=dict(params), log_path=self.log_dir / f"{name}.log", params_path=params_path)
        self.nodes[name] = node
        self.budgets[name] = RestartBudget(self.max_restarts, self.window_s)
        self._spawn(node)
        return node

    def restart(self, name: str) -> NodeProcess:
        """Start a new process of ``name`` (whose previous one has ended)."""
        node = self.nodes[name]
        if node.alive:
            raise RuntimeError(f"{name} is still running (pid {node.pid})")
        if not self._promote(node):
            self._spawn(node)
        return node

    def _child_env(self, report: Path | None) -> dict[str, str]:
        env = {**os.environ, **self.env, "PYTHONUNBUFFERED": "1", "RCUTILS_LOGGING_BUFFERED_STREAM": "1",
               "RCUTILS_COLORIZED_OUTPUT": "0", PARENT_ENV: str(os.getpid())}
        env.pop(REPORT_ENV, None)
        if report is not None:
            env[REPORT_ENV] = str(report)
        env.setdefault("OMP_NUM_THREADS", "1")
        return env

    def _next_report(self, node: NodeProcess) -> Path:
        node.incarnation += 1
        report = self.log_dir / f"{node.name}.{node.incarnation}.json"
        report.unlink(missing_ok=True)
        node.report_paths.append(report)
        return report

    def _popen(self, cmd: list[str], env: dict[str, str], *, stdin: int) -> subprocess.Popen:
        return subprocess.Popen(cmd, stdin=stdin, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True, text=True, bufsize=1, errors="replace")

    def _spawn(self, node: NodeProcess) -> None:
        report = self._next_report(node)
        cmd = self.command(node)
        with open(node.log_path, "a") as f:
            what = "started" if node.incarnation == 0 else f"restart {node.incarnation}"
            f.write(f"--- t3dp up: {node.name} {what} at {time.strftime('%H:%M:%S')}: {' '.join(cmd)}\n")
        node.proc = self._popen(cmd, self._child_env(report), stdin=subprocess.DEVNULL)
        node.returncode = None
        node.started_s = time.monotonic()
        node.started_from = "cold"
        node.reader = threading.Thread(target=self._read, args=(node, node.proc), name=f"t3dp-up-log-{node.name}",
                                       daemon=True)
        node.reader.start()
        self._log(f"{'started' if node.incarnation == 0 else 'restarted'} {node.name} (pid {node.proc.pid}, "
                  f"log {node.log_path})")

    # -------------------------------------------------------------------------------------- standby
    def _spawn_spare(self, node: NodeProcess) -> None:
        cmd = self.command(node, standby=True)
        node.spare = self._popen(cmd, self._child_env(None), stdin=subprocess.PIPE)
        node.spare_recent = collections.deque(maxlen=200)
        node.spare_reader = threading.Thread(target=self._read, args=(node, node.spare, node.spare_recent),
                                             name=f"t3dp-up-log-{node.name}-standby", daemon=True)
        node.spare_reader.start()
        self._log(f"standby {node.name} (pid {node.spare.pid}) waiting")

    def _promote(self, node: NodeProcess) -> bool:
        """Make ``node``'s spare its process (True), or False when it has no live spare."""
        spare, node.spare = node.spare, None
        if spare is None:
            return False
        if spare.poll() is not None or spare.stdin is None:
            self._spare_gone(node, spare)
            return False
        report = self._next_report(node)
        try:
            spare.stdin.write(f"go {report}\n")
            spare.stdin.flush()
        except (BrokenPipeError, OSError):
            node.incarnation -= 1
            node.report_paths.pop()
            return False
        with open(node.log_path, "a") as f:
            f.write(f"--- t3dp up: {node.name} restart {node.incarnation} at {time.strftime('%H:%M:%S')}: "
                    f"standby pid {spare.pid} promoted\n")
        node.proc, node.reader, node.spare_reader = spare, node.spare_reader, None
        node.recent, node.spare_recent = node.spare_recent, collections.deque(maxlen=200)
        node.returncode = None
        node.started_s = time.monotonic()
        node.started_from = "standby"
        self._log(f"restarted {node.name} (pid {spare.pid}, from standby, log {node.log_path})")
        return True

    def keep_spares(self, now_s: float | None = None) -> None:
        """Start the spares that are due (``standby``: a live node without one, ``standby_delay_s`` after its
        process started) and report spares that exited on their own (once; that node's restarts are then cold)."""
        if not self.standby:
            return
        now = time.monotonic() if now_s is None else now_s
        for node in self.nodes.values():
            if node.spare is not None and node.spare.poll() is not None:
                spare, node.spare = node.spare, None
                self._spare_gone(node, spare)
            if (node.alive and node.spare is None and not node.spare_failed
                    and now - node.started_s >= self.standby_delay_s):
                self._spawn_spare(node)

    def _spare_gone(self, node: NodeProcess, spare: subprocess.Popen) -> None:
        """A spare that exited on its own: one line with its last output; that node's restarts are cold now."""
        if node.spare_reader is not None:
            node.spare_reader.join(timeout=1.0)
            node.spare_reader = None
        lines = "\n".join("    " + t for t in list(node.spare_recent)[-12:]) or "    (nothing)"
        self._log(f"standby {node.name} (pid {spare.pid}) exited on its own ({describe_exit(spare.poll())}); "
                  f"its restarts are cold from now on; last lines:\n{lines}")
        node.spare_failed = True

    def _stop_spares(self) -> None:
        """SIGKILL every spare at once (they hold nothing: no ROS context, no state) and reap them."""
        spares = []
        for node in self.nodes.values():
            spare, node.spare = node.spare, None
            if spare is not None:
                spares.append((node, spare))
                if spare.poll() is None:
                    try:
                        spare.kill()
                    except ProcessLookupError:
                        pass
        for node, spare in spares:
            try:
                spare.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self._log(f"standby {node.name} (pid {spare.pid}) did not exit after SIGKILL")
            if spare.stdin is not None:
                try:
                    spare.stdin.close()
                except OSError:
                    pass
            if node.spare_reader is not None:
                node.spare_reader.join(timeout=2.0)
                node.spare_reader = None

    def _read(self, node: NodeProcess, proc: subprocess.Popen, recent: collections.deque | None = None) -> None:
        """Copy ``proc``'s lines to the node's log, ``recent`` (default the node's) and, with ``echo``, stderr."""
        assert proc.stdout is not None
        recent = node.recent if recent is None else recent
        with open(node.log_path, "a") as f:
            for line in proc.stdout:
                line = line.rstrip("\n")
                f.write(line + "\n")
                f.flush()
                recent.append(line)
                if self.echo:
                    with self._echo_lock:
                        print(f"[{node.name}] {line}", file=sys.stderr, flush=True)

    # -------------------------------------------------------------------------------------- watch
    def poll(self) -> list[NodeProcess]:
        """The nodes whose process ended since the last poll (``returncode`` set)."""
        ended = []
        for node in self.nodes.values():
            if node.proc is not None and node.returncode is None:
                code = node.proc.poll()
                if code is not None:
                    node.returncode = code
                    if node.reader is not None:
                        node.reader.join(timeout=1.0)  # its last lines are in the log
                    ended.append(node)
        return ended

    def may_restart(self, node: NodeProcess, now_s: float | None = None) -> bool:
        """Count ``node``'s death; True while its :class:`RestartBudget` allows another restart."""
        return self.budgets[node.name].record(time.monotonic() if now_s is None else now_s)

    def tail(self, name: str, lines: int = 12) -> str:
        """The last ``lines`` lines ``name`` wrote (its current / last process), indented."""
        node = self.nodes[name]
        text = list(node.recent)[-lines:]
        return "\n".join("    " + t for t in text) if text else "    (nothing)"

    def reports(self, name: str) -> list[dict[str, Any] | None]:
        """The exit report of each of ``name``'s processes, in order (None: it wrote none, e.g. SIGKILL)."""
        node = self.nodes.get(name)
        return [read_report(p) for p in node.report_paths] if node is not None else []

    def pids(self) -> dict[str, int]:
        """Running nodes -> pid."""
        return {n.name: n.pid for n in self.nodes.values() if n.alive and n.pid is not None}

    # -------------------------------------------------------------------------------------- stop
    def _signal(self, node: NodeProcess, sig: int) -> None:
        try:
            os.killpg(node.proc.pid, sig)  # the child leads its own session / process group
        except (ProcessLookupError, PermissionError):
            try:
                node.proc.send_signal(sig)
            except ProcessLookupError:
                pass

    def _wait(self, nodes: list[NodeProcess], timeout_s: float) -> list[NodeProcess]:
        end = time.monotonic() + timeout_s
        while True:
            self.poll()
            left = [n for n in nodes if n.returncode is None]
            if not left or time.monotonic() >= end:
                return left
            time.sleep(0.05)

    def stop(self, names: list[str] | None = None) -> dict[str, int | None]:
        """Stop the running nodes (all, or ``names``): SIGINT, SIGTERM after the grace period, then SIGKILL.
        All of them stop downstream first, in the stages of :data:`STOP_ORDER` (each stage gone before the
        next is signalled), so no node sees its upstream leave and reports it gone. Returns node -> exit code."""
        if names is not None:
            nodes = [self.nodes[n] for n in names if n in self.nodes]
            self._stop_group(nodes)
            return {n.name: n.returncode for n in nodes}
        self._stop_spares()
        staged = [n for stage in STOP_ORDER for n in stage]
        stages = [list(stage) for stage in STOP_ORDER] + [[n for n in self.nodes if n not in staged]]
        for stage in stages:
            self._stop_group([self.nodes[n] for n in stage if n in self.nodes])
        return {n.name: n.returncode for n in self.nodes.values()}

    def _stop_group(self, nodes: list[NodeProcess]) -> None:
        """SIGINT ``nodes`` at once, then escalate for those still running (the class doc)."""
        running = [n for n in nodes if n.alive]
        for node in running:
            self._signal(node, signal.SIGINT)
        left = self._wait(running, self.sigint_grace_s)
        if left:
            self._log(f"{', '.join(n.name for n in left)} still running {self.sigint_grace_s:g} s after SIGINT: SIGTERM")
            for node in left:
                self._signal(node, signal.SIGTERM)
            left = self._wait(left, self.sigterm_grace_s)
        if left:
            self._log(f"{', '.join(n.name for n in left)} still running {self.sigterm_grace_s:g} s after SIGTERM: SIGKILL")
            for node in left:
                self._signal(node, signal.SIGKILL)
            self._wait(left, 10.0)
        for node in nodes:
            if node.reader is not None:
                node.reader.join(timeout=2.0)


# ------------------------------------------------------------------------------------------------ ROS side
class LifecycleWatch:
    """The lifecycle state of nodes in other processes (``/<node>/get_state``, lifecycle_msgs/srv/GetState),
    asked without blocking: :meth:`state` sends a request when none is pending and returns the last answer. A
    request unanswered after ``retry_s`` is sent again (one sent before a restarted server's reader matched is
    lost, as is one the dead process's server still in the graph was sent). The ``node`` that owns the clients
    must be spun by an executor. ``retry_s`` bounds how late a restarted node is seen active: at 1 s every
    standby restart was reported ~0.8 s after its first chunk."""

    def __init__(self, node: Any, *, retry_s: float = 0.2) -> None:
        self._node = node
        self.retry_s = float(retry_s)
        self._clients: dict[str, Any] = {}
        self._pending: dict[str, tuple[Any, float]] = {}  # name -> (future, monotonic time sent)
        self._states: dict[str, str] = {}

    def state(self, name: str) -> str | None:
        """``'unconfigured'``, ``'inactive'``, ``'active'``, ... or None (no answer yet)."""
        from lifecycle_msgs.srv import GetState

        client = self._clients.get(name)
        if client is None:
            client = self._clients[name] = self._node.create_client(GetState, f"/{name}/get_state")
        future, sent = self._pending.pop(name, (None, 0.0))
        now = time.monotonic()
        if future is not None and future.done():
            try:
                self._states[name] = future.result().current_state.label
            except Exception:  # noqa: BLE001 - ask again
                pass
            future = None
        elif future is not None and now - sent > self.retry_s:
            future.cancel()
            remove = getattr(client, "remove_pending_request", None)
            if remove is not None:
                remove(future)
            future = None
        if future is None and client.service_is_ready():
            future, sent = client.call_async(GetState.Request()), now
        if future is not None:
            self._pending[name] = (future, sent)
        return self._states.get(name)

    def forget(self, name: str) -> None:
        """Drop the last answer about ``name`` (its process died): the next one comes from its next process."""
        self._states.pop(name, None)
        future, _ = self._pending.pop(name, (None, 0.0))
        if future is not None:
            future.cancel()


__all__ = ["LIFECYCLE_NODES", "NODE_MODULES", "STANDBY_FLAG", "STOP_ORDER", "LifecycleWatch", "NodeProcess", "RestartBudget", "Supervisor",
           "child_main", "describe_exit", "episode_dict", "node_report"]

if __name__ == "__main__":
    sys.exit(child_main())
