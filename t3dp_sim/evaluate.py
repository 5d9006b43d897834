"""Closed-loop evaluation of a policy bundle in the twin, in process (no ROS graph).

    report = evaluate_bundle("runs/reach/policy_fine/bundle", task="reach", split="heldout")
    t3dp sim eval --bundle runs/reach/policy_fine/bundle --task reach --split heldout [--episodes N] [--starts 3] [--workers 2] [--json] [--rrd run.rrd]

Protocol, per specification i of the split (20 train, 20 held-out, 10 dev) and start r < ``starts``:

* the env is reset to specification i with start configuration i of
  ``task.start_configurations(n, seed=START_SEEDS[split] + 1000 r)`` (train: seed 0, held-out: seed 1, dev: 3,
  see :data:`t3dp_sim.demos.START_SEEDS`; reach has no starts) and episode seed ``seed + i + 1000 r``;
* every control step runs the robot's execution path, :class:`t3dp_core.deploy.loop.ExecutionLoop`, with the
  robot's default settings (:class:`~t3dp_core.deploy.planner.PlannerConfig`,
  :class:`~t3dp_core.deploy.bridge.BridgeConfig` at the bundle's control rate): the planner keeps the
  observation history and plans a chunk every ``n_action_steps`` (8) steps from the instruction's embedding
  (computed once per episode; DDIM seed fixed per episode, as the node's ``seed`` parameter fixes it), and the
  bridge executes its first 8 points through the position limits, the 0.1 rad / 0.07 m max step and the
  watchdog; a tick that holds steps the env with its current target (the driver servos to the last command);
  each chunk reaches the bridge ``latency_steps`` control periods after its observation (default
  :data:`ROBOT_LATENCY_STEPS`, 1: the graph's camera-to-chunk latency, which the bridge's timed schedule rounds up
  to a whole period), so the planner's lead and the bridge's timed schedule act as on the robot (0: at once, an
  evaluation no robot can match);
* the camera renders only the steps whose observations the planner reads
  (:meth:`ExecutionLoop.needs_observation`; every step with ``render_every_step`` or a noisy camera): the
  results are the same, since frame k's point sampling uses seed k and the noise-free camera draws nothing;
* the episode ends when the task has been successful for :data:`SETTLE_STEPS` consecutive control steps
  (success-and-settled: a placement's success already requires the object released and at rest) or at the
  env's step limit (``max_steps``, :data:`t3dp_sim.env.DEFAULT_MAX_STEPS` unless given);
* success and final error [m -> cm] are the env's at the episode's end, length is the control steps taken;
  ``outcome`` says what a failure came to (never lifted, toppled, not released, placed off, unsettled: see
  :meth:`t3dp_sim.env.TwinEnv.outcome`), so execution failures are told apart from wrong targets.

Failure policy: as on the robot, a chunk the planner refuses (the bundle returns NaN / inf) publishes nothing;
the bridge runs out its chunk and holds, and the next observation is planned at once. Such refusals are counted
per episode (``refusals``, the first message under ``error``; ``errors`` counts the episodes with any), as are the
ticks that held (``holds``; ``idle_ticks``: those after the first command, i.e. the control loop waiting for a chunk or
the watchdog), and ``boundary_step_rad`` is the largest arm-joint change between the last command of one chunk and
the first of the next [rad]. A joint state the bridge refuses (the twin's fingers forced open past the gripper's
limit and tolerance, say) is handled as the bridge node handles it: the bridge holds until a reading within the
limits comes and the episode goes on; counted as ``state_rejections`` (the first message under ``error`` unless a
refusal came first). A bundle that cannot run on the twin's observations at all (a predict error: wrong
observation or condition shapes) raises :class:`EvaluationError`, since every episode would hit it.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from t3dp_core.bundle import PolicyBundle
from t3dp_core.deploy.embedding import InstructionEmbedding
from t3dp_core.deploy.loop import ExecutionLoop, bridge_config_for
from t3dp_core.deploy.bridge import BridgeConfig
from t3dp_core.deploy.planner import InferenceError, PlannerConfig
from t3dp_core.observation import Observation as PolicyObservation
from t3dp_core.pointcloud import decode_xyz
from t3dp_core.tasks import TRAINED_PHRASING, InstructionError, get_task
from t3dp_sim.demos import DEPTH_PROFILES, REPEAT_SEED_STRIDE, START_SEEDS, Job, make_env, split_jobs
from t3dp_sim.env import OUTCOMES, SETTLE_STEPS, TwinEnv
from t3dp_sim.env import Observation as TwinObservation

__all__ = ["ROBOT_LATENCY_STEPS", "SETTLE_STEPS", "EvaluationError", "evaluate_bundle", "format_report"]

#: Control periods from an observation to its chunk at the bridge in the robot's graph: camera stamp -> chunk is
#: 40-60 ms (p50) in ``t3dp demo`` (a process per node), so the point due at the observation's own tick has passed
#: and the first point executed is the next one, as ``latency_steps`` 1 makes it here (the bag of ``t3dp demo``:
#: every chunk's commands are its points 1..7). The default of :func:`evaluate_bundle` and ``t3dp sim eval``.
ROBOT_LATENCY_STEPS = 1


class EvaluationError(ValueError):
    """The evaluation cannot run as asked (bundle for another task, bad episode count or step limit)."""


def _policy_obs(obs: TwinObservation) -> PolicyObservation:
    if obs.points is None:
        raise RuntimeError("internal: the policy was given an observation that was not rendered")
    return PolicyObservation(points=obs.points, state=obs.state, stamp_ns=obs.stamp_ns, state_stamp_ns=obs.stamp_ns)


def _planner_seed(seed: int, job: Job) -> int:
    """The DDIM seed of every chunk of one episode (the policy node's ``seed``), distinct per episode."""
    key = [seed, job.spec_id] if job.repeat == 0 else [seed, job.spec_id, job.repeat]
    return int(np.random.SeedSequence(key).generate_state(1)[0] & 0x7FFFFFFF)


def _episode_seed(seed: int, job: Job) -> int:
    return seed + job.spec_id + REPEAT_SEED_STRIDE * job.repeat


class PlacementWatch:
    """Whether the object was lifted, and how far from the target it first came to rest after a lift [m].

    The first placement is where the policy put the object; what it did afterwards is kept apart. (The language
    variants' episodes classed ``toppled`` were mostly objects set down 3.5-7 cm off the target and then knocked
    over by the arm moving on after the release: ``results/move_pill_bottle_session13``.) Fed once per control
    step with the env (anything with ``is_lifted``, ``is_resting`` and ``final_error``)."""

    def __init__(self) -> None:
        self.lifted = False
        self.first_error_m: float | None = None

    def update(self, env) -> None:
        if env.is_lifted():
            self.lifted = True
        elif self.lifted and self.first_error_m is None and env.is_resting():
            self.first_error_m = float(env.final_error())


def _first_placement(per_spec: list[dict[str, Any]], threshold_m: float) -> dict[str, Any]:
    """Episodes whose object was placed (came to rest after a lift), how many of those first placements were
    within the success threshold, how many episodes failed after such a placement (an execution failure after a
    right placement), and the median first-placement error [cm]."""
    placed = [e for e in per_spec if e.get("first_place_error_cm") is not None]
    within = [e for e in placed if e["first_place_error_cm"] <= threshold_m * 100.0]
    return {"placed": len(placed), "within_threshold": len(within),
            "failed_after_placing_within": sum(not e["success"] for e in within),
            "median_error_cm": float(np.median([e["first_place_error_cm"] for e in placed])) if placed else None}


def _run_episode(bundle: PolicyBundle, env: TwinEnv, task_spec, job: Job, *, seed: int, settle_steps: int,
                 skip_unread: bool, latencies: list[float], recorder=None, offset_ns: int = 0,
                 planner: PlannerConfig | None = None, bridge: BridgeConfig | None = None,
                 latency_steps: int = 0, phrasing: str = TRAINED_PHRASING) -> dict[str, Any]:
    """One closed-loop episode (the module docstring's protocol); appends each chunk's latency [ms]."""
    instruction = task_spec.format_instruction(job.spec, phrasing=phrasing)
    planner_cfg = replace(planner or PlannerConfig(), seed=_planner_seed(seed, job))
    loop = ExecutionLoop.for_bundle(bundle, planner=planner_cfg, bridge=bridge, latency_steps=latency_steps)
    embedding = None
    if bundle.config.cond_dim > 0:
        embedding = InstructionEmbedding(vector=bundle.condition(instruction), fingerprint=bundle.fingerprint,
                                         instruction=instruction)
    loop.start(embedding)
    obs = env.reset(spec=job.spec, start=job.start, seed=_episode_seed(seed, job))
    if recorder is not None:
        recorder.instruction(instruction, stamp_ns=offset_ns)
        target = np.r_[job.spec, 0.0][:3] if task_spec.dim == 2 else np.asarray(job.spec)
        recorder.target(target, stamp_ns=offset_ns, label=instruction)
    period_ns = int(round(env.control_period_s * 1e9))
    streak, refusals, holds, first_refusal, state_rejections = 0, 0, 0, None, 0
    placement = PlacementWatch()
    idle, boundary_step, prev = 0, 0.0, None  # holds between the first and the last command; arm step at chunk switches
    while env.steps < env.max_steps and streak < settle_steps:
        out = loop.step(state=obs.state, now_ns=obs.stamp_ns,
                        observation=_policy_obs(obs) if obs.points is not None else None)
        if out.state_rejected is not None:
            state_rejections += 1
            first_refusal = first_refusal or f"bridge: {out.state_rejected}"
        if out.refusal is not None:
            if isinstance(out.refusal, InferenceError):
                raise EvaluationError(f"the bundle cannot run on the twin's observations: {out.refusal}") from out.refusal
            refusals += 1
            first_refusal = first_refusal or f"policy: {out.refusal}"
        if out.chunk is not None:
            latencies.append(out.chunk.inference_ms)
            if recorder is not None:
                t = offset_ns + obs.stamp_ns
                if obs.cloud is None or obs.points is None:
                    raise RuntimeError("internal: recording an observation that was not rendered")
                recorder.raw_cloud(decode_xyz(obs.cloud), env.calibration.T_base_camera, stamp_ns=t)
                recorder.policy_points(obs.points, stamp_ns=t)
                recorder.chunk(out.chunk.positions, stamp_ns=t, period_s=env.control_period_s,
                               executed=loop.bridge.config.n_execute)
                recorder.latency("policy_ms", out.chunk.inference_ms, stamp_ns=t)
        if out.command is None:
            holds += 1
            if prev is not None:
                idle += 1
        else:
            if prev is not None and out.command.chunk_stamp_ns != prev.chunk_stamp_ns:
                boundary_step = max(boundary_step, float(np.max(np.abs(out.command.positions[:6] - prev.positions[:6]))))
            prev = out.command
        action = out.command.positions if out.command is not None else env.target
        read = not skip_unread or loop.needs_observation(obs.stamp_ns + period_ns)
        obs, _, done, info = env.step(action, observe=read)
        placement.update(env)
        streak = streak + 1 if info["success"] else 0
        if done:
            break
    entry: dict[str, Any] = {
        "spec_id": job.spec_id, "repeat": job.repeat, "spec": [float(v) for v in job.spec], "instruction": instruction,
        "success": bool(env.success()), "final_error_cm": env.final_error() * 100.0,
        "length": env.steps, "outcome": env.outcome(lifted=placement.lifted), "holds": holds, "refusals": refusals,
        "state_rejections": state_rejections, "idle_ticks": idle, "boundary_step_rad": boundary_step,
        "first_place_error_cm": None if placement.first_error_m is None else placement.first_error_m * 100.0,
    }
    if first_refusal is not None:
        entry["error"] = first_refusal
    return entry


def _open_env(bundle: PolicyBundle, task: str, *, seed: int, max_steps: int | None, render_every_step: bool,
              camera: str) -> tuple[TwinEnv, bool]:
    env = make_env(task, profile=camera, seed=seed, max_steps=max_steps, control_period_s=bundle.control_period_s)
    skip_unread = not render_every_step and env.camera is not None and env.camera.noise is None
    return env, skip_unread


# One bundle and one env per worker process, made by the pool's initializer and used by every job it runs.
_WORKER: dict[str, Any] = {}


def _worker_init(bundle_path: str, task: str, kw: dict[str, Any]) -> None:
    import torch

    torch.set_num_threads(1)  # one core per worker: workers share the machine's cores
    bundle = PolicyBundle.load(bundle_path, inference=kw["inference"])
    bundle.warm_up()  # one-off costs (the trace) before the first episode, not in its latencies
    env, skip_unread = _open_env(bundle, task, seed=kw["seed"], max_steps=kw["max_steps"], render_every_step=kw["render_every_step"],
                                 camera=kw["camera"])
    _WORKER.update(bundle=bundle, env=env, skip_unread=skip_unread, task_spec=get_task(task), kw=kw)


def _worker_episode(job: Job) -> tuple[dict[str, Any], list[float], int]:
    w, latencies = _WORKER, []
    entry = _run_episode(w["bundle"], w["env"], w["task_spec"], job, seed=w["kw"]["seed"], settle_steps=w["kw"]["settle_steps"],
                         planner=w["kw"]["planner"], bridge=w["kw"]["bridge"], latency_steps=w["kw"]["latency_steps"],
                         phrasing=w["kw"]["phrasing"], skip_unread=w["skip_unread"], latencies=latencies)
    return entry, latencies, w["env"].max_steps


def evaluate_bundle(bundle: PolicyBundle | str | os.PathLike, *, task: str, split: str = "heldout",
                    episodes: int | None = None, starts: int = 1, seed: int = 0, workers: int = 1,
                    record: str | os.PathLike | None = None, progress: bool = True, max_steps: int | None = None,
                    settle_steps: int = SETTLE_STEPS, check_task: bool = True, render_every_step: bool = False,
                    planner: PlannerConfig | None = None, bridge: BridgeConfig | None = None,
                    latency_steps: int = ROBOT_LATENCY_STEPS, camera: str = "640x480",
                    phrasing: str = TRAINED_PHRASING) -> dict[str, Any]:
    """Run ``bundle`` closed loop on the split's specifications (see the module docstring for the protocol).

    Args:
        bundle: a loaded :class:`PolicyBundle` or its folder.
        task: the task family; split: ``heldout`` (default), ``train`` or ``dev``.
        episodes: only the first N specifications of the split (default all).
        starts: start configurations per specification (:func:`t3dp_sim.demos.split_jobs`; 1 = the split's own).
        seed: base seed (episode seeds, chunk sampling seeds).
        workers: episodes run in this many processes at once, one thread each (1: in this process). Each
            episode's outcome depends only on its job and seeds, not on the worker that ran it.
        record: write a Rerun recording there (.rrd; needs ``workers == 1``): per chunk the raw cloud
            (decimated, camera frame), the policy points, the chunk (joint curves and FK tool path) and the
            policy latency; per episode the instruction and the target; episodes follow each other on the
            ``stamp`` timeline.
        progress: show a progress bar.
        max_steps: episode step limit [control steps] (default the env's, :data:`DEFAULT_MAX_STEPS`).
        settle_steps: consecutive successful steps that end an episode early.
        check_task: refuse a bundle trained on another task.
        render_every_step: render every control step, also those whose observation is never read (slower; the
            same results, see the module docstring).
        planner, bridge: execution settings other than the robot's defaults (to compare them on the dev split
            before changing the defaults; the planner's seed is always the episode's).
        latency_steps: each chunk reaches the bridge this many control periods after its observation, as the
            graph's camera-to-chunk latency makes it on the robot (:class:`ExecutionLoop`; default
            :data:`ROBOT_LATENCY_STEPS`); 0 = at once.
        camera: the D435i depth profile the twin renders (:data:`t3dp_sim.demos.DEPTH_PROFILES`; default the
            640x480 the demonstrations are recorded with): to check that a bundle keeps its success at the
            profile the robot's camera runs.
        phrasing: the wording of each episode's instruction (:attr:`t3dp_core.tasks.TaskSpec.phrasing_names`;
            default the template every demonstration used): what a bundle's text side makes of a wording it never
            saw. The robot's language node accepts only the template.

    Returns:
        JSON-serialisable ``{"task", "split", "variant", "episodes", "starts", "success_rate", "success_ci95",
        "mean_final_error_cm", "mean_episode_length", "per_spec": [{"spec_id", "repeat", "spec", "instruction",
        "success", "final_error_cm", "length", "outcome", "first_place_error_cm", "holds", "refusals", "state_rejections",
        "error"?}], "policy_ms_p50",
        "policy_ms_p90", "policy_calls", "errors", "outcomes", "first_placement", "start_seed", "max_steps",
        "bundle", "fingerprint", "camera"}``; ``first_place_error_cm`` is where the object first came to rest after a lift
        (None: never placed; :class:`PlacementWatch`), ``first_placement`` its summary; final errors in cm, lengths in control
        steps, latency in ms (``bundle.predict`` wall time on this machine); ``success_ci95`` is the
        specification-bootstrap interval of :func:`t3dp_core.analysis.stats.success_interval`.

    Raises:
        EvaluationError: a bundle for another task (with ``check_task``), ``episodes``/``starts``/``workers``
            < 1, a recording with several workers, bad step limits, an unknown camera profile.
        ValueError: the bundle does not take the twin's observations (propagated from ``predict``).
    """
    from t3dp_core.analysis.stats import success_interval

    if not isinstance(bundle, PolicyBundle):
        bundle = PolicyBundle.load(bundle)
    task_spec = get_task(task)
    if check_task and bundle.meta.get("task") != task:
        raise EvaluationError(f"the bundle was trained on {bundle.meta.get('task')!r}, not {task!r} "
                              "(pass check_task=False to evaluate it anyway)")
    if settle_steps < 1:
        raise EvaluationError(f"settle_steps must be >= 1, got {settle_steps}")
    if starts < 1 or workers < 1:
        raise EvaluationError(f"starts and workers must be >= 1, got {starts} and {workers}")
    if camera not in DEPTH_PROFILES:
        raise EvaluationError(f"unknown camera profile {camera!r}; choose from {', '.join(DEPTH_PROFILES)}")
    try:
        task_spec.phrasing_template(phrasing)
    except ValueError as exc:  # an unknown phrasing, named with the task's
        raise EvaluationError(str(exc)) from None
    if phrasing != TRAINED_PHRASING and bundle.config.cond_dim > 0:
        try:  # the oracle's condition is the template's parse: it takes no other wording
            bundle.condition(task_spec.format_instruction(task_spec.splits()[split][0], phrasing=phrasing))
        except InstructionError as exc:
            raise EvaluationError(f"variant {bundle.meta.get('variant')!r} cannot read the {phrasing!r} phrasing: {exc}") from None
    if record is not None and workers > 1:
        raise EvaluationError("a Rerun recording needs workers=1 (episodes follow each other on one timeline)")
    jobs = split_jobs(task, split, starts=starts)
    if episodes is not None:
        if episodes < 1:
            raise EvaluationError(f"episodes must be >= 1, got {episodes}")
        jobs = [j for j in jobs if j.spec_id < episodes]
    recorder = None
    if record is not None:
        from t3dp_core.viz.recorder import RerunRecorder

        recorder = RerunRecorder("t3dp-sim-eval", rrd_path=Path(record))
    per_spec: list[dict[str, Any]] = []
    latencies: list[float] = []
    bar = tqdm(total=len(jobs), desc=f"eval {task}/{split}", unit="ep", disable=not progress)

    def done(entry: dict[str, Any]) -> None:
        per_spec.append(entry)
        bar.update(1)
        bar.set_postfix(success=f"{sum(e['success'] for e in per_spec)}/{len(per_spec)}")

    try:
        if workers > 1 and len(jobs) > 1:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            kw = {"seed": seed, "max_steps": max_steps, "settle_steps": settle_steps, "render_every_step": render_every_step,
                  "planner": planner, "bridge": bridge, "latency_steps": latency_steps, "inference": bundle.inference,
                  "phrasing": phrasing, "camera": camera}
            with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=mp.get_context("spawn"),
                                     initializer=_worker_init, initargs=(str(bundle.path), task, kw)) as pool:
                for entry, lat, used_max_steps in pool.map(_worker_episode, jobs):
                    latencies.extend(lat)
                    done(entry)
        else:
            bundle.warm_up()
            env, skip_unread = _open_env(bundle, task, seed=seed, max_steps=max_steps, render_every_step=render_every_step,
                                         camera=camera)
            with env:
                period_ns = int(round(env.control_period_s * 1e9))
                offset_ns = 0
                for job in jobs:
                    done(_run_episode(bundle, env, task_spec, job, seed=seed, settle_steps=settle_steps, skip_unread=skip_unread,
                                      planner=planner, bridge=bridge, latency_steps=latency_steps, phrasing=phrasing,
                                      latencies=latencies, recorder=recorder, offset_ns=offset_ns))
                    offset_ns += (env.max_steps + 10) * period_ns
                used_max_steps = env.max_steps
    finally:
        bar.close()
        if recorder is not None:
            recorder.close()
    lat = np.asarray(latencies, dtype=np.float64)
    errs = np.asarray([e["final_error_cm"] for e in per_spec])
    return {
        "task": task,
        "split": split,
        "variant": bundle.meta.get("variant"),
        "episodes": len(per_spec),
        "starts": starts,
        "success_rate": float(np.mean([e["success"] for e in per_spec])),
        "success_ci95": success_interval(per_spec),
        "mean_final_error_cm": float(errs.mean()),
        "mean_episode_length": float(np.mean([e["length"] for e in per_spec])),
        "mean_idle_ticks": float(np.mean([e["idle_ticks"] for e in per_spec])),
        "max_boundary_step_rad": float(max(e["boundary_step_rad"] for e in per_spec)),
        "per_spec": per_spec,
        "policy_ms_p50": float(np.percentile(lat, 50)) if lat.size else math.nan,
        "policy_ms_p90": float(np.percentile(lat, 90)) if lat.size else math.nan,
        "policy_calls": int(lat.size),
        "errors": sum("error" in e for e in per_spec),
        "outcomes": {k: n for k in OUTCOMES if (n := sum(e["outcome"] == k for e in per_spec))},
        "first_placement": _first_placement(per_spec, task_spec.success_threshold),
        "start_seed": START_SEEDS[split],
        "max_steps": used_max_steps,
        "execution": {"planner": {k: v for k, v in asdict(planner or PlannerConfig()).items() if k != "seed"},
                      "bridge": {k: v for k, v in asdict(bridge or bridge_config_for(bundle)).items()
                                 if k != "joint_names"},
                      "latency_steps": int(latency_steps)},
        "bundle": str(bundle.path),
        "fingerprint": bundle.fingerprint,
        "camera": camera,
        "phrasing": phrasing,
    }


