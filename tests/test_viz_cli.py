"""``t3dp viz``: a recorded bag into a Rerun recording with the stack's layout, and its refusals.

The recordings are read back with rerun 0.41's ``rerun.chunk.RrdReader``: rows per entity (one per message) and the
``stamp`` time line [ns]. The live mode runs the viz node (``t3dp_nodes.viz_node``); here only its wiring is checked
(the node itself runs in ``tests/test_graph.py``'s ``t3dp up`` test).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from t3dp.cli import main as cli
from t3dp_core import graph
from t3dp_core.bags import BagWriter, bag_info
from t3dp_core.bags.io import TYPESTORE, read_messages
from t3dp_core.calibration.defaults import twin_calibration
from t3dp_core.kinematics.piper import READY_Q
from t3dp_core.pointcloud import encode_realsense_cloud
from t3dp_core.pointcloud.synthetic import scene_cloud
from t3dp_core.robot import JOINT_NAMES
from t3dp_core.viz.bag import NOT_SHOWN, SHOWN, SensorClock

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "bags" / "reach_train_000"
T = TYPESTORE.types
MS = 1_000_000
#: The mapped-clock bag's recorder runs on the wall clock, its graph on sim time from 0 (t3dp up --twin).
WALL_NS = 1_765_000_000 * 1_000_000_000

#: The entity holding one row per message of each shown topic (chunk: its FK path; joints: joint1's series).
ENTITY = {
    graph.CLOUD: "/world/camera/raw_points",
    graph.POINTS: "/world/policy_points",
    graph.ACTION_CHUNK: "/world/chunk/ee_path",
    graph.JOINT_STATES: "/arm/state/joint1",
    graph.JOINT_COMMANDS: "/arm/command/joint1",
    graph.INSTRUCTION: "/instruction",
    graph.STATUS: "/status",
    graph.ESTOP: "/estop",
    graph.POLICY_LATENCY: "/latency/policy_ms",
    graph.GRAPH_LATENCY: "/latency/graph_ms",
    graph.REWARD: "/reward",
    graph.EPISODE: "/episode",
}


def read_rrd(path: Path) -> tuple[dict[str, int], dict[str, list[int]], dict[str, list], int]:
    """(temporal rows per entity, their ``stamp`` values [ns], their last column's values, blueprints in the file)."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    rows: dict[str, int] = {}
    stamps: dict[str, list[int]] = {}
    values: dict[str, list] = {}
    for chunk in reader.stream():
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        stamps.setdefault(chunk.entity_path, []).extend(batch.column("stamp").cast(pa.int64()).to_pylist())
        values.setdefault(chunk.entity_path, []).extend(batch.column(batch.num_columns - 1).to_pylist())
    return rows, stamps, values, len(reader.blueprints())


def test_the_shipped_bag_becomes_a_recording_with_every_message(tmp_path, capsys):
    out = tmp_path / "views" / "reach.rrd"
    assert cli(["viz", "--bag", str(SHIPPED), "--save", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"wrote {out}" in printed
    counts = {topic: t["count"] for topic, t in bag_info(SHIPPED)["topics"].items()}
    assert set(counts) <= set(ENTITY)  # every topic of the shipped bag is shown
    rows, stamps, _, blueprints = read_rrd(out)
    assert blueprints == 1
    for topic, n in counts.items():
        assert rows[ENTITY[topic]] == n, topic
    for joint in JOINT_NAMES:
        assert rows[f"/arm/state/{joint}"] == counts[graph.JOINT_STATES] and rows[f"/arm/command/{joint}"] == counts[graph.JOINT_COMMANDS]
    # the time line is the clouds' header stamps
    cloud_stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, _, m in read_messages(SHIPPED, topics=(graph.CLOUD,))]
    assert sorted(stamps[ENTITY[graph.CLOUD]]) == sorted(cloud_stamps)


def _cloud_msg(buf, *, frame_id: str):
    fields = [T["sensor_msgs/msg/PointField"](name=f.name, offset=f.offset, datatype=f.datatype, count=f.count) for f in buf.fields]
    stamp = T["builtin_interfaces/msg/Time"](sec=buf.stamp_ns // 10**9, nanosec=buf.stamp_ns % 10**9)
    return T["sensor_msgs/msg/PointCloud2"](header=T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id), height=buf.height, width=buf.width,
                                            fields=fields, is_bigendian=False, point_step=buf.point_step, row_step=buf.row_step,
                                            data=np.frombuffer(bytes(buf.data), np.uint8), is_dense=True)


def _header(ns: int):
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9), frame_id="base_link")


