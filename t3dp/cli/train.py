"""``t3dp train STAGE``: the three T3DP stages, alone or in order.

    t3dp train behavior --dataset demos.zarr --out runs/pill/behavior [--config stage1.yaml]
    t3dp train align --variant fine --behavior runs/pill/behavior/best --dataset demos.zarr --out runs/pill/align_fine
    t3dp train policy --variant fine --text runs/pill/align_fine/best --dataset demos.zarr --out runs/pill/policy_fine
    t3dp train all --variant fine --dataset demos.zarr --out runs/pill [--budget recipe | --config pipeline.yaml] [--resume]

Every stage takes ``--config`` (YAML of its dataclass; without it, its part of the ``recipe`` budget), ``--seed`` and ``--steps``, shows a progress bar and
writes config.yaml, loss.csv and loss.png beside its checkpoints, and prints its result as one JSON line
(t3dp_core.training.loop.StageResult.to_dict). Runs under ``torchrun`` unchanged.
"""

from __future__ import annotations

import argparse
import json

from t3dp_core.models.variants import VARIANTS

#: The budget of ``t3dp train all`` (and each stage's config) without --budget or --config, and of ``t3dp experiment
#: run`` without --budget: the configuration the results tables were trained with (t3dp_core.training.budgets).
DEFAULT_BUDGET = "recipe"


def _common(p: argparse.ArgumentParser, *, out_help: str) -> None:
    p.add_argument("--dataset", required=True, help="demonstration dataset (.zarr)")
    p.add_argument("--out", required=True, help=out_help)
    p.add_argument("--config", default=None, help="YAML of the stage's config dataclass (default: its part of the "
                                                  f"{DEFAULT_BUDGET!r} budget, t3dp_core.training.budgets)")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--resume", action="store_true", help="continue from OUT/last (weights, optimiser, schedule)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the T3DP stages")
    tsub = p.add_subparsers(dest="train_stage", metavar="STAGE")
    tsub.required = True
    b = tsub.add_parser("behavior", help="stage I: behaviour encoder + reward decoder")
    _common(b, out_help="run folder (best/, last/, config.yaml, loss.csv, loss.png)")
    b.set_defaults(func=_behavior)
    a = tsub.add_parser("align", help="stage II: language-behaviour alignment (LoRA + projection)")
    _common(a, out_help="run folder (best/ holds the text checkpoint)")
    a.add_argument("--variant", choices=list(VARIANTS), default="fine")
    a.add_argument("--behavior", required=False, help="stage I checkpoint folder (OUT/best of train behavior)")
    a.set_defaults(func=_align)
    po = tsub.add_parser("policy", help="stage III: DP3 policy on the frozen text side; writes OUT/bundle")
    _common(po, out_help="run folder (best/, bundle/)")
    po.add_argument("--variant", choices=list(VARIANTS), default="fine")
    po.add_argument("--text", default=None, help="stage II text checkpoint (not for --variant none)")
    po.add_argument("--preset", default=None, help="DP3 size preset: cpu or paper")
    po.set_defaults(func=_policy)
    al = tsub.add_parser("all", help="stages I, II and III in order (stage I reused when present)")
    _common(al, out_help="run folder")
    al.add_argument("--variant", choices=list(VARIANTS), default="fine")
    al.add_argument("--budget", default=None,
                    help="the stages' budget: a name of t3dp_core.training.budgets.BUDGETS (default recipe: the configuration "
                         "the results tables were trained with; cpu, paper, ...); --config replaces it")
    al.set_defaults(func=_all)


def _overrides(args: argparse.Namespace, **extra) -> dict:
    pairs = {"steps": args.steps, "seed": args.seed, **extra}
    return {k: v for k, v in pairs.items() if v is not None}


def _source(args: argparse.Namespace, section) -> str | dict:
    """A stage's config: --config, else its section of the :data:`DEFAULT_BUDGET` budget (``section(budget)``)."""
    if args.config is not None:
        return args.config
    from t3dp_core.config import config_to_dict
    from t3dp_core.training.budgets import get_budget

    return config_to_dict(section(get_budget(DEFAULT_BUDGET)))


def _behavior(args: argparse.Namespace) -> int:
    from t3dp_core.config import load_config
    from t3dp_core.data import DemoDataset
    from t3dp_core.training.behavior import BehaviorTrainConfig, train_behavior

    config = load_config(BehaviorTrainConfig, _source(args, lambda b: b.behavior), **_overrides(args))
    print(json.dumps(train_behavior(dataset=DemoDataset(args.dataset), out=args.out, config=config, resume=args.resume).to_dict()))
    return 0


def _align(args: argparse.Namespace) -> int:
    from t3dp.cli import CommandError
    from t3dp_core.config import load_config
    from t3dp_core.data import DemoDataset
    from t3dp_core.training.align import AlignTrainConfig, train_align

    if VARIANTS[args.variant].trains_text and not args.behavior:
        raise CommandError(f"--variant {args.variant} needs --behavior (a stage I checkpoint)")
    config = load_config(AlignTrainConfig, _source(args, lambda b: b.align), **_overrides(args, variant=args.variant))
    print(json.dumps(train_align(dataset=DemoDataset(args.dataset), behavior=args.behavior, out=args.out, config=config, resume=args.resume).to_dict()))
    return 0


def _policy(args: argparse.Namespace) -> int:
    from t3dp_core.config import load_config
    from t3dp_core.data import DemoDataset
    from t3dp_core.training.policy import PolicyStageConfig, train_policy

    config = load_config(PolicyStageConfig, _source(args, lambda b: b.policy_config(args.variant)),
                         **_overrides(args, variant=args.variant, preset=args.preset))
    print(json.dumps(train_policy(dataset=DemoDataset(args.dataset), text=args.text, out=args.out, config=config, resume=args.resume).to_dict()))
    return 0


def _all(args: argparse.Namespace) -> int:
    from t3dp_core.config import load_config
    from t3dp_core.data import DemoDataset
    from t3dp_core.training.pipeline import PipelineConfig, train_all

    from t3dp.cli import CommandError

    if args.steps is not None:
        raise CommandError("--steps is per stage: set behavior.steps, align.steps and policy.steps in --config, "
                           "or pick a --budget (t3dp train behavior|align|policy take --steps)")
    if args.config is not None and args.budget is not None:
        raise CommandError("give --config or --budget, not both")
    from t3dp_core.training.budgets import UnknownBudgetError, get_budget

    try:
        config = load_config(PipelineConfig, args.config) if args.config is not None else get_budget(args.budget or DEFAULT_BUDGET)
    except UnknownBudgetError as exc:
        raise CommandError(exc.args[0]) from None
    result = train_all(dataset=DemoDataset(args.dataset), out=args.out, config=config, variant=args.variant, seed=args.seed,
                       resume=args.resume)
    align, policy = result["align"], result["policy"]
    print(json.dumps({"bundle": result["bundle"], "align": str(align.best), "policy_val": policy.best_metric}))
    return 0
