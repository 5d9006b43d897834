"""``t3dp up``: the whole deployment graph, one supervised process per node (perception, language, policy, bridge
[+ twin, viz]).

    t3dp up --bundle runs/reach/bundle --twin reach                 # closed loop on the twin, bridge enabled
    t3dp up --config config/params.yaml --bundle B --instruction "Pick up the pill bottle and place it at x 30 cm, y 5 cm."
    t3dp up --twin reach --bundle B --duration 10 --rrd run.rrd --bag out_bag
    t3dp up --twin reach --bundle B --single-process               # every node in this process (debugging)
    t3dp up --twin move_pill_bottle --config config/params.yaml --config config/demo.yaml   # an overlay layered over it

Each node's log is ``LOG_DIR/<node>.log`` (``--log-dir``; default a new folder under ``~/.ros/log/t3dp_up/``),
and each line is also written to stderr prefixed ``[<node>]``. A node that dies is restarted (``--max-restarts``
per ``--restart-window`` seconds, then the graph stops and the exit code is 1); a node that fails to come up
stops the bring-up with exit code 1, naming it and the last lines of its log. Ctrl-C stops every child (SIGINT,
then SIGTERM, then SIGKILL).

Against the real robot (no ``--twin``) the bridge starts **disabled**: enable it explicitly with
``ros2 service call /t3dp/enable std_srvs/srv/SetBool "{data: true}"`` (or any SetBool client) once the
camera, the driver and the first chunks look right. ``--enable-bridge`` enables it at start-up anyway.
At the end, per-episode final error / success (twin) and the policy's latency figures are printed
(``--json``: as one JSON object). :mod:`t3dp_nodes.graph` describes the bring-up order and overrides.
"""

from __future__ import annotations

import argparse
import json
import sys

from t3dp.cli import CommandError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("up", help="bring up the ROS 2 graph, a supervised process per node (optionally with the twin)")
    p.add_argument("--config", action="append", default=None, metavar="PARAMS_YAML",
                   help="params file (default: the shipped config/params.yaml, t3dp_core.paths.PARAMS_FILE); repeat it to "
                        "layer overlays over it, a later file's values winning (as ros2 launch layers parameter files)")
    p.add_argument("--bundle", default=None, help="policy bundle folder (default: policy.bundle of the params file; with "
                   "--twin move_pill_bottle and none named, the shipped bundle)")
    p.add_argument("--twin", default=None, metavar="TASK", help="run the MuJoCo twin of TASK instead of the robot")
    p.add_argument("--instruction", default=None, help="instruction to publish (and the twin's target)")
    p.add_argument("--target", default=None, metavar="X,Y[,Z]",
                   help="the twin's episode target [m, base_link] (default: the one --instruction asks for, parsed "
                        "in the task's template or one of its phrasings; give it for any other wording)")
    p.add_argument("--duration", type=float, default=0.0, help="wall seconds to run (default: until the twin's "
                   "episodes end, or Ctrl-C)")
    p.add_argument("--episodes", type=int, default=None, help="twin episodes (default: the params file's)")
    p.add_argument("--rrd", default=None, help="record to this Rerun .rrd file (starts the viz node)")
    p.add_argument("--bag", default=None, help="record the graph's topics into this new bag folder")
    p.add_argument("--enable-bridge", action="store_true", help="enable the bridge at start-up also without --twin")
    p.add_argument("--threads", type=int, default=1,
                   help="--single-process: executor threads (1: SingleThreadedExecutor, the default)")
    p.add_argument("--single-process", action="store_true",
                   help="every node in this process (debugging; slower: one GIL; no restarts)")
    p.add_argument("--log-dir", default=None, help="per-node logs (default: a new folder under ~/.ros/log/t3dp_up)")
    p.add_argument("--max-restarts", type=int, default=3, help="restarts of one node per --restart-window (default 3)")
    p.add_argument("--restart-window", type=float, default=60.0, help="seconds (default 60)")
    p.add_argument("--standby", action="store_true",
                   help="keep a spare of every node (imports done, the policy's bundle loaded) that replaces it when it "
                        "dies: restarts in about a second instead of the interpreter's start-up (more memory)")
    p.add_argument("--standby-delay", type=float, default=10.0,
                   help="seconds after a node's process starts before its spare does (default 10: after the bring-up)")
    p.add_argument("--startup-timeout", type=float, default=180.0,
                   help="seconds a node may take to become active (default 180)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=_up)


def _up(args: argparse.Namespace) -> int:
    from t3dp_nodes.graph import DEFAULT_PARAMS_FILE, GraphError, GraphOptions, run_graph

    options = GraphOptions(
        config=args.config or DEFAULT_PARAMS_FILE,
        bundle=args.bundle,
        twin=args.twin,
        instruction=args.instruction,
        target=args.target,
        duration_s=args.duration,
        episodes=args.episodes,
        rrd=args.rrd,
        bag=args.bag,
        enable_bridge=True if args.enable_bridge else None,
        num_threads=args.threads,
        single_process=args.single_process,
        log_dir=args.log_dir,
        max_restarts=args.max_restarts, standby=args.standby, standby_delay_s=args.standby_delay,
        restart_window_s=args.restart_window,
        startup_timeout_s=args.startup_timeout,
    )
    if args.threads != 1 and not args.single_process:
        print("t3dp up: --threads applies to --single-process only (each node process runs its own executor)",
              file=sys.stderr)
    try:
        result = run_graph(options, log=(lambda s: None) if args.json else print)
    except GraphError as exc:
        raise CommandError(str(exc)) from None
    if args.json:
        print(json.dumps(result.to_dict()))
    else:
        for line in result.summary_lines():
            print(line)
    if result.error:
        raise CommandError(result.error)
    return 0
