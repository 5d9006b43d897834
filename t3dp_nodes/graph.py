"""Bring-up of the whole deployment graph in one process (``t3dp up``).

    result = run_graph(GraphOptions(config="config/params.yaml", twin="reach", bundle="runs/reach/bundle",
                                    duration_s=10.0))
    print(result.summary_lines())

Nodes (one rclpy context, one executor, single-threaded unless ``num_threads`` > 1:
:func:`t3dp_nodes.runner.make_executor`): ``perception``, ``language`` (skipped for a ``none``-variant
bundle), ``policy``, ``bridge``, and optionally ``twin`` (:mod:`t3dp_nodes.twin_node`) and ``viz``
(:mod:`t3dp_nodes.viz_node`). Parameters come from the params file (``config/params.yaml``: one
``/**/<node>:`` section per node) with these overrides, which win over the file:

* ``policy.bundle`` = ``bundle`` when given; ``language.text_encoder`` = the policy's bundle folder (so the
  embedding carries the bundle's fingerprint) and ``language.task`` = the twin's task, else the bundle's task;
* with a twin: ``use_sim_time`` true on every node but the twin (the twin publishes ``/clock``), ``twin.task``,
  ``twin.instruction`` = ``instruction`` and ``twin.episodes``;
* ``viz.rrd`` = ``rrd``.

Transport: ``FASTRTPS_DEFAULT_PROFILES_FILE`` is set to ``config/fastdds_shm.xml`` (64 MiB shared-memory
segment for 640x480 clouds) unless already set, before the context is created.

Order: every lifecycle node is configured, then activated (a failure stops the bring-up with the node's name);
then ``instruction`` (or, with a twin and no instruction, the twin target's instruction) is published on
``/t3dp/instruction`` (reliable, transient local); then, **only when running against the twin** (or with
``enable_bridge``), the bridge is enabled through ``/t3dp/enable``. On the real robot the bridge stays disabled
until the operator calls ``/t3dp/enable`` (``ros2 service call /t3dp/enable std_srvs/srv/SetBool "{data: true}"``).

The graph runs until ``duration_s`` of wall time after bring-up (0: no limit), until the twin finished its episodes, or until
Ctrl-C / an external shutdown; :class:`GraphResult` then holds the per-episode final error and success and the
policy's latency figures.
"""

from __future__ import annotations

from t3dp_core import graph

import json
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from t3dp_core.paths import PARAMS_FILE as DEFAULT_PARAMS_FILE
from t3dp_nodes.transport import use_shm_profile
from t3dp_nodes.runner import make_executor


class GraphError(RuntimeError):
    """The graph could not be brought up (bad options, a node failed to configure or activate)."""


@dataclass(frozen=True, kw_only=True)
class GraphOptions:
    """What ``t3dp up`` takes (see the module doc).

    config: params file (``/**/<node>:`` sections); None = node defaults only.
    bundle: policy bundle folder; None = the params file's ``policy.bundle``.
    twin: task of the twin to run (None: real sensors / driver).
    instruction: published on ``/t3dp/instruction`` (and the twin's target when given).
    duration_s: wall-time limit of the run after bring-up [s]; 0 = none.
    episodes: twin episodes (None: the params file's ``twin.episodes``).
    rrd: Rerun recording file (starts the viz node).
    bag: record the graph's topics into this new bag.
    enable_bridge: enable the bridge after activation; None = only with the twin.
    num_threads: executor threads (1: SingleThreadedExecutor; the nodes' long work runs in their worker threads).
    overrides: extra per-node parameter overrides ``{node: {name: value}}`` (win over everything above).
    """

    config: str | Path | None = DEFAULT_PARAMS_FILE
    bundle: str | Path | None = None
    twin: str | None = None
    instruction: str | None = None
    duration_s: float = 0.0
    episodes: int | None = None
    rrd: str | Path | None = None
    bag: str | Path | None = None
    #: Topics the bag records (None: all of bag_tools.GRAPH_TOPICS, the raw 640x480 cloud included: ~60 MB/s).
    bag_topics: tuple[str, ...] | None = None
    enable_bridge: bool | None = None
    num_threads: int = 1
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)


@dataclass
class GraphResult:
    """Outcome of :func:`run_graph`: twin episodes (finished ones; plus the running one when stopped early,
    marked ``complete`` false), policy statistics (:meth:`PolicyNode.stats`), bridge commands seen, wall time."""

    episodes: list[dict[str, Any]]
    policy: dict[str, Any]
    commands: int
    wall_s: float
    stop_reason: str
    bridge_enabled: bool
    bag_counts: dict[str, int] | None = None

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
        if self.bag_counts is not None:
            lines.append("bag: " + json.dumps(self.bag_counts))
        return lines

    def to_dict(self) -> dict[str, Any]:
        return {"episodes": self.episodes, "policy": self.policy, "commands": self.commands, "wall_s": self.wall_s,
                "stop_reason": self.stop_reason, "bridge_enabled": self.bridge_enabled, "bag_counts": self.bag_counts}


