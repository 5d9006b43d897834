"""Policy: observation + instruction embedding -> action chunk (lifecycle node ``policy``).

Inputs
    ``/t3dp/observation`` (std_msgs/Float32MultiArray, reliable depth 1; the perception node's, decoded by
    :func:`t3dp_nodes.codecs.observation_from_msg`): 512 points [m, ``base_link``] + the 7-value state, stamped
    with the cloud's header stamp.
    ``/t3dp/instruction_embedding`` (std_msgs/Float32MultiArray, reliable, transient local;
    :mod:`t3dp_nodes.codecs`): the condition c_l with the fingerprint of the text side that computed it.

Model
    ``bundle``: a :class:`t3dp_core.bundle.PolicyBundle` folder (text side + DP3 policy + normaliser +
    fingerprint). One chunk = one ``bundle.predict`` call (``num_inference_steps`` = 10 DDIM steps) on the last
    ``n_obs_steps`` (2) observations: the newest one and the one nearest to the bundle's observation spacing
    before it (its control period times its ``obs_stride``; ``obs_spacing_ms`` overrides it, -1 = the bundle's,
    0 = simply the previous observation). When no
    observation lies within half a spacing of that time the newest is repeated, as training pads episode
    starts.

Embedding checks
    An embedding whose fingerprint differs from ``bundle.fingerprint`` (another encoder, another LoRA, another
    variant) or whose size differs from the policy's ``cond_dim`` is **refused**: ``policy: error: embedding
    refused: ...`` on ``/t3dp/status`` and in the log. A refused embedding, and a rejected instruction (the
    language node's ``rejected=<reason>`` message on the same topic), withdraw the instruction in force: with
    ``on_refusal: hold`` (the default) the next observation is answered at once with a hold chunk (its own state
    repeated: the arm stops where it is), and so is every one after, until a valid embedding arrives; with
    ``keep`` the previous accepted embedding stays in use. A bundle of variant ``none`` (``cond_dim`` 0) needs no
    embedding and ignores the topic. A conditioned bundle publishes nothing until an accepted embedding arrived
    (status ``waiting for an instruction embedding``).

Threading
    The subscriptions run in the executor's thread (a SingleThreadedExecutor when the node runs alone); the
    chunk is computed in the node's worker thread (:class:`t3dp_nodes.coalesce.LatestWorker`, made in
    on_activate), so that observations and embeddings keep flowing while a chunk is computed (a
    MultiThreadedExecutor with a callback group per role busy-waits in Jazzy; see that module). An observation
    arriving meanwhile replaces the pending one (the newest wins, nothing queues up) and the replaced one is
    counted in ``skipped``. ``torch_threads`` (default 1) bounds the intra-op threads of the policy so that
    perception keeps a core.

Outputs
    ``/t3dp/action_chunk`` (trajectory_msgs/JointTrajectory, reliable depth 1): ``horizon`` (16) points, joint
    names joint1..joint6 + gripper (the driver's), positions [rad x6, m], ``time_from_start`` = k * control
    period (k = 0..15), ``header.stamp`` = the observation's (= the cloud's) stamp, ``header.frame_id``
    ``base_link``. Point k is the target for ``stamp + k`` periods: point 0 is the policy's action for the
    current observation step (index ``n_obs_steps - 1`` of the predicted sequence, as DP3 executes), the tail
    is padded by repeating the last predicted action (``first_point: sequence`` publishes the raw sequence
    instead).

    ``/t3dp/policy_latency_ms`` (std_msgs/Float32, reliable depth 10): wall time of the ``predict`` call [ms].
    ``/t3dp/graph_latency_ms`` (std_msgs/Float32): node clock at publication - observation stamp [ms], i.e.
    camera stamp -> chunk out (meaningful when the node clock is the sensor clock: the system clock on the
    robot, ``/clock`` with the twin or a bag). Both also appear in :meth:`PolicyNode.stats`.

Liveliness
    The node offers its liveliness on ``/t3dp/alive/policy`` (the bridge watches it) and watches ``watch_nodes``
    (default ``perception``; ``perception,language`` adds the language node): one that dies or leaves is reported
    within about the 0.5 s lease (``policy: error: perception node is gone (liveliness lost, 0.5 s lease) ...`` on
    ``/t3dp/status``, a standing error in ``/diagnostics``) and once more when it is back. Reporting only: without
    observations no chunk goes out anyway, and the embedding in force stays valid without the language node.

Refusals (status + throttled log, nothing published): a stale observation (node clock - stamp >
``max_observation_age_ms``, checked on arrival, before inference and before its chunk is published), an observation that fails to decode,
no embedding yet, a predict error, and a chunk holding NaN/inf (never published).

Run: ``python -m t3dp_nodes.policy_node --ros-args -p bundle:=runs/pill/policy_fine/bundle``.
"""

