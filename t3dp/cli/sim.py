"""``t3dp sim ...``: the MuJoCo twin: expert demonstrations (dataset + bags), closed-loop evaluation, splits.

    t3dp sim demos --task reach --split train --out demos/ [--bags] [--noise] [--seed 0] [--camera 424x240]
    t3dp sim eval --bundle runs/reach/policy_fine/bundle --task reach --split heldout [--episodes N] [--starts 3] [--workers 2] [--json] [--rrd run.rrd]
        [--camera 424x240]
    t3dp sim targets --task move_pill_bottle --out splits.png
    t3dp sim expert --task move_stapler [--split heldout] [--json]

Specification i of a split runs from start configuration i (train: ``start_configurations(20, seed=0)``,
held-out: ``seed=1``; :data:`t3dp_sim.demos.START_SEEDS`). Off-screen rendering uses ``MUJOCO_GL`` (egl unless
set).
"""

from __future__ import annotations

import argparse
import json
import sys

from t3dp.cli import CommandError
from t3dp_core.deploy.bridge import SCHEDULES
from t3dp_core.deploy.planner import CONSISTENCY_ON
from t3dp_core.models.backend import BACKENDS, DEFAULT_BACKEND
from t3dp_core.pointcloud.synthetic import DEPTH_PROFILES
from t3dp_core.tasks import PHRASINGS, TASKS, TRAINED_PHRASING

TASK_CHOICES = tuple(TASKS)
SPLIT_CHOICES = ("train", "heldout", "dev")
CAMERA_CHOICES = tuple(DEPTH_PROFILES)


