"""A recorded bag into Rerun (``t3dp viz --bag``): every message on the graph's topics, in :class:`RerunRecorder`'s
layout, on the bag's sensor time line.

    topics = check_bag("bags/reach_train_000")                        # BagError before anything is written
    with RerunRecorder("t3dp", rrd_path="reach.rrd") as rec:
        report = log_bag("bags/reach_train_000", rec, calibration=twin_calibration())
    print("\\n".join(report.summary_lines()))

What each topic becomes is :data:`SHOWN` (topic names from :mod:`t3dp_core.graph`); the graph's other topics are
:data:`NOT_SHOWN`, and any other topic is counted, not shown. A message that cannot be shown (a chunk lacking a
joint, a cloud that does not decode, a joint state lacking a joint) is counted under ``unusable``. Bags are the
MCAP layout of ``t3dp bag record`` / ``t3dp up --bag`` and of the twin's recorder (``t3dp sim demos --bags``).

Clocks. A bag holds two: each message's log time (when the recorder got it, on the recorder's clock) and the
header stamps (sensor time: the camera's and the driver's, or sim time with the twin). The Rerun time line
``stamp`` is the header stamp [s]. Messages without a header (instruction, status, e-stop, latency, reward,
episode) are placed at their log time mapped onto the sensor clock: as it is when the two
clocks agree (the sensor messages' log time - stamp has a median under 1 s: one wall clock, or the twin's
recorder writing sim time), else (a recorder on the wall clock, a graph on sim time) minus d(t), the smallest
log time - stamp of the sensor messages (the raw cloud, the joint states) logged within 1 s of it (the least
delayed shows the clock difference best; the nearest one when none is that close).

Derived latency: ``latency/chunk_age_ms`` (``latency/points_age_ms``): a chunk's (the policy points') log time on
the sensor clock minus its header stamp, i.e. from the camera stamp of the cloud it was computed from to its
receipt at the recorder [ms], at the chunk's stamp. With a mapped clock the camera's own transport delay is left
out (the offset d(t) includes it).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from t3dp_core import graph
from t3dp_core.bags.io import BagError, bag_info, read_messages
from t3dp_core.calibration.file import Calibration
from t3dp_core.pointcloud import CloudError, cloud_from_message, decode_xyz
from t3dp_core.robot import JointStateError, joint_vector
from t3dp_core.stamps import header_stamp_ns
from t3dp_core.viz.messages import LATENCY_SERIES, chunk_rows
from t3dp_core.viz.recorder import RerunRecorder

#: Graph topics the recording shows, and as what (entity paths of :mod:`t3dp_core.viz.recorder`).
SHOWN: dict[str, str] = {
    graph.CLOUD: "world/camera/raw_points (every raw_every-th cloud, every raw_decimation-th point, placed with the calibration)",
    graph.POINTS: "world/policy_points; latency/points_age_ms",
    graph.ACTION_CHUNK: "chunk/<joint>, commands/<joint> (first action), world/chunk/ee_path (FK); latency/chunk_age_ms",
    graph.JOINT_STATES: "arm/state/<joint>",
    graph.JOINT_COMMANDS: "arm/command/<joint>",
    graph.INSTRUCTION: "instruction",
    graph.STATUS: "status",
    graph.ESTOP: "estop",
    graph.POLICY_LATENCY: f"latency/{LATENCY_SERIES[graph.POLICY_LATENCY]}",
    graph.GRAPH_LATENCY: f"latency/{LATENCY_SERIES[graph.GRAPH_LATENCY]}",
    graph.REWARD: "reward",
    graph.EPISODE: "episode",
}
#: Graph topics a bag may carry that the recording does not show, and why.
NOT_SHOWN: dict[str, str] = {
    graph.EMBEDDING: "a vector; the instruction it encodes is shown",
    graph.OBSERVATION: "the policy points and the joint state again",
    graph.CLOCK: "time only",
    graph.DIAGNOSTICS: "heartbeats; /t3dp/status carries the reasons",
    **{graph.alive_topic(node): "liveliness only (who publishes); a lost node is a /t3dp/status error" for node in graph.ALIVE_NODES},
}
#: Topics whose header stamps are sensor time (they define the log-time -> sensor-clock mapping).
SENSOR_TOPICS: frozenset[str] = frozenset({graph.CLOUD, graph.JOINT_STATES})
#: A median log time - stamp below this [ns] means the bag's log times are on the sensor clock.
ONE_CLOCK_NS = 1_000_000_000
#: Sensor messages within this [ns] of a log time give its clock offset.
OFFSET_WINDOW_NS = 1_000_000_000
#: Derived latency series of a topic (log time on the sensor clock - header stamp).
AGE_SERIES: dict[str, str] = {graph.ACTION_CHUNK: "chunk_age_ms", graph.POINTS: "points_age_ms"}


def check_bag(path: str | os.PathLike) -> dict[str, int]:
    """The shown topics of the bag at ``path`` with their message counts (read from its metadata; no message is read).

    Raises :class:`BagError` when the bag is missing or unreadable, holds no message on any shown topic, or carries
    a shown topic with another type than the graph's."""
    return _shown_topics(path, bag_info(path))


