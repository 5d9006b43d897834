"""``t3dp calib show FILE``: validate a camera-to-robot calibration file and print what it says.

    t3dp calib show calibration/twin_d435i.yaml
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calib", help="camera-to-robot calibration files")
    csub = p.add_subparsers(dest="calib_command", metavar="SUBCOMMAND")
    csub.required = True
    show = csub.add_parser("show", help="validate a calibration file and print its transform and workspace")
    show.add_argument("file")
    show.add_argument("--json", action="store_true")
    show.set_defaults(func=_show)


def _show(args: argparse.Namespace) -> int:
    from t3dp_core.calibration import load_calibration

    c = load_calibration(args.file)
    if args.json:
        print(json.dumps({**c.to_dict(), "T_base_camera": c.T_base_camera.round(6).tolist()}))
        return 0
    print(f"{args.file}: {c.parent_frame} <- {c.child_frame} ({c.provenance.method}, {c.provenance.date or 'undated'})")
    print(np.array2string(c.T_base_camera, precision=4, suppress_small=True))
    print(f"workspace min {list(c.workspace.min)} max {list(c.workspace.max)} [m, {c.parent_frame}]")
    return 0