from __future__ import annotations

import sys
from dataclasses import fields
from pathlib import Path
from typing import Any, Callable

from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from std_msgs.msg import Float32, Float32MultiArray, String
from trajectory_msgs.msg import JointTrajectory

from t3dp_core import graph
from t3dp_core.models.backend import BACKENDS as INFERENCE_BACKENDS
from t3dp_core.models.backend import DEFAULT_BACKEND as DEFAULT_INFERENCE
from t3dp_core.deploy.planner import (
    EmbeddingRefusedError,
    InferenceError,
    NoConditionError,
    NonFiniteActionError,
    PlannerConfig,
    PolicyLogic,
    StaleObservationError,
)
from t3dp_nodes import qos
from t3dp_nodes.coalesce import LatestWorker
from t3dp_nodes.runner import WorkerNode, run_node
from t3dp_nodes.codecs import (
    EmbeddingMessageError,
    chunk_to_msg,
    embedding_from_msg,
    observation_from_msg,
    rejection_from_msg,
)
from t3dp_nodes.params import (
    ParameterValidationError,
    ParamSpec,
    as_bool,
    params_from_config,
    as_float,
    as_int,
    declare_parameters,
    one_of,
    read_parameters,
    topic_name,
)
from t3dp_nodes.status import PeerWatcher, StatusReporter, ros_reporter, watch_list

NODE_NAME = "policy"
OBSERVATION_TOPIC = graph.OBSERVATION
EMBEDDING_TOPIC = graph.EMBEDDING
CHUNK_TOPIC = graph.ACTION_CHUNK
POLICY_LATENCY_TOPIC = graph.POLICY_LATENCY
GRAPH_LATENCY_TOPIC = graph.GRAPH_LATENCY
STATUS_TOPIC = graph.STATUS
#: Nodes whose liveliness the policy can watch (``watch_nodes``).
WATCHABLE = ("perception", "language")


# ------------------------------------------------------------------------------------------------ errors
class BundleParamError(ValueError):
    """The ``bundle`` parameter does not name a bundle folder."""


# ------------------------------------------------------------------------------------------------ params
def existing_bundle() -> Callable[[Any], Path]:
    """Path of a bundle folder (holds ``bundle.json``)."""

    def check(value: Any) -> Path:
        if not isinstance(value, str) or not value.strip():
            raise BundleParamError("must be the path of a bundle folder (t3dp train ... writes one)")
        path = Path(value).expanduser()
        if not (path / "bundle.json").is_file():
            raise BundleParamError(f"{path} is not a bundle folder (no bundle.json)")
        return path

    check.__doc__ = "path of a bundle folder (with bundle.json)"
    return check


#: The planner's defaults are the node's (one definition: :class:`PlannerConfig`).
_PLANNER = PlannerConfig()

PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("bundle", "", "policy bundle folder (text side + DP3 + normaliser + fingerprint)", check=existing_bundle()),
    ParamSpec("observation_topic", OBSERVATION_TOPIC, "observations of the perception node", check=topic_name()),
    ParamSpec("embedding_topic", EMBEDDING_TOPIC, "instruction embeddings of the language node", check=topic_name()),
    ParamSpec("chunk_topic", CHUNK_TOPIC, "action chunks out (JointTrajectory)",
              check=topic_name(forbidden=(graph.DRIVER_JOINT_STATES,))),
    *params_from_config(_PLANNER),
    ParamSpec("torch_threads", 1, "intra-op threads of the policy (leave cores to perception)", check=as_int(lo=1, hi=256)),
    ParamSpec("inference", DEFAULT_INFERENCE, "how the denoiser runs: 'onnx' (ONNX Runtime, the fastest on a CPU; actions "
              "equal to eager's within float32 rounding), 'traced' (TorchScript trace; bit-identical at the cpu widths) "
              "or 'eager' (t3dp_core.models.inference)", check=one_of(INFERENCE_BACKENDS)),
    ParamSpec("watch_nodes", "perception", "nodes whose liveliness (/t3dp/alive/<node>) the policy watches and reports "
              "when gone (comma-separated, out of perception, language; empty: none)", check=watch_list(WATCHABLE)),
    ParamSpec("status_period_s", 2.0, "the same problem is reported at most once per this period [s]",
              check=as_float(lo=0.0, hi=3600.0)),
    ParamSpec("autostart", True, "main(): configure and activate on start", check=as_bool()),
)


#: Parameters that are :class:`PlannerConfig` fields.
PLANNER_PARAMS: tuple[str, ...] = tuple(f.name for f in fields(PlannerConfig))


def planner_config_from_values(values: dict[str, Any]) -> PlannerConfig:
    """:class:`PlannerConfig` from checked parameter values (raises ``ValueError``)."""
    return PlannerConfig(**{k: values[k] for k in PLANNER_PARAMS})


#: Bundles a spare loaded before it was promoted (:func:`standby`), by resolved path: (bundle, file stamps).
_PRELOADED: dict[str, Any] = {}


def load_bundle(path: Path) -> Any:
    """Default bundle loader (:meth:`PolicyBundle.load`); tests inject their own. The text side is loaded only
    if something asks for it (the node takes embeddings from the language node), so a (re)started policy node
    does not import transformers. A bundle a spare preloaded (:func:`standby`) is taken instead, once."""
    from t3dp_core.bundle import PolicyBundle

    key = str(Path(path).expanduser().resolve())
    preloaded = _PRELOADED.pop(key, None)
    if preloaded is not None and preloaded[1] == _bundle_stamp(key):
        return preloaded[0]
    return PolicyBundle.load(path, text="lazy")  # none prepared, or the folder was rewritten since (new weights)


def _bundle_stamp(folder: str) -> tuple:
    """(mtime_ns, size) of the bundle's files: a spare's bundle is used only if the folder is unchanged."""
    out = []
    for name in ("bundle.json", "policy.safetensors", "normalizer.safetensors"):
        try:
            st = (Path(folder) / name).stat()
            out.append((st.st_mtime_ns, st.st_size))
        except OSError:
            out.append(None)
    return tuple(out)


def standby(ros_args: list[str]) -> None:
    """A spare policy process before its promotion (:mod:`t3dp_nodes.supervisor`, "Standby"): load the bundle
    its params files name, set its inference backend and warm it up (the trace), and import torch, so the
    promoted node configures in well under a second. Later ``--params-file`` entries win, as in rclpy."""
    from t3dp_nodes.graph import file_params

    values: dict[str, Any] = {}
    for flag, arg in zip(ros_args, ros_args[1:]):
        if flag == "--params-file":
            values.update(file_params(Path(arg), NODE_NAME))
    if not values.get("bundle"):
        return
    import torch

    torch.set_num_threads(int(values.get("torch_threads", 1)))
    key = str(Path(str(values["bundle"])).expanduser().resolve())
    stamp = _bundle_stamp(key)
    bundle = load_bundle(Path(key))
    bundle.inference = values.get("inference", DEFAULT_INFERENCE)
    bundle.warm_up()
    _PRELOADED[key] = (bundle, stamp)


