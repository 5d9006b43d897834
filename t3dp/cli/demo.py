"""``t3dp demo``: what the stack does, on a machine with no robot (``make demo`` runs it).

1. Preprocessing: the twin camera's 640x480 realsense-layout cloud -> the policy's 512 points in base_link
   (the function the perception node and the dataset builder share), with its latency.
2. Closed loop: the shipped bundle (``bundles/move_pill_bottle_slots``, variant ``slots``) drives the MuJoCo twin
   through the full ROS 2 graph (twin node -> perception -> policy <- language; policy -> bridge -> twin) on held-out
   instructions it never saw in training: the first in the task's template, the next in wordings no demonstration
   used (``TaskSpec.phrasings``), since a ``slots`` bundle reads the numbers by the words that name them (a bundle
   that reads only the template gets the template every episode). Per episode it prints the final error and
   success, and the graph latency; it records an MCAP bag (the graph's topics without the raw cloud) and a Rerun ``.rrd``.

    t3dp demo [--out outputs/demo] [--episodes 2]
    rerun outputs/demo/demo.rrd
"""

from __future__ import annotations

from t3dp_core import graph
from t3dp_core.paths import DEMO_PARAMS_OVERLAY, PARAMS_FILE, SHIPPED_BUNDLE

import argparse
import json
import shutil
from pathlib import Path

import numpy as np

#: Written into the output folder the demo creates; a folder without it is never emptied.
MARKER = ".t3dp-demo"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the embedded demo (no robot needed)")
    p.add_argument("--out", default="outputs/demo",
                   help="output folder: created, or replaced if an earlier demo created it (any other non-empty folder is refused)")
    p.add_argument("--episodes", type=int, default=2, help="held-out instructions run closed loop")
    p.add_argument("--bundle", default=str(SHIPPED_BUNDLE), help="bundle to run (default: the shipped one)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from t3dp.cli import CommandError

    out = Path(args.out)
    _prepare_out(out)
    _preprocessing(out)
    bundle = Path(args.bundle)
    if not (bundle / "bundle.json").is_file():
        raise CommandError(f"no bundle at {bundle}: the closed-loop part of the demo needs one (t3dp experiment run)")
    _closed_loop(out, bundle, episodes=args.episodes)
    return 0


def _prepare_out(out: Path) -> None:
    """Create ``out``, or empty it when an earlier demo created it; refuse anything else that holds files."""
    from t3dp.cli import CommandError

    if out.exists() and not out.is_dir():
        raise CommandError(f"--out {out} is a file, not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not (out / MARKER).is_file():
            raise CommandError(f"--out {out} is a non-empty folder the demo did not create; "
                               "choose another folder or empty it yourself")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / MARKER).write_text("created by t3dp demo; the next demo with this --out replaces this folder\n")


def _preprocessing(out: Path) -> None:
    from t3dp_core.calibration.defaults import TWIN_CALIBRATION_FILE, twin_calibration
    from t3dp_core.pointcloud import CloudPreprocessor, xyz_view
    from t3dp_core.bench.preprocess import bench_preprocess
    from t3dp_core.pointcloud.synthetic import ARM_PROXY, DEFAULT_OBJECTS, scene_cloud
    from t3dp_core.viz import RerunRecorder

    calib = twin_calibration()
    cloud = scene_cloud(calib, objects=DEFAULT_OBJECTS + ARM_PROXY)
    obs = CloudPreprocessor(calibration=calib)(cloud, seed=0)
    print(f"[preprocessing] {TWIN_CALIBRATION_FILE.name}: {cloud.num_points} realsense points -> {obs.num_cropped} in the "
          f"workspace -> {obs.points.shape[0]} policy points in base_link")
    with RerunRecorder("t3dp_demo_preprocessing", rrd_path=out / "preprocessing.rrd") as rec:
        rec.workspace(calib.workspace.min, calib.workspace.max)
        rec.raw_cloud(np.asarray(xyz_view(cloud)), calib.T_base_camera, stamp_ns=0)
        rec.policy_points(obs.points, stamp_ns=0)
    r = bench_preprocess(calibration=calib, iters=100, baseline_iters=5)
    print("[preprocessing] latency (unpinned):", json.dumps({k: r[k] for k in ("p50_ms", "p99_ms", "baseline_p50_ms")}))


def _closed_loop(out: Path, bundle: Path, *, episodes: int) -> None:
    from t3dp_core.bundle import PolicyBundle
    from t3dp_core.tasks import TRAINED_PHRASING, get_task
    from t3dp_nodes.bag_tools import GRAPH_TOPICS
    from t3dp_nodes.graph import GraphOptions, run_graph
    from t3dp_sim.demos import split_jobs

    loaded = PolicyBundle.load(bundle)
    info = loaded.info()
    task = get_task(info["task"])
    print(f"[closed loop] bundle {bundle.name}: task {task.name}, variant {info['variant']}, fingerprint {info['fingerprint']}")
    # a bundle that reads numbers in any wording (slots) gets episode k in the task's k-th phrasing (the template
    # first, then wordings it was never trained on); any other bundle reads the template only
    reads_wording = loaded.conditioner.reads_wording
    phrasings = task.phrasing_names if reads_wording else (TRAINED_PHRASING,)
    topics = tuple(t for t in GRAPH_TOPICS if t != graph.CLOUD)
    results = []
    # the twin evaluator's held-out episodes: specification k with its own start (t3dp sim eval --split heldout)
    for k, job in enumerate(split_jobs(task.name, "heldout")[:episodes]):
        phrasing = phrasings[k % len(phrasings)]
        instruction = task.format_instruction(job.spec, phrasing=phrasing)
        start = "" if job.start is None else ",".join(f"{v:.6f}" for v in job.start)
        print(f"[closed loop] episode {k + 1}/{episodes} (held-out, {phrasing} wording): {instruction!r}"
              + (f", object start {start}" if start else ""))
        # the shipped parameters with the demo's overlay (config/demo.yaml: only the twin's clock differs); the twin
        # is given the specification itself, so it judges the episode by the numbers, not by parsing the wording
        spec = ",".join(f"{v:.6f}" for v in job.spec)
        res = run_graph(GraphOptions(config=(PARAMS_FILE, DEMO_PARAMS_OVERLAY), bundle=bundle, twin=task.name,
                                     instruction=instruction, target=spec, episodes=1, overrides={"twin": {"start": start}},
                                     rrd=out / ("demo.rrd" if k == 0 else f"demo_{k + 1}.rrd"), bag=out / f"bag_{k + 1}",
                                     bag_topics=topics), log=lambda s: None)
        for line in res.summary_lines(first_episode=k + 1):  # one twin episode per run_graph call
            print("   ", line)
        results.append(res.to_dict())
    ok = sum(ep["success"] for r in results for ep in r["episodes"] if ep["complete"])
    print(f"[closed loop] {ok}/{len(results)} held-out episodes succeeded; bags in {out}/bag_*, Rerun: rerun {out}/demo.rrd")
    (out / "demo.json").write_text(json.dumps(results, indent=2, default=float))
