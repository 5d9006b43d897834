"""``t3dp bench graph``: a recorded bag replayed at 30 Hz through perception + policy; end-to-end latency.

    t3dp bench graph --json                       # bag recorded from the twin here, untrained cpu-preset bundle
    t3dp bench graph --camera 640x480 --json      # the same with 6.1 MB clouds instead of the robot's 2.0 MB
    t3dp bench graph --inference traced --json    # the policy's denoiser as a TorchScript trace (default onnx)
    t3dp bench graph --bag bags/pill_000 --bundle runs/pill/policy_fine/bundle --rate-hz 30

What runs
    * The player is a separate process (``t3dp bag play BAG --restamp``), as the camera driver is: it publishes
      the bag's raw CDR bytes at the recorded timing, scaled so that the clouds come at ``rate_hz``, with every
      header stamp shifted onto the system clock (stamp = the wall time the message is published).
    * What ``t3dp up`` runs by default: perception and the policy each in its own process, started exactly as
      ``t3dp up`` starts them (:class:`t3dp_nodes.supervisor.Supervisor`: ``python -m t3dp_nodes.supervisor
      NODE --ros-args --params-file ...``, each node's own ``main()`` and SingleThreadedExecutor, the policy's
      chunks in its worker thread); this process only holds the probe that measures. ``--in-process``: both
      nodes in this process (as ``t3dp up --single-process``). All with the Fast DDS profile
      ``config/fastdds_shm.xml`` (64 MiB shared-memory segment) unless ``FASTRTPS_DEFAULT_PROFILES_FILE`` is set.
      The policy uses ``torch_threads`` = 1. A conditioned bundle gets its embedding from this process (the
      bundle's own text side, published latched), so the language node is not part of the timed path.
    * Without ``--bundle`` an **untrained** DP3 bundle of the ``cpu`` preset (down_dims 32/64/128, cond_dim
      256 with the ``global`` variant's MiniLM text side, 10 DDIM steps) is written with
      :func:`make_untrained_bundle`: latency does not depend on the weights. Without ``--bag`` a bag of
      ``frames`` twin frames (realsense-layout clouds of ``camera``, by default the robot's depth profile
      424x240, and joint states) is written with :func:`write_twin_bag` with ``joint_states_per_frame`` (8)
      joint states per 32 ms cloud: 250 Hz, above the PiPer driver's 200 Hz feedback.

Reported (one JSON object)
    ``p50_ms`` / ``p99_ms`` / ``mean_ms`` / ``max_ms``: chunk receipt (system clock, in this process) - the
    chunk's header stamp (= the cloud's shifted stamp = when the player published the cloud) [ms], i.e. cloud
    out of the driver -> chunk out of the policy, DDS transfer both ways included.
    ``chunks_per_s``: chunks received / time between the first and the last; the policy plans for one
    observation per ``replan_every`` control periods (deployed: the bundle's ``n_action_steps`` = 8, i.e. one
    chunk per 0.8 s at 10 Hz, as the bridge executes 8 points of each). ``clouds_played``: clouds the player
    published; ``throttled_clouds``: clouds perception did not take because they came faster than its
    ``max_rate_hz`` (10 Hz: two of every three at 30 Hz); ``dropped_clouds``: the others that gave no
    ``/t3dp/points`` (DDS depth-1 overwrites, replaced in perception's newest-wins slot while it was busy, or
    rejected); ``policy_skipped``: observations the policy
    replaced while busy (its newest-wins counter). ``perception_p50_ms`` / ``perception_p99_ms``: observation
    receipt here - cloud stamp [ms] (the perception stage with both DDS hops).
    ``latency_trend_ms`` / ``perception_trend_ms``: median latency of the second half minus the first, for
    chunks / observations (a growing queue shows as a large positive trend; ``queue_growing`` is true when
    either is above 20 ms). ``cpu_percent_graph``: CPU time of the graph (the perception and policy processes;
    ``--in-process``: this process) / wall time x 100 (100 = one core); ``cpu_percent_player`` /
    ``cpu_percent_perception`` / ``cpu_percent_policy`` / ``cpu_percent_probe``: the same for the player, each
    node process and this process (the probe) (psutil when installed, else null). ``policy_skipped`` /
    ``policy_stale`` / ``policy_inference_*``: the policy's statistics (from its process's exit report).
    ``perception_clouds``: clouds perception processed (``/t3dp/points`` messages); ``observations``: of those,
    the ones paired with a joint state within ``max_state_age_ms`` (``/t3dp/observation``);
    ``load_average_1min``: the machine's load when the bench ended (other processes compete for the cores).
"""