# ------------------------------------------------------------------------------------------------ node
class PolicyNode(WorkerNode):
    """Lifecycle node; the bundle is loaded in on_configure, subscriptions made in on_activate.

    ``bundle_loader`` maps the ``bundle`` path to a loaded bundle (default :func:`load_bundle`).
    """

    def __init__(self, *, node_name: str = NODE_NAME, bundle_loader: Callable[[Path], Any] = load_bundle,
                 **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        declare_parameters(self, PARAMS, validate=planner_config_from_values)
        self._loader = bundle_loader
        self.values: dict[str, Any] = {}
        self.bundle: Any = None
        self.logic: PolicyLogic | None = None
        self.status: StatusReporter | None = None
        self._pubs: dict[str, Any] = {}
        self._status_pub = None
        self.peers: PeerWatcher | None = None

    # lifecycle ---------------------------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.values = read_parameters(self, PARAMS)
            bundle = self._loader(self.values["bundle"])
            period = float(bundle.control_period_s)
            logic = PolicyLogic(bundle, config=planner_config_from_values(self.values))
        except (ParameterValidationError, OSError, ValueError, KeyError, RuntimeError) as exc:
            self.get_logger().error(f"configure failed: {exc}")
            return TransitionCallbackReturn.FAILURE
        import torch

        torch.set_num_threads(self.values["torch_threads"])
        if hasattr(type(bundle), "warm_up"):  # a PolicyBundle (tests inject plain fakes)
            try:
                bundle.inference = self.values["inference"]
                warm_s = bundle.warm_up()  # the trace is recorded now, not on the first real chunk
            except (ValueError, RuntimeError) as exc:
                self.get_logger().error(f"configure failed: bundle {self.values['bundle']}: warm-up chunk: {exc}")
                return TransitionCallbackReturn.FAILURE
            self.get_logger().info(f"inference {bundle.inference}: warm-up chunk {warm_s * 1e3:.0f} ms")
        self.bundle, self.logic = bundle, logic
        self._status_pub = self.create_publisher(String, STATUS_TOPIC, qos.STATUS)
        self.status = ros_reporter(self, self._status_pub, period_s=self.values["status_period_s"], alive=NODE_NAME)
        self.peers = PeerWatcher.watch_nodes(self, self.status, self.values["watch_nodes"],
                                             lost_note=": its input to the policy stops until it is back")
        latency_qos = 10
        self._pubs = {
            "chunk": self.create_lifecycle_publisher(JointTrajectory, self.values["chunk_topic"], qos.ACTION_CHUNK),
            "policy_ms": self.create_lifecycle_publisher(Float32, POLICY_LATENCY_TOPIC, latency_qos),
            "graph_ms": self.create_lifecycle_publisher(Float32, GRAPH_LATENCY_TOPIC, latency_qos),
        }
        cfg = bundle.config
        self.get_logger().info(
            f"configured: bundle {self.values['bundle']} (fingerprint {bundle.fingerprint}, cond_dim {cfg.cond_dim}, "
            f"horizon {cfg.horizon}, {cfg.num_inference_steps} DDIM steps, period {period:g} s) -> "
            f"{self.values['chunk_topic']}"
        )
        return super().on_configure(state)

    def _make_worker(self) -> LatestWorker:
        # a chunk being computed when the node deactivates finishes and is NOT published (WorkerNode)
        return LatestWorker(lambda _: self._infer_pending(), name="t3dp-policy", on_error=self._on_worker_error)

    def _make_subscriptions(self) -> list:
        return [
            self.create_subscription(Float32MultiArray, self.values["observation_topic"], self._on_observation,
                                     qos.OBSERVATION),
            self.create_subscription(Float32MultiArray, self.values["embedding_topic"], self._on_embedding,
                                     qos.LATCHED),
        ]

    def _release(self) -> None:
        self._destroy_inputs()  # stops the worker: no inference runs after this
        for pub in self._pubs.values():
            self.destroy_lifecycle_publisher(pub)
        self._pubs = {}
        if self._status_pub is not None:
            self.destroy_publisher(self._status_pub)
        self._status_pub = None
        self.logic = None
        self.bundle = None
        if self.status is not None:
            self.status.close()  # its /diagnostics heartbeat, liveliness beacon and peer watcher
        self.status = None
        self.peers = None

    # API -----------------------------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """Counters and latency percentiles since configure (see :class:`PolicyStats`); {} when unconfigured."""
        logic = self.logic
        return logic.stats.summary() if logic is not None else {}

    # callbacks ---------------------------------------------------------------------------------------
    def _now_ns(self) -> int:
        return int(self.get_clock().now().nanoseconds)

    def _on_embedding(self, msg: Float32MultiArray) -> None:
        logic, status = self.logic, self.status
        if logic is None or status is None:
            return
        if not logic.needs_condition:
            status.info("embedding ignored: the bundle (variant none) takes no language condition", key="emb:unused")
            return
        rejected = rejection_from_msg(msg)
        if rejected is not None:
            logic.clear_condition(f"instruction rejected: {rejected}")
            status.throttle.reset("emb:rejected")
            what = "holding the arm until a valid one arrives" if logic.hold_reason else "keeping the previous one (on_refusal keep)"
            status.warn(f"instruction rejected ({rejected}): {what}", key="emb:rejected")
            return
        try:
            emb = embedding_from_msg(msg)
            logic.on_embedding(emb)
        except EmbeddingMessageError as exc:
            status.error(f"embedding refused: {exc}", key="emb:malformed")
            return
        except EmbeddingRefusedError as exc:
            status.throttle.reset("emb:refused")
            status.error(str(exc), key="emb:refused")
            return
        status.throttle.reset("emb:accepted")
        status.info(f"embedding accepted for {emb.instruction!r}", key="emb:accepted")

    def _on_observation(self, msg: Float32MultiArray) -> None:
        logic, status = self.logic, self.status
        if logic is None or status is None:
            return
        try:
            obs = observation_from_msg(msg)
            logic.on_observation(obs, self._now_ns())
        except StaleObservationError as exc:
            status.warn(str(exc), key="obs:stale")
            return
        except ValueError as exc:  # ObservationMessageError and the observation's own shape / NaN checks
            status.warn(f"observation ignored: {exc}", key="obs:malformed")
            return
        worker = self._worker
        if worker is not None and logic.has_pending:
            worker.offer(None)

    def _on_worker_error(self, exc: BaseException) -> None:
        status = self.status
        if status is not None:
            status.error(f"inference failed ({type(exc).__name__}): {exc}", key="chunk:internal")

    def _infer_pending(self) -> None:
        """One chunk for the pending observation (in the worker thread)."""
        logic, status, pubs = self.logic, self.status, dict(self._pubs)
        if logic is None or status is None or not pubs:
            return
        item = logic.take_pending()
        if item is None:
            return
        obs, history, embedding = item
        try:
            result = logic.infer(obs, history, embedding, self._now_ns())
        except StaleObservationError as exc:
            status.warn(str(exc), key="obs:stale")
            return
        except NoConditionError as exc:
            status.warn(str(exc), key="obs:no_condition")
            return
        except NonFiniteActionError as exc:
            status.error(str(exc), key="chunk:nonfinite")
            return
        except InferenceError as exc:
            status.error(str(exc), key="chunk:error")
            return
        if self._stopping:  # deactivated while computing: the chunk is not sent
            return
        try:  # the clock may have moved on meanwhile (a slow inference; a twin's episode reset skips 2 s)
            graph_ms = logic.release(result, self._now_ns())
        except StaleObservationError as exc:
            status.warn(str(exc), key="obs:stale")
            return
        if result.hold is not None:
            status.warn(f"holding (a chunk of the current state): {result.hold}", key="chunk:hold")
        msg = chunk_to_msg(result.positions, stamp_ns=result.stamp_ns, period_s=logic.control_period_s)
        pubs["chunk"].publish(msg)
        pubs["policy_ms"].publish(Float32(data=float(result.inference_ms)))
        pubs["graph_ms"].publish(Float32(data=float(graph_ms)))
        if logic.stats.chunks == 1:
            status.info(f"first chunk published ({result.inference_ms:.1f} ms inference, {graph_ms:.1f} ms "
                        "from the camera stamp)", key="chunk:first")


def main(args: list[str] | None = None) -> int:
    """Run the node (configure + activate unless ``autostart`` is false); inference in its worker thread."""
    return run_node(PolicyNode, name="policy", args=args, threads=1, lifecycle=True)


__all__ = ["PARAMS", "PolicyNode", "load_bundle", "main"]

if __name__ == "__main__":
    sys.exit(main())