def _node(args: argparse.Namespace) -> int:
    from t3dp_nodes.twin_node import main

    ros = ["--ros-args", "-p", f"task:={args.task}"]
    if args.instruction:
        ros += ["-p", f"instruction:={args.instruction}"]
    extra = [a for a in args.ros_args if a != "--ros-args"]
    return main(ros + extra)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="MuJoCo twin: demos, eval, targets, expert")
    ssub = p.add_subparsers(dest="sim_command", metavar="SUBCOMMAND")
    ssub.required = True

    d = ssub.add_parser("demos", help="expert demonstrations of a split -> DIR/<task>_<split>.zarr (+ bags)",
                        description="Run the scripted expert with rendering on every specification of the split "
                                    "(paired with start configuration i), keep the successful episodes and write "
                                    "DIR/<task>_<split>.zarr; with --bags also one ROS 2 bag (MCAP) per episode "
                                    "under DIR/bags/<task>_<split>_<i:03d> with the real robot's topics.")
    d.add_argument("--task", required=True, choices=TASK_CHOICES)
    d.add_argument("--split", required=True, choices=SPLIT_CHOICES)
    d.add_argument("--out", required=True, help="output folder")
    d.add_argument("--bags", action="store_true", help="also write one bag per kept episode")
    d.add_argument("--noise", action="store_true", help="D435i depth noise (stereo z^2 noise + 1%% dropout)")
    d.add_argument("--seed", type=int, default=0, help="base seed; episode i uses seed + i (default 0)")
    d.add_argument("--episodes", type=int, default=None, help="only the first N specifications (default all 20)")
    d.add_argument("--starts", type=int, default=1,
                   help="demonstrations per specification, each from another object start (default 1)")
    d.add_argument("--coverage", type=int, default=None,
                   help="with --split train: N training specifications (1-40; the paper's coverage runs): N of the "
                        "20 spread over the region, or the 20 and N-20 more; DIR/<task>_train_cN.zarr")
    d.add_argument("--camera", default=CAMERA_CHOICES[0], choices=CAMERA_CHOICES,
                   help="depth profile of the rendered cloud (212x120: 424x240 + decimation filter 2)")
    d.add_argument("--max-frames", type=int, default=None, help="truncate each episode to N frames (use with --keep-failed)")
    d.add_argument("--keep-failed", action="store_true", help="keep unsuccessful (or truncated) episodes too")
    d.add_argument("--overwrite", action="store_true", help="replace an existing dataset / bags of this task and split")
    d.add_argument("--json", action="store_true", help="print the summary as one JSON object, no progress bar")
    d.set_defaults(func=_demos)

    e = ssub.add_parser("eval", help="closed-loop success of a policy bundle on a split",
                        description="Closed loop in process, through the robot's execution path: the policy node's "
                                    "planner (history, replan gate, lead, consistency) and the bridge's logic (timed "
                                    "schedule, limits, max step, watchdog) with the robot's defaults, each chunk handed "
                                    "to the bridge --latency-steps control periods after its observation, until "
                                    "success-and-settled or the step limit. Reports success rate, final error [cm], "
                                    "episode length [steps] and policy latency p50 [ms].")
    e.add_argument("--bundle", required=True, help="bundle folder (t3dp train ... output)")
    e.add_argument("--task", required=True, choices=TASK_CHOICES)
    e.add_argument("--split", default="heldout", choices=SPLIT_CHOICES)
    e.add_argument("--episodes", type=int, default=None, help="only the first N specifications (default all 20)")
    e.add_argument("--starts", type=int, default=1, help="start configurations per specification (default 1: the split's own)")
    e.add_argument("--workers", type=int, default=1, help="episodes run in this many processes at once (one core each)")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--max-steps", type=int, default=None, help="episode step limit [control steps] (default the task's)")
    e.add_argument("--latency-steps", type=int, default=None,
                   help="chunks reach the bridge this many control periods after their observation (default 1: the "
                        "robot graph's latency; 0: at once)")
    e.add_argument("--inference", default=DEFAULT_BACKEND, choices=BACKENDS,
                   help="how the denoiser runs (t3dp_core.models.inference; default onnx, the robot's: eager's actions "
                        "within float32 rounding; traced: bit-identical at the cpu widths)")
    e.add_argument("--schedule", default=None, choices=SCHEDULES, help="the bridge's chunk schedule (default: the robot's)")
    e.add_argument("--blend-steps", type=int, default=None, help="the bridge's blend_steps (default: the robot's)")
    e.add_argument("--lead-steps", type=int, default=None, help="the planner's lead_steps (default: the robot's)")
    e.add_argument("--replan-every", type=int, default=None, help="the planner's replan_every (default: the robot's)")
    e.add_argument("--consistency", type=float, default=None, help="the planner's consistency (default: the robot's)")
    e.add_argument("--consistency-on", default=None, choices=CONSISTENCY_ON, help="the planner's consistency_on (default: the robot's)")
    e.add_argument("--camera", default=CAMERA_CHOICES[0], choices=CAMERA_CHOICES,
                   help="depth profile the twin renders (default 640x480, the demonstrations' own): a bundle's success "
                        "at the profile the robot's camera runs")
    e.add_argument("--phrasing", default=TRAINED_PHRASING, choices=PHRASINGS,
                   help="the wording of each episode's instruction (t3dp_core.tasks; default the template every "
                        "demonstration used; the others no demonstration used, and the robot's language node refuses)")
    e.add_argument("--rrd", default=None, help="write a Rerun recording (.rrd)")
    e.add_argument("--json", action="store_true", help="print the report as one JSON object, no progress bar")
    e.set_defaults(func=_eval)

    c = ssub.add_parser("compare", help="success of evaluation reports and their differences, paired per specification",
                        description="Read `t3dp sim eval --json` reports of the same split, episodes and evaluation seed "
                                    "(e.g. one bundle under two execution settings, or two bundles): each one's success "
                                    "with its 95 %% interval (bootstrap over specifications) and outcomes, then each "
                                    "report minus the first, paired per specification.")
    c.add_argument("reports", nargs="+", help="report JSON files (the first is the reference)")
    c.add_argument("--json", action="store_true", help="print one JSON object")
    c.set_defaults(func=_compare)

    t = ssub.add_parser("targets", help="PNG of the training / held-out targets over the feasible region",
                        description="Plot the task's 20 training and 20 held-out specifications (t3dp_core.tasks.plot_splits).")
    t.add_argument("--task", required=True, choices=TASK_CHOICES)
    t.add_argument("--out", required=True, help="PNG path")
    t.set_defaults(func=_targets)

    x = ssub.add_parser("expert", help="scripted expert success rate on a split (physics only)",
                        description="Expert success on the split, specification i with start configuration i "
                                    "(train: starts seed 0, heldout: seed 1; --seed overrides), without rendering.")
    x.add_argument("--task", required=True, choices=TASK_CHOICES)
    x.add_argument("--split", default="train", choices=SPLIT_CHOICES)
    x.add_argument("--seed", type=int, default=None, help="start-configuration and episode seed (default per split)")
    x.add_argument("--json", action="store_true", help="print one JSON object")
    x.set_defaults(func=_expert)

    n = ssub.add_parser("node", help="the twin as a ROS 2 node: realsense clouds, /joint_states_single, /clock; "
                        "obeys /joint_ctrl_single like the AgileX driver")
    n.add_argument("--task", required=True, choices=TASK_CHOICES)
    n.add_argument("--instruction", default="", help="the episode's target as an instruction (success reporting)")
    n.add_argument("ros_args", nargs=argparse.REMAINDER, help="extra arguments after --ros-args (e.g. -p camera_noise:=true)")
    n.set_defaults(func=_node)


def _demos(args: argparse.Namespace) -> int:
    from t3dp_sim.demos import DemoError, record_demos

    try:
        summary = record_demos(args.task, split=args.split, out=args.out, bags=args.bags, noise=args.noise, seed=args.seed,
                               episodes=args.episodes, profile=args.camera, max_frames=args.max_frames,
                               keep_failed=args.keep_failed, overwrite=args.overwrite, progress=not args.json,
                               starts=args.starts, coverage=args.coverage)
    except DemoError as exc:
        raise CommandError(str(exc)) from None
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"{summary['task']} / {summary['split']}: expert success {summary['successes']}/{summary['episodes']} "
          f"({summary['expert_success_rate'] * 100:.0f}%), kept {summary['kept']} episodes, {summary['frames']} frames "
          f"({summary['camera']} clouds{', noisy' if summary['noise'] else ''})")
    print(f"  dataset: {summary['dataset']}")
    if summary["bags"]:
        print(f"  bags:    {len(summary['bags'])} under {args.out}/bags/")
    for f in summary["failures"]:
        print(f"  spec {f['spec_id']}: {f['reason']}")
    return 0


