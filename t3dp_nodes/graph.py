"""Bring-up of the whole deployment graph (``t3dp up``): one OS process per node, supervised.

    result = run_graph(GraphOptions(config="config/params.yaml", twin="reach", bundle="runs/reach/bundle",
                                    duration_s=10.0))
    print(result.summary_lines())

Nodes: ``perception``, ``language`` (skipped for a ``none``-variant bundle), ``policy``, ``bridge``, and
optionally ``twin`` (:mod:`t3dp_nodes.twin_node`) and ``viz`` (:mod:`t3dp_nodes.viz_node`). Parameters come from
the params file (``config/params.yaml``: one ``/**/<node>:`` section per node) with these overrides, which win
over the file:

* ``policy.bundle`` = ``bundle`` when given; ``language.text_encoder`` = the policy's bundle folder (so the
  embedding carries the bundle's fingerprint) and ``language.task`` = the twin's task, else the bundle's task;
* with a twin: ``use_sim_time`` true on every node but the twin (the twin publishes ``/clock``), ``twin.task``,
  ``twin.instruction`` = ``instruction``, ``twin.spec`` = ``target`` and ``twin.episodes``; the twin's target is
  checked before any node starts, and an instruction a template-only bundle cannot read is refused then too;
* ``viz.rrd`` = ``rrd``;
* ``overrides`` (``{node: {name: value}}``) win over all of the above.

Processes (the default)
    Each node is its own process, started by :class:`t3dp_nodes.supervisor.Supervisor` as
    ``python -m t3dp_nodes.supervisor NODE --ros-args --params-file CONFIG --params-file LOG_DIR/params/NODE.yaml``
    (the node module's own ``main()``; the second file holds the overrides above, plus ``autostart: true``, so each
    child's main configures and activates it, also after a restart). This process keeps one small rclpy node
    (``t3dp_up``) that publishes the instruction, calls ``/t3dp/enable``, counts bridge commands, records the
    bag and watches the graph. Logs: ``LOG_DIR/NODE.log`` per node (default ``LOG_DIR``: a new folder under
    ``$ROS_LOG_DIR`` or ``~/.ros/log``, ``t3dp_up/<date>-<time>-*``), each line also on stderr prefixed
    ``[NODE]``. The summary comes from each child's exit report (``LOG_DIR/NODE.<n>.json``: the policy's
    statistics, the twin's episodes; :mod:`t3dp_nodes.supervisor` says why files rather than topics).

    Order: perception, policy, language, bridge (and viz) start together; each lifecycle node must reach
    ``active`` (asked over ``/<node>/get_state``) within ``startup_timeout_s``, else -- or when one exits first
    -- the bring-up stops every child and raises :class:`GraphError` naming the node, its exit code and the last
    lines of its log. Then the instruction is published, the twin starts (``--duration`` counts from its first
    ``/clock``) and, **only when running against the twin** (or with ``enable_bridge``), the bridge is enabled
    through ``/t3dp/enable``. On the real robot the bridge stays disabled until the operator calls
    ``/t3dp/enable`` (``ros2 service call /t3dp/enable std_srvs/srv/SetBool "{data: true}"``).

    Supervision: a node whose process ends while the graph runs (crash, kill -9) is reported at once (one line:
    the node, its exit code) and restarted -- at most ``max_restarts`` times within ``restart_window_s``; one more
    death and the graph is stopped and :attr:`GraphResult.error` says why (``t3dp up`` exits 1). The restarted
    node is configured and activated by its own main; its time back in the loop (from the death to its first
    output: a chunk for the policy, an observation for perception, an embedding for the language node, a
    command for an enabled bridge, ``/clock`` for the twin) is logged and kept in :attr:`GraphResult.restarts`.
    A restarted bridge is re-enabled only against the twin: on the robot it stays **disabled** (one log line
    says so) until the operator enables it again.

    Stopping (duration, the twin's episodes done, Ctrl-C / SIGTERM, ``stop``): SIGINT to every child, SIGTERM to
    those still running after ``stop_grace_s``, SIGKILL 5 s later.

``single_process`` (``t3dp up --single-process``, for debugging in one interpreter): every node in this
process, one rclpy context and executor (single-threaded unless ``num_threads`` > 1:
:func:`t3dp_nodes.runner.make_executor`), with the same order, overrides and summary, and no supervision.

Transport: ``FASTRTPS_DEFAULT_PROFILES_FILE`` is set to ``config/fastdds_shm.xml`` (64 MiB shared-memory
segment for 640x480 clouds) unless already set, before any context is created (the children inherit it).

The graph runs until ``duration_s`` of wall time after bring-up (0: no limit), until the twin finished its
episodes, or until Ctrl-C / an external shutdown; :class:`GraphResult` then holds the per-episode final error
and success and the policy's latency figures.
"""

from __future__ import annotations

from t3dp_core import graph

import json
import os
import re
import signal
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from t3dp_core.paths import PARAMS_FILE as DEFAULT_PARAMS_FILE
from t3dp_core.runtime import NODE, tune_allocator
from t3dp_nodes.transport import use_shm_profile
from t3dp_nodes.runner import make_executor


class GraphError(RuntimeError):
    """The graph could not be brought up (bad options, a node failed to configure, activate or start)."""