from __future__ import annotations

from t3dp_core import graph

import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from t3dp_core.deploy.perception import DEFAULT_MAX_RATE_HZ
from t3dp_core.paths import TWIN_CALIBRATION_FILE
from t3dp_core.models.backend import DEFAULT_BACKEND, Backend
from t3dp_core.pointcloud.synthetic import ROBOT_DEPTH_PROFILE
from t3dp_nodes.transport import use_shm_profile

CLOUD_TOPIC = graph.CLOUD
JOINT_STATE_TOPIC = graph.JOINT_STATES


class BenchGraphError(RuntimeError):
    """The graph bench could not run (no chunks, player failure, bad bag)."""


# ------------------------------------------------------------------------------------------------ bundle
def make_untrained_bundle(directory: str | os.PathLike, *, task: str = "move_pill_bottle", variant: str = "global",
                          preset: str = "cpu", down_dims: tuple[int, ...] | None = None, proj_dim: int = 256,
                          control_period_s: float = 0.1, action_span_rad: float = 0.2, seed: int = 0) -> Path:
    """Write a bundle with a randomly initialised DP3 policy (for latency benches and graph tests).

    Args:
        directory: new bundle folder.
        task: task name stored in ``bundle.json``.
        variant: text side (``none``: no language, cond_dim 0; ``raw``; ``global`` / ``fine``: MiniLM + LoRA
            + projection to ``proj_dim``, untrained).
        preset: DP3 size preset (:data:`t3dp_core.models.dp3.PRESETS`); ``down_dims`` overrides its widths.
        control_period_s: period of the chunk's points [s].
        action_span_rad: the normaliser's action and state range is the ready pose +- this [rad] (the gripper
            0 .. 0.07 m), so the untrained policy's actions (clipped to [-1, 1] before unnormalising) stay near
            the ready pose and inside the PiPer limits.
        seed: torch seed of the initialisation.
    """
    import torch

    from t3dp_core.bundle import write_bundle
    from t3dp_core.data.normalizer import MinMaxNormalizer
    from t3dp_core.kinematics.piper import READY_Q
    from t3dp_core.models.condition import build_conditioner
    from t3dp_core.models.dp3 import DP3Policy, make_config
    from t3dp_core.models.text_encoder import TextEncoderConfig
    from t3dp_core.robot import GRIPPER_MAX_OPENING, POSITION_LOWER, POSITION_UPPER

    torch.manual_seed(seed)
    conditioner = build_conditioner(variant, TextEncoderConfig(proj_dim=proj_dim))
    overrides: dict[str, Any] = {"cond_dim": conditioner.cond_dim}
    if down_dims is not None:
        overrides["down_dims"] = tuple(down_dims)
    policy = DP3Policy(make_config(preset, **overrides)).eval()
    centre = np.r_[np.asarray(READY_Q[:6], np.float64), GRIPPER_MAX_OPENING / 2]
    span = np.r_[np.full(6, action_span_rad), GRIPPER_MAX_OPENING / 2]
    lo = np.clip(centre - span, POSITION_LOWER, POSITION_UPPER).astype(np.float32)
    hi = np.clip(centre + span, POSITION_LOWER, POSITION_UPPER).astype(np.float32)
    normalizer = MinMaxNormalizer({"state": (lo, hi), "action": (lo, hi)})
    return write_bundle(directory, conditioner=conditioner, policy=policy, normalizer=normalizer, task=task,
                        control_period_s=control_period_s,
                        extra={"untrained": True, "preset": preset, "made_by": "t3dp_nodes.bench.graph"})


