"""``t3dp calib``: camera-to-robot calibration files (see docs/calibration.md).

    t3dp calib show calibration/twin_d435i.yaml
    t3dp calib tf calibration/twin_d435i.yaml      # ros2 run tf2_ros static_transform_publisher ... (base_link -> camera_link)
    t3dp calib collect --bag bags/calib --prior calibration/rough.yaml --out pairs.yaml   # or --live
    t3dp calib solve pairs.yaml --out calibration/my_mount.yaml --workspace-from calibration/twin_d435i.yaml
    t3dp calib check calibration/my_mount.yaml --pairs pairs.yaml --rrd outputs/calib_check.rrd

The live collector is the only rclpy code here (t3dp_core never imports rclpy): it feeds the same
:class:`t3dp_core.calibration.collect.PairCollector` a bag is fed.
"""

from __future__ import annotations

from t3dp_core import graph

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
    tf = csub.add_parser("tf", help="the static TF transform of a calibration (base_link -> camera_link) as a "
                                    "static_transform_publisher command")
    tf.add_argument("file")
    tf.add_argument("--child", default="camera_link", choices=("camera_link", "optical"),
                    help="camera_link (under realsense-ros's own TF, the default) or the optical frame itself "
                         "(a camera driver that publishes no TF)")
    tf.add_argument("--camera-link", default=None,
                    help="realsense-ros's root frame (default <camera_name>_link from the file's <camera_name>_depth_optical_frame)")
    tf.add_argument("--json", action="store_true")
    tf.set_defaults(func=_tf)
    solve = csub.add_parser("solve", help="fit the camera -> base extrinsic from collected point pairs")
    solve.add_argument("pairs", help="pairs YAML (pairs: [{base: [x,y,z], camera: [x,y,z]}, ...])")
    solve.add_argument("--out", required=True, help="calibration YAML to write")
    solve.add_argument("--workspace-from", required=True, help="calibration file whose workspace box to keep")
    solve.add_argument("--outlier-threshold", type=float, default=0.01, help="[m] residual above which a pair is dropped")
    solve.set_defaults(func=_solve)

    collect = csub.add_parser("collect", help="pair the sphere centre from forward kinematics with its fit in the depth cloud, one pair per still pose")
    src = collect.add_mutually_exclusive_group(required=True)
    src.add_argument("--bag", help="rosbag2 folder (MCAP or sqlite3) or .mcap file to read")
    src.add_argument("--live", action="store_true", help="subscribe to the live topics (rclpy) instead")
    collect.add_argument("--out", required=True, help="pairs YAML to write (what 'calib solve' reads)")
    _add_target_args(collect)
    collect.add_argument("--prior", help="rough calibration YAML: searches the cloud only near the predicted sphere centre (recommended)")
    collect.add_argument("--cloud-topic", default=graph.CLOUD)
    collect.add_argument("--joint-topic", default=graph.JOINT_STATES)
    collect.add_argument("--velocity-threshold", type=float, default=0.02, help="[rad/s] joint speed below which the arm counts as still")
    collect.add_argument("--settle", type=float, default=0.5, help="[s] the arm must have been still this long before a cloud is used")
    collect.add_argument("--clouds-per-pose", type=int, default=3, help="clouds fitted per still pose (median centre)")
    collect.add_argument("--poses", type=int, default=15, help="--live: stop after this many pairs")
    collect.add_argument("--duration", type=float, default=0.0, help="--live: stop after this many seconds (0: no limit; Ctrl-C also stops and saves)")
    collect.set_defaults(func=_collect)

    check = csub.add_parser("check", help="residuals of pairs under a calibration, and a Rerun recording of them")
    check.add_argument("file", help="calibration YAML to check")
    check.add_argument("--pairs", help="pairs YAML (from 'calib collect'); default: collect them from --bag")
    check.add_argument("--bag", help="bag to collect pairs from (with the calibration as prior) and to draw clouds from")
    check.add_argument("--rrd", help="write a Rerun recording here")
    _add_target_args(check)
    check.add_argument("--max-rms-mm", type=float, default=5.0, help="exit 1 when the RMS residual exceeds this [mm]")
    check.add_argument("--cloud-topic", default=graph.CLOUD)
    check.add_argument("--joint-topic", default=graph.JOINT_STATES)
    check.set_defaults(func=_check)