@dataclass(frozen=True, kw_only=True)
class GraphOptions:
    """What ``t3dp up`` takes (see the module doc).

    config: params file (``/**/<node>:`` sections), or several layered in order, a later file's value winning
        (as ``ros2 launch`` layers several ``parameters``): the shipped file, then an overlay of differences such
        as ``config/demo.yaml``; None = node defaults only.
    bundle: policy bundle folder; None = the params file's ``policy.bundle`` (with the twin and none named there: the
        shipped bundle when it was trained on the twin's task).
    twin: task of the twin to run (None: real sensors / driver).
    instruction: published on ``/t3dp/instruction`` (and the twin's target when given, unless ``target`` is).
    target: the twin's episode target ``"x,y"`` (placements) or ``"x,y,z"`` (reach) [m, base_link]; None: the one
        ``instruction`` asks for, which the twin parses in the task's template or one of its phrasings (an
        instruction in any other wording, which a ``slots`` bundle may take, needs ``target``).
    duration_s: wall-time limit of the run after bring-up [s]; 0 = none.
    episodes: twin episodes (None: the params file's ``twin.episodes``).
    rrd: Rerun recording file (starts the viz node).
    bag: record the graph's topics into this new bag.
    enable_bridge: enable the bridge after activation; None = only with the twin.
    num_threads: executor threads of the single process (1: SingleThreadedExecutor); each child process runs
        its node's own executor.
    overrides: extra per-node parameter overrides ``{node: {name: value}}`` (win over everything above).
    single_process: every node in this process (debugging) instead of a process per node.
    log_dir: per-node logs, parameter files and exit reports (None: a new folder under ``~/.ros/log/t3dp_up``).
    max_restarts / restart_window_s: a node that dies is restarted at most this often within this window [s].
    standby: a spare process per node waits, imports done and (policy) bundle loaded, and replaces a node that dies.
    startup_timeout_s: longest wait for a node to become active (model loading on a loaded machine) [s].
    stop_grace_s: SIGINT -> SIGTERM wait when stopping the children [s] (then SIGKILL after 5 s more).
    echo_node_logs: copy every child's log lines to stderr, prefixed ``[NODE]``.
    """

    config: str | Path | Sequence[str | Path] | None = DEFAULT_PARAMS_FILE
    bundle: str | Path | None = None
    twin: str | None = None
    instruction: str | None = None
    target: str | None = None
    duration_s: float = 0.0
    episodes: int | None = None
    rrd: str | Path | None = None
    bag: str | Path | None = None
    #: Topics the bag records (None: all of bag_tools.GRAPH_TOPICS, the raw 640x480 cloud included: ~60 MB/s).
    bag_topics: tuple[str, ...] | None = None
    enable_bridge: bool | None = None
    num_threads: int = 1
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    single_process: bool = False
    log_dir: str | Path | None = None
    max_restarts: int = 3
    restart_window_s: float = 60.0
    #: Keep a spare process of every node, promoted when the node dies (:mod:`t3dp_nodes.supervisor`, "Standby").
    standby: bool = False
    #: A spare starts this long after its node's process [s] (not during the bring-up).
    standby_delay_s: float = 10.0
    startup_timeout_s: float = 180.0
    stop_grace_s: float = 10.0
    echo_node_logs: bool = True


@dataclass
class GraphResult:
    """Outcome of :func:`run_graph`: twin episodes (finished ones; plus the running one when stopped early,
    marked ``complete`` false), policy statistics (:meth:`PolicyNode.stats`), bridge commands seen, wall time;
    with processes also the restarts (node, exit code, seconds from the death to active and back in the loop),
    ``error`` (why the supervisor gave up; None) and the log folder."""

    episodes: list[dict[str, Any]]
    policy: dict[str, Any]
    commands: int
    wall_s: float
    stop_reason: str
    bridge_enabled: bool
    bag_counts: dict[str, int] | None = None
    restarts: list[dict[str, Any]] = field(default_factory=list)
    error: str | None = None
    mode: str = "processes"
    log_dir: str | None = None

    def summary_lines(self, *, first_episode: int = 1) -> list[str]:
        """Printable summary; episodes are numbered from ``first_episode`` (a caller running several graphs)."""
        lines = []
        for ep in self.episodes:
            tag = "" if ep["complete"] else " (stopped early)"
            lines.append(f"episode {ep['index'] + first_episode}: {'success' if ep['success'] else 'failure'}, final error "
                         f"{ep['final_error_m']:.4f} m, target {ep['spec']} m, {ep['duration_s']:g} s sim{tag}")
        p = self.policy

        def ms(v: Any) -> str:
            return "n/a" if v is None else f"{v:.1f} ms"

        lines.append(
            f"policy: {p.get('chunks', 0)} chunks, {p.get('skipped', 0)} observations skipped while busy, "
            f"{p.get('stale', 0)} stale, {p.get('refused_embeddings', 0)} embeddings refused; inference p50 "
            f"{ms(p.get('inference_p50_ms'))} / p99 {ms(p.get('inference_p99_ms'))}; camera stamp -> chunk p50 "
            f"{ms(p.get('graph_p50_ms'))} / p99 {ms(p.get('graph_p99_ms'))}"
        )
        lines.append(f"bridge: {'enabled' if self.bridge_enabled else 'disabled'}, {self.commands} commands; "
                     f"stopped after {self.wall_s:.1f} s ({self.stop_reason})")
        for r in self.restarts:
            back = "not back before the end" if r.get("back_s") is None else f"back in the loop after {r['back_s']:.1f} s"
            active = "" if r.get("active_s") is None else f", active after {r['active_s']:.1f} s"
            lines.append(f"restart: {r['node']} ({r['exit']}) {back}{active}" + (", from standby" if r.get("from") == "standby" else ""))
        if self.bag_counts is not None:
            lines.append("bag: " + json.dumps(self.bag_counts))
        if self.error:
            lines.append(f"error: {self.error.splitlines()[0]}")
        return lines

    def to_dict(self) -> dict[str, Any]:
        return {"episodes": self.episodes, "policy": self.policy, "commands": self.commands, "wall_s": self.wall_s,
                "stop_reason": self.stop_reason, "bridge_enabled": self.bridge_enabled, "bag_counts": self.bag_counts,
                "restarts": self.restarts, "error": self.error, "mode": self.mode, "log_dir": self.log_dir}


