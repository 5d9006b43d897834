"""``t3dp viz``: watch the stack in Rerun, from a recorded bag or a running graph, in one layout
(:func:`t3dp_core.viz.recorder.default_blueprint`).

    t3dp viz --bag bags/reach_train_000                     # opens a viewer (needs a display)
    t3dp viz --bag bags/reach_train_000 --save reach.rrd    # then: rerun reach.rrd
    t3dp viz --bag out_bag --connect rerun+http://127.0.0.1:9876/proxy   # a viewer already running
    t3dp viz --live [--save run.rrd] [--spawn | --connect URL] [--use-sim-time]   # until Ctrl-C (exit 0)

``--bag``: every message on the graph's topics, on the bag's sensor time line (:mod:`t3dp_core.viz.bag` says what
each topic becomes and how messages without a header stamp are placed). ``--live``: the viz node
(:mod:`t3dp_nodes.viz_node`) against the running graph. Without ``--save`` or ``--connect`` a viewer is spawned,
which needs a display (``DISPLAY`` / ``WAYLAND_DISPLAY``; macOS and Windows always have one): without one the
command refuses and says to use ``--save``. ``--save`` replaces an existing file.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from t3dp.cli import CommandError

#: ``--connect`` without a URL: a viewer started with ``rerun`` on this machine.
DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("viz", help="show a recorded bag or the live graph in Rerun (one layout for both)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--bag", help="a recorded bag (MCAP folder or .mcap file: t3dp bag record, t3dp up --bag, t3dp sim demos --bags)")
    src.add_argument("--live", action="store_true", help="run the viz node against the running graph until Ctrl-C")
    p.add_argument("--save", metavar="OUT.rrd", default=None, help="write the recording to this .rrd file (replaced if it exists)")
    viewer = p.add_mutually_exclusive_group()
    viewer.add_argument("--spawn", action="store_true", help="open a Rerun viewer (the default without --save / --connect)")
    viewer.add_argument("--connect", metavar="URL", nargs="?", const=DEFAULT_CONNECT_URL, default=None,
                        help=f"stream to a running viewer (default URL {DEFAULT_CONNECT_URL})")
    p.add_argument("--calibration", default=None, help="calibration YAML placing the raw cloud (default: the twin's)")
    p.add_argument("--raw-every", type=int, default=None,
                   help="log every n-th raw cloud (default: every one for --bag, the node's default for --live)")
    p.add_argument("--raw-decimation", type=int, default=8, help="keep every n-th point of a logged raw cloud (default 8)")
    p.add_argument("--use-sim-time", action="store_true", help="--live: the node clock is /clock (a twin or a bag played with --clock)")
    p.add_argument("--json", action="store_true", help="--bag: print what was logged as one JSON object")
    p.set_defaults(func=_viz)


def display_available() -> bool:
    """Whether a viewer window can open here: macOS / Windows, or an X11 / Wayland display in the environment."""
    return sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _outputs(args: argparse.Namespace) -> tuple[str | None, bool, str | None]:
    """(rrd path, spawn, connect URL) from the options; refuses a spawn without a display."""
    spawn = args.spawn or (args.save is None and args.connect is None)
    if spawn and not display_available():
        how = "--spawn was given but" if args.spawn else "no --save or --connect given, and"
        raise CommandError(f"{how} there is no display to open a Rerun viewer on (DISPLAY / WAYLAND_DISPLAY unset): "
                           "use --save OUT.rrd (then rerun OUT.rrd where there is one) or --connect URL")
    for name in ("raw_every", "raw_decimation"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise CommandError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    return args.save, spawn, args.connect


def _viz(args: argparse.Namespace) -> int:
    rrd, spawn, connect = _outputs(args)
    if args.live:
        from t3dp_nodes.viz_node import run_live

        return run_live(rrd=rrd, spawn=spawn, connect_url=connect, calibration_file=args.calibration, raw_every=args.raw_every,
                        raw_decimation=args.raw_decimation, use_sim_time=args.use_sim_time)
    if args.use_sim_time:
        raise CommandError("--use-sim-time applies to --live only (a bag is shown on its own header stamps)")
    from t3dp_core.calibration import load_calibration
    from t3dp_core.calibration.defaults import twin_calibration
    from t3dp_core.viz.bag import check_bag, log_bag
    from t3dp_core.viz.recorder import RerunRecorder

    check_bag(args.bag)  # a missing bag or one without graph topics fails before a file or viewer is made
    calibration = load_calibration(args.calibration) if args.calibration else twin_calibration()
    with RerunRecorder("t3dp", rrd_path=rrd, spawn=spawn, connect_url=connect, raw_decimation=args.raw_decimation) as rec:
        report = log_bag(args.bag, rec, calibration=calibration, raw_every=args.raw_every or 1)
    if args.json:
        print(json.dumps({**report.to_dict(), "rrd": rrd, "spawn": spawn, "connect": connect}))
        return 0
    for line in report.summary_lines():
        print(line)
    if rrd is not None:
        print(f"wrote {rrd} (rerun {rrd})")
    return 0