def _duration(ns: int):
    return T["builtin_interfaces/msg/Duration"](sec=ns // 10**9, nanosec=ns % 10**9)


def write_graph_bag(path: Path, *, frames: int = 3) -> None:
    """What ``t3dp up --twin --bag`` records: every shown topic, plus the graph's /clock and a foreign topic, with the
    recorder's log times on the wall clock (WALL_NS + sim time + delivery delay)."""
    calib = twin_calibration()
    q = np.asarray(READY_Q, float)
    jointstate = T["sensor_msgs/msg/JointState"]
    with BagWriter(path) as bag:
        bag.write(graph.INSTRUCTION, T["std_msgs/msg/String"](data="Move the gripper to x 22 cm, y 0 cm, z 8 cm."), stamp_ns=WALL_NS + 2 * MS)
        for k in range(frames):
            t = (k + 1) * 100 * MS
            bag.write(graph.JOINT_STATES, jointstate(header=_header(t - MS), name=list(JOINT_NAMES), position=q, velocity=np.zeros(0),
                                                     effort=np.zeros(0)), stamp_ns=WALL_NS + t + 4 * MS)
            bag.write(graph.CLOUD, _cloud_msg(scene_cloud(calib, stamp_ns=t), frame_id="camera_depth_optical_frame"), stamp_ns=WALL_NS + t + 5 * MS)
            pts = encode_realsense_cloud(np.random.default_rng(k).uniform(0.1, 0.3, (512, 3)), frame_id="base_link", stamp_ns=t)
            bag.write(graph.POINTS, _cloud_msg(pts, frame_id="base_link"), stamp_ns=WALL_NS + t + 20 * MS)
            points = [T["trajectory_msgs/msg/JointTrajectoryPoint"](positions=q + 0.01 * i, velocities=np.zeros(0), accelerations=np.zeros(0),
                                                                   effort=np.zeros(0), time_from_start=_duration(i * 100 * MS)) for i in range(16)]
            bag.write(graph.ACTION_CHUNK, T["trajectory_msgs/msg/JointTrajectory"](header=_header(t), joint_names=list(JOINT_NAMES), points=points),
                      stamp_ns=WALL_NS + t + 60 * MS)
            bag.write(graph.POLICY_LATENCY, T["std_msgs/msg/Float32"](data=30.0 + k), stamp_ns=WALL_NS + t + 60 * MS)
            bag.write(graph.GRAPH_LATENCY, T["std_msgs/msg/Float32"](data=55.0 + k), stamp_ns=WALL_NS + t + 60 * MS)
            bag.write(graph.JOINT_COMMANDS, jointstate(header=_header(t + 61 * MS), name=list(JOINT_NAMES), position=q + 0.01,
                                                       velocity=np.zeros(0), effort=np.zeros(0)), stamp_ns=WALL_NS + t + 62 * MS)
            bag.write(graph.REWARD, T["std_msgs/msg/Float32"](data=-0.1 * k), stamp_ns=WALL_NS + t + 62 * MS)
            bag.write(graph.CLOCK, T["rosgraph_msgs/msg/Clock"](clock=_header(t).stamp), stamp_ns=WALL_NS + t + MS)
        bag.write(graph.STATUS, T["std_msgs/msg/String"](data="bridge: warn: chunk ignored: bridge disabled"), stamp_ns=WALL_NS + 250 * MS)
        bag.write(graph.ESTOP, T["std_msgs/msg/Bool"](data=True), stamp_ns=WALL_NS + 260 * MS)
        bag.write(graph.EPISODE, T["std_msgs/msg/String"](data=json.dumps({"task": "reach"})), stamp_ns=WALL_NS + 270 * MS)
        bag.write("/foreign", T["std_msgs/msg/String"](data="not the graph's"), stamp_ns=WALL_NS + 270 * MS)


def test_a_graph_bag_shows_every_shown_topic_on_the_sensor_clock(tmp_path, capsys):
    write_graph_bag(tmp_path / "graph_bag", frames=3)
    out = tmp_path / "graph.rrd"
    assert cli(["viz", "--bag", str(tmp_path / "graph_bag"), "--save", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    counts = {topic: t["count"] for topic, t in bag_info(tmp_path / "graph_bag")["topics"].items()}
    assert set(SHOWN) <= set(counts)  # the bag exercises every shown topic
    assert report["logged"] == {topic: counts[topic] for topic in SHOWN} and report["unusable"] == {}
    assert report["not_shown"] == {graph.CLOCK: 3, "/foreign": 1} and report["one_clock"] is False
    assert report["derived"] == {"chunk_age_ms": 3, "points_age_ms": 3}
    rows, stamps, values, _ = read_rrd(out)
    for topic in SHOWN:
        assert rows[ENTITY[topic]] == counts[topic], topic
    for joint in JOINT_NAMES:
        assert rows[f"/chunk/{joint}"] == rows[f"/commands/{joint}"] == counts[graph.ACTION_CHUNK]
    # header-less messages land on sim time: log time - (the least delayed sensor message's log time - stamp: 5 ms
    # for the clouds and the joint states alike)
    assert stamps["/status"] == [245 * MS] and stamps["/estop"] == [255 * MS] and stamps["/instruction"] == [-3 * MS]
    assert sorted(stamps["/latency/policy_ms"]) == [(k + 1) * 100 * MS + 55 * MS for k in range(3)]
    # a chunk's age: its receipt on the sensor clock - its (the camera's) stamp, logged at that stamp
    assert sorted(stamps["/latency/chunk_age_ms"]) == [(k + 1) * 100 * MS for k in range(3)]
    assert np.allclose(np.ravel(values["/latency/chunk_age_ms"]), 55.0) and np.allclose(np.ravel(values["/latency/points_age_ms"]), 15.0)
    assert sorted(stamps[ENTITY[graph.ACTION_CHUNK]]) == sorted(stamps[ENTITY[graph.CLOUD]])


def test_shown_and_not_shown_cover_the_graph_once():
    assert not set(SHOWN) & set(NOT_SHOWN)
    assert set(SHOWN) | set(NOT_SHOWN) == set(graph.MESSAGE_TYPES)


def test_sensor_clock_maps_log_times_onto_stamps():
    assert SensorClock([], []).to_stamp(123) == 123
    same = SensorClock([10 * MS, 20 * MS], [2 * MS, 3 * MS])  # one clock: a few ms of delivery delay
    assert same.one_clock and same.to_stamp(15 * MS) == 15 * MS
    wall = SensorClock([WALL_NS + 100 * MS, WALL_NS + 200 * MS, WALL_NS + 5000 * MS], [WALL_NS + 9 * MS, WALL_NS + 5 * MS, WALL_NS + 7 * MS])
    assert not wall.one_clock
    assert wall.to_stamp(WALL_NS + 150 * MS) == 145 * MS  # the smallest offset within 1 s
    assert wall.to_stamp(WALL_NS + 4500 * MS) == 4493 * MS  # only the message at 5 s is within 1 s
    assert wall.to_stamp(WALL_NS + 2500 * MS) == 2495 * MS  # none within 1 s: the nearest one's (at 200 ms)
    assert wall.to_stamp(WALL_NS + 3000 * MS) == 2993 * MS  # (at 5 s)


def test_a_missing_bag_is_one_line_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "x.rrd"
    assert cli(["viz", "--bag", str(tmp_path / "nope"), "--save", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0 and "bag not found" in err and "nope" in err
    assert not out.exists()


def test_a_bag_without_graph_topics_is_refused(tmp_path, capsys):
    with BagWriter(tmp_path / "foreign") as bag:
        bag.write("/chatter", T["std_msgs/msg/String"](data="hello"), stamp_ns=1)
        bag.write(graph.CLOCK, T["rosgraph_msgs/msg/Clock"](clock=_header(1).stamp), stamp_ns=1)  # a graph topic viz does not show
    out = tmp_path / "x.rrd"
    assert cli(["viz", "--bag", str(tmp_path / "foreign"), "--save", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0 and "no messages on any topic of the t3dp graph" in err and "/chatter (1)" in err
    assert not out.exists()


@pytest.mark.parametrize("where", ["under_a_file", "a_folder"])
def test_an_unwritable_save_path_is_one_line(tmp_path, capsys, where):
    (tmp_path / "file").write_text("x")
    out = tmp_path / "file" / "x.rrd" if where == "under_a_file" else tmp_path
    assert cli(["viz", "--bag", str(SHIPPED), "--save", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0 and "cannot write the Rerun recording" in err and str(out) in err


@pytest.mark.parametrize("mode", [["--bag", str(SHIPPED)], ["--live"], ["--bag", str(SHIPPED), "--spawn"]])
def test_no_display_and_no_save_is_refused(monkeypatch, capsys, mode):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert cli(["viz", *mode]) == 1
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0 and "no display" in err and "--save" in err


def test_live_runs_the_viz_node_with_the_options(tmp_path, monkeypatch, ctx):
    """--live hands the viz node its outputs and options and returns run_node's exit code (0 after Ctrl-C)."""
    from t3dp_nodes import viz_node

    calls = []
    monkeypatch.setattr(viz_node, "run_node", lambda make, **kw: calls.append((make, kw)) or 0)
    out = tmp_path / "live.rrd"
    assert cli(["viz", "--live", "--save", str(out), "--raw-every", "2", "--use-sim-time"]) == 0
    (make, kw), = calls
    assert kw["name"] == "viz" and kw["lifecycle"] is False
    node = make(context=ctx)
    try:
        assert node.values["rrd"] == str(out) and node.values["raw_every"] == 2 and node.values["spawn"] is False
        assert node.values["connect_url"] == "" and node.get_parameter("use_sim_time").value is True
    finally:
        node.destroy_node()
    assert out.is_file()
