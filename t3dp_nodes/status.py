"""``/t3dp/status``: human-readable reasons for refusals, and a throttle so that a burst is reported once.

Format (std_msgs/String, reliable, :data:`t3dp_nodes.qos.STATUS`), one line per message::

    <node>: <level>: <reason>

``<node>`` is the node's name (``perception``, ``language``, ``bridge``), ``<level>`` one of ``info``,
``warn``, ``error`` and ``<reason>`` a sentence naming what was refused and why, e.g.::

    perception: warn: cloud rejected: cloud has no z field (fields: rgb, x, y)
    bridge: error: chunk rejected: point 3 holds a non-finite value for joint2

Reasons never contain a newline (they are flattened). :func:`parse_status` reads a line back.

Throttling ("log once per burst"): every report carries a *key*, the kind of problem (e.g.
``"cloud:MissingFieldError"``; by default the reason with its numbers masked); the reason text may vary. A key is reported when it was not reported
during the last ``period_s`` seconds; repeats inside that window are counted and the next report of the key
says how many were suppressed. A bad camera at 30 Hz therefore produces one log line and one status message
per ``period_s`` instead of 30 per second, while a new kind of problem is reported at once.

Standing conditions (:meth:`StatusReporter.standing` / :meth:`StatusReporter.clear`): a problem that lasts until
something ends it (a watched node is gone) stays in the ``/diagnostics`` summary until cleared, however long ago
it was reported.

Liveliness (``/t3dp/alive/<node>``, :mod:`t3dp_core.graph`): :func:`ros_reporter` with ``alive=<node>`` makes the
node's :class:`AliveBeacon` (a latched publisher offering DDS liveliness with the graph's lease, asserted at 10 Hz);
:class:`PeerWatcher` subscribes to other nodes' beacons with the same lease and turns rclpy's liveliness events
(``alive_count``) into reports: ``<node> node is gone (liveliness lost, 0.5 s lease)`` (an error on
``/t3dp/status``, a standing error in ``/diagnostics``, published at once) and ``<node> node is back`` (info, once).
:class:`PeerWatch` is its ROS-free core. A node never seen alive is not reported (it may not run in this graph).
"""

from __future__ import annotations

import enum
import os
import re
import threading
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence


class StatusFormatError(ValueError):
    """A string is not a ``<node>: <level>: <reason>`` status line."""


class Level(str, enum.Enum):
    """Severity of a status report."""

    INFO = "info"
    WARN = "warn"
    ERROR = "error"


@dataclass(frozen=True)
class StatusLine:
    """One parsed status message."""

    node: str
    level: Level
    reason: str

    def __str__(self) -> str:
        return format_status(self.node, self.level, self.reason)


_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def default_key(reason: str) -> str:
    """Throttle key of a reason: its text with every number replaced by ``#`` (so "523 ms old" and
    "611 ms old" are the same kind of problem)."""
    return _NUMBER.sub("#", reason)


def _flatten(text: str) -> str:
    return " ".join(str(text).split())


def format_status(node: str, level: Level | str, reason: str) -> str:
    """``"<node>: <level>: <reason>"`` with whitespace runs (newlines included) collapsed to one space."""
    lvl = Level(level)
    name = _flatten(node)
    if not name or ":" in name:
        raise StatusFormatError(f"node name must be non-empty and free of ':', got {node!r}")
    return f"{name}: {lvl.value}: {_flatten(reason)}"


def parse_status(text: str) -> StatusLine:
    """Inverse of :func:`format_status`."""
    parts = text.split(": ", 2)
    if len(parts) != 3:
        raise StatusFormatError(f"not a '<node>: <level>: <reason>' line: {text!r}")
    node, level, reason = parts
    try:
        lvl = Level(level)
    except ValueError:
        raise StatusFormatError(f"unknown level {level!r} in {text!r}; expected info, warn or error") from None
    return StatusLine(node=node, level=lvl, reason=reason)


@dataclass
class _KeyState:
    last_emit_s: float
    suppressed: int = 0