def _bundle_meta(path: str | Path) -> dict[str, Any]:
    meta_path = Path(path).expanduser() / "bundle.json"
    if not meta_path.is_file():
        raise GraphError(f"policy: not a bundle folder: {path} (no bundle.json)")
    try:
        return json.loads(meta_path.read_text())
    except ValueError as exc:
        raise GraphError(f"policy: {meta_path}: not valid JSON ({exc})") from None


def _language_overrides(options: GraphOptions, meta: dict[str, Any], bundle: str) -> dict[str, Any] | None:
    """The language node's overrides for ``bundle`` (its text side, and the task that parses instructions: the
    twin's, else the bundle's when it names a known task); None when the bundle's variant reads no language."""
    from t3dp_core.tasks import TASKS

    if meta.get("variant") == "none":
        return None
    task = options.twin or (meta.get("task") if meta.get("task") in TASKS else None)
    return {"text_encoder": bundle, **({"task": task} if task is not None else {})}


def _twin_overrides(options: GraphOptions) -> dict[str, Any]:
    """The twin node's overrides from ``--twin``, ``--instruction``, ``--target`` and ``--episodes``."""
    over: dict[str, Any] = {"task": options.twin}
    if options.instruction:
        over["instruction"] = options.instruction
    if options.target:
        over["spec"] = options.target
    if options.episodes is not None:
        over["episodes"] = int(options.episodes)
    return over


def params_files(config: str | Path | Sequence[str | Path] | None) -> tuple[Path, ...]:
    """``GraphOptions.config`` as the tuple of params files it names, in layering order (later wins)."""
    if config is None:
        return ()
    return (Path(config),) if isinstance(config, (str, Path)) else tuple(Path(c) for c in config)


def _check(options: GraphOptions) -> tuple[tuple[Path, ...], bool, bool]:
    """(params files, with the twin, enable the bridge) after checking the options."""
    from t3dp_core.tasks import TASKS

    if options.duration_s < 0:
        raise GraphError(f"duration_s must be >= 0 [s], got {options.duration_s}")
    if options.twin is not None and options.twin not in TASKS:
        raise GraphError(f"unknown twin task {options.twin!r}; choose from {', '.join(TASKS)}")
    if options.target and options.twin is None:
        raise GraphError("a target is the twin's episode target: it needs a twin (t3dp up --twin TASK --target X,Y[,Z])")
    config = params_files(options.config)
    for path in config:
        if not path.is_file():
            raise GraphError(f"params file not found: {path}")
    sim = options.twin is not None
    return config, sim, options.enable_bridge if options.enable_bridge is not None else sim


def _twin_target(options: GraphOptions, meta: dict[str, Any], *, with_language: bool,
                 log: Callable[[str], None]) -> np.ndarray:
    """The twin's episode target [m, base_link], checked before any node starts (the twin would refuse it at
    configure, the language node an instruction the bundle does not read): GraphError naming the fix. Warns when
    the instruction asks for another place than a target given beside it."""
    from t3dp_core.models.variants import VARIANTS
    from t3dp_core.tasks import InstructionError, get_task
    from t3dp_nodes.language_node import LanguageLogic

    task = get_task(options.twin)
    values = {**file_params(options.config, "twin"), **_twin_overrides(options), **options.overrides.get("twin", {})}
    target, instruction = str(values.get("spec") or ""), str(values.get("instruction") or "")
    try:
        spec = task.resolve_target(spec=target, instruction=instruction)
    except InstructionError as exc:
        raise GraphError(f"twin: {exc}" + ("" if target else "; with t3dp up: --target X,Y[,Z]")) from None
    text = LanguageLogic.normalise(options.instruction or "")  # the text as the language node will check it
    variant = VARIANTS.get(str(meta.get("variant")))
    if text and with_language and variant is not None and not variant.reads_wording:
        try:
            task.parse_instruction(text)
        except InstructionError as exc:
            raise GraphError(f"language: {exc} (a {variant.name!r} bundle reads the template only; a 'slots' "
                             "bundle reads other wordings)") from None
    if text and target:
        try:
            asked = task.parse_instruction(text, accept="phrasings")
        except InstructionError:
            asked = None  # a wording the twin does not parse: the target is the only statement of the place
        if asked is not None and not np.allclose(asked, spec, atol=5e-3):
            log(f"warning: the instruction asks for {np.round(asked, 3).tolist()} m, the twin's target is "
                f"{np.round(spec, 3).tolist()} m: the episode is judged against the target")
    return spec


def file_params(config: str | Path | Sequence[str | Path] | None, node: str) -> dict[str, Any]:
    """``node``'s parameters in the params file, or files layered in order (sections ``/**``, ``/**/<node>``,
    ``<node>``, ``/<node>``)."""
    import yaml

    merged: dict[str, Any] = {}
    for path in params_files(config):
        try:
            doc = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise GraphError(f"params file {path} is not valid YAML: {exc}") from None
        for key in ("/**", "**", f"/**/{node}", node, f"/{node}"):
            section = doc.get(key) if isinstance(doc, dict) else None
            if isinstance(section, dict) and isinstance(section.get("ros__parameters"), dict):
                merged.update(section["ros__parameters"])
    return merged


