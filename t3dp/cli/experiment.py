"""``t3dp experiment run --task T``: the unseen-specification experiment on the twin (see t3dp_sim.experiment).

    t3dp experiment run --task move_pill_bottle [--seeds 0 1 2] [--budget recipe|cpu] [--episodes 20] [--starts 3 --workers 2] [--out results/move_pill_bottle]
"""

from __future__ import annotations

import argparse

from t3dp.cli.train import DEFAULT_BUDGET
from t3dp_core.models.variants import VARIANTS
from t3dp_core.tasks import TASKS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("experiment", help="DP3 vs raw vs global vs fine on held-out specifications in the twin")
    esub = p.add_subparsers(dest="experiment_command", metavar="SUBCOMMAND")
    esub.required = True
    run = esub.add_parser("run", help="make/reuse demos, train all variants, evaluate, analyse, write results/")
    run.add_argument("--task", required=True, choices=tuple(TASKS))
    run.add_argument("--seeds", type=int, nargs="+", default=[0])
    # the registry's order (torch-free; t3dp_sim.experiment would load torch at start-up); a test keeps it VARIANT_ORDER
    variants = list(VARIANTS)
    run.add_argument("--variants", nargs="+", default=variants, choices=variants,
                     help="spec is the oracle ceiling (the parsed numbers, not language)")
    run.add_argument("--budget", default=DEFAULT_BUDGET,
                     help="optimisation budget of every stage: a name of t3dp_core.training.budgets.BUDGETS (default "
                          "recipe: the tables since session 15, hours per seed here; cpu: the first tables, minutes per "
                          "variant; paper, ...); an unknown name is refused with the list")
    run.add_argument("--episodes", type=int, default=None, help="evaluation episodes per split (default: all 20)")
    run.add_argument("--no-train-eval", action="store_true", help="skip the training-split evaluation (held-out and dev only)")
    run.add_argument("--starts", type=int, default=1, help="evaluation start configurations per specification (3: the powered tables)")
    run.add_argument("--demo-starts", type=int, default=None,
                     help="training demonstrations per specification (default t3dp_sim.experiment.DEMO_STARTS = 5, chosen "
                          "on dev; 1: the earlier tables)")
    run.add_argument("--workers", type=int, default=1, help="evaluation episodes in this many processes at once (2: both cores)")
    run.add_argument("--out", default=None, help="default results/<task>")
    run.set_defaults(func=_run)
    curve = esub.add_parser("curve", help="success against training length: every snapshot of a stage III run on train/dev",
                            description="Evaluates RUN/snapshots/step<k>/bundle (PolicyStageConfig.snapshot_steps) on the "
                                        "chosen splits (train, dev; never heldout) and writes RUN/curve.json and curve.png.")
    curve.add_argument("--run", required=True, help="stage III output folder (holds snapshots/)")
    curve.add_argument("--task", required=True, choices=tuple(TASKS))
    curve.add_argument("--splits", nargs="+", default=["train", "dev"], choices=["train", "dev"])
    curve.add_argument("--starts", type=int, default=1)
    curve.add_argument("--workers", type=int, default=1)
    curve.add_argument("--seed", type=int, default=1000, help="evaluation seed (default 1000: no training seed)")
    curve.set_defaults(func=_curve)


def _run(args: argparse.Namespace) -> int:
    from t3dp_sim.experiment import markdown_table, run_experiment

    summary = run_experiment(task=args.task, out=args.out or f"results/{args.task}", seeds=tuple(args.seeds), variants=tuple(args.variants),
                             budget=args.budget, episodes=args.episodes, eval_train=not args.no_train_eval,
                             starts=args.starts, workers=args.workers,
                             **({} if args.demo_starts is None else {"demo_starts": args.demo_starts}))
    print(markdown_table(summary))
    return 0


def _curve(args: argparse.Namespace) -> int:
    from t3dp.cli import CommandError
    from t3dp_sim.curve import CurveError, training_curve

    try:
        curve = training_curve(args.run, task=args.task, splits=tuple(args.splits), starts=args.starts, seed=args.seed,
                               workers=args.workers)
    except CurveError as exc:
        raise CommandError(str(exc)) from None
    for p in curve["points"]:
        cells = ", ".join(f"{s} {p[s]['success_rate'] * 100:.0f} % [{p[s]['success_ci95']['low'] * 100:.0f}, "
                          f"{p[s]['success_ci95']['high'] * 100:.0f}]" for s in curve["splits"])
        print(f"step {p['step']:6d}: {cells}")
    return 0
