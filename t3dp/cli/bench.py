"""``t3dp bench TARGET --json``: speed and memory figures as one JSON object (never timed tests).

    t3dp bench preprocess --json
"""

from __future__ import annotations

import argparse
import json
import platform
from typing import Callable

from t3dp.cli import CommandError
from t3dp_core.models.backend import BACKENDS, DEFAULT_BACKEND
from t3dp_core.pointcloud.synthetic import DEPTH_PROFILES, ROBOT_DEPTH_PROFILE
from t3dp_core.tasks import TASKS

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
    from t3dp_core.bench.preprocess import bench_preprocess, pin_to_one_core

    if args.iters < 100:
        raise CommandError("--iters must be >= 100")
    cpu = pin_to_one_core()
    calib = load_calibration(args.calibration) if args.calibration else twin_calibration()
    result = bench_preprocess(calibration=calib, iters=args.iters, progress=not args.json)
    result["cpu"] = cpu
    return result


def _language_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--iters", type=int, default=None, help="timed calls of each path (default 300)")
    p.add_argument("--model", default="minilm", help="text encoder: minilm, clip or a local path")
    p.add_argument("--threads", type=int, default=1)


@bench("language", "one instruction through the (LoRA) text encoder", _language_args)
def _language(args: argparse.Namespace) -> dict:
    from t3dp_core.bench.language import bench_language
    from t3dp_core.bench.preprocess import pin_to_one_core

    cpu = pin_to_one_core() if args.threads == 1 else "unpinned"
    iters = {} if args.iters is None else {"iters": args.iters}
    return {**bench_language(model=args.model, threads=args.threads, **iters), "cpu": cpu}


def _policy_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="cpu", help="DP3 size preset: cpu or paper")
    p.add_argument("--iters", type=int, default=50)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--cond-dim", type=int, default=256, help="language condition width (0: the DP3 baseline)")


@bench("policy", "one 10-step DDIM action chunk of the DP3 policy", _policy_args)
def _policy(args: argparse.Namespace) -> dict:
    from t3dp_core.bench.policy import bench_policy
    from t3dp_core.models.dp3 import PRESETS
    from t3dp_core.bench.preprocess import pin_to_one_core

    if args.preset not in PRESETS:
        raise CommandError(f"unknown preset {args.preset!r}; choose from {', '.join(PRESETS)}")
    cpu = pin_to_one_core() if args.threads == 1 else "unpinned"
    iters = args.iters if args.preset != "paper" else min(args.iters, 10)
    result = bench_policy(preset=args.preset, iters=iters, threads=args.threads, cond_dim=args.cond_dim)
    return {**result, "cpu": cpu, "target_speedup": 1.5, "meets_target": bool(result["speedup"] >= 1.5)}


def _train_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="cpu", help="DP3 size preset: cpu or paper")
    p.add_argument("--batch-size", type=int, default=32, help="batch of the optimised path (the baseline's is 32)")
    p.add_argument("--steps", type=int, default=10, help="timed steps per path and round")
    p.add_argument("--rounds", type=int, default=3, help="alternating rounds (median reported)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16"), help="the optimised path's precision")


@bench("train", "stage III (and stage I) training throughput [samples/s]: the optimised step against the plain one", _train_args)
def _train(args: argparse.Namespace) -> dict:
    from t3dp_core.models.dp3 import PRESETS
    from t3dp_core.bench.preprocess import pin_to_one_core
    from t3dp_core.bench.training import bench_train

    if args.preset not in PRESETS:
        raise CommandError(f"unknown preset {args.preset!r}; choose from {', '.join(PRESETS)}")
    if min(args.batch_size, args.steps, args.rounds, args.threads) < 1:
        raise CommandError("--batch-size, --steps, --rounds and --threads must be >= 1")
    cpu = pin_to_one_core() if args.threads == 1 else "unpinned"
    return {**bench_train(preset=args.preset, batch_size=args.batch_size, steps=args.steps, rounds=args.rounds,
                          threads=args.threads, precision=args.precision), "cpu": cpu}


