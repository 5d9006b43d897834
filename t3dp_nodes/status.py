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
"""

from __future__ import annotations

import enum
import re
import threading
from dataclasses import dataclass, field
from typing import Callable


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
        self._recent_lock = threading.Lock()
        self.heartbeat: Heartbeat | None = None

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

    def summary(self) -> tuple[Level, str]:
        """The worst level reported (throttled or not) within the last ``max(2 x period, 2 s)`` and its reason;
        ``(INFO, "ok")`` when nothing worse than info was: what the node's diagnostics status says."""
        window = max(2.0 * self.throttle.period_s, 2.0)
        now = self._clock_s()
        with self._recent_lock:
            live = [(t, lvl, reason) for t, lvl, reason in self._recent.values() if now - t <= window and lvl is not Level.INFO]
        if not live:
            return Level.INFO, "ok"
        _, lvl, reason = max(live, key=lambda e: (e[1] is Level.ERROR, e[0]))  # errors first, then the newest
        return lvl, reason

    def close(self) -> None:
        """Free the ``/diagnostics`` heartbeat (ROS side), if any."""
        if self.heartbeat is not None:
            self.heartbeat.destroy()
            self.heartbeat = None

    def info(self, reason: str, *, key: str | None = None) -> bool:
        return self.report(Level.INFO, reason, key=key)

    def warn(self, reason: str, *, key: str | None = None) -> bool:
        return self.report(Level.WARN, reason, key=key)

    def error(self, reason: str, *, key: str | None = None) -> bool:
        return self.report(Level.ERROR, reason, key=key)


def ros_reporter(node, publisher, *, period_s: float = 2.0) -> StatusReporter:
    """A :class:`StatusReporter` for an rclpy ``node``: lines go to ``publisher`` (std_msgs/String on
    ``/t3dp/status``) and to the node's logger; the throttle runs on the monotonic clock (not ``/clock``). The
    node's summary also goes to ``/diagnostics`` at 1 Hz (:class:`Heartbeat`; freed by
    :meth:`StatusReporter.close`)."""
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


__all__ = [
    "Heartbeat",
    "Level",
    "StatusFormatError",
    "StatusLine",
    "StatusReporter",
    "StatusThrottle",
    "default_key",
    "format_status",
    "parse_status",
    "ros_reporter",
]