def run_graph(options: GraphOptions, *, log: Callable[[str], None] = print,
              stop: threading.Event | None = None) -> GraphResult:
    """Bring the graph up, run it, take it down (see the module doc). ``stop`` ends the run when set."""
    options = _with_default_bundle(options, log=log)
    if options.single_process:
        return _run_single_process(options, log=log, stop=stop)
    return _run_processes(options, log=log, stop=stop)


def _with_default_bundle(options: GraphOptions, *, log: Callable[[str], None]) -> GraphOptions:
    """With the twin and no bundle named anywhere (``--bundle``, an override, the params file): the shipped bundle
    when it was trained on the twin's task (said in one line); otherwise ``options`` unchanged (the bring-up
    then refuses with "no bundle")."""
    from dataclasses import replace

    from t3dp_core.paths import SHIPPED_BUNDLE

    if options.twin is None or options.bundle or options.overrides.get("policy", {}).get("bundle"):
        return options
    config = [p for p in params_files(options.config) if p.is_file()]
    if file_params(config, "policy").get("bundle"):
        return options
    try:
        shipped_task = _bundle_meta(SHIPPED_BUNDLE).get("task")
    except GraphError:  # an install without the shipped bundle: the bring-up refuses with "no bundle"
        return options
    if shipped_task != options.twin:
        return options
    log(f"no bundle named: the shipped one for {options.twin} ({SHIPPED_BUNDLE})")
    return replace(options, bundle=str(SHIPPED_BUNDLE))


# ------------------------------------------------------------------------------------------------ processes
_EPISODE_LINE = re.compile(
    r"^twin: info: episode (?P<k>\d+)(?:/(?P<n>\d+))? done: (?P<ok>success|failure), final error (?P<err>\S+) m "
    r"\(\S+, target \[(?P<spec>[^\]]*)\] m, (?P<dur>\S+) s sim, (?P<cmds>\d+) commands\)")


def episode_from_status(line: str) -> tuple[dict[str, Any], bool] | None:
    """(episode dict, last episode?) of the twin's ``episode k/n done: ...`` status line; None for other lines."""
    m = _EPISODE_LINE.match(line)
    if m is None:
        return None
    k = int(m["k"])
    spec = [round(float(v), 4) for v in m["spec"].split(",") if v.strip()]
    ep = {"index": k - 1, "success": m["ok"] == "success", "final_error_m": float(m["err"]), "spec": spec,
          "duration_s": float(m["dur"]), "commands": int(m["cmds"]), "complete": True}
    return ep, m["n"] is not None and k >= int(m["n"])


def _default_log_dir() -> Path:
    base = Path(os.environ["ROS_LOG_DIR"]) if os.environ.get("ROS_LOG_DIR") else \
        Path(os.environ.get("ROS_HOME") or "~/.ros").expanduser() / "log"
    root = base / "t3dp_up"
    root.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=time.strftime("%Y%m%d-%H%M%S-"), dir=root))


def _spin_in_thread(executor: Any) -> tuple[threading.Thread, list[BaseException]]:
    """Spin ``executor`` in a daemon thread; an exception it raises (other than the context's shutdown) lands in
    the returned list, for the main thread to report."""
    from rclpy.executors import ExternalShutdownException

    errors: list[BaseException] = []

    def spin() -> None:
        try:
            executor.spin()
        except ExternalShutdownException:
            pass
        except BaseException as exc:  # noqa: BLE001 - reported by the main thread
            errors.append(exc)

    thread = threading.Thread(target=spin, name="t3dp-up-executor", daemon=True)
    thread.start()
    return thread, errors


def _enable_bridge(request: Callable[[], Any] | None, *, timeout_s: float, sim: bool, log: Callable[[str], None]) -> bool:
    """Call ``/t3dp/enable`` through ``request`` (a function returning the call's future) and wait up to
    ``timeout_s`` for success (GraphError otherwise); None: leave the bridge disabled and say how to enable it."""
    if request is None:
        log("bridge disabled: enable it with ros2 service call /t3dp/enable std_srvs/srv/SetBool '{data: true}'")
        return False
    future = request()
    deadline = time.monotonic() + timeout_s
    while not future.done() and time.monotonic() < deadline:
        time.sleep(0.01)
    if not future.done() or not future.result().success:
        why = future.result().message if future.done() else "no response"
        raise GraphError(f"enabling the bridge failed: {why}")
    log("bridge enabled (twin)" if sim else "bridge enabled")
    return True


def _stop_reason(spin_error: list[BaseException], ctx: Any, stop: threading.Event | None, *, duration_s: float,
                 t_run: float, twin_finished: bool, signalled: str | None = None) -> str | None:
    """Why the running graph should stop now, or None (GraphError when the executor thread failed): a signal, an
    external shutdown, ``stop``, ``--duration`` since ``t_run`` (monotonic), or the twin's episodes done."""
    if spin_error:
        raise GraphError(f"executor failed: {spin_error[0]!r}")
    if signalled is not None:
        return signalled
    if not ctx.ok():
        return "external shutdown"
    if stop is not None and stop.is_set():
        return "stopped"
    if duration_s and time.monotonic() - t_run >= duration_s:
        return f"duration {duration_s:g} s"
    if twin_finished:
        return "twin episodes done"
    return None


class _Stopped(Exception):
    """``stop`` was set (or the context shut down) during the bring-up."""