def _shown_topics(path: str | os.PathLike, info: dict) -> dict[str, int]:
    topics = {name: t for name, t in info["topics"].items() if name in SHOWN and t["count"] > 0}
    if not topics:
        have = ", ".join(f"{name} ({t['count']})" for name, t in sorted(info["topics"].items())) or "no topics"
        raise BagError(f"{path}: no messages on any topic of the t3dp graph that viz shows (the bag has: {have}; "
                       f"shown: {', '.join(SHOWN)})")
    for name, t in topics.items():
        if t["type"] != graph.MESSAGE_TYPES[name]:
            raise BagError(f"{path}: {name} is {t['type']} in the bag, the graph's type is {graph.MESSAGE_TYPES[name]}")
    return {name: int(t["count"]) for name, t in topics.items()}


class SensorClock:
    """Maps a bag's log times [ns, recorder clock] onto its header stamps [ns, sensor clock] (module doc: Clocks)."""

    def __init__(self, log_ns: list[int], offset_ns: list[int]) -> None:
        """``log_ns`` / ``offset_ns``: log time and log time - header stamp of each sensor message."""
        order = np.argsort(np.asarray(log_ns, np.int64), kind="stable")
        self._t = np.asarray(log_ns, np.int64)[order]
        self._d = np.asarray(offset_ns, np.int64)[order]
        self.one_clock = self._t.size == 0 or abs(float(np.median(self._d))) < ONE_CLOCK_NS

    def to_stamp(self, log_ns: int) -> int:
        """``log_ns`` on the sensor clock [ns]."""
        if self.one_clock:
            return int(log_ns)
        lo = int(np.searchsorted(self._t, log_ns - OFFSET_WINDOW_NS, side="left"))
        hi = int(np.searchsorted(self._t, log_ns + OFFSET_WINDOW_NS, side="right"))
        if hi > lo:
            return int(log_ns - self._d[lo:hi].min())
        i = int(np.clip(np.searchsorted(self._t, log_ns), 1, self._t.size - 1)) if self._t.size > 1 else 0
        if self._t.size > 1 and abs(self._t[i - 1] - log_ns) <= abs(self._t[i] - log_ns):
            i -= 1
        return int(log_ns - self._d[i])


@dataclass
class BagVizReport:
    """What :func:`log_bag` logged: messages per topic, and what it left out and why."""

    bag: str
    #: shown topic -> messages logged
    logged: dict[str, int] = field(default_factory=dict)
    #: shown topic -> clouds left out by ``raw_every``
    decimated: dict[str, int] = field(default_factory=dict)
    #: shown topic -> messages that could not be shown (see the module doc)
    unusable: dict[str, int] = field(default_factory=dict)
    #: topic in the bag not shown (the graph's NOT_SHOWN and foreign topics) -> messages
    not_shown: dict[str, int] = field(default_factory=dict)
    #: derived latency series (``latency/<name>``) -> samples
    derived: dict[str, int] = field(default_factory=dict)
    #: True: log times used as they are; False: mapped onto the sensor clock
    one_clock: bool = True
    #: first / last stamp of a logged message on the time line [ns] (0 when none)
    start_ns: int = 0
    end_ns: int = 0

    def to_dict(self) -> dict:
        return {"bag": self.bag, "logged": self.logged, "decimated": self.decimated, "unusable": self.unusable,
                "not_shown": self.not_shown, "derived": self.derived, "one_clock": self.one_clock,
                "start_ns": self.start_ns, "end_ns": self.end_ns}

    def summary_lines(self) -> list[str]:
        clock = "log times on the sensor clock" if self.one_clock else "log times mapped onto the sensor clock"
        lines = [f"{self.bag}: {sum(self.logged.values())} messages from {len(self.logged)} topics, "
                 f"{(self.end_ns - self.start_ns) / 1e9:.3f} s of sensor time ({clock})"]
        for topic in sorted(set(self.logged) | set(self.decimated) | set(self.unusable)):
            extra = []
            if self.decimated.get(topic):
                extra.append(f"{self.decimated[topic]} left out by --raw-every")
            if self.unusable.get(topic):
                extra.append(f"{self.unusable[topic]} unusable")
            lines.append(f"  {topic:40s} {self.logged.get(topic, 0)}" + (f" ({', '.join(extra)})" if extra else ""))
        for name, n in sorted(self.derived.items()):
            lines.append(f"  {'latency/' + name:40s} {n} (derived)")
        if self.not_shown:
            lines.append("  not shown: " + ", ".join(f"{t} ({n})" for t, n in sorted(self.not_shown.items())))
        return lines