# ------------------------------------------------------------------------------------------------ bag
def write_twin_bag(path: str | os.PathLike, *, task: str = "reach", frames: int = 60, frame_period_s: float = 0.032,
                   joint_states_per_frame: int = 4, seed: int = 0, spec=None, instruction: bool = True,
                   camera: str = "640x480") -> Path:
    """Record ``frames`` twin frames into a new MCAP bag (what the D435i + the PiPer driver would publish).

    Per frame: the realsense-layout cloud (``camera_depth_optical_frame``, stamp = sim time) and
    ``joint_states_per_frame`` joint states spread over the frame period (the last one at the cloud stamp),
    while the arm follows a slow sinusoid around the ready pose. Also one ``/t3dp/instruction`` (the
    specification's instruction) at the start when ``instruction``.

    Args:
        frame_period_s: time between clouds [s]; frame_period_s / joint_states_per_frame must be a multiple of the 2 ms physics step (0.032 s / 4 = 8 ms).
        camera: the D435i depth profile of the clouds (:data:`t3dp_core.pointcloud.synthetic.DEPTH_PROFILES`).
    """
    from t3dp_core.bags import BagWriter
    from t3dp_core.bags.topics import INSTRUCTION
    from t3dp_core.kinematics.piper import READY_Q
    from t3dp_core.tasks import get_task
    from t3dp_sim.env import READY_OPENING, TwinEnv

    n_js = max(1, int(joint_states_per_frame))
    sub_period = frame_period_s / n_js
    steps = int(round(sub_period / 0.002))
    if steps < 1 or abs(steps * 0.002 * n_js - frame_period_s) > 1e-9:
        raise BenchGraphError(f"frame_period_s / joint_states_per_frame must be a multiple of 2 ms, got {frame_period_s}")
    t = get_task(task)
    spec = np.asarray(spec if spec is not None else t.splits()["train"][0], np.float64)
    base = np.r_[np.asarray(READY_Q[:6]), READY_OPENING]
    with TwinEnv(task, control_period_s=steps * 0.002, render=False, max_steps=10**9, seed=seed) as env:
        from t3dp_sim.demos import profile_camera

        env.reset(spec=spec, seed=seed)
        cam = profile_camera(env, camera, seed=seed)
        t0_ns = 1_000_000_000  # keep stamps away from 0 (ROS time 0 means "unset")
        try:
            with BagWriter(path) as bag:
                if instruction:
                    bag.string(INSTRUCTION, t.format_instruction(spec), stamp_ns=t0_ns)
                for k in range(frames):
                    for j in range(n_js):
                        phase = 2 * np.pi * (k * n_js + j + 1) * sub_period / 4.0
                        target = base + np.r_[0.15 * np.sin(phase), 0.1 * np.sin(phase), np.zeros(5)]
                        obs, *_ = env.step(target)
                        bag.joint_state(obs.state, stamp_ns=t0_ns + obs.stamp_ns)
                    stamp = t0_ns + int(round(env.data.time * 1e9))
                    bag.cloud(cam.capture(stamp_ns=stamp))
        finally:
            cam.close()
    return Path(path)


# ------------------------------------------------------------------------------------------------ bench
def _cloud_times(bag: Path) -> tuple[float, int]:
    """(median period between the bag's clouds [s], number of clouds)."""
    from t3dp_core.bags import read_messages

    times = [t for topic, t, _ in read_messages(bag, topics=(CLOUD_TOPIC,))]
    if len(times) < 3:
        raise BenchGraphError(f"{bag}: needs at least 3 clouds on {CLOUD_TOPIC}, has {len(times)}")
    return float(np.median(np.diff(times))) / 1e9, len(times)


def trend_ms(lat: np.ndarray) -> float:
    """Median of the second half minus the first [ms] (a queue that grows shows as a large positive value)."""
    lat = np.asarray(lat, dtype=np.float64)
    half = len(lat) // 2
    return float(np.median(lat[half:]) - np.median(lat[:half])) if half >= 2 else 0.0


def latency_stats(lat: np.ndarray) -> dict[str, float | None]:
    """``p50_ms`` / ``p99_ms`` / ``mean_ms`` / ``max_ms`` of latencies [ms] (rounded to 0.01 ms; None when empty)."""
    lat = np.asarray(lat, dtype=np.float64)
    if not lat.size:
        return {"p50_ms": None, "p99_ms": None, "mean_ms": None, "max_ms": None}
    return {"p50_ms": round(float(np.percentile(lat, 50)), 2), "p99_ms": round(float(np.percentile(lat, 99)), 2),
            "mean_ms": round(float(lat.mean()), 2), "max_ms": round(float(lat.max()), 2)}