def _bundle_meta(path: str | Path) -> dict[str, Any]:
    meta_path = Path(path).expanduser() / "bundle.json"
    if not meta_path.is_file():
        raise GraphError(f"not a bundle folder: {path} (no bundle.json)")
    return json.loads(meta_path.read_text())


def _episode_dict(result: Any, *, complete: bool) -> dict[str, Any]:
    return {"index": result.index, "success": result.success, "final_error_m": result.final_error_m,
            "spec": [round(v, 4) for v in result.spec], "duration_s": result.duration_s,
            "commands": result.commands, "complete": complete}


def run_graph(options: GraphOptions, *, log: Callable[[str], None] = print,
              stop: threading.Event | None = None) -> GraphResult:
    """Bring the graph up, run it, take it down (see the module doc). ``stop`` ends the run when set."""
    use_shm_profile()
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    from std_srvs.srv import SetBool

    from t3dp_core.tasks import TASKS, get_task
    from t3dp_nodes import qos
    from t3dp_nodes.bag_tools import GRAPH_TOPICS, BagRecorder
    from t3dp_nodes.bridge_node import BridgeNode
    from t3dp_nodes.language_node import LanguageNode
    from t3dp_nodes.perception_node import PerceptionNode
    from t3dp_nodes.policy_node import PolicyNode

    if options.duration_s < 0:
        raise GraphError(f"duration_s must be >= 0 [s], got {options.duration_s}")
    if options.twin is not None and options.twin not in TASKS:
        raise GraphError(f"unknown twin task {options.twin!r}; choose from {', '.join(TASKS)}")
    config = Path(options.config) if options.config is not None else None
    if config is not None and not config.is_file():
        raise GraphError(f"params file not found: {config}")
    sim = options.twin is not None
    enable = options.enable_bridge if options.enable_bridge is not None else sim

    def params(node: str, base: dict[str, Any]) -> list:
        merged = {**base, **options.overrides.get(node, {})}
        if sim and node != "twin":
            merged.setdefault("use_sim_time", True)
        return [Parameter(k, value=v) for k, v in merged.items()]

    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=["--ros-args", "--params-file", str(config)] if config is not None else None)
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
        task = options.twin or (meta.get("task") if meta.get("task") in TASKS else None)
        language = None
        if meta.get("variant") != "none":
            lang_over: dict[str, Any] = {"text_encoder": str(bundle_path)}
            if task is not None:
                lang_over["task"] = task
            language = LanguageNode(context=ctx, parameter_overrides=params("language", lang_over))
            nodes.append(language)
        bridge = BridgeNode(context=ctx, parameter_overrides=params("bridge", {}))
        nodes.append(bridge)
        if sim:
            from t3dp_nodes.twin_node import TwinNode

            twin_over: dict[str, Any] = {"task": options.twin}
            if options.instruction:
                twin_over["instruction"] = options.instruction
            if options.episodes is not None:
                twin_over["episodes"] = int(options.episodes)
            twin = TwinNode(context=ctx, parameter_overrides=params("twin", {**twin_over, "autostart": False}))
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
        spin_error: list[BaseException] = []

        def spin() -> None:
            try:
                executor.spin()
            except ExternalShutdownException:
                pass
            except BaseException as exc:  # noqa: BLE001 - reported by the main thread
                spin_error.append(exc)

        spin_thread = threading.Thread(target=spin, name="t3dp-up-executor", daemon=True)
        spin_thread.start()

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
        if enable:
            client = helper.create_client(SetBool, graph.ENABLE)
            if not client.wait_for_service(timeout_sec=5.0):
                raise GraphError("the bridge's /t3dp/enable service did not appear")
            future = client.call_async(SetBool.Request(data=True))
            deadline = time.monotonic() + 5.0
            while not future.done() and time.monotonic() < deadline:
                time.sleep(0.01)
            if not future.done() or not future.result().success:
                why = future.result().message if future.done() else "no response"
                raise GraphError(f"enabling the bridge failed: {why}")
            enabled = True
            log("bridge enabled (twin)" if sim else "bridge enabled")
        else:
            log("bridge disabled: enable it with ros2 service call /t3dp/enable std_srvs/srv/SetBool '{data: true}'")

        try:
            while True:
                if spin_error:
                    raise GraphError(f"executor failed: {spin_error[0]!r}")
                if not ctx.ok():
                    stop_reason = "external shutdown"
                    break
                if stop is not None and stop.is_set():
                    stop_reason = "stopped"
                    break
                if options.duration_s and time.monotonic() - t_run >= options.duration_s:
                    stop_reason = f"duration {options.duration_s:g} s"
                    break
                if twin is not None and twin.finished:
                    stop_reason = "twin episodes done"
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
            episodes = [_episode_dict(r, complete=True) for r in twin.results]
            running = twin.current_result()
            if running is not None and running.duration_s > 0 and not twin.finished:
                episodes.append(_episode_dict(running, complete=False))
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
                       bag_counts=bag_counts)


__all__ = ["DEFAULT_PARAMS_FILE", "GraphError", "GraphOptions", "GraphResult", "run_graph"]