def _add_target_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--radius", type=float, default=0.025, help="[m] sphere radius (measure it: calipers across the ball / 2)")
    p.add_argument("--offset", type=float, nargs=3, default=(0.0, 0.0, 0.040), metavar=("X", "Y", "Z"),
                   help="[m] sphere centre in the tool frame (tool point between the fingertip pads; z = approach axis)")
    p.add_argument("--free-radius", action="store_true", help="fit the radius too (less accurate on the visible cap)")
    p.add_argument("--roi", type=float, default=0.06, help="[m] search radius around the predicted centre")
    p.add_argument("--threshold-mm", type=float, default=3.0, help="[mm] inlier band around the sphere surface")
    p.add_argument("--min-inliers", type=int, default=80, help="fewer sphere points than this: the pose is skipped")


def _collect_options(args: argparse.Namespace):
    from t3dp_core.calibration.collect import CalibrationTarget, FitOptions, StillnessOptions

    target = CalibrationTarget(radius_m=args.radius, offset_m=tuple(args.offset))
    fit = FitOptions(roi_radius_m=args.roi, inlier_threshold_mm=args.threshold_mm, min_inliers=args.min_inliers,
                     free_radius=args.free_radius)
    clouds = getattr(args, "clouds_per_pose", 3)
    still = StillnessOptions(velocity_threshold=getattr(args, "velocity_threshold", 0.02), settle_s=getattr(args, "settle", 0.5),
                             clouds_per_pose=clouds, max_attempts_per_pose=max(6, 2 * clouds))
    return target, fit, still


def _print_pair(i: int, pair) -> None:
    c, b = pair.camera * 1000, pair.base * 1000
    print(f"pair {i:2d}: base ({b[0]:6.1f}, {b[1]:6.1f}, {b[2]:6.1f}) mm  camera ({c[0]:6.1f}, {c[1]:6.1f}, {c[2]:6.1f}) mm  "
          f"fit rms {pair.fit_rms_m * 1000:.2f} mm, {pair.num_inliers} pts, {pair.num_clouds} clouds, spread {pair.spread_m * 1000:.2f} mm",
          flush=True)


def _collect(args: argparse.Namespace) -> int:
    from t3dp_core.calibration import load_calibration
    from t3dp_core.calibration.collect import collect_from_bag, save_collected_pairs

    target, fit, still = _collect_options(args)
    prior = load_calibration(args.prior) if args.prior else None
    if args.bag:
        result = collect_from_bag(args.bag, cloud_topic=args.cloud_topic, joint_topic=args.joint_topic, target=target,
                                  prior=prior, fit=fit, still=still)
        for i, pair in enumerate(result.pairs):
            _print_pair(i, pair)
        source = f"bag {args.bag}"
    else:
        result = _collect_live(args, target=target, prior=prior, fit=fit, still=still)
        source = f"live {args.cloud_topic} + {args.joint_topic}"
    for s in result.skipped:
        print(f"skipped the still pose at t={s.stamp_ns * 1e-9:.3f} s: {s.reason}")
    save_collected_pairs(args.out, result, source=source)
    print(f"{len(result.pairs)} pairs from {result.num_clouds} clouds and {result.num_joint_states} joint states -> {args.out}")
    if len(result.pairs) < 10:
        print(f"note: {len(result.pairs)} poses; 10-15 spread in x, y and height give a reliable extrinsic")
    return 0


