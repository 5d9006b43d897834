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
    solve = csub.add_parser("solve", help="fit the camera -> base extrinsic from collected point pairs")
    solve.add_argument("pairs", help="pairs YAML (pairs: [{base: [x,y,z], camera: [x,y,z]}, ...])")
    solve.add_argument("--out", required=True, help="calibration YAML to write")
    solve.add_argument("--workspace-from", required=True, help="calibration file whose workspace box to keep")
    solve.add_argument("--outlier-threshold", type=float, default=0.01, help="[m] residual above which a pair is dropped")
    solve.set_defaults(func=_solve)


def _solve(args: argparse.Namespace) -> int:
    from t3dp_core.calibration import Calibration, Provenance, load_calibration, save_calibration
    from t3dp_core.calibration.file import today
    from t3dp_core.calibration.solve import load_pairs, solve_extrinsic

    camera, base = load_pairs(args.pairs)
    result = solve_extrinsic(camera, base, outlier_threshold_m=args.outlier_threshold)
    workspace = load_calibration(args.workspace_from).workspace
    prov = Provenance(date=today(), method="kabsch_sphere", num_poses=int(result.inliers.sum()), residual_rms_m=result.rms_m,
                      notes=f"{int((~result.inliers).sum())} of {len(base)} pairs rejected as outliers")
    save_calibration(Calibration.from_matrix(result.T_base_camera, workspace=workspace, provenance=prov), args.out)
    for i, (r, ok) in enumerate(zip(result.residuals_m, result.inliers)):
        print(f"pose {i:2d}: residual {r * 1000:6.2f} mm{'' if ok else '  (outlier, rejected)'}")
    print(f"RMS over {int(result.inliers.sum())} inliers: {result.rms_m * 1000:.2f} mm -> {args.out}")
    return 0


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
