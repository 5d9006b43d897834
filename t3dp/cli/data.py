"""``t3dp data info PATH``: what a demonstration dataset holds.

    t3dp data info demos/move_pill_bottle.zarr [--json]
"""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("data", help="inspect demonstration datasets")
    dsub = p.add_subparsers(dest="data_command", metavar="SUBCOMMAND")
    dsub.required = True
    info = dsub.add_parser("info", help="episodes, frames, tasks and specifications per split")
    info.add_argument("path", help="dataset folder (.zarr)")
    info.add_argument("--json", action="store_true", help="print one JSON object")
    info.set_defaults(func=_info)


def _info(args: argparse.Namespace) -> int:
    from t3dp_core.data import DemoDataset

    summary = DemoDataset(args.path).summary()
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"{summary['path']}: {summary['episodes']} episodes, {summary['frames']} frames, tasks: {', '.join(summary['tasks']) or '-'}")
    for split, s in summary["splits"].items():
        lengths = s["episode_length"]
        print(f"  {split}: {s['episodes']} episodes, {s['frames']} frames (length {lengths['min']}-{lengths['max']}), sources: {', '.join(s['sources'])}")
        for task, t in s["tasks"].items():
            print(f"    {task}: {t['episodes']} episodes, {t['specifications']} specifications")
    return 0
