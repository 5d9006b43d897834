"""``t3dp train STAGE``: the T3DP training stages.

    t3dp train behavior --dataset demos.zarr --out runs/pill/behavior [--config stage1.yaml] [--steps N] [--seed S] [--resume]
"""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the T3DP stages")
    tsub = p.add_subparsers(dest="train_stage", metavar="STAGE")
    tsub.required = True
    b = tsub.add_parser("behavior", help="stage I: behaviour encoder + reward decoder")
    b.add_argument("--dataset", required=True, help="demonstration dataset (.zarr)")
    b.add_argument("--out", required=True, help="run folder (checkpoints, config.yaml, loss.csv, loss.png)")
    b.add_argument("--config", default=None, help="BehaviorTrainConfig YAML")
    b.add_argument("--steps", type=int, default=None)
    b.add_argument("--seed", type=int, default=None)
    b.add_argument("--resume", action="store_true", help="continue from OUT/last")
    b.set_defaults(func=_behavior)


def _behavior(args: argparse.Namespace) -> int:
    from t3dp_core.config import load_config
    from t3dp_core.data import DemoDataset
    from t3dp_core.training.behavior import BehaviorTrainConfig, train_behavior

    overrides = {k: v for k, v in (("steps", args.steps), ("seed", args.seed)) if v is not None}
    config = load_config(BehaviorTrainConfig, args.config, **overrides)
    result = train_behavior(dataset=DemoDataset(args.dataset), out=args.out, config=config, resume=args.resume)
    print(json.dumps(result))
    return 0
