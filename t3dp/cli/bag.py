"""``t3dp bag ...``: inspect bags and turn them into training data.

    t3dp bag info bags/pill_000
    t3dp bag to-dataset bags/pill_* --out demos.zarr [--calibration FILE] [--task T] [--reward topic|tool_distance]
"""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bag", help="ROS 2 bags (MCAP): info, to-dataset")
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
    conv.add_argument("--overwrite", action="store_true")
    conv.set_defaults(func=_to_dataset)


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
                         reward=args.reward, overwrite=args.overwrite)
    print(json.dumps(ds.summary()))
    return 0
