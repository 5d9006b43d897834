"""Playing bags into a live rclpy graph and recording a live graph into bags, without rosbag2.

    player = BagPlayer(node, "bags/pill_000", rate=1.0, clock=True)
    stats = player.play()                 # blocks; publishes at the recorded timing
    with BagRecorder(node, "out_bag", topics=[graph.ACTION_CHUNK]) as rec:
        executor.spin_once(...)            # messages are written as they arrive

    t3dp bag play BAG [--rate R] [--loop | --loops N] [--clock] [--restamp] [--topics T ...]
    t3dp bag record OUT --topics T ... [--duration S]

Playing
    Messages are read with rosbags (``Stores.ROS2_JAZZY``) and published **as the recorded CDR bytes**
    (``Publisher.publish(bytes)`` -> ``rmw_publish_serialized_message``; verified: a subscriber receives the
    same message it would from a typed publish), so nothing is deserialised on the way. Timing: message i goes
    out at ``start + (t_i - t_0) / rate`` on the wall clock (``t`` = the bag's log time [ns]).

    ``--clock``: ``/clock`` (rosgraph_msgs/Clock) carries the bag time (or, with ``--restamp``, the shifted
    time) before every message and every ``1 / clock_hz`` s in between; run the graph with ``use_sim_time``.

    ``--restamp``: every message whose first field is a ``std_msgs/Header`` gets its stamp mapped onto the
    wall clock, ``stamp' = start + (stamp - t_0) / rate`` (patched in place in the CDR bytes by
    :func:`t3dp_nodes.codecs.restamp_cdr`: ``sec`` int32 at byte 4, ``nanosec`` uint32 at byte 8, after the
    4-byte encapsulation header), so that nodes on the system clock see fresh data whose relative timing is
    preserved. Each loop continues the time line (it never goes backwards).

    Robot commands: topics of :data:`t3dp_core.bags.topics.ROBOT_COMMAND_TOPICS` (``/joint_ctrl_single``, the
    driver's command input: a replay would bypass the bridge's enable, e-stop, clamps and watchdog) are **never
    published** unless named in ``allow_commands`` (``--allow-command TOPIC``), and even then playing is refused
    while anything but the twin subscribes to them (a driver is listening): the player looks for
    :data:`COMMAND_DISCOVERY_S` before it starts (discovery of another process takes time) and again every
    :data:`COMMAND_RECHECK_S` while it plays, and stops when a driver appears. Skipped ones are listed in
    ``skipped``.

    QoS per topic: the graph's publisher QoS (:mod:`t3dp_core.graph`) made reliable: latched topics
    (``/t3dp/instruction``, ``/t3dp/instruction_embedding``) reliable + transient local; clouds reliable depth 1
    (as realsense-ros); everything else reliable at the graph's depth (10 where anyone may publish).

Recording
    A subscription per topic with ``raw=True`` (serialised bytes) whose QoS is adapted to the publishers found
    (reliable only if every publisher is, transient local only if every publisher is; unknown: best effort,
    which matches any publisher). The type comes from the graph (publishers are waited for up to
    ``discovery_timeout_s``) or, for the graph's own topics, from :data:`KNOWN_TYPES`. Bytes are written
    unchanged into a new MCAP bag (rosbags ``Writer``, version 9, the same layout as
    :class:`t3dp_core.bags.BagWriter`); the log time is the recorder node's clock at receipt.
"""

from __future__ import annotations

import importlib
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer

from t3dp_core import graph
from t3dp_core.bags.io import TYPESTORE, BagError, offered_qos
from t3dp_core.bags.topics import ROBOT_COMMAND_TOPICS
from t3dp_nodes import qos
from t3dp_nodes.codecs import NS_PER_S, StampError, cdr_stamp_ns, clock_msg, restamp_cdr

HEADER_TYPE = "std_msgs/msg/Header"
CLOCK_TOPIC = graph.CLOCK
CLOCK_TYPE = graph.MESSAGE_TYPES[graph.CLOCK]

#: Types of the graph's topics (:mod:`t3dp_core.graph`), for recording before a publisher is seen.
KNOWN_TYPES: dict[str, str] = graph.MESSAGE_TYPES
#: Topics whose t3dp publisher is latched (transient local): played and recorded latched.
LATCHED_TOPICS = frozenset(t.name for t in graph.TOPICS if t.publish is not None and t.publish.durability == "transient_local")
#: What ``t3dp up --bag`` records.
GRAPH_TOPICS: tuple[str, ...] = (
    graph.CLOUD,
    graph.JOINT_STATES,
    graph.JOINT_COMMANDS,
    graph.INSTRUCTION,
    graph.ACTION_CHUNK,
    graph.POINTS,
    graph.STATUS,
    graph.POLICY_LATENCY,
    graph.GRAPH_LATENCY,
)


