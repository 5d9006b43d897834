"""``t3dp bench graph``: a recorded bag replayed at 30 Hz through perception + policy; end-to-end latency.

    t3dp bench graph --json                       # bag recorded from the twin here, untrained cpu-preset bundle
    t3dp bench graph --bag bags/pill_000 --bundle runs/pill/policy_fine/bundle --rate-hz 30

What runs
    * The player is a separate process (``t3dp bag play BAG --restamp``), as the camera driver is: it publishes
      the bag's raw CDR bytes at the recorded timing, scaled so that the clouds come at ``rate_hz``, with every
      header stamp shifted onto the system clock (stamp = the wall time the message is published).
    * Perception runs in its own process (``python -m t3dp_nodes.perception_node``, as ``ros2 launch`` runs
      it; ``--in-process``: in this process, as ``t3dp up`` does) and the policy in this process under a
      SingleThreadedExecutor (its chunks in its worker thread), all with the Fast DDS profile
      ``config/fastdds_shm.xml`` (64 MiB shared-memory segment) unless ``FASTRTPS_DEFAULT_PROFILES_FILE`` is set.
      The policy uses ``torch_threads`` = 1. A conditioned bundle gets its embedding from this process (the
      bundle's own text side, published latched), so the language node is not part of the timed path.
    * Without ``--bundle`` an **untrained** DP3 bundle of the ``cpu`` preset (down_dims 32/64/128, cond_dim
      256 with the ``global`` variant's MiniLM text side, 10 DDIM steps) is written with
      :func:`make_untrained_bundle`: latency does not depend on the weights. Without ``--bag`` a bag of
      ``frames`` twin frames (640x480 realsense-layout clouds + joint states) is written with
      :func:`write_twin_bag` with ``joint_states_per_frame`` (8) joint states per 32 ms cloud: 250 Hz, above
      the PiPer driver's 200 Hz feedback.

Reported (one JSON object)
    ``p50_ms`` / ``p99_ms`` / ``mean_ms`` / ``max_ms``: chunk receipt (system clock, in this process) - the
    chunk's header stamp (= the cloud's shifted stamp = when the player published the cloud) [ms], i.e. cloud
    out of the driver -> chunk out of the policy, DDS transfer both ways included.
    ``chunks_per_s``: chunks received / time between the first and the last; the policy plans for one
    observation per ``replan_every`` control periods (deployed: the bundle's ``n_action_steps`` = 8, i.e. one
    chunk per 0.8 s at 10 Hz, as the bridge executes 8 points of each). ``clouds_played``: clouds the player
    published; ``dropped_clouds``: played clouds that gave no ``/t3dp/points`` (DDS depth-1 overwrites,
    replaced in perception's newest-wins slot while it was busy, or rejected); ``policy_skipped``: observations the policy
    replaced while busy (its newest-wins counter). ``perception_p50_ms`` / ``perception_p99_ms``: observation
    receipt here - cloud stamp [ms] (the perception stage with both DDS hops).
    ``latency_trend_ms`` / ``perception_trend_ms``: median latency of the second half minus the first, for
    chunks / observations (a growing queue shows as a large positive trend; ``queue_growing`` is true when
    either is above 20 ms). ``cpu_percent_graph``: CPU time of this process
    (perception + policy + executor) / wall time x 100 (``resource.getrusage``; 100 = one core);
    ``cpu_percent_player`` / ``cpu_percent_perception``: the same for the player and (with
    ``perception_process``) the perception process (psutil when installed, else null).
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

from t3dp_core.paths import TWIN_CALIBRATION_FILE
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
                        extra={"untrained": True, "preset": preset, "made_by": "t3dp_nodes.bench_graph"})


# ------------------------------------------------------------------------------------------------ bag
def write_twin_bag(path: str | os.PathLike, *, task: str = "reach", frames: int = 60, frame_period_s: float = 0.032,
                   joint_states_per_frame: int = 4, seed: int = 0, spec=None, instruction: bool = True) -> Path:
    """Record ``frames`` twin frames into a new MCAP bag (what the D435i + the PiPer driver would publish).

    Per frame: the realsense-layout cloud (``camera_depth_optical_frame``, stamp = sim time) and
    ``joint_states_per_frame`` joint states spread over the frame period (the last one at the cloud stamp),
    while the arm follows a slow sinusoid around the ready pose. Also one ``/t3dp/instruction`` (the
    specification's instruction) at the start when ``instruction``.

    Args:
        frame_period_s: time between clouds [s]; frame_period_s / joint_states_per_frame must be a multiple of the 2 ms physics step (0.032 s / 4 = 8 ms).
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
        from t3dp_sim.camera import DepthCamera

        env.reset(spec=spec, seed=seed)
        cam = DepthCamera(env.model, env.data, seed=seed)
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


def _trend(lat: np.ndarray) -> float:
    """Median of the second half minus the first [ms] (a queue that grows shows as a large positive value)."""
    half = len(lat) // 2
    return float(np.median(lat[half:]) - np.median(lat[:half])) if half >= 2 else 0.0


def _cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def bench_graph(*, bag: str | os.PathLike | None = None, bundle: str | os.PathLike | None = None, rate_hz: float = 30.0,
                frames: int = 90, duration_s: float = 60.0, loops: int | None = None, torch_threads: int = 1,
                max_state_age_ms: float = 100.0, replan_every: int = -1, joint_states_per_frame: int = 8,
                perception_process: bool = True, workdir: str | os.PathLike | None = None,
                progress: bool = False) -> dict[str, Any]:
    """Run the bench (see the module docstring) and return its figures.

    Args:
        bag: bag to replay (needs clouds + joint states); default: ``frames`` twin frames recorded here.
        bundle: bundle folder; default: an untrained ``cpu``-preset bundle written here.
        rate_hz: cloud rate of the replay [Hz].
        duration_s: replay length [s]: the bag is looped to last about this long (DP3 replans every 8 control
            periods, 0.8 s, so 60 s gives ~75 chunks).
        loops: times the bag is played (overrides ``duration_s``).
        joint_states_per_frame: joint states per cloud in the recorded bag (8: 250 Hz at 32 ms frames).
        replan_every: the policy's ``replan_every`` (-1: the bundle's ``n_action_steps``, as deployed; 1: a
            chunk for every observation, a stress test of the policy's newest-wins hand-off).
        torch_threads: the policy's intra-op threads.
        perception_process: run perception in its own process (as ``ros2 launch`` does: one process per node,
            no GIL shared with the policy); False: perception and policy in this process (as ``t3dp up``).
        max_state_age_ms: the perception node's pairing window [ms] (100 = the deployed value; a larger one
            keeps clouds from being rejected when joint states lag on a loaded machine).
        workdir: where the bag / bundle are written (default: a temporary folder, removed afterwards).
    """
    profile = use_shm_profile()
    own_tmp = tempfile.TemporaryDirectory(prefix="t3dp_bench_graph_") if workdir is None else None
    work = Path(own_tmp.name if own_tmp is not None else workdir)
    work.mkdir(parents=True, exist_ok=True)
    try:
        t_setup = time.perf_counter()
        bag_path = Path(bag) if bag is not None else write_twin_bag(work / "twin_bag", frames=frames,
                                                                    joint_states_per_frame=joint_states_per_frame)
        bundle_path = Path(bundle) if bundle is not None else make_untrained_bundle(work / "bundle")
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
                      replan_every=replan_every,
                      max_state_age_ms=max_state_age_ms, perception_process=perception_process, progress=progress)
        result.update({
            "bag": str(bag_path) if bag is not None else f"twin reach, {frames} frames (recorded by the bench)",
            "bundle": str(bundle_path) if bundle is not None else "untrained cpu preset (global variant, cond_dim 256)",
            "rate_hz": rate_hz,
            "fastdds_profile": profile,
            "torch_threads": torch_threads,
            "max_state_age_ms": max_state_age_ms,
            "processes": "player | perception | policy" if perception_process else "player | perception + policy",
            "load_average_1min": round(os.getloadavg()[0], 2),
            "cpu_count": os.cpu_count(),
        })
        return result
    finally:
        if own_tmp is not None:
            own_tmp.cleanup()