def _collect_live(args: argparse.Namespace, *, target, prior, fit, still):
    """Subscribe to the cloud and joint-state topics and feed a PairCollector until enough pairs."""
    import time

    import rclpy
    from sensor_msgs.msg import JointState, PointCloud2

    from t3dp_core.calibration.collect import PairCollector
    from t3dp_nodes import qos
    from t3dp_nodes.codecs import cloud_from_msg, joint_positions_from_msg, stamp_to_ns

    collector = PairCollector(target=target, prior=prior, fit=fit, still=still)
    found: list = []

    def on_joints(msg: JointState) -> None:
        pair = collector.add_joint_state(stamp_to_ns(msg.header.stamp), joint_positions_from_msg(msg))
        if pair is not None:
            _announce(pair)

    def on_cloud(msg: PointCloud2) -> None:
        pair = collector.add_cloud(cloud_from_msg(msg))
        if pair is not None:
            _announce(pair)

    def _announce(pair) -> None:
        found.append(pair)
        _print_pair(len(found) - 1, pair)
        print(f"  -> move the arm to the next pose ({len(found)}/{args.poses}) and hold it still for {still.settle_s + 0.5:.1f} s", flush=True)

    rclpy.init()
    node = rclpy.create_node("t3dp_calib_collect")
    try:
        node.create_subscription(JointState, args.joint_topic, on_joints, qos.JOINT_STATES)
        node.create_subscription(PointCloud2, args.cloud_topic, on_cloud, qos.SENSOR_DATA)
        print(f"listening on {args.joint_topic} and {args.cloud_topic}; hold the arm still at each pose (Ctrl-C to stop and save)", flush=True)
        t0 = time.monotonic()
        try:
            while len(found) < args.poses and (args.duration <= 0 or time.monotonic() - t0 < args.duration):
                rclpy.spin_once(node, timeout_sec=0.1)
        except KeyboardInterrupt:
            print("stopping: saving what was collected", flush=True)
    finally:
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return collector.finish()


def _check(args: argparse.Namespace) -> int:
    from t3dp.cli import CommandError
    from t3dp_core.calibration import load_calibration
    from t3dp_core.calibration.check import check_pairs, format_report, log_check_rerun
    from t3dp_core.calibration.collect import collect_from_bag, load_pair_joints
    from t3dp_core.calibration.solve import load_pairs

    if not args.pairs and not args.bag:
        raise CommandError("calib check needs --pairs or --bag (or both)")
    calib = load_calibration(args.file)
    clouds, joints = None, None
    if args.bag:
        target, fit, still = _collect_options(args)
        result = collect_from_bag(args.bag, cloud_topic=args.cloud_topic, joint_topic=args.joint_topic, target=target,
                                  prior=calib, fit=fit, still=still, keep_cloud_stride=4)
        clouds = [p.cloud for p in result.pairs]
        joints = np.array([p.q for p in result.pairs]).reshape(-1, 7)
        camera, base = result.camera, result.base
        if not result.pairs:
            raise CommandError(f"no pairs in {args.bag}" + (f": {result.skipped[0].reason}" if result.skipped else ""))
    if args.pairs:
        camera, base = load_pairs(args.pairs)
        joints = load_pair_joints(args.pairs)
        if clouds is not None and len(clouds) != len(camera):
            clouds = None  # the bag's poses are not the pairs file's: draw no clouds rather than wrong ones
    report = check_pairs(calib, camera, base)
    print(f"{args.file}: {calib.parent_frame} <- {calib.child_frame} ({calib.provenance.method}, {calib.provenance.date or 'undated'})")
    print(format_report(report))
    if args.rrd:
        log_check_rerun(args.rrd, calibration=calib, report=report, joints=joints, clouds=clouds, target_radius_m=args.radius)
        print(f"rerun recording: {args.rrd} (open with: rerun {args.rrd})")
    if report.rms_m * 1000 > args.max_rms_mm:
        raise CommandError(f"RMS residual {report.rms_m * 1000:.2f} mm exceeds --max-rms-mm {args.max_rms_mm:g}")
    return 0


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


def _tf(args: argparse.Namespace) -> int:
    import shlex

    from t3dp.cli import CommandError
    from t3dp_core.calibration import load_calibration
    from t3dp_core.calibration.tf import camera_static_transform

    try:
        tf = camera_static_transform(load_calibration(args.file), child=args.child, camera_link=args.camera_link)
    except ValueError as exc:
        raise CommandError(f"{args.file}: {exc}") from None
    if args.json:
        print(json.dumps({"parent": tf.parent, "child": tf.child, "translation": list(tf.translation),
                          "rotation_xyzw": list(tf.rotation_xyzw), "arguments": tf.publisher_arguments()}))
        return 0
    print(shlex.join(["ros2", "run", "tf2_ros", "static_transform_publisher", *tf.publisher_arguments()]))
    return 0