#: How long a player asked to publish a robot command topic first looks for a driver subscribing to it [s]. A
#: subscription in another process on the same host was seen after 0.01 s or, when the first announcements were
#: missed, after 2.8-2.9 s (Fast DDS announces participants every 3 s); another host can take longer.
COMMAND_DISCOVERY_S = 4.0
#: The node name rmw reports for a subscription whose node is not discovered yet.
UNKNOWN_NODE = "_NODE_NAME_UNKNOWN_"
#: While playing a robot command topic, the player looks for a driver again at most this often [s].
COMMAND_RECHECK_S = 0.2


class BagToolError(BagError):
    """A topic's type is unknown, a message type cannot be imported, or the bag cannot be played/recorded."""


def message_class(msgtype: str) -> type:
    """The rclpy message class of ``pkg/msg/Name`` (raises :class:`BagToolError`)."""
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        raise BagToolError(f"not a message type name 'pkg/msg/Name': {msgtype!r}")
    try:
        return getattr(importlib.import_module(f"{parts[0]}.msg"), parts[2])
    except (ImportError, AttributeError) as exc:
        raise BagToolError(f"message type {msgtype} is not available to rclpy here: {exc}") from None


def publisher_qos(topic: str) -> QoSProfile:
    """The QoS the player publishes ``topic`` with: the graph's publisher QoS, made reliable (a replay should
    lose nothing; reliable publishers match every subscriber but a transient-local one, which only latched
    topics have, and those are published latched); reliable depth 10 for topics the graph does not know or lets
    anyone publish."""
    entry = graph.BY_NAME.get(topic)
    if entry is None or entry.publish is None:
        return qos.profile(graph.SERIES)
    return qos.profile(graph.Qos("reliable", entry.publish.depth, entry.publish.durability))


def has_header(msgtype: str) -> bool:
    """True when the first field of ``msgtype`` is a std_msgs/Header (its stamp can be patched in the CDR)."""
    try:
        fields = TYPESTORE.fielddefs[msgtype][1]
    except KeyError:
        return False
    return bool(fields) and fields[0][1][1] == HEADER_TYPE


# ------------------------------------------------------------------------------------------------ player
@dataclass
class PlayStats:
    """What a :meth:`BagPlayer.play` call published: per-topic counts, lateness [ms], wall time [s]."""

    published: dict[str, int] = field(default_factory=dict)
    max_late_ms: float = 0.0
    wall_s: float = 0.0
    loops: int = 0
    first_stamp_ns: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"published": dict(self.published), "max_late_ms": round(self.max_late_ms, 3),
                "wall_s": round(self.wall_s, 3), "loops": self.loops}