@dataclass
class StatusThrottle:
    """Once-per-burst gate: ``allow(key, now_s)`` is True when ``key`` was not allowed in the last ``period_s``.

    ``now_s`` is any monotonic clock in seconds (the node passes its steady clock; tests pass numbers).
    """

    period_s: float = 2.0
    _keys: dict[str, _KeyState] = field(default_factory=dict, repr=False)
    # reports come from the executor thread and a node's worker thread (t3dp_nodes.coalesce)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.period_s >= 0.0:
            raise ValueError(f"period_s must be >= 0 [s], got {self.period_s}")

    def allow(self, key: str, now_s: float) -> tuple[bool, int]:
        """(report now?, number of reports of ``key`` suppressed since its last report)."""
        with self._lock:
            st = self._keys.get(key)
            if st is None or now_s - st.last_emit_s >= self.period_s:
                suppressed = 0 if st is None else st.suppressed
                self._keys[key] = _KeyState(last_emit_s=now_s)
                return True, suppressed
            st.suppressed += 1
            return False, st.suppressed

    def reset(self, key: str | None = None) -> None:
        """Forget ``key`` (or every key): its next report goes out at once."""
        with self._lock:
            if key is None:
                self._keys.clear()
            else:
                self._keys.pop(key, None)


class StatusReporter:
    """Throttled reporting to the log and to ``/t3dp/status`` at once, without ROS.

    ``publish`` receives the formatted status line; ``log`` receives (level, message). The node wires them to a
    String publisher and to its rclpy logger; tests pass lists' ``append``.
    """

    def __init__(
        self,
        node: str,
        *,
        publish: Callable[[str], None],
        log: Callable[[Level, str], None],
        clock_s: Callable[[], float],
        period_s: float = 2.0,
    ) -> None:
        self.node = node
        self._publish = publish
        self._log = log
        self._clock_s = clock_s
        self.throttle = StatusThrottle(period_s=period_s)
        self._recent: dict[str, tuple[float, Level, str]] = {}  # key -> (time, level, reason), suppressed or not
        self._standing: dict[str, tuple[Level, str]] = {}  # key -> (level, reason), until cleared
        self._recent_lock = threading.Lock()
        self.heartbeat: Heartbeat | None = None
        self.beacon: AliveBeacon | None = None
        self.watchers: list[PeerWatcher] = []

    def report(self, level: Level | str, reason: str, *, key: str | None = None) -> bool:
        """Report ``reason`` unless ``key`` (default: :func:`default_key` of the reason) was reported within
        the period.

        Returns True when something was logged and published.
        """
        lvl = Level(level)
        key = key if key is not None else default_key(reason)
        now = self._clock_s()
        with self._recent_lock:
            self._recent[key] = (now, lvl, reason)
        ok, suppressed = self.throttle.allow(key, now)
        if not ok:
            return False
        text = reason if not suppressed else f"{reason} ({suppressed} similar suppressed)"
        self._log(lvl, text)
        self._publish(format_status(self.node, lvl, text))
        return True

    def standing(self, key: str, level: Level | str, reason: str) -> None:
        """Keep ``reason`` in :meth:`summary` until :meth:`clear` (``key``): a condition that lasts (a watched node
        is gone), not a burst. Report it once with :meth:`report` as well; this does not log or publish."""
        with self._recent_lock:
            self._standing[key] = (Level(level), reason)

    def clear(self, key: str) -> None:
        """End the standing condition ``key`` and forget its recent report: the summary no longer shows it."""
        with self._recent_lock:
            self._standing.pop(key, None)
            self._recent.pop(key, None)
        self.throttle.reset(key)

    def summary(self) -> tuple[Level, str]:
        """The worst level reported (throttled or not) within the last ``max(2 x period, 2 s)``, or standing
        (:meth:`standing`), and its reason; ``(INFO, "ok")`` when nothing worse than info was: what the node's
        diagnostics status says."""
        window = max(2.0 * self.throttle.period_s, 2.0)
        now = self._clock_s()
        with self._recent_lock:
            live = [(t, lvl, reason) for t, lvl, reason in self._recent.values() if now - t <= window and lvl is not Level.INFO]
            live += [(now, lvl, reason) for lvl, reason in self._standing.values() if lvl is not Level.INFO]
        if not live:
            return Level.INFO, "ok"
        _, lvl, reason = max(live, key=lambda e: (e[1] is Level.ERROR, e[0]))  # errors first, then the newest
        return lvl, reason

    def publish_summary(self) -> None:
        """Send the ``/diagnostics`` status now (ROS side; nothing without a heartbeat), not at the next 1 Hz tick."""
        if self.heartbeat is not None:
            self.heartbeat.publish()

    def close(self) -> None:
        """Free the ROS side, if any: the peer watchers, the liveliness beacon and the ``/diagnostics`` heartbeat."""
        watchers, self.watchers = self.watchers, []
        for watcher in watchers:
            watcher.destroy()
        if self.beacon is not None:
            self.beacon.destroy()
            self.beacon = None
        if self.heartbeat is not None:
            self.heartbeat.destroy()
            self.heartbeat = None

    def info(self, reason: str, *, key: str | None = None) -> bool:
        return self.report(Level.INFO, reason, key=key)

    def warn(self, reason: str, *, key: str | None = None) -> bool:
        return self.report(Level.WARN, reason, key=key)

    def error(self, reason: str, *, key: str | None = None) -> bool:
        return self.report(Level.ERROR, reason, key=key)


