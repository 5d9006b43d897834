"""``t3dp bench TARGET --json``: speed and memory figures as one JSON object (never timed tests).

    t3dp bench preprocess --json
"""

from __future__ import annotations

import argparse
import json
import platform
from typing import Callable

from t3dp.cli import CommandError

#: bench target -> (help, add_arguments, run). Other issues add their targets here.
BENCHES: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], dict]]] = {}


def bench(name: str, help: str, add_arguments: Callable[[argparse.ArgumentParser], None] = lambda p: None):
    def deco(run: Callable[[argparse.Namespace], dict]):
        BENCHES[name] = (help, add_arguments, run)
        return run

    return deco


def _preprocess_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--iters", type=int, default=200, help="timed runs (>= 100)")
    p.add_argument("--calibration", default=None, help="calibration YAML (default: the twin's)")


@bench("preprocess", "decode + transform + crop + 512-point FPS of a 640x480 realsense cloud", _preprocess_args)
def _preprocess(args: argparse.Namespace) -> dict:
    from t3dp_core.calibration import load_calibration
    from t3dp_core.calibration.defaults import twin_calibration
    from t3dp_core.pointcloud.bench import bench_preprocess, pin_to_one_core

    if args.iters < 100:
        raise CommandError("--iters must be >= 100")
    cpu = pin_to_one_core()
    calib = load_calibration(args.calibration) if args.calibration else twin_calibration()
    result = bench_preprocess(calibration=calib, iters=args.iters, progress=not args.json)
    result["cpu"] = cpu
    return result


def _language_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--iters", type=int, default=100)
    p.add_argument("--model", default="minilm", help="text encoder: minilm, clip or a local path")
    p.add_argument("--threads", type=int, default=1)


@bench("language", "one instruction through the (LoRA) text encoder", _language_args)
def _language(args: argparse.Namespace) -> dict:
    from t3dp_core.models.bench_language import bench_language
    from t3dp_core.pointcloud.bench import pin_to_one_core

    cpu = pin_to_one_core() if args.threads == 1 else "unpinned"
    return {**bench_language(model=args.model, iters=args.iters, threads=args.threads), "cpu": cpu}


def _policy_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="cpu", help="DP3 size preset: cpu or paper")
    p.add_argument("--iters", type=int, default=50)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--cond-dim", type=int, default=256, help="language condition width (0: the DP3 baseline)")


@bench("policy", "one 10-step DDIM action chunk of the DP3 policy", _policy_args)
def _policy(args: argparse.Namespace) -> dict:
    from t3dp_core.bench_policy import bench_policy
    from t3dp_core.pointcloud.bench import pin_to_one_core

    cpu = pin_to_one_core() if args.threads == 1 else "unpinned"
    iters = args.iters if args.preset != "paper" else min(args.iters, 10)
    return {**bench_policy(preset=args.preset, iters=iters, threads=args.threads, cond_dim=args.cond_dim), "cpu": cpu, "target_p50_ms": 30.0}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks that print JSON")
    bsub = p.add_subparsers(dest="bench_target", metavar="TARGET")
    bsub.required = True
    for name, (help_text, add_arguments, run) in BENCHES.items():
        bp = bsub.add_parser(name, help=help_text)
        bp.add_argument("--json", action="store_true", help="print only the JSON object")
        add_arguments(bp)
        bp.set_defaults(func=lambda args, run=run: _run(args, run))


def _run(args: argparse.Namespace, run: Callable[[argparse.Namespace], dict]) -> int:
    result = run(args)
    result.setdefault("machine", f"{platform.machine()} {platform.processor() or ''}".strip())
    print(json.dumps(result, indent=None if args.json else 2))
    return 0