def _eval(args: argparse.Namespace) -> int:
    from t3dp_sim.evaluate import EvaluationError, evaluate_bundle, format_report

    from dataclasses import replace

    from t3dp_core.bundle import PolicyBundle
    from t3dp_core.deploy.loop import bridge_config_for
    from t3dp_core.deploy.planner import PlannerConfig

    try:
        bundle = PolicyBundle.load(args.bundle, inference=args.inference)
        bridge = bridge_config_for(bundle)
        bridge = replace(bridge, **{k: v for k, v in (("schedule", args.schedule), ("blend_steps", args.blend_steps))
                                    if v is not None})
        planner = PlannerConfig(**{k: v for k, v in (("lead_steps", args.lead_steps), ("replan_every", args.replan_every),
                                                      ("consistency", args.consistency), ("consistency_on", args.consistency_on))
                                   if v is not None})
        report = evaluate_bundle(bundle, task=args.task, split=args.split, episodes=args.episodes, seed=args.seed,
                                 starts=args.starts, workers=args.workers, record=args.rrd, progress=not args.json,
                                 max_steps=args.max_steps, planner=planner, bridge=bridge, camera=args.camera,
                                 phrasing=args.phrasing, **({} if args.latency_steps is None else {"latency_steps": args.latency_steps}))
    except EvaluationError as exc:
        raise CommandError(str(exc)) from None
    if args.json:
        print(json.dumps(report))
    else:
        print(format_report(report))
        if args.rrd:
            print(f"  recording: {args.rrd}")
    if report["errors"]:
        print(f"t3dp: warning: {report['errors']} episode(s) ended on a refused policy output (see per_spec errors)",
              file=sys.stderr)
    return 0


def _compare(args: argparse.Namespace) -> int:
    from pathlib import Path

    from t3dp_core.analysis.stats import paired_difference, success_interval

    reports = []
    for path in args.reports:
        try:
            r = json.loads(Path(path).read_text())
            episodes = r["per_spec"]
            key = (r["task"], r["split"], r.get("starts", 1), r.get("episodes"))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise CommandError(f"{path}: not a t3dp sim eval --json report ({type(exc).__name__}: {exc})") from None
        reports.append((path, r, episodes, key))
    first = reports[0]
    for path, _, _, key in reports[1:]:
        if key != first[3]:
            raise CommandError(f"{path} covers (task, split, starts, episodes) {key}, {first[0]} {first[3]}: not paired")
    out = {"reports": [{"report": path, "success": success_interval(eps), "outcomes": r.get("outcomes", {}),
                        "first_placement": r.get("first_placement"), "execution": r.get("execution")}
                       for path, r, eps, _ in reports],
           "differences": [{"report": path, "minus": first[0], **paired_difference(eps, first[2])}
                           for path, _, eps, _ in reports[1:]]}
    if args.json:
        print(json.dumps(out))
        return 0
    for item in out["reports"]:
        s = item["success"]
        outcomes = ", ".join(f"{k} {v}" for k, v in item["outcomes"].items())
        fp = item["first_placement"]
        placed = (f"; first placement within the threshold {fp['within_threshold']}/{fp['placed']} placed, median "
                  f"{fp['median_error_cm']:.2f} cm" if fp and fp["placed"] else "")
        print(f"{item['report']}: {100 * s['rate']:.1f} % [{100 * s['low']:.1f}, {100 * s['high']:.1f}] of {s['episodes']} "
              f"episodes ({outcomes}{placed})")
    for d in out["differences"]:
        mark = " (significant)" if d["significant"] else ""
        print(f"{d['report']} - {d['minus']}: {100 * d['diff']:+.1f} [{100 * d['low']:+.1f}, {100 * d['high']:+.1f}] "
              f"points over {d['specs']} specifications{mark}")
    return 0


def _targets(args: argparse.Namespace) -> int:
    from t3dp_core.tasks import get_task, plot_splits

    plot_splits(get_task(args.task), args.out)
    print(args.out)
    return 0


def _expert(args: argparse.Namespace) -> int:
    from t3dp_sim.demos import START_SEEDS
    from t3dp_sim.experts import evaluate_expert

    seed = START_SEEDS[args.split] if args.seed is None else args.seed
    result = evaluate_expert(args.task, split=args.split, pairing="paired", render=False, seed=seed)
    result["seed"] = seed
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"{result['task']} / {result['split']}: expert success {result['successes']}/{result['episodes']} "
          f"({result['success_rate'] * 100:.0f}%), final error mean {result['final_error_m']['mean'] * 100:.2f} cm, "
          f"max {result['final_error_m']['max'] * 100:.2f} cm")
    for f in result["failures"]:
        reason = f["error"] if "error" in f else f"final error {f['final_error_m'] * 100:.1f} cm"
        print(f"  spec {f['spec_id']}: {reason}")
    return 0