class BagPlayer:
    """Publishes a bag's messages on ``node`` at the recorded timing (see the module doc).

    Args:
        node: an rclpy node (publishers are created on it; it need not be spun).
        bag: bag folder (or file) readable by rosbags.
        rate: playback speed factor (> 0).
        loops: times the bag is played (``0`` = until :meth:`stop`).
        clock: publish ``/clock``.
        clock_hz: ``/clock`` rate between messages [Hz].
        restamp: map header stamps onto the wall clock.
        topics: only these topics (default: all but robot commands).
        allow_commands: robot command topics to publish anyway (the twin only; see the module doc). The player then
            looks for a driver for ``discovery_s`` before it is made and every :data:`COMMAND_RECHECK_S` while it
            plays, and refuses (or stops) with :class:`BagToolError` when anything but the twin subscribes.
        discovery_s: see ``allow_commands`` [s].
    """

    def __init__(self, node: Any, bag: str | Path, *, rate: float = 1.0, loops: int = 1, clock: bool = False,
                 clock_hz: float = 100.0, restamp: bool = False, topics: Sequence[str] | None = None,
                 allow_commands: Sequence[str] = (), discovery_s: float = COMMAND_DISCOVERY_S) -> None:
        if not rate > 0:
            raise BagToolError(f"rate must be > 0, got {rate}")
        if loops < 0:
            raise BagToolError(f"loops must be >= 0, got {loops}")
        if not clock_hz > 0:
            raise BagToolError(f"clock_hz must be > 0, got {clock_hz}")
        self.node = node
        self.bag = Path(bag)
        if not self.bag.exists():
            raise BagToolError(f"bag not found: {self.bag}")
        self.rate, self.loops, self.clock, self.clock_hz, self.restamp = float(rate), int(loops), bool(clock), float(clock_hz), bool(restamp)
        self._stop = threading.Event()
        reader = self._open()
        try:
            conns = [c for c in reader.connections if topics is None or c.topic in topics]
            unknown = sorted(set(allow_commands) - ROBOT_COMMAND_TOPICS)
            if unknown:
                raise BagToolError(f"allow_commands names {', '.join(unknown)}, not a robot command topic "
                                   f"({', '.join(sorted(ROBOT_COMMAND_TOPICS))})")
            asked = sorted(ROBOT_COMMAND_TOPICS & set(topics or ()) - set(allow_commands))
            if asked:
                raise BagToolError(f"{', '.join(asked)} moves the arm, bypassing the bridge: name it with "
                                   f"--allow-command {asked[0]} (the twin only) to play it")
            self.skipped = sorted({c.topic for c in conns if c.topic in ROBOT_COMMAND_TOPICS and c.topic not in allow_commands})
            conns = [c for c in conns if c.topic not in self.skipped]
            if not conns:
                raise BagToolError(f"{self.bag}: none of the topics {list(topics or [])} is in the bag")
            self.topics: dict[str, str] = {c.topic: c.msgtype for c in conns}
            self.start_ns, self.end_ns = int(reader.start_time), int(reader.end_time)
        finally:
            reader.close()
        self._commands = sorted(set(self.topics) & ROBOT_COMMAND_TOPICS)
        self._discovery_s = max(0.0, float(discovery_s))
        self._unnamed_since: float | None = None
        if self._commands:
            # a driver in another process is seen only once discovery has run: look for the whole window; a
            # subscription whose node is still unnamed at its end is refused (it cannot be told from a driver)
            end = time.monotonic() + self._discovery_s
            while True:
                last = time.monotonic() >= end
                self._refuse_if_driver("refusing to play", patience_s=0.0 if last else self._discovery_s)
                if last:
                    break
                time.sleep(0.05)
            for topic in self._commands:
                node.get_logger().warning(f"playing robot commands on {topic}: they bypass the bridge (twin only)")
        self._publishers = {t: node.create_publisher(message_class(mt), t, publisher_qos(t)) for t, mt in self.topics.items()}
        self._header = {t: has_header(mt) for t, mt in self.topics.items()}
        self._clock_pub = node.create_publisher(message_class(CLOCK_TYPE), CLOCK_TOPIC, 10) if self.clock else None

    def _refuse_if_driver(self, what: str, *, patience_s: float) -> None:
        """Raise :class:`BagToolError` if a node other than the twin subscribes to a played robot command topic, or
        one whose name is not discovered yet has for ``patience_s`` [s] (its name arrives after its endpoint)."""
        now = time.monotonic()
        unnamed = False
        for topic in self._commands:
            names = {i.node_name for i in self.node.get_subscriptions_info_by_topic(topic)} - {"twin"}
            named = sorted(names - {UNKNOWN_NODE})
            if named:
                raise BagToolError(f"{what} {topic}: {', '.join(named)} subscribes to it (a driver would move the "
                                   "arm outside the bridge)")
            if UNKNOWN_NODE in names:
                unnamed = True
                self._unnamed_since = now if self._unnamed_since is None else self._unnamed_since
                if now - self._unnamed_since >= patience_s:
                    raise BagToolError(f"{what} {topic}: a node whose name is not known subscribes to it (it may be a "
                                       "driver, which would move the arm outside the bridge)")
        if not unnamed:
            self._unnamed_since = None

    def _open(self) -> AnyReader:
        try:
            reader = AnyReader([self.bag], default_typestore=TYPESTORE)
            reader.open()
        except Exception as exc:  # rosbags raises several types for unreadable input
            raise BagToolError(f"{self.bag}: not a readable ROS 2 bag ({exc})") from None
        return reader

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    def wait_for_subscribers(self, timeout_s: float, *, topics: Iterable[str] | None = None) -> bool:
        """Wait until every publisher (of ``topics``, default all) has a subscriber; False on timeout."""
        wanted = [self._publishers[t] for t in (topics or self._publishers)]
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if all(p.get_subscription_count() > 0 for p in wanted):
                return True
            time.sleep(0.02)
        return False

    def stop(self) -> None:
        """Ask a running :meth:`play` to return after the current message."""
        self._stop.set()

    def play(self) -> PlayStats:
        """Publish the bag (blocking; see the module doc for timing, ``/clock`` and restamping)."""
        stats = PlayStats(published={t: 0 for t in self.topics})
        wall0 = time.time_ns()
        mono0 = time.monotonic_ns()
        loop_span_ns = (self.end_ns - self.start_ns) + int(NS_PER_S / self.clock_hz)  # bag time per loop
        loop = 0
        checked_mono = time.monotonic()
        while not self._stop.is_set() and (self.loops == 0 or loop < self.loops):
            reader = self._open()
            try:
                conns = [c for c in reader.connections if c.topic in self.topics]
                for conn, t, raw in reader.messages(connections=conns):
                    if self._stop.is_set():
                        break
                    bag_ns = int(t) - self.start_ns + loop * loop_span_ns  # bag time since the start [ns]
                    due_mono = mono0 + int(bag_ns / self.rate)
                    self._sleep_until(due_mono, bag_ns, wall0)
                    late_ms = (time.monotonic_ns() - due_mono) / 1e6
                    stats.max_late_ms = max(stats.max_late_ms, late_ms)
                    if self.restamp and self._header[conn.topic]:
                        try:
                            stamp = cdr_stamp_ns(raw)
                            data = restamp_cdr(raw, self._to_wall(stamp - self.start_ns + loop * loop_span_ns, wall0))
                        except StampError as exc:
                            raise BagToolError(f"{conn.topic}: {exc}") from None
                    else:
                        data = raw if isinstance(raw, bytes) else bytes(raw)
                    if self._clock_pub is not None:
                        self._clock_pub.publish(clock_msg(stamp_ns=self._clock_time(bag_ns, wall0)))
                    if conn.topic in self._commands and time.monotonic() - checked_mono >= COMMAND_RECHECK_S:
                        self._refuse_if_driver("stopped playing", patience_s=self._discovery_s)  # a driver came up
                        checked_mono = time.monotonic()
                    self._publishers[conn.topic].publish(data)
                    stats.published[conn.topic] += 1
                    if stats.first_stamp_ns is None:
                        stats.first_stamp_ns = self._clock_time(bag_ns, wall0)
            finally:
                reader.close()
            loop += 1
        stats.loops = loop
        stats.wall_s = (time.monotonic_ns() - mono0) / 1e9
        return stats

    def _to_wall(self, bag_ns: int, wall0: int) -> int:
        return wall0 + int(bag_ns / self.rate)

    def _clock_time(self, bag_ns: int, wall0: int) -> int:
        return self._to_wall(bag_ns, wall0) if self.restamp else self.start_ns + bag_ns

    def _sleep_until(self, due_mono: int, bag_ns: int, wall0: int) -> None:
        step_ns = int(NS_PER_S / self.clock_hz)
        while not self._stop.is_set():
            left = due_mono - time.monotonic_ns()
            if left <= 0:
                return
            if self._clock_pub is not None and left > step_ns:
                time.sleep(step_ns / 1e9)
                now_bag = int((time.monotonic_ns() - (due_mono - int(bag_ns / self.rate))) * self.rate)
                self._clock_pub.publish(clock_msg(stamp_ns=self._clock_time(min(now_bag, bag_ns), wall0)))
            else:
                time.sleep(min(left, step_ns) / 1e9)