def _cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def process_handle(pid: int | None) -> Any:
    """A ``psutil.Process`` of ``pid`` for :func:`process_cpu_s`; None without psutil (optional), without a pid
    or when the process is gone."""
    try:
        import psutil
    except ImportError:
        return None
    if pid is None:
        return None
    try:
        return psutil.Process(pid)
    except psutil.Error:
        return None


def process_cpu_s(proc: Any) -> float:
    """User + system CPU time [s] of a :func:`process_handle` (0 once the process has ended)."""
    import psutil

    try:
        ct = proc.cpu_times()
        return ct.user + ct.system
    except psutil.Error:  # the process just ended
        return 0.0


def bench_graph(*, bag: str | os.PathLike | None = None, bundle: str | os.PathLike | None = None, rate_hz: float = 30.0,
                frames: int = 90, duration_s: float = 60.0, loops: int | None = None, torch_threads: int = 1,
                max_state_age_ms: float = 100.0, max_rate_hz: float = DEFAULT_MAX_RATE_HZ, replan_every: int = -1,
                joint_states_per_frame: int = 8, camera: str = ROBOT_DEPTH_PROFILE, inference: Backend = DEFAULT_BACKEND,
                in_process: bool = False,
                workdir: str | os.PathLike | None = None, progress: bool = False) -> dict[str, Any]:
    """Run the bench (see the module docstring) and return its figures.

    Args:
        bag: bag to replay (needs clouds + joint states); default: ``frames`` twin frames recorded here.
        bundle: bundle folder; default: an untrained ``cpu``-preset bundle written here.
        rate_hz: cloud rate of the replay [Hz].
        duration_s: replay length [s]: the bag is looped to last about this long (DP3 replans every 8 control
            periods, 0.8 s, so 60 s gives ~75 chunks).
        loops: times the bag is played (overrides ``duration_s``).
        joint_states_per_frame: joint states per cloud in the recorded bag (8: 250 Hz at 32 ms frames).
        camera: the depth profile of the recorded bag's clouds (:data:`t3dp_core.pointcloud.synthetic.DEPTH_PROFILES`;
            default the robot's, :data:`~t3dp_core.pointcloud.synthetic.ROBOT_DEPTH_PROFILE`, 2.0 MB per cloud;
            640x480: 6.1 MB).
        replan_every: the policy's ``replan_every`` (-1: the bundle's ``n_action_steps``, as deployed; 1: a
            chunk for every observation, a stress test of the policy's newest-wins hand-off).
        torch_threads: the policy's intra-op threads.
        inference: the policy node's denoiser backend (:data:`t3dp_core.models.backend.BACKENDS`; default the
            node's own).
        in_process: perception and the policy in this process (as ``t3dp up --single-process``); False (the
            default): each in its own process, started as ``t3dp up`` starts them
            (:class:`t3dp_nodes.supervisor.Supervisor`; their logs under ``workdir/logs``).
        max_state_age_ms: the perception node's pairing window [ms] (100 = the deployed value; a larger one
            keeps clouds from being rejected when joint states lag on a loaded machine).
        max_rate_hz: the perception node's ``max_rate_hz`` (default: the deployed 10 Hz, every third cloud of the
            30 Hz replay; 0 = every cloud, as before session 18).
        workdir: where the bag / bundle are written (default: a temporary folder, removed afterwards).
    """
    profile = use_shm_profile()
    own_tmp = tempfile.TemporaryDirectory(prefix="t3dp_bench_graph_") if workdir is None else None
    work = Path(own_tmp.name if own_tmp is not None else workdir)
    work.mkdir(parents=True, exist_ok=True)
    try:
        t_setup = time.perf_counter()
        bag_path = Path(bag) if bag is not None else write_twin_bag(work / "twin_bag", frames=frames, camera=camera,
                                                                    joint_states_per_frame=joint_states_per_frame)
        bundle_path = Path(bundle) if bundle is not None else make_untrained_bundle(work / "bundle")
        # the bag just written (550 MB at 640x480) is still in the page cache as dirty pages; written back during
        # the timed run (the kernel's expiry or its dirty threshold) it can stall the processes that write (logs)
        os.sync()
        setup_s = time.perf_counter() - t_setup
        if progress:
            print(f"bench graph: bag {bag_path}, bundle {bundle_path} ({setup_s:.1f} s set-up)", file=sys.stderr)
        period, clouds = _cloud_times(bag_path)
        play_rate = 1.0 / (period * rate_hz)
        if loops is None:
            loops = max(1, math.ceil(duration_s * rate_hz / clouds))
        if loops < 1:
            raise BenchGraphError(f"loops must be >= 1, got {loops}")
        result = _run(bag_path, bundle_path, play_rate=play_rate, loops=loops, torch_threads=torch_threads,
                      replan_every=replan_every, max_state_age_ms=max_state_age_ms, max_rate_hz=max_rate_hz,
                      inference=inference, in_process=in_process, progress=progress,
                      log_dir=work / "logs")
        result.update({
            "bag": str(bag_path) if bag is not None else f"twin reach, {frames} {camera} frames (recorded by the bench)",
            "camera": None if bag is not None else camera,
            "bundle": str(bundle_path) if bundle is not None else "untrained cpu preset (global variant, cond_dim 256)",
            "rate_hz": rate_hz,
            "fastdds_profile": profile,
            "torch_threads": torch_threads,
            "inference": inference,
            "max_state_age_ms": max_state_age_ms,
            "perception_max_rate_hz": max_rate_hz,
            "processes": "player | perception + policy (single process)" if in_process
                         else "player | perception | policy (process per node, as t3dp up)",
            "load_average_1min": round(os.getloadavg()[0], 2),
            "cpu_count": os.cpu_count(),
        })
        return result
    finally:
        if own_tmp is not None:
            own_tmp.cleanup()