def _sim_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--frames", type=int, default=30, help="depth frames timed (after 2 warm-up frames)")
    p.add_argument("--task", default="move_pill_bottle", choices=tuple(TASKS))
    p.add_argument("--physics-steps", type=int, default=5000, help="mj_step calls timed")


@bench("sim", "the twin: one 640x480 depth frame (render_ms) and physics steps per second", _sim_args)
def _sim(args: argparse.Namespace) -> dict:
    from t3dp_sim.bench import bench_sim

    if args.frames < 1 or args.physics_steps < 1:
        raise CommandError("--frames and --physics-steps must be >= 1")
    return bench_sim(frames=args.frames, task=args.task, physics_steps=args.physics_steps)


def _graph_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bag", default=None, help="bag to replay (default: twin frames recorded by the bench)")
    p.add_argument("--bundle", default=None, help="bundle (default: an untrained cpu-preset bundle)")
    p.add_argument("--rate-hz", type=float, default=30.0, help="cloud rate of the replay [Hz]")
    p.add_argument("--frames", type=int, default=90, help="twin frames recorded when no --bag is given")
    p.add_argument("--joint-states-per-frame", type=int, default=8, help="joint states per recorded 32 ms twin frame (8: 250 Hz)")
    p.add_argument("--camera", default=ROBOT_DEPTH_PROFILE, choices=tuple(DEPTH_PROFILES),
                   help=f"depth profile of the recorded twin frames (default {ROBOT_DEPTH_PROFILE}, the robot's: 2.0 MB "
                        "clouds; 640x480: 6.1 MB)")
    p.add_argument("--duration-s", type=float, default=60.0, help="replay length [s] (the bag is looped)")
    p.add_argument("--loops", type=int, default=None, help="times the bag is played (overrides --duration-s)")
    p.add_argument("--replan-every", type=int, default=-1,
                   help="the policy's replan_every (-1: the bundle's n_action_steps, as deployed; 1: every observation)")
    p.add_argument("--threads", type=int, default=1, help="the policy's torch threads")
    p.add_argument("--inference", default=DEFAULT_BACKEND, choices=BACKENDS,
                   help=f"the policy's denoiser backend (default {DEFAULT_BACKEND}, the node's)")
    p.add_argument("--max-state-age-ms", type=float, default=100.0, help="perception's joint-state pairing window [ms]")
    p.add_argument("--perception-max-rate-hz", type=float, default=None,
                   help="perception's max_rate_hz (default: the deployed 10 Hz; 0 = every cloud of the 30 Hz replay)")
    p.add_argument("--in-process", action="store_true",
                   help="perception + policy in one process (as t3dp up --single-process); default: a process per "
                        "node, as t3dp up runs them")


@bench("graph", "a bag replayed at 30 Hz through perception + policy: cloud stamp -> chunk latency", _graph_args)
def _graph(args: argparse.Namespace) -> dict:
    from t3dp_nodes.bench.graph import bench_graph

    if args.rate_hz <= 0 or args.frames < 3 or (args.loops is not None and args.loops < 1) or args.duration_s <= 0:
        raise CommandError("--rate-hz and --duration-s must be > 0, --frames >= 3 and --loops >= 1")
    if args.joint_states_per_frame < 1:
        raise CommandError("--joint-states-per-frame must be >= 1")
    if args.perception_max_rate_hz is not None and not args.perception_max_rate_hz >= 0:
        raise CommandError("--perception-max-rate-hz must be >= 0 (0 = every cloud)")
    if args.replan_every == 0 or args.replan_every < -1:
        raise CommandError("--replan-every must be -1 (the bundle's) or >= 1")
    return bench_graph(bag=args.bag, bundle=args.bundle, rate_hz=args.rate_hz, frames=args.frames, loops=args.loops,
                       duration_s=args.duration_s, replan_every=args.replan_every,
                       joint_states_per_frame=args.joint_states_per_frame, camera=args.camera,
                       torch_threads=args.threads, inference=args.inference, max_state_age_ms=args.max_state_age_ms,
                       **({} if args.perception_max_rate_hz is None else {"max_rate_hz": args.perception_max_rate_hz}),
                       in_process=args.in_process, progress=not args.json)