def _run(bag: Path, bundle_path: Path, *, play_rate: float, loops: int, torch_threads: int, replan_every: int,
         max_state_age_ms: float, perception_process: bool, progress: bool) -> dict[str, Any]:
    import rclpy
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Float32MultiArray, String
    from trajectory_msgs.msg import JointTrajectory

    from t3dp_nodes import qos
    from t3dp_nodes.conversions import stamp_to_ns
    from t3dp_nodes.embedding_msg import embedding_to_msg
    from t3dp_nodes.perception_node import PerceptionNode, observation_from_msg
    from t3dp_nodes.policy_node import PolicyNode
    from t3dp_nodes.runner import make_executor

    SUCCESS = TransitionCallbackReturn.SUCCESS
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    nodes: list = []
    perception_proc: subprocess.Popen | None = None
    executor = make_executor(1, context=ctx)
    spin_thread = None
    try:
        perception = None
        if perception_process:
            perception_proc = subprocess.Popen(
                [sys.executable, "-m", "t3dp_nodes.perception_node", "--ros-args", "-p",
                 f"max_state_age_ms:={float(max_state_age_ms)}", "-p", f"calibration_file:={TWIN_CALIBRATION_FILE}"],
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
        else:
            perception = PerceptionNode(context=ctx, parameter_overrides=[
                Parameter("max_state_age_ms", value=float(max_state_age_ms)),
                Parameter("calibration_file", value=str(TWIN_CALIBRATION_FILE))])  # the bag is the twin's
        policy = PolicyNode(context=ctx, parameter_overrides=[
            Parameter("bundle", value=str(bundle_path)), Parameter("torch_threads", value=torch_threads),
            Parameter("max_observation_age_ms", value=1000.0), Parameter("replan_every", value=int(replan_every))])
        probe = rclpy.create_node("bench_graph_probe", context=ctx)
        nodes = [n for n in (perception, policy, probe) if n is not None]
        for node in nodes[:-1]:
            if node.trigger_configure() != SUCCESS or node.trigger_activate() != SUCCESS:
                raise BenchGraphError(f"{node.get_name()} failed to configure/activate (see its log)")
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
        if policy.logic.needs_condition:
            from t3dp_core.bags import read_messages

            texts = [m.data for _, _, m in read_messages(bag, topics=(graph.INSTRUCTION,))]
            text = texts[0] if texts else "Move the gripper to x 30 cm, y 0 cm, z 5 cm."
            emb_pub = probe.create_publisher(Float32MultiArray, graph.EMBEDDING, qos.LATCHED)
            emb_pub.publish(embedding_to_msg(policy.bundle.condition(text), fingerprint=policy.bundle.fingerprint,
                                             instruction=text))
        for node in nodes:
            executor.add_node(node)
        spin_thread = threading.Thread(target=executor.spin, daemon=True)
        spin_thread.start()
        deadline = time.monotonic() + 30.0
        while not probe.count_publishers(graph.OBSERVATION):
            if time.monotonic() > deadline or (perception_proc is not None and perception_proc.poll() is not None):
                raise BenchGraphError("the perception node did not come up")
            time.sleep(0.05)
        deadline = time.monotonic() + 10.0
        while policy.logic is not None and policy.logic.needs_condition and policy.logic.embedding is None:
            if time.monotonic() > deadline:
                raise BenchGraphError("the policy did not receive the embedding")
            time.sleep(0.02)
        cmd = [sys.executable, "-m", "t3dp", "bag", "play", str(bag), "--rate", f"{play_rate:.6f}", "--restamp",
               "--topics", CLOUD_TOPIC, JOINT_STATE_TOPIC, "--wait-for-subscribers", "15", "--json"]
        if loops > 1:
            cmd += ["--loops", str(loops)]
        cpu0, wall0 = _cpu_s(), time.perf_counter()
        player = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  env={**os.environ, "OMP_NUM_THREADS": "1"})
        player_cpu = None
        try:
            import psutil

            proc = psutil.Process(player.pid)
        except ImportError:  # psutil is optional
            proc = None
        cpu_player_s = 0.0
        perc = psutil.Process(perception_proc.pid) if (proc is not None and perception_proc is not None) else None
        perc_cpu0 = sum(perc.cpu_times()[:2]) if perc is not None else 0.0
        while player.poll() is None:
            if proc is not None:
                try:
                    ct = proc.cpu_times()
                    cpu_player_s = ct.user + ct.system
                except psutil.Error:  # the process just ended
                    pass
            time.sleep(0.05)
        perc_cpu = (sum(perc.cpu_times()[:2]) - perc_cpu0) if perc is not None else None
        out, err = player.communicate()
        time.sleep(0.3)  # let the last chunk arrive
        wall = time.perf_counter() - wall0
        cpu_graph = _cpu_s() - cpu0
        if player.returncode != 0:
            raise BenchGraphError(f"player failed (exit {player.returncode}): {err.strip()[-2000:]}")
        play = json.loads(out.strip().splitlines()[-1])
        if proc is not None:
            player_cpu = 100.0 * cpu_player_s / max(play.get("wall_s", wall), 1e-9)
        stats = policy.stats()
        with lock:
            data = list(rx)
        if not data:
            raise BenchGraphError("no chunk arrived; status: " + " | ".join(status_lines[-5:]))
        lat = np.array([(r - s) / 1e6 for r, s in data])
        trend = _trend(lat)
        with lock:
            olat = np.asarray(obs_lat)
        obs_trend = _trend(olat)
        span_s = (data[-1][0] - data[0][0]) / 1e9
        clouds = int(play["published"].get(CLOUD_TOPIC, 0))
        return {
            "p50_ms": round(float(np.percentile(lat, 50)), 2),
            "p99_ms": round(float(np.percentile(lat, 99)), 2),
            "mean_ms": round(float(lat.mean()), 2),
            "max_ms": round(float(lat.max()), 2),
            "chunks": len(lat),
            "chunks_per_s": round(len(lat) / span_s, 2) if span_s > 0 else None,
            "chunk_spacing_p50_ms": round(float(np.median(np.diff([st for _, st in data]))) / 1e6, 1) if len(data) > 1 else None,
            "clouds_played": clouds,
            "dropped_clouds": max(0, clouds - counts["points"]),
            "perception_clouds": counts["points"],
            "observations": counts["observations"],
            "perception_p50_ms": round(float(np.percentile(olat, 50)), 2) if olat.size else None,
            "perception_p99_ms": round(float(np.percentile(olat, 99)), 2) if olat.size else None,
            "replan_every": int(replan_every) if replan_every > 0 else int(policy.bundle.config.n_action_steps),
            "policy_skipped": stats.get("skipped"),
            "policy_stale": stats.get("stale"),
            "policy_inference_p50_ms": stats.get("inference_p50_ms"),
            "policy_inference_p99_ms": stats.get("inference_p99_ms"),
            "latency_trend_ms": round(trend, 2),
            "perception_trend_ms": round(obs_trend, 2),
            "queue_growing": bool(trend > 20.0 or obs_trend > 20.0),
            "cpu_percent_graph": round(100.0 * cpu_graph / wall, 1),
            "cpu_percent_player": None if player_cpu is None else round(player_cpu, 1),
            "cpu_percent_perception": None if perc_cpu is None else round(100.0 * perc_cpu / wall, 1),
            "player_max_late_ms": play.get("max_late_ms"),
            "target_p99_ms": 100.0,
        }
    finally:
        if perception_proc is not None:
            perception_proc.terminate()
            try:
                perception_proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                perception_proc.kill()
        executor.shutdown()
        if spin_thread is not None:
            spin_thread.join(timeout=5.0)
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=ctx)


__all__ = ["BenchGraphError", "bench_graph", "make_untrained_bundle", "write_twin_bag"]