def _run(bag: Path, bundle_path: Path, *, play_rate: float, loops: int, torch_threads: int, replan_every: int,
         max_state_age_ms: float, max_rate_hz: float, inference: Backend, in_process: bool, progress: bool,
         log_dir: Path) -> dict[str, Any]:
    import rclpy
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Float32MultiArray, String
    from trajectory_msgs.msg import JointTrajectory

    from t3dp_nodes import qos
    from t3dp_nodes.codecs import embedding_to_msg, observation_from_msg, stamp_to_ns
    from t3dp_nodes.runner import make_executor
    from t3dp_nodes.supervisor import LifecycleWatch, Supervisor, describe_exit

    SUCCESS = TransitionCallbackReturn.SUCCESS
    meta = json.loads((bundle_path / "bundle.json").read_text())
    needs_condition = int(meta.get("cond_dim", 0) or 0) > 0
    perception_params = {"max_state_age_ms": float(max_state_age_ms), "max_rate_hz": float(max_rate_hz),
                         "calibration_file": str(TWIN_CALIBRATION_FILE)}
    policy_params = {"bundle": str(bundle_path), "torch_threads": int(torch_threads), "inference": inference,
                     "max_observation_age_ms": 1000.0,
                     "replan_every": int(replan_every)}
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    nodes: list = []
    sup: Supervisor | None = None
    executor = make_executor(1, context=ctx)
    spin_thread = None
    try:
        policy = None
        probe = rclpy.create_node("bench_graph_probe", context=ctx)
        if in_process:  # as t3dp up --single-process
            from t3dp_nodes.perception_node import PerceptionNode
            from t3dp_nodes.policy_node import PolicyNode

            perception = PerceptionNode(context=ctx, parameter_overrides=[
                Parameter(k, value=v) for k, v in perception_params.items()])  # the bag is the twin's
            policy = PolicyNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in policy_params.items()])
            nodes = [perception, policy]
            for node in nodes:
                if node.trigger_configure() != SUCCESS or node.trigger_activate() != SUCCESS:
                    raise BenchGraphError(f"{node.get_name()} failed to configure/activate (see its log)")
        else:  # as t3dp up: a process per node, the same child command and parameter files
            sup = Supervisor(log_dir, params_files=(), echo=False,
                             log=(lambda line: print(f"bench graph: {line}", file=sys.stderr)) if progress else (lambda line: None))
            sup.start("perception", {**perception_params, "autostart": True})
            sup.start("policy", {**policy_params, "autostart": True})
        nodes.append(probe)
        rx: list[tuple[int, int]] = []  # (receipt ns on the system clock, header stamp ns)
        lock = threading.Lock()

        def on_chunk(msg: JointTrajectory) -> None:
            now = time.time_ns()
            with lock:
                rx.append((now, stamp_to_ns(msg.header.stamp)))

        probe.create_subscription(JointTrajectory, graph.ACTION_CHUNK, on_chunk, qos.ACTION_CHUNK)
        counts = {"points": 0, "observations": 0}

        def count(key: str):
            def cb(_raw) -> None:
                with lock:
                    counts[key] += 1
            return cb

        obs_lat: list[float] = []  # observation receipt - cloud stamp [ms]: the perception stage

        def on_observation(msg: Float32MultiArray) -> None:
            now = time.time_ns()
            stamp = observation_from_msg(msg).stamp_ns
            with lock:
                counts["observations"] += 1
                obs_lat.append((now - stamp) / 1e6)

        probe.create_subscription(PointCloud2, graph.POINTS, count("points"), qos.SENSOR_DATA, raw=True)
        probe.create_subscription(Float32MultiArray, graph.OBSERVATION, on_observation, qos.OBSERVATION)
        status_lines: list[str] = []
        probe.create_subscription(String, graph.STATUS, lambda m: status_lines.append(m.data), qos.STATUS)
        for node in nodes:
            executor.add_node(node)
        spin_thread = threading.Thread(target=executor.spin, daemon=True)
        spin_thread.start()
        if sup is not None:
            watch = LifecycleWatch(probe)
            deadline = time.monotonic() + 180.0
            while not all(watch.state(n) == "active" for n in ("perception", "policy")):
                for node in sup.poll():
                    raise BenchGraphError(f"{node.name} failed to come up ({describe_exit(node.returncode)}):\n"
                                          f"{sup.tail(node.name)}")
                if time.monotonic() > deadline:
                    raise BenchGraphError("perception / policy did not become active within 180 s")
                time.sleep(0.1)
        if needs_condition:
            from t3dp_core.bags import read_messages

            texts = [m.data for _, _, m in read_messages(bag, topics=(graph.INSTRUCTION,))]
            text = texts[0] if texts else "Move the gripper to x 30 cm, y 0 cm, z 5 cm."
            if policy is not None:
                condition, fingerprint = policy.bundle.condition(text), policy.bundle.fingerprint
            else:
                from t3dp_core.bundle import PolicyBundle

                own = PolicyBundle.load(bundle_path)  # its text side, here: not on the timed path
                condition, fingerprint = own.condition(text), own.fingerprint
                del own
            emb_pub = probe.create_publisher(Float32MultiArray, graph.EMBEDDING, qos.LATCHED)
            emb_pub.publish(embedding_to_msg(condition, fingerprint=fingerprint, instruction=text))
        deadline = time.monotonic() + 30.0
        while not probe.count_publishers(graph.OBSERVATION):
            if time.monotonic() > deadline or (sup is not None and sup.poll()):
                raise BenchGraphError("the perception node did not come up")
            time.sleep(0.05)
        deadline = time.monotonic() + 20.0
        while needs_condition and not any(line.startswith("policy: info: embedding accepted") for line in status_lines):
            if time.monotonic() > deadline:
                raise BenchGraphError("the policy did not accept the embedding; status: " + " | ".join(status_lines[-5:]))
            time.sleep(0.02)
        cmd = [sys.executable, "-m", "t3dp", "bag", "play", str(bag), "--rate", f"{play_rate:.6f}", "--restamp",
               "--topics", CLOUD_TOPIC, JOINT_STATE_TOPIC, "--wait-for-subscribers", "15", "--json"]
        if loops > 1:
            cmd += ["--loops", str(loops)]

        graph_procs = {n: process_handle(sup.nodes[n].pid) for n in ("perception", "policy")} if sup is not None else {}
        graph_cpu0 = {n: process_cpu_s(p) for n, p in graph_procs.items() if p is not None}
        cpu0, wall0 = _cpu_s(), time.perf_counter()
        player = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  env={**os.environ, "OMP_NUM_THREADS": "1"})
        proc = process_handle(player.pid)
        cpu_player_s = 0.0
        while player.poll() is None:
            if proc is not None:
                cpu_player_s = max(cpu_player_s, process_cpu_s(proc))
            if sup is not None:
                for node in sup.poll():
                    player.kill()
                    raise BenchGraphError(f"{node.name} died during the bench ({describe_exit(node.returncode)}):\n"
                                          f"{sup.tail(node.name)}")
            time.sleep(0.05)
        graph_cpu = {n: process_cpu_s(p) - graph_cpu0.get(n, 0.0) for n, p in graph_procs.items() if p is not None}
        out, err = player.communicate()
        time.sleep(0.3)  # let the last chunk arrive
        wall = time.perf_counter() - wall0
        cpu_here = _cpu_s() - cpu0
        if player.returncode != 0:
            raise BenchGraphError(f"player failed (exit {player.returncode}): {err.strip()[-2000:]}")
        play = json.loads(out.strip().splitlines()[-1])
        player_cpu = 100.0 * cpu_player_s / max(play.get("wall_s", wall), 1e-9) if proc is not None else None
        if policy is not None:
            stats, clouds_stats = policy.stats(), perception.cloud_stats()
        else:  # the policy and perception processes' exit reports (t3dp_nodes.supervisor)
            sup.stop()
            reports = sup.reports("policy")
            stats = (reports[-1] or {}).get("policy", {}) if reports else {}
            reports = sup.reports("perception")
            clouds_stats = (reports[-1] or {}).get("perception", {}) if reports else {}
        throttled = int(clouds_stats.get("throttled_clouds", 0))
        with lock:
            data = list(rx)
        if not data:
            raise BenchGraphError("no chunk arrived; status: " + " | ".join(status_lines[-5:]))
        lat = np.array([(r - s) / 1e6 for r, s in data])
        trend = trend_ms(lat)
        with lock:
            olat = np.asarray(obs_lat)
        obs_trend = trend_ms(olat)
        span_s = (data[-1][0] - data[0][0]) / 1e9
        clouds = int(play["published"].get(CLOUD_TOPIC, 0))
        n_action_steps = int(meta.get("policy", {}).get("n_action_steps", 8))

        def pct(v: float | None) -> float | None:
            return None if v is None else round(100.0 * v / wall, 1)

        return {
            **latency_stats(lat),
            "chunks": len(lat),
            "chunks_per_s": round(len(lat) / span_s, 2) if span_s > 0 else None,
            "chunk_spacing_p50_ms": round(float(np.median(np.diff([st for _, st in data]))) / 1e6, 1) if len(data) > 1 else None,
            "clouds_played": clouds,
            "throttled_clouds": throttled,
            "dropped_clouds": max(0, clouds - throttled - counts["points"]),
            "perception_clouds": counts["points"],
            "observations": counts["observations"],
            "perception_p50_ms": round(float(np.percentile(olat, 50)), 2) if olat.size else None,
            "perception_p99_ms": round(float(np.percentile(olat, 99)), 2) if olat.size else None,
            "replan_every": int(replan_every) if replan_every > 0 else n_action_steps,
            "policy_skipped": stats.get("skipped"),
            "policy_stale": stats.get("stale"),
            "policy_inference_p50_ms": stats.get("inference_p50_ms"),
            "policy_inference_p99_ms": stats.get("inference_p99_ms"),
            "latency_trend_ms": round(trend, 2),
            "perception_trend_ms": round(obs_trend, 2),
            "queue_growing": bool(trend > 20.0 or obs_trend > 20.0),
            "cpu_percent_graph": pct(cpu_here) if in_process else (pct(sum(graph_cpu.values())) if graph_cpu else None),
            "cpu_percent_player": None if player_cpu is None else round(player_cpu, 1),
            "cpu_percent_perception": pct(graph_cpu.get("perception")),
            "cpu_percent_policy": pct(graph_cpu.get("policy")),
            "cpu_percent_probe": None if in_process else pct(cpu_here),
            "player_max_late_ms": play.get("max_late_ms"),
            "target_p99_ms": 100.0,
        }
    finally:
        if sup is not None:
            sup.stop()
        executor.shutdown()
        if spin_thread is not None:
            spin_thread.join(timeout=5.0)
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=ctx)


__all__ = ["BenchGraphError", "bench_graph", "latency_stats", "make_untrained_bundle", "process_cpu_s", "process_handle",
           "trend_ms", "write_twin_bag"]
