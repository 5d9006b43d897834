"""``t3dp bag ...``: inspect bags, turn them into training data, play them into / record them from a live graph.

    t3dp bag info bags/pill_000
    t3dp bag to-dataset bags/pill_* --out demos.zarr [--calibration FILE] [--task T] [--reward topic|tool_distance]
        [--control-period-s 0.1]
    t3dp bag play bags/pill_000 [--rate R] [--loop | --loops N] [--clock] [--restamp] [--topics T ...]
    t3dp bag record OUT --topics T ... [--duration S]

play / record use rclpy (no rosbag2): :mod:`t3dp_nodes.bag_tools` describes timing, /clock, restamping and QoS.
"""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bag", help="ROS 2 bags (MCAP): info, to-dataset, play, record")
    bsub = p.add_subparsers(dest="bag_command", metavar="SUBCOMMAND")
    bsub.required = True
    info = bsub.add_parser("info", help="topics, types, counts and duration")
    info.add_argument("bag")
    info.add_argument("--json", action="store_true")
    info.set_defaults(func=_info)
    conv = bsub.add_parser("to-dataset", help="bags -> training dataset through the deployed preprocessing")
    conv.add_argument("bags", nargs="+")
    conv.add_argument("--out", required=True)
    conv.add_argument("--calibration", default=None, help="calibration YAML (default: the twin's)")
    conv.add_argument("--task", default=None, help="task whose template parses the instruction (bags without /t3dp/episode)")
    conv.add_argument("--split", choices=("train", "heldout"), default=None)
    conv.add_argument("--reward", choices=("topic", "tool_distance"), default="topic")
    conv.add_argument("--control-period-s", type=float, default=None,
                      help="keep the clouds one control period apart (real recordings: e.g. 0.1 for a 30 Hz camera "
                           "and a 10 Hz policy); default: every cloud is a frame (twin bags)")
    conv.add_argument("--overwrite", action="store_true")
    conv.set_defaults(func=_to_dataset)
    play = bsub.add_parser("play", help="publish a bag's messages at the recorded timing (rclpy)")
    play.add_argument("bag")
    play.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1)")
    loop = play.add_mutually_exclusive_group()
    loop.add_argument("--loop", action="store_true", help="play until Ctrl-C")
    loop.add_argument("--loops", type=int, default=1, help="times the bag is played (default 1)")
    play.add_argument("--clock", action="store_true", help="publish /clock (run the graph with use_sim_time)")
    play.add_argument("--restamp", action="store_true", help="map header stamps onto the wall clock")
    play.add_argument("--topics", nargs="+", default=None, help="only these topics (default: all but robot commands)")
    play.add_argument("--allow-command", action="append", default=[], metavar="TOPIC",
                      help="also publish this robot command topic (/joint_ctrl_single: bypasses the bridge; refused "
                           "while a driver subscribes; for the twin only)")
    play.add_argument("--wait-for-subscribers", type=float, default=0.0, metavar="S",
                      help="wait up to S seconds until every topic has a subscriber")
    play.add_argument("--json", action="store_true", help="print the published counts as JSON")
    play.set_defaults(func=_play)
    rec = bsub.add_parser("record", help="record live topics into a new MCAP bag (rclpy, raw bytes)")
    rec.add_argument("out")
    rec.add_argument("--topics", nargs="+", default=None, help="topics (default: the t3dp graph's topics)")
    rec.add_argument("--duration", type=float, default=0.0, help="seconds to record (default: until Ctrl-C)")
    rec.add_argument("--discovery-timeout", type=float, default=2.0, help="seconds to wait for each topic's publisher")
    rec.set_defaults(func=_record)


def _info(args: argparse.Namespace) -> int:
    from t3dp_core.bags import bag_info

    info = bag_info(args.bag)
    if args.json:
        print(json.dumps(info))
        return 0
    print(f"{info['path']}: {info['duration_s']} s")
    for topic, t in sorted(info["topics"].items()):
        print(f"  {topic:40s} {t['type']:32s} {t['count']}")
    return 0


def _to_dataset(args: argparse.Namespace) -> int:
    from t3dp_core.bags.to_dataset import bags_to_dataset
    from t3dp_core.calibration import load_calibration
    from t3dp_core.calibration.defaults import twin_calibration
    from t3dp_core.pointcloud import CloudPreprocessor

    calib = load_calibration(args.calibration) if args.calibration else twin_calibration()
    ds = bags_to_dataset(args.bags, args.out, preprocessor=CloudPreprocessor(calibration=calib), task=args.task, split=args.split,
                         reward=args.reward, control_period_s=args.control_period_s, overwrite=args.overwrite)
    print(json.dumps(ds.summary()))
    return 0


def _play(args: argparse.Namespace) -> int:
    from t3dp_nodes.bag_tools import play_command

    loops = 0 if args.loop else args.loops
    stats = play_command(args.bag, rate=args.rate, loops=loops, clock=args.clock, restamp=args.restamp,
                         topics=args.topics, wait_for_subscribers_s=args.wait_for_subscribers,
                         allow_commands=tuple(args.allow_command))
    if args.json:
        print(json.dumps(stats.to_dict()))
    else:
        print(f"{args.bag}: {sum(stats.published.values())} messages in {stats.wall_s:.2f} s "
              f"({stats.loops} loop(s), at most {stats.max_late_ms:.1f} ms late)")
        for topic, n in sorted(stats.published.items()):
            print(f"  {topic:40s} {n}")
    return 0


def _record(args: argparse.Namespace) -> int:
    from t3dp_nodes.bag_tools import GRAPH_TOPICS, record_command

    counts = record_command(args.out, topics=args.topics or list(GRAPH_TOPICS), duration_s=args.duration,
                            discovery_timeout_s=args.discovery_timeout)
    print(json.dumps({"bag": args.out, "counts": counts}))
    return 0