def ros_reporter(node, publisher, *, period_s: float = 2.0, alive: str | None = None) -> StatusReporter:
    """A :class:`StatusReporter` for an rclpy ``node``: lines go to ``publisher`` (std_msgs/String on
    ``/t3dp/status``) and to the node's logger; the throttle runs on the monotonic clock (not ``/clock``). The
    node's summary also goes to ``/diagnostics`` at 1 Hz (:class:`Heartbeat`), and with ``alive`` (one of
    :data:`t3dp_core.graph.ALIVE_NODES`: the node's role) the node offers its liveliness on
    ``/t3dp/alive/<alive>`` (:class:`AliveBeacon`); both are freed by :meth:`StatusReporter.close`."""
    import time

    from std_msgs.msg import String

    logger = node.get_logger()

    def log(level: Level, text: str) -> None:
        # One call site per severity: rclpy refuses one call site logging at different severities.
        if level is Level.ERROR:
            logger.error(text)
        elif level is Level.WARN:
            logger.warning(text)
        else:
            logger.info(text)

    def publish(line: str) -> None:
        publisher.publish(String(data=line))

    reporter = StatusReporter(
        node.get_name(),
        publish=publish,
        log=log,
        clock_s=time.monotonic,
        period_s=period_s,
    )
    reporter.heartbeat = Heartbeat(node, reporter)
    if alive is not None:
        reporter.beacon = AliveBeacon(node, alive)
    return reporter