class _Watch:
    """What the supervisor hears from the graph (callbacks in the executor thread, read by the main loop)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.last: dict[str, float] = {}  # what -> monotonic time of the last message
        self.counts: dict[str, int] = {}
        self.episodes: list[tuple[int, dict[str, Any]]] = []  # (twin process, episode) from the status lines
        self.twin_process = 0
        self.twin_finished = False
        self.policy_ms: list[float] = []
        self.graph_ms: list[float] = []

    def seen(self, what: str) -> Callable[[Any], None]:
        def cb(_msg: Any) -> None:
            now = time.monotonic()
            with self.lock:
                self.last[what] = now
                self.counts[what] = self.counts.get(what, 0) + 1
        return cb

    def since(self, what: str, t: float) -> bool:
        with self.lock:
            return self.last.get(what, -1.0) > t

    def count(self, what: str) -> int:
        with self.lock:
            return self.counts.get(what, 0)

    def on_status(self, msg: Any) -> None:
        parsed = episode_from_status(msg.data)
        if parsed is not None:
            with self.lock:
                self.episodes.append((self.twin_process, parsed[0]))
                self.twin_finished = self.twin_finished or parsed[1]

    def series(self, into: list[float]) -> Callable[[Any], None]:
        def cb(msg: Any) -> None:
            with self.lock:
                into.append(float(msg.data))
        return cb


#: What shows a restarted node is back in the loop: its first output after its death.
_BACK = {"policy": ("chunk", "first chunk"), "perception": ("observation", "first observation"),
         "language": ("embedding", "first embedding"), "twin": ("clock", "first /clock")}


def _policy_summary(reports: list[dict[str, Any] | None], watch: _Watch) -> dict[str, Any]:
    """The policy's figures: its one process's stats; over restarts the counters summed over the exit reports
    and the latency percentiles from ``/t3dp/policy_latency_ms`` / ``/t3dp/graph_latency_ms`` (every process);
    from the topics alone when no report came back."""
    stats = [r["policy"] for r in reports if r and r.get("policy")]
    if len(reports) == 1 and len(stats) == 1:
        return stats[0]
    out: dict[str, Any] = {}
    for s in stats:
        for k, v in s.items():
            if isinstance(v, int) and not isinstance(v, bool):
                out[k] = out.get(k, 0) + v
    with watch.lock:
        pol, gra = list(watch.policy_ms), list(watch.graph_ms)
    if len(stats) < len(reports):  # a process wrote no report (killed): count chunks on the topic
        out["chunks"] = max(out.get("chunks", 0), watch.count("chunk"))
    for key, values in (("inference", pol), ("graph", gra)):
        out[f"{key}_p50_ms"] = float(np.percentile(values, 50)) if values else None
        out[f"{key}_p99_ms"] = float(np.percentile(values, 99)) if values else None
    out["processes"] = len(reports)
    return out


def _run_processes(options: GraphOptions, *, log: Callable[[str], None],
                   stop: threading.Event | None) -> GraphResult:
    """The default: a process per node under a :class:`~t3dp_nodes.supervisor.Supervisor` (module doc)."""
    use_shm_profile()
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float32, Float32MultiArray, String
    from std_srvs.srv import SetBool
    from trajectory_msgs.msg import JointTrajectory

    from t3dp_core.tasks import get_task
    from t3dp_nodes import qos
    from t3dp_nodes.bag_tools import GRAPH_TOPICS, BagRecorder
    from t3dp_nodes.supervisor import LIFECYCLE_NODES, NODE_MODULES, LifecycleWatch, Supervisor, describe_exit

    config, sim, enable = _check(options)
    if options.max_restarts < 0 or options.restart_window_s <= 0 or options.startup_timeout_s <= 0:
        raise GraphError("max_restarts must be >= 0, restart_window_s and startup_timeout_s > 0")
    in_file = {n: file_params(config, n) for n in NODE_MODULES}

    def node_params(name: str, base: dict[str, Any]) -> dict[str, Any]:
        merged = {**base, **options.overrides.get(name, {})}
        if sim and name != "twin":
            merged.setdefault("use_sim_time", True)
        if name in LIFECYCLE_NODES or name == "twin":
            merged["autostart"] = True  # each child's main configures + activates it (twin: starts stepping)
        return {k: str(v) if isinstance(v, Path) else v for k, v in merged.items()}

    bundle = options.overrides.get("policy", {}).get("bundle") or options.bundle or in_file["policy"].get("bundle")
    if not bundle:
        raise GraphError("no bundle: pass --bundle or set policy.bundle in the params file")
    meta = _bundle_meta(bundle)
    bundle = str(Path(bundle).expanduser().resolve())
    params: dict[str, dict[str, Any]] = {"perception": node_params("perception", {}),
                                         "policy": node_params("policy", {"bundle": bundle})}
    lang = _language_overrides(options, meta, bundle)
    with_language = lang is not None
    if with_language:
        params["language"] = node_params("language", lang)
    params["bridge"] = node_params("bridge", {})
    if options.rrd is not None:
        params["viz"] = node_params("viz", {"rrd": str(Path(options.rrd).expanduser().resolve())})
    text = options.instruction
    if sim:
        params["twin"] = node_params("twin", _twin_overrides(options))
        spec = _twin_target(options, meta, with_language=with_language, log=log)
        if text is None and with_language:
            text = get_task(options.twin).format_instruction(spec)
    period = float(meta.get("control_period_s", 0.1))
    bridge_hz = float({**in_file["bridge"], **params["bridge"]}.get("control_rate_hz", 10.0))
    if abs(bridge_hz * period - 1.0) > 0.05:
        log(f"warning: bridge control_rate_hz {bridge_hz:g} does not match the bundle's control period "
            f"{period:g} s: every chunk will be rejected")
    log_dir = Path(options.log_dir) if options.log_dir is not None else _default_log_dir()
    log_dir.mkdir(parents=True, exist_ok=True)

    ctx = rclpy.Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    helper = rclpy.create_node("t3dp_up", context=ctx)
    executor = make_executor(1, context=ctx)
    executor.add_node(helper)
    spin_thread, spin_error = _spin_in_thread(executor)
    watch = _Watch()
    helper.create_subscription(JointState, graph.JOINT_COMMANDS, watch.seen("command"), qos.JOINT_COMMAND, raw=True)
    helper.create_subscription(JointTrajectory, graph.ACTION_CHUNK, watch.seen("chunk"), qos.ACTION_CHUNK, raw=True)
    helper.create_subscription(Float32MultiArray, graph.OBSERVATION, watch.seen("observation"), qos.OBSERVATION, raw=True)
    helper.create_subscription(Float32MultiArray, graph.EMBEDDING, watch.seen("embedding"), qos.LATCHED, raw=True)
    helper.create_subscription(Clock, graph.CLOCK, watch.seen("clock"), qos.SERIES, raw=True)
    helper.create_subscription(String, graph.STATUS, watch.on_status, qos.STATUS)
    helper.create_subscription(Float32, graph.POLICY_LATENCY, watch.series(watch.policy_ms), qos.SERIES)
    helper.create_subscription(Float32, graph.GRAPH_LATENCY, watch.series(watch.graph_ms), qos.SERIES)
    lifecycle = LifecycleWatch(helper)
    enable_client = helper.create_client(SetBool, graph.ENABLE)
    sup = Supervisor(log_dir, params_files=config, log=log, echo=options.echo_node_logs,
                     sigint_grace_s=options.stop_grace_s, max_restarts=options.max_restarts,
                     window_s=options.restart_window_s, standby=options.standby, standby_delay_s=options.standby_delay_s)
    recorder = None
    t_start = time.monotonic()
    stop_reason = "finished"
    enabled = False
    error: str | None = None
    restarts: list[dict[str, Any]] = []

    def died(name: str) -> GraphError:
        node = sup.nodes[name]
        return GraphError(f"{name} failed to come up ({describe_exit(node.returncode)}); last lines of its log "
                          f"{node.log_path}:\n{sup.tail(name)}")

    def is_up(name: str) -> bool:
        if name in LIFECYCLE_NODES:
            return lifecycle.state(name) == "active"
        if name == "twin":
            return watch.since("clock", sup.nodes[name].started_s)
        return any(n == name for n, _ in helper.get_node_names_and_namespaces())

    def wait_up(names: list[str]) -> None:
        deadline = time.monotonic() + options.startup_timeout_s
        while True:
            for node in sup.poll():
                raise died(node.name)
            if spin_error:
                raise GraphError(f"executor failed: {spin_error[0]!r}")
            if signalled:
                raise KeyboardInterrupt  # Ctrl-C during the bring-up: t3dp: interrupted (after the children stopped)
            if (stop is not None and stop.is_set()) or not ctx.ok():
                raise _Stopped
            pending = [n for n in names if not is_up(n)]
            if not pending:
                return
            if time.monotonic() > deadline:
                raise GraphError("; ".join(
                    f"{n} did not come up within {options.startup_timeout_s:g} s (lifecycle state: "
                    f"{lifecycle.state(n) if n in LIFECYCLE_NODES else 'n/a'}); last lines of its log "
                    f"{sup.nodes[n].log_path}:\n{sup.tail(n)}" for n in pending))
            time.sleep(0.1)

    def request_enable() -> Any:
        if not enable_client.wait_for_service(timeout_sec=10.0):
            raise GraphError("the bridge's /t3dp/enable service did not appear")
        return enable_client.call_async(SetBool.Request(data=True))

    pending: dict[str, dict[str, Any]] = {}  # restarted nodes not back in the loop yet
    # Ctrl-C / SIGTERM stop the graph in order (the children have sessions of their own: the terminal's SIGINT
    # reaches only this process); restored in the finally below.
    signalled: list[str] = []
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        def on_signal(signum: int, _frame: Any) -> None:
            signalled.append("interrupted" if signum == signal.SIGINT else "terminated")

        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
    try:
        log(f"logs: {log_dir}")
        first = [n for n in ("perception", "policy", "language", "bridge", "viz") if n in params]
        for name in first:
            sup.start(name, params[name])
        wait_up(first)
        log(f"graph up: {', '.join(first)} active ({time.monotonic() - t_start:.1f} s)")
        if text and with_language:
            pub = helper.create_publisher(String, graph.INSTRUCTION, qos.LATCHED)
            pub.publish(String(data=text))
            log(f"instruction: {text!r}")
        if sim:
            sup.start("twin", params["twin"])
            wait_up(["twin"])
        if options.bag is not None:
            topics = list(options.bag_topics) if options.bag_topics is not None else list(GRAPH_TOPICS)
            recorder = BagRecorder(helper, options.bag, topics=topics, discovery_timeout_s=0.0)
        t_run = time.monotonic()  # --duration counts from here (bring-up excluded)
        enabled = _enable_bridge(request_enable if enable else None, timeout_s=10.0, sim=sim, log=log)

        while True:
            now = time.monotonic()
            for node in sup.poll():
                name, code = node.name, node.returncode
                lifecycle.forget(name)
                if name == "twin":
                    with watch.lock:
                        watch.twin_process += 1
                allowed = sup.may_restart(node, now)
                budget = f"at most {options.max_restarts} per {options.restart_window_s:g} s"
                if not allowed:
                    error = (f"{name} died {sup.budgets[name].recent} times within {options.restart_window_s:g} s "
                             f"({describe_exit(code)}; {budget}); last lines of its log {node.log_path}:\n{sup.tail(name)}")
                    log(f"{name} died ({describe_exit(code)}) after {now - node.started_s:.1f} s: giving up "
                        f"({sup.budgets[name].recent} deaths within {options.restart_window_s:g} s)")
                    break
                log(f"{name} died ({describe_exit(code)}) after {now - node.started_s:.1f} s: restarting it "
                    f"(restart {node.incarnation + 1}; {budget})")
                sup.restart(name)
                if name in pending:  # died again before it was back: one entry per death
                    restarts.append(pending.pop(name))
                pending[name] = {"node": name, "exit": describe_exit(code), "exit_code": code, "died_s": now,
                                 "active_s": None, "back_s": None, "enable": None, "from": sup.nodes[name].started_from}
            if error is not None:
                stop_reason = "gave up"
                break
            sup.keep_spares(now)
            for name, rec in list(pending.items()):
                t0 = rec["died_s"]
                if name in LIFECYCLE_NODES and rec["active_s"] is None and lifecycle.state(name) == "active":
                    rec["active_s"] = round(time.monotonic() - t0, 2)
                    log(f"{name} active again {rec['active_s']:.1f} s after it died")
                    if name == "bridge":
                        if sim and enabled:
                            rec["enable"] = request_enable()
                        elif not sim:  # the robot: never re-enabled by t3dp up (safety)
                            enabled = False
                            log("bridge restarted: it stays DISABLED (re-enabled automatically only against the twin); "
                                "enable it with ros2 service call /t3dp/enable std_srvs/srv/SetBool '{data: true}'")
                if name == "bridge":
                    fut = rec["enable"]
                    if rec["active_s"] is not None and fut is None:
                        back, what = True, "active (disabled)"
                    elif fut is not None and fut.done():
                        ok = fut.result() is not None and fut.result().success
                        if not ok:
                            enabled = False
                            log(f"bridge restarted but re-enabling it failed: {fut.result().message if fut.result() else 'no answer'}")
                            back, what = True, "active (enabling failed)"
                        else:
                            back, what = watch.since("command", t0), "first command"
                    else:
                        back, what = False, ""
                elif name in _BACK:
                    key, what = _BACK[name]
                    back = watch.since(key, t0) and (name not in LIFECYCLE_NODES or rec["active_s"] is not None)
                else:
                    back, what = is_up(name), "node discovered"
                if back:
                    rec["back_s"] = round(time.monotonic() - t0, 2)
                    rec["back_on"] = what
                    log(f"{name} back in the loop {rec['back_s']:.1f} s after it died ({what})")
                    rec.pop("enable", None)
                    restarts.append(pending.pop(name))
            why = _stop_reason(spin_error, ctx, stop, duration_s=options.duration_s, t_run=t_run,
                               twin_finished=sim and watch.twin_finished, signalled=signalled[0] if signalled else None)
            if why is not None:
                stop_reason = why
                break
            time.sleep(0.05)
    except _Stopped:
        stop_reason = "stopped" if ctx.ok() else "external shutdown"
    finally:
        for rec in pending.values():
            rec.pop("enable", None)
            restarts.append(rec)
        sup.stop()
        bag_counts = None
        if recorder is not None:
            recorder.close()
            bag_counts = dict(recorder.counts)
        executor.shutdown(timeout_sec=5.0)
        spin_thread.join(timeout=5.0)
        helper.destroy_node()
        rclpy.try_shutdown(context=ctx)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    for rec in restarts:
        rec.pop("died_s", None)
    episodes: list[dict[str, Any]] = []
    if sim:
        with watch.lock:
            heard = list(watch.episodes)
        for k, report in enumerate(sup.reports("twin")):
            if report is not None and "episodes" in report:
                episodes += report["episodes"]
            else:  # no exit report (killed): the episodes its status lines announced
                episodes += [ep for proc, ep in heard if proc == k]
        for i, ep in enumerate(episodes):
            ep["index"] = i
    commands = watch.count("command")
    return GraphResult(episodes=episodes, policy=_policy_summary(sup.reports("policy"), watch), commands=commands,
                       wall_s=round(time.monotonic() - t_start, 3), stop_reason=stop_reason, bridge_enabled=enabled,
                       bag_counts=bag_counts, restarts=restarts, error=error, mode="processes", log_dir=str(log_dir))


# ------------------------------------------------------------------------------------------------ one process
def _run_single_process(options: GraphOptions, *, log: Callable[[str], None],
                        stop: threading.Event | None) -> GraphResult:
    """``--single-process``: every node in this process, one rclpy context + executor (debugging)."""
    use_shm_profile()
    tune_allocator(NODE)  # run_node's thresholds (not its periodic release: this mode is for debugging)
    import rclpy
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    from std_srvs.srv import SetBool

    from t3dp_core.tasks import get_task
    from t3dp_nodes.supervisor import episode_dict
    from t3dp_nodes import qos
    from t3dp_nodes.bag_tools import GRAPH_TOPICS, BagRecorder
    from t3dp_nodes.bridge_node import BridgeNode
    from t3dp_nodes.language_node import LanguageNode
    from t3dp_nodes.perception_node import PerceptionNode
    from t3dp_nodes.policy_node import PolicyNode

    config, sim, enable = _check(options)

    def params(node: str, base: dict[str, Any]) -> list:
        merged = {**base, **options.overrides.get(node, {})}
        if sim and node != "twin":
            merged.setdefault("use_sim_time", True)
        return [Parameter(k, value=v) for k, v in merged.items()]

    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=["--ros-args", *(a for p in config for a in ("--params-file", str(p)))] if config else None)
    nodes: list = []
    executor = make_executor(options.num_threads, context=ctx)
    spin_thread: threading.Thread | None = None
    recorder = None
    twin = viz = None
    t_start = time.monotonic()
    stop_reason = "finished"
    enabled = False
    commands = [0]
    policy = None
    try:
        perception = PerceptionNode(context=ctx, parameter_overrides=params("perception", {}))
        policy = PolicyNode(context=ctx, parameter_overrides=params(
            "policy", {"bundle": str(options.bundle)} if options.bundle is not None else {}))
        nodes += [perception, policy]
        bundle_path = policy.get_parameter("bundle").value
        if not bundle_path:
            raise GraphError("no bundle: pass --bundle or set policy.bundle in the params file")
        meta = _bundle_meta(bundle_path)
        lang_over = _language_overrides(options, meta, str(bundle_path))
        if sim:
            _twin_target(options, meta, with_language=lang_over is not None, log=log)
        language = None
        if lang_over is not None:
            language = LanguageNode(context=ctx, parameter_overrides=params("language", lang_over))
            nodes.append(language)
        bridge = BridgeNode(context=ctx, parameter_overrides=params("bridge", {}))
        nodes.append(bridge)
        if sim:
            from t3dp_nodes.twin_node import TwinNode

            twin = TwinNode(context=ctx, parameter_overrides=params("twin", {**_twin_overrides(options), "autostart": False}))
            nodes.append(twin)
        if options.rrd is not None:
            from t3dp_nodes.viz_node import VizNode

            viz = VizNode(context=ctx, parameter_overrides=params("viz", {"rrd": str(options.rrd)}))
            nodes.append(viz)
        helper = rclpy.create_node("t3dp_up", context=ctx)
        nodes.append(helper)

        for node in (perception, policy, language, bridge):
            if node is None:
                continue
            if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                raise GraphError(f"{node.get_name()} failed to configure (see its log line above)")
        for node in (perception, policy, language, bridge):
            if node is None:
                continue
            if node.trigger_activate() != TransitionCallbackReturn.SUCCESS:
                raise GraphError(f"{node.get_name()} failed to activate")
        period = float(policy.bundle.control_period_s)
        bridge_hz = float(bridge.get_parameter("control_rate_hz").value)
        if abs(bridge_hz * period - 1.0) > 0.05:
            log(f"warning: bridge control_rate_hz {bridge_hz:g} does not match the bundle's control period "
                f"{period:g} s: every chunk will be rejected")

        helper.create_subscription(JointState, bridge.get_parameter("command_topic").value,
                                   lambda m: commands.__setitem__(0, commands[0] + 1), qos.JOINT_COMMAND)
        if options.bag is not None:
            topics = list(options.bag_topics) if options.bag_topics is not None else list(GRAPH_TOPICS)
            recorder = BagRecorder(helper, options.bag, topics=topics, discovery_timeout_s=0.0)

        for node in nodes:
            executor.add_node(node)
        spin_thread, spin_error = _spin_in_thread(executor)

        text = options.instruction
        if text is None and twin is not None and language is not None:
            text = get_task(options.twin).format_instruction(twin.spec)
        if text and language is not None:
            pub = helper.create_publisher(String, graph.INSTRUCTION, qos.LATCHED)
            pub.publish(String(data=text))
            log(f"instruction: {text!r}")
        t_run = time.monotonic()  # --duration counts from here (bring-up excluded)
        if twin is not None:
            twin.start()
        def request_enable() -> Any:
            client = helper.create_client(SetBool, graph.ENABLE)
            if not client.wait_for_service(timeout_sec=5.0):
                raise GraphError("the bridge's /t3dp/enable service did not appear")
            return client.call_async(SetBool.Request(data=True))

        enabled = _enable_bridge(request_enable if enable else None, timeout_s=5.0, sim=sim, log=log)

        try:
            while True:
                why = _stop_reason(spin_error, ctx, stop, duration_s=options.duration_s, t_run=t_run,
                                   twin_finished=twin is not None and twin.finished)
                if why is not None:
                    stop_reason = why
                    break
                time.sleep(0.05)
        except KeyboardInterrupt:
            stop_reason = "interrupted"
    finally:
        executor.shutdown(timeout_sec=5.0)
        if spin_thread is not None:
            spin_thread.join(timeout=5.0)
        episodes: list[dict[str, Any]] = []
        if twin is not None:
            twin.stop()
            episodes = [episode_dict(r, complete=True) for r in twin.results]
            running = twin.current_result()
            if running is not None and running.duration_s > 0 and not twin.finished:
                episodes.append(episode_dict(running, complete=False))
        policy_stats = policy.stats() if policy is not None else {}
        bag_counts = None
        if recorder is not None:
            recorder.close()
            bag_counts = dict(recorder.counts)
        for node in reversed(nodes):
            try:
                node.destroy_node()
            except Exception as exc:  # noqa: BLE001 - keep tearing down the others
                log(f"warning: destroying {node.get_name()} failed: {exc}")
        rclpy.try_shutdown(context=ctx)
    return GraphResult(episodes=episodes, policy=policy_stats, commands=commands[0],
                       wall_s=round(time.monotonic() - t_start, 3), stop_reason=stop_reason, bridge_enabled=enabled,
                       bag_counts=bag_counts, mode="single-process")


__all__ = ["DEFAULT_PARAMS_FILE", "GraphError", "GraphOptions", "GraphResult", "file_params", "params_files", "run_graph"]
