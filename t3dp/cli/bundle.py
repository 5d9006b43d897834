"""``t3dp bundle info B``: what a deployable bundle holds (task, variant, fingerprint, sizes);
``t3dp bundle geometry B``: how its text side lays out a split's specifications.

    t3dp bundle info runs/pill/policy_fine/bundle [--json]
    t3dp bundle geometry runs/pill/align_fine/best --task move_pill_bottle --split dev [--phrasing swapped] [--json]
"""

from __future__ import annotations

import argparse
import json

from t3dp_core.tasks import PHRASINGS, TRAINED_PHRASING


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bundle", help="inspect deployable bundles")
    bsub = p.add_subparsers(dest="bundle_command", metavar="SUBCOMMAND")
    bsub.required = True
    info = bsub.add_parser("info", help="task, variant, text fingerprint, policy size")
    info.add_argument("path")
    info.add_argument("--json", action="store_true")
    info.set_defaults(func=_info)
    geo = bsub.add_parser("geometry", help="Spearman, kNN@3 and the read-out error [cm] of a text side's conditions on a split",
                          description="The conditions a bundle's (or a stage II checkpoint's) text side gives the instructions "
                                      "of a split: Spearman between specification and condition distances, kNN@3, and the "
                                      "read-out error (a ridge fit on the training instructions, scored on the split) [cm].")
    geo.add_argument("path", help="a bundle folder or a text checkpoint folder (text.json)")
    geo.add_argument("--task", default=None, help="the task whose instructions are embedded (default: the bundle's)")
    geo.add_argument("--split", default="dev", choices=("train", "dev", "heldout"))
    geo.add_argument("--phrasing", default=TRAINED_PHRASING, choices=PHRASINGS,
                     help="the wording of the split's instructions (t3dp_core.tasks; default the template every "
                          "demonstration used); the read-out is fitted on the training instructions' template")
    geo.add_argument("--json", action="store_true")
    geo.set_defaults(func=_geometry)


def _info(args: argparse.Namespace) -> int:
    from t3dp_core.bundle import PolicyBundle

    info = PolicyBundle.load(args.path).info()
    if args.json:
        print(json.dumps(info))
        return 0
    for k, v in info.items():
        print(f"{k:>16}: {v}")
    return 0


def _geometry(args: argparse.Namespace) -> int:
    from pathlib import Path

    from t3dp.cli import CommandError
    from t3dp_core.analysis.geometry import condition_geometry
    from t3dp_core.checkpoint import read_json
    from t3dp_core.models.condition import TextConditioner
    from t3dp_core.tasks import TASKS, InstructionError

    path = Path(args.path)
    task = args.task
    if task is None and (path / "bundle.json").is_file():
        task = read_json(path / "bundle.json").get("task")
    if task not in TASKS:
        raise CommandError(f"{path}: name the task with --task ({', '.join(TASKS)})" if task is None else
                           f"unknown task {task!r}; choose from {', '.join(TASKS)}")
    cond = TextConditioner.load(path)
    if cond.cond_dim == 0:
        raise CommandError(f"{path}: variant {cond.variant.name!r} gives no condition")
    try:
        geometry = condition_geometry(cond.embed, task=task, split=args.split, phrasing=args.phrasing)
    except (ValueError, InstructionError) as exc:  # an unknown phrasing; the oracle's parser refusing an untrained one
        raise CommandError(str(exc)) from None
    report = {"path": str(path), "variant": cond.variant.name, "fingerprint": cond.fingerprint, "task": task, "split": args.split,
              "phrasing": args.phrasing, **geometry}
    if args.json:
        print(json.dumps(report))
        return 0
    for k, v in report.items():
        print(f"{k:>16}: {v:.3f}" if isinstance(v, float) else f"{k:>16}: {v}")
    return 0