class Heartbeat:
    """The node's ``/diagnostics`` status at ``rate_hz``: :meth:`StatusReporter.summary` as a
    ``diagnostic_msgs/DiagnosticStatus`` named ``t3dp/<node>`` (OK / WARN / ERROR). Its arrival is the node's
    heartbeat: a tool that stops hearing it knows the node is dead or wedged. :meth:`destroy` frees the publisher
    and timer (call it where the node frees its other resources)."""

    def __init__(self, node, reporter: StatusReporter, *, rate_hz: float = 1.0) -> None:
        from diagnostic_msgs.msg import DiagnosticArray

        from t3dp_core import graph
        from t3dp_nodes import qos

        self._node, self._reporter = node, reporter
        self._t0 = node.get_clock().now().nanoseconds
        self._pub = node.create_publisher(DiagnosticArray, graph.DIAGNOSTICS, qos.SERIES)
        self._timer = node.create_timer(1.0 / rate_hz, self.publish)

    def publish(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

        from t3dp_nodes.codecs import header_msg

        level, reason = self._reporter.summary()
        code = {Level.INFO: DiagnosticStatus.OK, Level.WARN: DiagnosticStatus.WARN, Level.ERROR: DiagnosticStatus.ERROR}[level]
        now = self._node.get_clock().now()
        status = DiagnosticStatus(level=code, name=f"t3dp/{self._reporter.node}", message=reason, hardware_id="t3dp",
                                  values=[KeyValue(key="uptime_s", value=f"{(now.nanoseconds - self._t0) / 1e9:.1f}")])
        msg = DiagnosticArray(header=header_msg(stamp_ns=now.nanoseconds), status=[status])
        self._pub.publish(msg)

    def destroy(self) -> None:
        self._node.destroy_timer(self._timer)
        self._node.destroy_publisher(self._pub)


# ------------------------------------------------------------------------------------------------ liveliness
def watch_list(allowed: Sequence[str]) -> Callable[[Any], tuple[str, ...]]:
    """Parameter checker: a comma-separated list of node roles out of ``allowed`` (empty: watch none)."""

    def check(value: Any) -> tuple[str, ...]:
        if not isinstance(value, str):
            raise ValueError(f"must be a comma-separated list of nodes out of {', '.join(allowed)} (a string)")
        names = tuple(n.strip() for n in value.split(",") if n.strip())
        unknown = [n for n in names if n not in allowed]
        if unknown:
            raise ValueError(f"{', '.join(unknown)}: not a node this one can watch ({', '.join(allowed)})")
        if len(set(names)) != len(names):
            raise ValueError("a node is named twice")
        return names

    check.__doc__ = f"comma-separated, out of {', '.join(allowed)}; empty: none"
    return check


@dataclass(frozen=True)
class PeerChange:
    """A watched node went (``alive`` False) or came back (True); ``reason`` says so for people."""

    node: str
    alive: bool
    reason: str


class PeerWatch:
    """Which watched nodes are gone, from liveliness events (ROS-free; :class:`PeerWatcher` feeds it).

    :meth:`on_liveliness` takes a node's ``alive_count`` (its live publishers on ``/t3dp/alive/<node>``) and
    ``not_alive_count_change`` (> 0: a publisher's lease expired, i.e. its process died or hangs; otherwise a
    publisher that left went away cleanly). A node is *gone* when its alive count falls to 0 after it had been
    seen alive, and *back* when it rises again. A node never seen alive is not gone (it may not run here).
    """

    def __init__(self, nodes: Sequence[str], *, lease_ms: float) -> None:
        self.nodes = tuple(nodes)
        self.lease_ms = float(lease_ms)
        self._seen: set[str] = set()
        self._lost: dict[str, str] = {}
        self._lock = threading.Lock()

    def on_liveliness(self, node: str, *, alive_count: int, not_alive_count_change: int = 0) -> PeerChange | None:
        """The change this event makes, or None."""
        with self._lock:
            if alive_count > 0:
                self._seen.add(node)
                if self._lost.pop(node, None) is None:
                    return None
                return PeerChange(node, True, f"{node} node is back (liveliness regained)")
            if node not in self._seen or node in self._lost:
                return None
            why = (f"liveliness lost, {self.lease_ms / 1000:g} s lease" if not_alive_count_change > 0
                   else "it left the graph: shut down or cleaned up")
            reason = f"{node} node is gone ({why})"
            self._lost[node] = reason
            return PeerChange(node, False, reason)

    @property
    def lost(self) -> dict[str, str]:
        """Gone node -> why (in the order they went)."""
        with self._lock:
            return dict(self._lost)

    @property
    def seen(self) -> frozenset[str]:
        """The watched nodes seen alive at least once."""
        with self._lock:
            return frozenset(self._seen)


class AliveBeacon:
    """The node's liveliness on ``/t3dp/alive/<role>`` (:data:`t3dp_nodes.qos.ALIVE`: latched, liveliness manual
    by topic with the graph's lease): one message naming the node and its pid, then ``assert_liveliness`` at
    :data:`t3dp_core.graph.ALIVE_ASSERT_HZ` from a timer of the node's executor on the steady clock (a paused
    ``/clock`` does not stop it; a dead process or a wedged executor does). Manual, not automatic: with Fast DDS
    2.14 automatic liveliness never reaches a reader in the same process (:mod:`t3dp_core.graph`). :meth:`destroy`
    frees the publisher and the timer (a clean leave, told apart from a lost lease)."""

    def __init__(self, node, role: str) -> None:
        from rclpy.clock import Clock, ClockType
        from std_msgs.msg import String

        from t3dp_core import graph
        from t3dp_nodes import qos

        self._node = node
        self.topic = graph.alive_topic(role)
        self._pub = node.create_publisher(String, self.topic, qos.ALIVE)
        self._pub.publish(String(data=f"{node.get_fully_qualified_name()} pid {os.getpid()}"))  # asserts it too
        self._timer = node.create_timer(1.0 / graph.ALIVE_ASSERT_HZ, self._pub.assert_liveliness,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))

    def destroy(self) -> None:
        self._node.destroy_timer(self._timer)
        self._node.destroy_publisher(self._pub)