def _soak_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--minutes", type=float, required=True, help="length of the run [min] after the bring-up (the issue: 30)")
    p.add_argument("--task", default="move_pill_bottle", choices=tuple(TASKS), help="the twin's task")
    p.add_argument("--bundle", default=None, help="policy bundle (default: the shipped bundles/move_pill_bottle_slots)")
    p.add_argument("--sample-s", type=float, default=10.0, help="RSS sampling period [s]")
    p.add_argument("--window-s", type=float, default=60.0, help="latency / command window [s]")
    p.add_argument("--warmup-s", type=float, default=None,
                   help="start RSS = the first sample at or after this [s] (default: min(60 s, 10 %% of the run))")
    p.add_argument("--config", default=None, help="params file (default: the shipped config/params.yaml)")
    p.add_argument("--log-dir", default=None, help="the nodes' logs (default: as t3dp up, under ~/.ros/log/t3dp_up)")
    p.add_argument("--startup-timeout", type=float, default=180.0, help="seconds a node may take to become active")


@bench("soak", "the twin graph as t3dp up --twin runs it, for --minutes: RSS growth per process, commands, "
               "status errors, restarts, latency over time", _soak_args)
def _soak(args: argparse.Namespace) -> dict:
    from t3dp_nodes.bench.soak import BenchSoakError, bench_soak
    from t3dp_nodes.graph import DEFAULT_PARAMS_FILE

    try:
        return bench_soak(minutes=args.minutes, task=args.task, bundle=args.bundle, sample_s=args.sample_s,
                          window_s=args.window_s, warmup_s=args.warmup_s, config=args.config or DEFAULT_PARAMS_FILE,
                          log_dir=args.log_dir, startup_timeout_s=args.startup_timeout, progress=not args.json)
    except BenchSoakError as exc:
        raise CommandError(str(exc)) from None


def _discovery_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tries", type=int, default=8, help="fresh subscriber processes per profile (>= 2)")
    p.add_argument("--profile", default=None, help="Fast DDS profile (default: the shipped config/fastdds_shm.xml); "
                   "the baseline is the same file without its discovery settings")


@bench("discovery", "a fresh process joining the graph: rclpy.init -> first message from a running node, with the "
                    "shipped Fast DDS profile and with Fast DDS's default discovery settings", _discovery_args)
def _discovery(args: argparse.Namespace) -> dict:
    from t3dp_nodes.bench.discovery import BenchDiscoveryError, bench_discovery

    try:
        return bench_discovery(tries=args.tries, profile=args.profile)
    except (BenchDiscoveryError, ValueError) as exc:
        raise CommandError(str(exc)) from None


def _clouds_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=10.0, help="measured seconds per subscriber block")
    p.add_argument("--rate-hz", type=float, default=30.0, help="the publisher's cloud rate [Hz] (the D435i's 30)")
    p.add_argument("--blocks", type=int, default=3, help="subscriber blocks per allocator, alternating")


@bench("clouds", "CPU per 640x480 camera cloud taken by a node, with the node allocator settings every t3dp node "
                 "runs with and with glibc's defaults (the baseline)", _clouds_args)
def _clouds(args: argparse.Namespace) -> dict:
    from t3dp_nodes.bench.clouds import BenchCloudsError, bench_clouds

    try:
        return bench_clouds(seconds=args.seconds, rate_hz=args.rate_hz, blocks=args.blocks)
    except (BenchCloudsError, ValueError) as exc:
        raise CommandError(str(exc)) from None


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