def format_report(report: dict[str, Any]) -> str:
    """A human-readable table of :func:`evaluate_bundle`'s report."""
    lines = [f"{report['task']} / {report['split']} (variant {report['variant']}): "
             f"success {report['success_rate'] * 100:.0f}% over {report['episodes']} episodes"
             + (f" (95 % interval over specifications {report['success_ci95']['low'] * 100:.0f}-{report['success_ci95']['high'] * 100:.0f} %)"
                if "success_ci95" in report else "") + ", "
             f"mean final error {report['mean_final_error_cm']:.2f} cm, mean length {report['mean_episode_length']:.1f} "
             f"steps, policy p50 {report['policy_ms_p50']:.1f} ms"
             + ("; outcomes " + ", ".join(f"{k} {n}" for k, n in report["outcomes"].items()) if report.get("outcomes") else "")
             + (f"; first placement within the threshold {fp['within_threshold']}/{fp['placed']} placed "
                f"({fp['failed_after_placing_within']} failed after it)"
                if (fp := report.get("first_placement")) and fp["placed"] else "")]
    for e in report["per_spec"]:
        spec = ", ".join(f"{v * 100:.0f}" for v in e["spec"])
        note = f"  [{e['error']}]" if "error" in e else ""
        start = f" start {e['repeat']}" if report.get("starts", 1) > 1 else ""
        lines.append(f"  {e['spec_id']:2d}{start} ({spec}) cm  {'ok  ' if e['success'] else 'FAIL'}  "
                     f"{e['final_error_cm']:6.2f} cm  {e['length']:4d} steps  {e.get('outcome', '')}{note}")
    return "\n".join(lines)
