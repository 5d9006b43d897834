"""rclpy QoS profiles of the t3dp graph, built from :mod:`t3dp_core.graph` (where each topic's QoS is defined once).

Every node takes its profiles from here so that publishers and subscribers of one topic always agree; the rules
(best-effort subscriptions for sensors, operator inputs subscribed once per kind of publisher) are in
:mod:`t3dp_core.graph` and ``docs/graph.md``.
"""

from __future__ import annotations

from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy

from t3dp_core import graph


def profile(spec: graph.Qos) -> QoSProfile:
    """The rclpy profile of a :class:`t3dp_core.graph.Qos` (a finite liveliness lease with its kind)."""
    lease = {} if spec.lease_ms is None else {
        "liveliness": LivelinessPolicy.MANUAL_BY_TOPIC if spec.liveliness == "manual_by_topic" else LivelinessPolicy.AUTOMATIC,
        "liveliness_lease_duration": Duration(nanoseconds=int(round(spec.lease_ms * 1e6)))}
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=spec.depth,
        reliability=ReliabilityPolicy.RELIABLE if spec.reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if spec.durability == "transient_local" else DurabilityPolicy.VOLATILE,
        **lease,
    )


def publisher(topic: str) -> QoSProfile:
    """What t3dp publishes ``topic`` with (the graph's ``publish``)."""
    spec = graph.topic(topic).publish
    if spec is None:
        raise KeyError(f"t3dp does not publish {topic}")
    return profile(spec)


def subscriptions(topic: str) -> tuple[QoSProfile, ...]:
    """t3dp's subscriptions to ``topic`` (one per kind of publisher it must hear)."""
    return tuple(profile(q) for q in graph.topic(topic).subscribe)


#: Camera clouds and ``/t3dp/points``: best effort, newest only.
SENSOR_DATA: QoSProfile = profile(graph.SENSOR_DATA)
#: ``/joint_states_single`` subscriptions (the driver publishes at 200 Hz; bursts are not dropped at depth 20).
JOINT_STATES: QoSProfile = profile(graph.JOINT_STATE_SUB)
#: What a driver (and the twin) publishes its joint states with.
DRIVER_STATE: QoSProfile = profile(graph.DRIVER_STATE)
#: Reliable + transient local, depth 1: the last sample reaches late subscribers.
LATCHED: QoSProfile = profile(graph.LATCHED)
#: ``/t3dp/action_chunk``: reliable, only the newest chunk matters.
ACTION_CHUNK: QoSProfile = publisher(graph.ACTION_CHUNK)
#: ``/joint_ctrl_single``: what the AgileX driver subscribes with (reliable, depth 1).
JOINT_COMMAND: QoSProfile = publisher(graph.JOINT_COMMANDS)
#: ``/t3dp/observation`` (perception -> policy): reliable, newest only.
OBSERVATION: QoSProfile = publisher(graph.OBSERVATION)
#: ``/t3dp/status``: reliable with room for a burst of reasons.
STATUS: QoSProfile = publisher(graph.STATUS)
#: Latency series and ``/clock``.
SERIES: QoSProfile = profile(graph.SERIES)
#: ``/t3dp/alive/<node>``: latched, liveliness manual by topic with the graph's lease (publisher and watchers alike).
ALIVE: QoSProfile = profile(graph.ALIVE)
#: ``/t3dp/estop``: from any publisher, latched ones included (a bridge started after the press still sees it).
ESTOP_SUBSCRIPTIONS: tuple[QoSProfile, ...] = subscriptions(graph.ESTOP)
#: ``/t3dp/instruction``: latched publishers and default-QoS ones.
INSTRUCTION_SUBSCRIPTIONS: tuple[QoSProfile, ...] = subscriptions(graph.INSTRUCTION)

__all__ = ["ACTION_CHUNK", "ALIVE", "DRIVER_STATE", "ESTOP_SUBSCRIPTIONS", "INSTRUCTION_SUBSCRIPTIONS", "JOINT_COMMAND", "JOINT_STATES",
           "LATCHED", "OBSERVATION", "SENSOR_DATA", "SERIES", "STATUS", "profile", "publisher", "subscriptions"]
