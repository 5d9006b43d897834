"""Perception: camera cloud + joint state -> the policy observation (lifecycle node ``perception``).

Inputs
    ``cloud_topic`` (default ``/camera/camera/depth/color/points``): sensor_msgs/PointCloud2 in
    ``camera_depth_optical_frame`` [m], subscribed best effort depth 1 (connects to reliable publishers too).
    ``joint_state_topic`` (default ``/joint_states_single``): sensor_msgs/JointState, matched by name
    (joint1..joint6 [rad], gripper opening [m]), best effort depth 20.

Processing
    Clouds are taken at most ``max_rate_hz`` (10) times per second of their stamps, the policy's control rate
    (:meth:`PerceptionLogic.admit`: a 30 fps camera gives every third cloud, the 10 Hz twin every cloud; the others
    are counted in ``throttled_clouds`` and cost nothing). Each taken cloud goes through
    :class:`t3dp_core.pointcloud.CloudPreprocessor` - the function that builds the
    training data - with the calibration in ``calibration_file`` (camera -> ``base_link``, workspace crop,
    voxel pre-filter, farthest point sampling to ``num_points`` = 512). The joint state paired with a cloud is
    the newest one stamped at or before the cloud's header stamp, as the dataset pairs them (else the first after
    it), within ``max_state_age_ms`` (:meth:`PerceptionLogic.pair`); the last 2 s of joint states are kept for this.
    A cloud arriving while one is being processed waits
    in a one-place slot; a newer one replaces it (the newest wins, nothing queues up; counted in
    ``replaced_clouds``).

Outputs
    ``/t3dp/points``: sensor_msgs/PointCloud2, the 512 points in ``base_link`` [m] (x, y, z float32), stamp =
    the cloud's stamp, sensor-data QoS. Published for every usable cloud, also when no joint state pairs (for
    visualisation).

    ``/t3dp/observation``: std_msgs/Float32MultiArray, reliable depth 1 (:data:`t3dp_nodes.qos.OBSERVATION`),
    published only when a joint state pairs. One message, so the points and the state can never be mismatched
    (no message_filters needed on the policy side). Encoding: :func:`t3dp_nodes.codecs.observation_to_msg`
    (the layout is in :mod:`t3dp_nodes.codecs`); decode with :func:`t3dp_nodes.codecs.observation_from_msg`
    -> :class:`Observation`.

    ``/t3dp/status``: ``perception: <level>: <reason>`` for every refused input, throttled per kind of problem
    (:mod:`t3dp_nodes.status`), as is the log.

    ``/t3dp/alive/perception``: the node's liveliness (DDS liveliness, 0.5 s lease; from configure to cleanup),
    watched by the policy and the bridge: a killed perception process is known to them within about the lease.

Bad input (no x/y/z field, all NaN, empty cloud, a frame other than the calibration's, too few points in the
workspace, a joint state lacking a joint or holding NaN, no joint state near the cloud stamp): a status
message and a throttled log line, nothing derived from it is published, the node keeps running.

Run: ``python -m t3dp_nodes.perception_node [--ros-args -p calibration_file:=...]`` (configures and activates
itself unless ``autostart`` is false).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import Float32MultiArray, String

from t3dp_core import graph
from t3dp_core.calibration import Calibration, CalibrationError, load_calibration
from t3dp_core.observation import Observation
from t3dp_core.calibration.defaults import TWIN_CALIBRATION_FILE
from t3dp_core.pointcloud import CloudError, CloudPreprocessor, PreprocessConfig
from t3dp_core.robot import BASE_FRAME, DRIVER_JOINT_NAMES, JOINT_NAMES
from t3dp_core.deploy.perception import (DEFAULT_MAX_RATE_HZ, DEFAULT_MAX_STATE_AGE_MS, PerceptionLogic, PerceptionResult,
                                         StaleStateError)
from t3dp_nodes import qos
from t3dp_nodes.coalesce import LatestWorker
from t3dp_nodes.runner import WorkerNode, run_node
from t3dp_nodes.codecs import (
    JointStateError,
    cloud_from_msg,
    joint_positions_from_msg,
    observation_to_msg,
    points_to_msg,
    stamp_to_ns,
)
from t3dp_nodes.params import (
    ParameterValidationError,
    ParamSpec,
    as_bool,
    DRIVER_JOINT_NAMES_PARAM,
    as_float,
    as_int,
    declare_parameters,
    existing_file,
    read_parameters,
    topic_name,
)
from t3dp_nodes.status import StatusReporter, ros_reporter

NODE_NAME = "perception"
POINTS_TOPIC = graph.POINTS
OBSERVATION_TOPIC = graph.OBSERVATION
STATUS_TOPIC = graph.STATUS


# ------------------------------------------------------------------------------------------------ node
PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("cloud_topic", graph.CLOUD, "input PointCloud2 (camera optical frame, m)",
              check=topic_name()),
    ParamSpec("joint_state_topic", graph.JOINT_STATES, "input JointState of the driver (rad, gripper m)",
              check=topic_name()),
    DRIVER_JOINT_NAMES_PARAM,
    ParamSpec("calibration_file", "", "calibration YAML: base_link <- camera + workspace (t3dp calib); "
              "unset: refused, except with use_sim_time (the twin's camera)", check=existing_file(allow_empty=True)),
    ParamSpec("max_state_age_ms", DEFAULT_MAX_STATE_AGE_MS, "largest |joint state stamp - cloud stamp| paired [ms]",
              check=as_float(lo=0.0, hi=10_000.0, lo_open=True)),
    ParamSpec("max_rate_hz", DEFAULT_MAX_RATE_HZ, "clouds processed at most this often, by their stamps [Hz]: the "
              "policy's control rate (a 30 fps camera: every third cloud); 0 = every cloud", check=as_float(lo=0.0, hi=1000.0)),
    ParamSpec("num_points", PreprocessConfig.num_points, "points per observation (must match the policy)", check=as_int(lo=1, hi=65536)),
    ParamSpec("min_points", PreprocessConfig.min_points, "fewer points in the workspace is a rejected cloud",
              check=as_int(lo=1, hi=65536)),
    ParamSpec("voxel_size", PreprocessConfig.voxel_size, "voxel pre-filter edge [m], 0 = off",
              check=as_float(lo=0.0, hi=0.1)),
    ParamSpec("fps_seed", 0, "farthest point sampling start seed", check=as_int(lo=0, hi=2**31 - 1)),
    ParamSpec("status_period_s", 2.0, "the same problem is reported at most once per this period [s]",
              check=as_float(lo=0.0, hi=3600.0)),
    ParamSpec("autostart", True, "main(): configure and activate on start", check=as_bool()),
)


def calibration_path(value: Path | None, *, sim_time: bool) -> Path:
    """The calibration file perception uses: the one set, or, when unset, the twin's camera only on sim time (the
    twin or a replayed twin bag). On the robot an unset file is refused: the twin's extrinsics would put every
    point in the wrong place and the policy would act on it."""
    if value is not None:
        return value
    if sim_time:
        return TWIN_CALIBRATION_FILE
    raise CalibrationError("calibration_file is not set: set it to your camera's calibration (`t3dp calib solve`, "
                           "docs/calibration.md); the twin's is used only with use_sim_time (the twin, a replayed bag)")


def camera_tf_arguments(params_file: str | Path, *, calibration_file: str = "", sim_time: bool = False) -> list[str]:
    """``static_transform_publisher`` arguments of ``base_link -> camera_link`` from the calibration perception
    uses (``calibration_file`` if given, else the params file's ``perception.calibration_file``, the twin's on
    sim time; :func:`calibration_path`). The launch file's ``camera_tf:=true`` runs it
    (:mod:`t3dp_core.calibration.tf`). Raises ``ValueError`` naming what is missing."""
    from t3dp_core.calibration.tf import camera_static_transform
    from t3dp_nodes.graph import file_params

    chosen = calibration_file or file_params(Path(params_file).expanduser(), NODE_NAME).get("calibration_file", "")
    path = calibration_path(Path(str(chosen)).expanduser() if chosen else None, sim_time=sim_time)
    return camera_static_transform(load_calibration(path)).publisher_arguments()


def build_logic(values: dict[str, Any], *, sim_time: bool = False) -> tuple[PerceptionLogic, Calibration]:
    """Logic from checked parameter values; raises ``ValueError`` (CalibrationError included) naming the problem."""
    calibration = load_calibration(calibration_path(values["calibration_file"], sim_time=sim_time))
    config = PreprocessConfig(
        num_points=values["num_points"], voxel_size=values["voxel_size"], min_points=values["min_points"]
    )
    pre = CloudPreprocessor(calibration=calibration, config=config)
    return PerceptionLogic(pre, max_state_age_ms=values["max_state_age_ms"], max_rate_hz=values["max_rate_hz"],
                           seed=values["fps_seed"]), calibration


class PerceptionNode(WorkerNode):
    """Lifecycle node; publishers made in on_configure, subscriptions in on_activate (see the module doc)."""

    def __init__(self, *, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        declare_parameters(self, PARAMS)
        self.values: dict[str, Any] = {}
        self._driver_names: tuple[str, ...] = JOINT_NAMES
        self.logic: PerceptionLogic | None = None
        self.status: StatusReporter | None = None
        self._status_pub = None
        self._points_pub = None
        self._obs_pub = None

    # lifecycle ---------------------------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.values = read_parameters(self, PARAMS)
            self.logic, calibration = build_logic(self.values, sim_time=bool(self.get_parameter("use_sim_time").value))
            self._driver_names = DRIVER_JOINT_NAMES[self.values["driver_joint_names"]]
        except (ParameterValidationError, CalibrationError, ValueError) as exc:
            self.get_logger().error(f"configure failed: {exc}")
            return TransitionCallbackReturn.FAILURE
        self._status_pub = self.create_publisher(String, STATUS_TOPIC, qos.STATUS)
        self.status = ros_reporter(self, self._status_pub, period_s=self.values["status_period_s"], alive=NODE_NAME)
        self._points_pub = self.create_lifecycle_publisher(PointCloud2, POINTS_TOPIC, qos.SENSOR_DATA)
        self._obs_pub = self.create_lifecycle_publisher(Float32MultiArray, OBSERVATION_TOPIC, qos.OBSERVATION)
        self.get_logger().info(
            f"configured: {self.values['cloud_topic']} in {calibration.child_frame} -> {POINTS_TOPIC}, "
            f"{OBSERVATION_TOPIC} ({self.values['num_points']} points, {BASE_FRAME})"
        )
        return super().on_configure(state)

    # The cloud is preprocessed in the worker thread (t3dp_nodes.coalesce): the executor keeps taking the 200 Hz
    # joint states meanwhile, and a cloud that arrives while one is processed replaces the waiting one.
    def _make_worker(self) -> LatestWorker:
        return LatestWorker(self._process_cloud, name="t3dp-perception")

    def _make_subscriptions(self) -> list:
        return [
            self.create_subscription(PointCloud2, self.values["cloud_topic"], self._on_cloud, qos.SENSOR_DATA),
            self.create_subscription(JointState, self.values["joint_state_topic"], self._on_joint_state, qos.JOINT_STATES),
        ]

    def _release(self) -> None:
        self._destroy_inputs()
        for pub in (self._points_pub, self._obs_pub):
            if pub is not None:
                self.destroy_lifecycle_publisher(pub)
        if self._status_pub is not None:
            self.destroy_publisher(self._status_pub)
        self._points_pub = self._obs_pub = self._status_pub = None
        self.logic = None
        if self.status is not None:
            self.status.close()  # its /diagnostics heartbeat and liveliness beacon
        self.status = None

    # callbacks ---------------------------------------------------------------------------------------
    def _on_joint_state(self, msg: JointState) -> None:
        if self.logic is None or self.status is None:
            return
        try:
            q = joint_positions_from_msg(msg, names=self._driver_names)
            self.logic.on_joint_state(q, stamp_to_ns(msg.header.stamp))
        except (JointStateError, ValueError) as exc:
            self.status.warn(f"joint state ignored: {exc}", key="joint_state")

    def _on_cloud(self, msg: PointCloud2) -> None:
        worker, logic = self._worker, self.logic
        if worker is not None and logic is not None and logic.admit(stamp_to_ns(msg.header.stamp)):
            worker.offer(msg)

    @property
    def throttled_clouds(self) -> int:
        """Clouds not taken because they came faster than ``max_rate_hz``, since configure."""
        logic = self.logic
        return logic.throttled if logic is not None else 0

    def cloud_stats(self) -> dict[str, int]:
        """Clouds throttled (above ``max_rate_hz``) and replaced (a newer one while busy): its exit report's
        ``perception``."""
        return {"throttled_clouds": self.throttled_clouds, "replaced_clouds": self.replaced_clouds}

    @property
    def replaced_clouds(self) -> int:
        """Clouds overwritten by a newer one before they were processed (the newest wins), since activation."""
        worker = self._worker
        return worker.replaced if worker is not None else 0

    def _process_cloud(self, msg: PointCloud2) -> None:
        logic, status, points_pub, obs_pub = self.logic, self.status, self._points_pub, self._obs_pub
        if logic is None or status is None or points_pub is None or obs_pub is None:
            return
        try:
            result = logic.on_cloud(cloud_from_msg(msg))
        except CloudError as exc:
            status.warn(f"cloud rejected: {exc}", key=f"cloud:{type(exc).__name__}")
            return
        except Exception as exc:  # noqa: BLE001 - a sensor callback must not kill the node
            status.error(f"cloud processing failed ({type(exc).__name__}): {exc}", key="cloud:internal")
            return
        if self._stopping:  # deactivating: nothing more goes out
            return
        points_pub.publish(points_to_msg(result.cloud.points, stamp_ns=result.stamp_ns))
        if result.observation is None:
            status.warn(f"no observation: {result.state_problem}", key="state:stale")
            return
        obs_pub.publish(observation_to_msg(result.observation))


def main(args: list[str] | None = None) -> int:
    """Run the node (configure + activate unless ``autostart`` is false) until Ctrl-C or shutdown."""
    return run_node(PerceptionNode, name="perception", args=args, threads=1, lifecycle=True)


__all__ = [
    "Observation",
    "PerceptionLogic",
    "PerceptionNode",
    "PerceptionResult",
    "StaleStateError",
    "main",
]

if __name__ == "__main__":
    sys.exit(main())
