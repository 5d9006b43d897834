"""The deployment graph, defined once: every topic's name, type, QoS, producers, consumers, frame and units.

Nodes, bag tools, benches, calibration and CLI defaults take topic names from here; :mod:`t3dp_nodes.qos` builds
the rclpy QoS profiles from :class:`Qos`; ``docs/graph.md`` is :func:`graph_markdown` (a test keeps them equal).
ROS-free: plain data.

QoS rules this table follows (DDS request/offer matching):

* a **best-effort subscription** matches reliable and best-effort publishers alike: the camera cloud and the
  joint states are subscribed best effort (realsense-ros publishes its cloud reliable; a driver may publish best
  effort);
* a **transient-local subscription** does not match a volatile publisher, and a reliable one does not match a
  best-effort publisher. Inputs that people and other tools publish (``/t3dp/instruction``, ``/t3dp/estop``:
  ``ros2 topic pub``, rqt, Foxglove, a pedal node) are therefore subscribed several times, once per kind of
  publisher: latched (a late subscriber still gets the last sample), reliable volatile (the tools' default) and,
  for the e-stop, best effort (matches anything). A sample delivered twice is handled idempotently;
* t3dp's own latched outputs (the embedding) are published transient local: a volatile subscriber still
  matches them;
* a subscription that requests a finite **liveliness lease** does not match a publisher offering the default
  (infinite) lease. The lease is therefore only on the ``/t3dp/alive/<node>`` topics, which only t3dp nodes
  publish (never on inputs that tools publish, nor on topics bags replay): each t3dp node offers liveliness
  ``manual_by_topic`` with a :data:`ALIVE_LEASE_MS` lease there and asserts it at :data:`ALIVE_ASSERT_HZ` from
  its executor (steady clock), so a watcher learns of a killed or wedged node within about one lease (measured
  0.4-0.5 s after SIGKILL with a 0.5 s lease). Not ``automatic``: with Fast DDS 2.14 (the Jazzy wheels) an
  automatic writer's liveliness never reaches a reader in the same process (it is lost one lease after the
  last write although the node runs: nodes sharing a process, the graph tests), and an automatic writer cannot
  assert it by hand. A replayed or hand-published ``/t3dp/alive/...`` offers no lease and never matches a
  watcher: it cannot fake a live node.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Reliability = Literal["reliable", "best_effort"]
Durability = Literal["volatile", "transient_local"]
Liveliness = Literal["automatic", "manual_by_topic"]


@dataclass(frozen=True)
class Qos:
    """One QoS profile (keep-last history of ``depth``)."""

    reliability: Reliability
    depth: int
    durability: Durability = "volatile"
    #: Liveliness lease [ms]; None: the DDS default (automatic, infinite lease).
    lease_ms: float | None = None
    #: The liveliness kind with a lease: ``manual_by_topic`` publishers assert it themselves (see the module doc).
    liveliness: Liveliness = "automatic"

    def describe(self) -> str:
        rel = "reliable" if self.reliability == "reliable" else "best effort"
        dur = ", transient local" if self.durability == "transient_local" else ""
        lease = (f", liveliness {self.liveliness.replace('_', ' ')}, lease {self.lease_ms:g} ms"
                 if self.lease_ms is not None else "")
        return f"{rel}{dur}, depth {self.depth}{lease}"


# The profiles, by role.
SENSOR_DATA = Qos("best_effort", 1)
JOINT_STATE_SUB = Qos("best_effort", 20)
DRIVER_STATE = Qos("reliable", 10)
LATCHED = Qos("reliable", 1, "transient_local")
NEWEST = Qos("reliable", 1)
STATUS_QOS = Qos("reliable", 50)
SERIES = Qos("reliable", 10)
OPERATOR_RELIABLE = Qos("reliable", 10)
OPERATOR_BEST_EFFORT = Qos("best_effort", 10)
#: The liveliness lease of the ``/t3dp/alive/<node>`` topics [ms]: a killed node is known within about this long.
ALIVE_LEASE_MS = 500.0
#: How often a node asserts its liveliness [Hz] (a node whose executor stalls for a lease is reported gone).
ALIVE_ASSERT_HZ = 10.0
#: ``/t3dp/alive/<node>``: latched (one message: who publishes), liveliness manual by topic with the lease; the
#: watchers request the same.
ALIVE = Qos("reliable", 1, "transient_local", lease_ms=ALIVE_LEASE_MS, liveliness="manual_by_topic")


@dataclass(frozen=True)
class Topic:
    """One edge of the graph.

    name / type: the ROS name and ``pkg/msg/Name`` type (``pkg/srv/Name`` for the service).
    publish: what the producer offers (t3dp's publisher, or what the external producer is known to offer).
    subscribe: t3dp's subscriptions to it (several: one per kind of publisher it must hear).
    producers / consumers: who writes and who reads it.
    units: frame and units of the payload.
    robot_command: it moves the arm (never replayed from a bag unless asked, never published except by the bridge).
    """

    name: str
    type: str
    publish: Qos | None
    subscribe: tuple[Qos, ...]
    producers: str
    consumers: str
    units: str
    robot_command: bool = False


CLOUD = "/camera/camera/depth/color/points"
JOINT_STATES = "/joint_states_single"
JOINT_COMMANDS = "/joint_ctrl_single"
#: The AgileX launch file remaps the driver's command input here: t3dp never publishes or commands on it.
DRIVER_JOINT_STATES = "/joint_states"
INSTRUCTION = "/t3dp/instruction"
EMBEDDING = "/t3dp/instruction_embedding"
OBSERVATION = "/t3dp/observation"
POINTS = "/t3dp/points"
ACTION_CHUNK = "/t3dp/action_chunk"
STATUS = "/t3dp/status"
ESTOP = "/t3dp/estop"
ENABLE = "/t3dp/enable"
POLICY_LATENCY = "/t3dp/policy_latency_ms"
GRAPH_LATENCY = "/t3dp/graph_latency_ms"
REWARD = "/t3dp/reward"
EPISODE = "/t3dp/episode"
CLOCK = "/clock"
DIAGNOSTICS = "/diagnostics"
#: ``/t3dp/alive/<node>``: each t3dp node's liveliness (:func:`alive_topic`).
ALIVE_PREFIX = "/t3dp/alive/"
#: The t3dp nodes that offer liveliness, and who watches each.
ALIVE_WATCHERS: dict[str, str] = {
    "perception": "policy, bridge",
    "policy": "bridge",
    "language": "policy (optional: its watch_nodes)",
    "bridge": "tools (e.g. `ros2 topic echo`)",
}
ALIVE_NODES: tuple[str, ...] = tuple(ALIVE_WATCHERS)


def alive_topic(node: str) -> str:
    """``/t3dp/alive/<node>`` for one of :data:`ALIVE_NODES` (ValueError names them)."""
    if node not in ALIVE_WATCHERS:
        raise ValueError(f"{node!r} offers no liveliness topic; the nodes that do: {', '.join(ALIVE_NODES)}")
    return ALIVE_PREFIX + node


TOPICS: tuple[Topic, ...] = (
    Topic(CLOUD, "sensor_msgs/msg/PointCloud2", Qos("reliable", 1), (SENSOR_DATA,),
          "camera (realsense-ros) or twin", "perception, viz, calibration",
          "`camera_depth_optical_frame`, m; x y z float32 + rgb at offset 16 (point_step 20)"),
    Topic(JOINT_STATES, "sensor_msgs/msg/JointState", DRIVER_STATE, (JOINT_STATE_SUB,),
          "PiPer driver (piper_ros) or twin", "perception, bridge, calibration",
          "names joint1..joint6 [rad] + gripper [m, opening]; matched by name"),
    Topic(JOINT_COMMANDS, "sensor_msgs/msg/JointState", NEWEST, (NEWEST,),
          "bridge (the only t3dp publisher)", "PiPer driver or twin",
          "joint targets joint1..joint6 [rad] + gripper [m]; never `/joint_states`", robot_command=True),
    Topic(INSTRUCTION, "std_msgs/msg/String", LATCHED, (LATCHED, OPERATOR_RELIABLE),
          "user (any QoS), twin", "language, viz", "one instruction per message"),
    Topic(EMBEDDING, "std_msgs/msg/Float32MultiArray", LATCHED, (LATCHED,),
          "language", "policy", "the condition c_l; layout labels carry the encoder fingerprint and the instruction"),
    Topic(OBSERVATION, "std_msgs/msg/Float32MultiArray", NEWEST, (NEWEST,),
          "perception", "policy", "512 points [m, `base_link`] + the 7 state values + both stamps"),
    Topic(POINTS, "sensor_msgs/msg/PointCloud2", SENSOR_DATA, (SENSOR_DATA,),
          "perception", "viz (and debugging)", "`base_link`, 512 points, m"),
    Topic(ACTION_CHUNK, "trajectory_msgs/msg/JointTrajectory", NEWEST, (NEWEST,),
          "policy", "bridge, viz", "16 points [rad, m], time_from_start k control periods, stamp = observation stamp"),
    Topic(STATUS, "std_msgs/msg/String", STATUS_QOS, (STATUS_QOS,),
          "every node", "user", "`<node>: <level>: <reason>`, once per burst"),
    Topic(ESTOP, "std_msgs/msg/Bool", None, (LATCHED, OPERATOR_RELIABLE, OPERATOR_BEST_EFFORT),
          "user (any QoS)", "bridge", "true stops and latches until released and re-enabled"),
    Topic(ENABLE, "std_srvs/srv/SetBool", None, (), "user", "bridge", "service: true enables, false disables"),
    Topic(POLICY_LATENCY, "std_msgs/msg/Float32", SERIES, (SERIES,),
          "policy", "viz, benches", "wall time of one predict [ms]"),
    Topic(GRAPH_LATENCY, "std_msgs/msg/Float32", SERIES, (SERIES,),
          "policy", "viz, benches", "node clock at publication - the cloud's stamp [ms]"),
    Topic(REWARD, "std_msgs/msg/Float32", SERIES, (), "twin recordings", "bags -> dataset", "dense reward of a control step"),
    Topic(EPISODE, "std_msgs/msg/String", LATCHED, (), "twin recordings", "bags -> dataset", "the episode's metadata (JSON)"),
    Topic(CLOCK, "rosgraph_msgs/msg/Clock", SERIES, (), "twin, `t3dp bag play --clock`", "every node with use_sim_time",
          "sim / bag time"),
    Topic(DIAGNOSTICS, "diagnostic_msgs/msg/DiagnosticArray", SERIES, (SERIES,),
          "every node, 1 Hz", "rqt_robot_monitor, Foxglove, the aggregator",
          "one status `t3dp/<node>`: the worst level reported in the last status period (OK when none) and its reason; "
          "its arrival is the node's heartbeat"),
    *(Topic(alive_topic(node), "std_msgs/msg/String", ALIVE, (ALIVE,), node, watchers,
            "one latched message (the node's name and pid); the DDS liveliness of its publisher says the process lives "
            "(lost within the lease after a kill)") for node, watchers in ALIVE_WATCHERS.items()),
)

BY_NAME: dict[str, Topic] = {t.name: t for t in TOPICS}
#: Topics that move the arm.
ROBOT_COMMAND_TOPICS: frozenset[str] = frozenset(t.name for t in TOPICS if t.robot_command)
#: Message types by topic (the service excluded), e.g. for recording before a publisher is seen.
MESSAGE_TYPES: dict[str, str] = {t.name: t.type for t in TOPICS if "/msg/" in t.type}


def topic(name: str) -> Topic:
    """The graph's entry for ``name`` (KeyError names the known topics)."""
    try:
        return BY_NAME[name]
    except KeyError:
        raise KeyError(f"{name} is not a topic of the t3dp graph ({', '.join(BY_NAME)})") from None


def graph_markdown() -> str:
    """``docs/graph.md``: the table above, for people (kept equal to the file by a test)."""
    lines = [
        "# The deployment graph",
        "",
        "Generated from `t3dp_core/graph.py` (`python -m t3dp_core.graph > docs/graph.md`); a test keeps the two",
        "equal. Frames: `base_link` is the robot base (the calibration's parent frame); clouds arrive in the camera's",
        "optical frame and perception moves them to `base_link`. Time: header stamps from the sensor, `/clock` with",
        "the twin or a replayed bag.",
        "",
        "| topic | type | producers -> consumers | published with | t3dp subscribes with | frame / units |",
        "|---|---|---|---|---|---|",
    ]
    for t in TOPICS:
        pub = t.publish.describe() if t.publish is not None else "any"
        subs = "; ".join(q.describe() for q in t.subscribe) or "-"
        flag = " **(moves the arm)**" if t.robot_command else ""
        lines.append(f"| `{t.name}`{flag} | {t.type} | {t.producers} -> {t.consumers} | {pub} | {subs} | {t.units} |")
    lines += [
        "",
        "QoS rules: a best-effort subscription matches any publisher; a transient-local one matches only",
        "transient-local publishers, a reliable one only reliable publishers. Inputs that people publish",
        "(`/t3dp/instruction`, `/t3dp/estop`) are subscribed once per kind of publisher, so `ros2 topic pub`, rqt,",
        "Foxglove, a pedal node or a latched publisher all reach them; a sample delivered twice is handled",
        "idempotently. `/joint_ctrl_single` moves the arm: only the bridge publishes it, and `t3dp bag play` never",
        "replays it unless asked (`--allow-command`), and not while a driver listens.",
        "",
        f"Liveliness: each t3dp node offers DDS liveliness (manual by topic, lease {ALIVE_LEASE_MS:g} ms, asserted at",
        f"{ALIVE_ASSERT_HZ:g} Hz from its executor) on its own `/t3dp/alive/<node>` topic, and the watchers (the bridge:",
        "policy and perception; the policy: perception, optionally language) request the same: a killed or wedged node",
        "is reported within about one lease (status and `/diagnostics` error naming it; the bridge holds until it is",
        "back and sends a fresh chunk). A subscription with a finite lease does not match a publisher with the default",
        "(infinite) one, so the lease is on no other topic: tools and bag replays keep matching everything else, and a",
        "replayed `/t3dp/alive/...` fakes nothing. (Not automatic liveliness: with Fast DDS 2.14 it never reaches a",
        "reader in the same process, so nodes sharing a process would see each other gone after one lease.)",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(graph_markdown(), end="")