class PeerWatcher:
    """Watches other nodes' ``/t3dp/alive/<node>`` (the same lease requested) and reports through ``reporter``.

    Either way ``on_change`` runs first (the bridge holds before anything is said). A node gone: an error on
    ``/t3dp/status`` (``<reason>`` + ``lost_note``) and a standing error in ``/diagnostics`` (sent at once); back:
    the standing error cleared, one info line (``<reason>`` + ``back_note``) and ``/diagnostics`` at once. The callbacks run in the node's executor. Made
    by :meth:`watch`; freed by :meth:`StatusReporter.close` (or :meth:`destroy`)."""

    def __init__(self, node, reporter: StatusReporter, nodes: Sequence[str], *,
                 on_change: Callable[[PeerChange], None] | None = None, lost_note: str = "", back_note: str = "") -> None:
        from functools import partial

        from rclpy.event_handler import SubscriptionEventCallbacks
        from std_msgs.msg import String

        from t3dp_core import graph
        from t3dp_nodes import qos

        self._node, self._reporter = node, reporter
        self._on_change, self._lost_note, self._back_note = on_change, lost_note, back_note
        self.watch = PeerWatch(nodes, lease_ms=graph.ALIVE_LEASE_MS)
        self._subs = [
            node.create_subscription(String, graph.alive_topic(name), lambda _msg: None, qos.ALIVE,
                                     event_callbacks=SubscriptionEventCallbacks(liveliness=partial(self._on_liveliness, name)))
            for name in self.watch.nodes
        ]

    @classmethod
    def watch_nodes(cls, node, reporter: StatusReporter, nodes: Sequence[str], **kwargs: Any) -> PeerWatcher | None:
        """A watcher of ``nodes`` registered with ``reporter`` (freed by its close), or None for no nodes."""
        if not nodes:
            return None
        watcher = cls(node, reporter, nodes, **kwargs)
        reporter.watchers.append(watcher)
        return watcher

    @property
    def lost(self) -> dict[str, str]:
        return self.watch.lost

    def _on_liveliness(self, name: str, info: Any) -> None:
        change = self.watch.on_liveliness(name, alive_count=int(info.alive_count),
                                          not_alive_count_change=int(info.not_alive_count_change))
        if change is not None:
            self.apply(change)

    def apply(self, change: PeerChange) -> None:
        """Report ``change`` and pass it on (what a liveliness event that changes something does)."""
        rep, key = self._reporter, f"peer:{change.node}"
        if self._on_change is not None:  # first: the bridge holds before anything is said
            self._on_change(change)
        if change.alive:
            rep.clear(key)
            rep.throttle.reset(key + ":back")
            rep.info(change.reason + self._back_note, key=key + ":back")
        else:
            rep.throttle.reset(key)
            rep.standing(key, Level.ERROR, change.reason + self._lost_note)
            rep.error(change.reason + self._lost_note, key=key)
        rep.publish_summary()

    def destroy(self) -> None:
        for sub in self._subs:
            self._node.destroy_subscription(sub)
        self._subs = []


__all__ = [
    "AliveBeacon",
    "Heartbeat",
    "Level",
    "PeerChange",
    "PeerWatch",
    "PeerWatcher",
    "StatusFormatError",
    "StatusLine",
    "StatusReporter",
    "StatusThrottle",
    "default_key",
    "format_status",
    "parse_status",
    "ros_reporter",
    "watch_list",
]