def log_bag(path: str | os.PathLike, recorder: RerunRecorder, *, calibration: Calibration, raw_every: int = 1) -> BagVizReport:
    """Log every message on the bag's :data:`SHOWN` topics into ``recorder`` (the module doc says where and when).

    ``calibration`` places the raw cloud (camera -> ``base_link``) and draws its workspace box; ``raw_every``: log
    every n-th raw cloud (the first one included). Raises :class:`BagError` as :func:`check_bag` does."""
    if int(raw_every) < 1:
        raise ValueError(f"raw_every must be >= 1, got {raw_every}")
    path = Path(path)
    info = bag_info(path)
    shown = _shown_topics(path, info)
    report = BagVizReport(bag=str(path))
    report.not_shown = {name: int(t["count"]) for name, t in info["topics"].items() if name not in shown and t["count"] > 0}
    lo, hi = calibration.workspace.as_arrays()
    recorder.workspace(lo, hi)
    T_base_camera = calibration.T_base_camera  # noqa: N806
    sensor_log: list[int] = []
    sensor_offset: list[int] = []
    deferred: list[tuple[str, int, object]] = []  # header-less: placed once the sensor clock is known
    ages: list[tuple[str, int, int]] = []  # (series, log time, stamp)
    span: list[int] = []  # first / last stamp of a logged message [ns]
    clouds_seen = 0
    period_s = 0.1

    def count(bucket: dict[str, int], topic: str) -> None:
        bucket[topic] = bucket.get(topic, 0) + 1

    def show(topic: str, msg, stamp: int) -> None:
        nonlocal clouds_seen, period_s
        if topic == graph.CLOUD:
            clouds_seen += 1
            if (clouds_seen - 1) % raw_every:
                count(report.decimated, topic)
                return
            try:
                xyz = decode_xyz(cloud_from_message(msg))
            except CloudError:
                count(report.unusable, topic)
                return
            recorder.raw_cloud(xyz, T_base_camera, stamp_ns=stamp)
        elif topic == graph.POINTS:
            try:
                recorder.policy_points(decode_xyz(cloud_from_message(msg)), stamp_ns=stamp)
            except CloudError:
                count(report.unusable, topic)
                return
        elif topic == graph.ACTION_CHUNK:
            parsed = chunk_rows(msg)
            if parsed is None:
                count(report.unusable, topic)
                return
            rows, period = parsed
            period_s = period if period is not None else period_s
            recorder.chunk(rows, stamp_ns=stamp, period_s=period_s)
        elif topic in (graph.JOINT_STATES, graph.JOINT_COMMANDS):
            try:
                q = joint_vector(msg.name, msg.position)
            except JointStateError:
                count(report.unusable, topic)
                return
            (recorder.joint_state if topic == graph.JOINT_STATES else recorder.joint_command)(q, stamp_ns=stamp)
        elif topic == graph.INSTRUCTION:
            recorder.instruction(str(msg.data), stamp_ns=stamp)
        elif topic == graph.STATUS:
            recorder.status(str(msg.data), stamp_ns=stamp)
        elif topic == graph.ESTOP:
            recorder.estop(bool(msg.data), stamp_ns=stamp)
        elif topic in LATENCY_SERIES:
            recorder.latency(LATENCY_SERIES[topic], float(msg.data), stamp_ns=stamp)
        elif topic == graph.REWARD:
            recorder.reward(float(msg.data), stamp_ns=stamp)
        elif topic == graph.EPISODE:
            recorder.episode(str(msg.data), stamp_ns=stamp)
        else:  # tests/test_viz_cli.py logs a bag with every SHOWN topic
            raise AssertionError(f"no viz for {topic}")
        count(report.logged, topic)
        span[:] = [min(span[0], stamp), max(span[1], stamp)] if span else [stamp, stamp]

    for topic, log_ns, msg in read_messages(path, topics=tuple(shown)):
        if not hasattr(msg, "header"):
            deferred.append((topic, log_ns, msg))
            continue
        stamp = header_stamp_ns(msg)  # 0 included: the twin's first frame is at sim time 0
        if topic in SENSOR_TOPICS:
            sensor_log.append(log_ns)
            sensor_offset.append(log_ns - stamp)
        if topic in AGE_SERIES:
            ages.append((AGE_SERIES[topic], log_ns, stamp))
        show(topic, msg, stamp)
    clock = SensorClock(sensor_log, sensor_offset)
    for topic, log_ns, msg in deferred:
        show(topic, msg, clock.to_stamp(log_ns))
    for series, log_ns, stamp in ages:
        recorder.latency(series, (clock.to_stamp(log_ns) - stamp) / 1e6, stamp_ns=stamp)
        report.derived[series] = report.derived.get(series, 0) + 1
    report.one_clock = clock.one_clock
    report.start_ns, report.end_ns = span or (0, 0)
    return report


__all__ = ["AGE_SERIES", "NOT_SHOWN", "SHOWN", "BagVizReport", "SensorClock", "check_bag", "log_bag"]