# ------------------------------------------------------------------------------------------------ recorder
def adapted_qos(node: Any, topic: str) -> QoSProfile:
    """A subscription QoS that matches every publisher of ``topic`` found now (see the module doc)."""
    infos = node.get_publishers_info_by_topic(topic)
    reliable = bool(infos) and all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
    latched = bool(infos) and all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
    if not infos and topic in LATCHED_TOPICS:
        reliable = latched = True
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=10,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def resolve_type(node: Any, topic: str, *, timeout_s: float = 2.0) -> str:
    """``pkg/msg/Name`` of ``topic`` from the graph (waiting up to ``timeout_s``) or :data:`KNOWN_TYPES`."""
    end = time.monotonic() + timeout_s
    while True:
        for name, types in node.get_topic_names_and_types():
            if name == topic and types:
                return types[0]
        if time.monotonic() >= end:
            break
        time.sleep(0.05)
    if topic in KNOWN_TYPES:
        return KNOWN_TYPES[topic]
    raise BagToolError(f"no publisher of {topic} found within {timeout_s:g} s and its type is not known")


class BagRecorder:
    """Records ``topics`` from the graph ``node`` lives in into a new MCAP bag ``out`` (see the module doc).

    The node must be spun (by any executor) for messages to arrive; :meth:`close` finishes the bag.
    """

    def __init__(self, node: Any, out: str | Path, *, topics: Sequence[str], discovery_timeout_s: float = 2.0,
                 callback_group: Any = None) -> None:
        if not topics:
            raise BagToolError("record needs at least one topic")
        self.node = node
        self.path = Path(out)
        if self.path.exists():
            raise BagToolError(f"{self.path} exists; bags are never overwritten")
        self.types = {t: resolve_type(node, t, timeout_s=discovery_timeout_s) for t in topics}
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._lock = threading.Lock()
        self._closed = False
        self.counts: dict[str, int] = {t: 0 for t in topics}
        self._conns = {t: self._writer.add_connection(t, mt, typestore=TYPESTORE, offered_qos_profiles=offered_qos(t))
                       for t, mt in self.types.items()}
        self._subs = [
            node.create_subscription(message_class(mt), t, self._callback(t), adapted_qos(node, t), raw=True,
                                     callback_group=callback_group)
            for t, mt in self.types.items()
        ]

    def _callback(self, topic: str):
        conn = self._conns[topic]

        def on_message(raw: bytes) -> None:
            t = int(self.node.get_clock().now().nanoseconds)
            with self._lock:
                if self._closed:
                    return
                self._writer.write(conn, t, bytes(raw))
                self.counts[topic] += 1

        return on_message

    def close(self) -> None:
        """Stop the subscriptions and finish the bag (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for sub in self._subs:
            self.node.destroy_subscription(sub)
        self._subs = []
        self._writer.close()

    def __enter__(self) -> BagRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------------------------------------ CLI
def play_command(bag: str, *, rate: float = 1.0, loops: int = 1, clock: bool = False, restamp: bool = False,
                 topics: Sequence[str] | None = None, wait_for_subscribers_s: float = 0.0,
                 allow_commands: Sequence[str] = ()) -> PlayStats:
    """``t3dp bag play``: its own rclpy context and node (``t3dp_bag_player``); Ctrl-C stops."""
    import rclpy

    from t3dp_core.runtime import NODE, tune_allocator
    from t3dp_nodes.transport import use_shm_profile

    use_shm_profile()
    tune_allocator(NODE)  # clouds of ~5 MB: reused heap blocks (t3dp_core.runtime)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("t3dp_bag_player", context=ctx)
    try:
        player = BagPlayer(node, bag, rate=rate, loops=loops, clock=clock, restamp=restamp, topics=topics,
                           allow_commands=allow_commands)
        if player.skipped:
            print(f"not playing {', '.join(player.skipped)} (robot commands; --allow-command TOPIC for the twin)", file=sys.stderr)
        if wait_for_subscribers_s > 0 and not player.wait_for_subscribers(wait_for_subscribers_s):
            raise BagToolError(f"no subscriber on every topic after {wait_for_subscribers_s:g} s")
        try:
            return player.play()
        except KeyboardInterrupt:
            player.stop()
            raise
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def record_command(out: str, *, topics: Sequence[str], duration_s: float = 0.0,
                   discovery_timeout_s: float = 2.0) -> dict[str, int]:
    """``t3dp bag record``: records until ``duration_s`` (0 = until Ctrl-C); returns per-topic counts."""
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    from t3dp_core.runtime import NODE, tune_allocator
    from t3dp_nodes.runner import release_memory_periodically
    from t3dp_nodes.transport import use_shm_profile

    use_shm_profile()
    tune_allocator(NODE)  # clouds of ~5 MB: reused heap blocks (t3dp_core.runtime)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("t3dp_bag_recorder", context=ctx)
    release_memory_periodically(node)  # NODE's release, as run_node does: the recorder takes every camera cloud
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    recorder = None
    try:
        recorder = BagRecorder(node, out, topics=topics, discovery_timeout_s=discovery_timeout_s)
        end = time.monotonic() + duration_s if duration_s > 0 else None
        try:
            while end is None or time.monotonic() < end:
                executor.spin_once(timeout_sec=0.05)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        return dict(recorder.counts)
    finally:
        if recorder is not None:
            recorder.close()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


__all__ = [
    "GRAPH_TOPICS",
    "KNOWN_TYPES",
    "BagPlayer",
    "BagRecorder",
    "BagToolError",
    "PlayStats",
    "adapted_qos",
    "has_header",
    "message_class",
    "play_command",
    "publisher_qos",
    "record_command",
    "resolve_type",
]
