"""Closed-loop evaluation of a policy bundle in the twin, in process (no ROS graph).

    report = evaluate_bundle("runs/reach/policy_fine/bundle", task="reach", split="heldout")
    t3dp sim eval --bundle runs/reach/policy_fine/bundle --task reach --split heldout [--episodes N] [--json] [--rrd run.rrd]

Protocol, per specification i of the split (20 each):

* the env is reset to specification i with start configuration i of
  ``task.start_configurations(20, seed=START_SEEDS[split])`` (train: seed 0, held-out: seed 1, see
  :data:`t3dp_sim.demos.START_SEEDS`; reach has no starts) and episode seed ``seed + i``;
* the last ``n_obs_steps`` (2) observations are kept; every ``n_action_steps`` (8) control steps the bundle
  predicts a chunk from them and the instruction's condition (computed once per episode), with a
  deterministic sampling seed per (seed, i, chunk), and its first ``n_action_steps`` actions are executed;
  the camera renders only the steps whose observations the next chunk reads (the last ``n_obs_steps`` of
  each executed chunk; every step with ``render_every_step`` or a noisy camera): the results are the same,
  since frame k's point sampling uses seed k and the noise-free camera draws nothing;
* the episode ends when the task has been successful for :data:`SETTLE_STEPS` consecutive control steps
  (success-and-settled: a placement's success already requires the object released and at rest) or at the
  env's step limit (``max_steps``, :data:`t3dp_sim.env.DEFAULT_MAX_STEPS` unless given);
* success and final error [m -> cm] are the env's at the episode's end, length is the control steps taken.

Failure policy: when the bundle refuses its own output (``PolicyBundle.predict`` raises ``RuntimeError`` for a
NaN / inf or misshapen chunk) or the env refuses an action (:class:`t3dp_sim.env.ActionError`), that episode
ends there and counts as a failure, with the message under ``per_spec[i]["error"]`` and in the ``errors``
count; the evaluation goes on. Wiring errors (a bundle for another task, observation or condition shapes the
bundle does not take: ``ValueError``) propagate, since every episode would hit them.
"""

from __future__ import annotations

import math
import os
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from t3dp_core.bundle import Observation as PolicyObservation
from t3dp_core.bundle import PolicyBundle
from t3dp_core.pointcloud import decode_xyz
from t3dp_core.tasks import get_task
from t3dp_sim.demos import START_SEEDS, split_jobs
from t3dp_sim.env import ActionError, TwinEnv
from t3dp_sim.env import Observation as TwinObservation

__all__ = ["SETTLE_STEPS", "EvaluationError", "evaluate_bundle", "format_report"]

#: Consecutive successful control steps that end an episode early (0.3 s at 10 Hz).
SETTLE_STEPS = 3


class EvaluationError(ValueError):
    """The evaluation cannot run as asked (bundle for another task, bad episode count or step limit)."""


def _policy_obs(obs: TwinObservation) -> PolicyObservation:
    if obs.points is None:
        raise RuntimeError("internal: the policy was given an observation that was not rendered")
    return PolicyObservation(points=obs.points, state=obs.state, stamp_ns=obs.stamp_ns)


def _chunk_seed(seed: int, spec_id: int, chunk: int) -> int:
    return int(np.random.SeedSequence([seed, spec_id, chunk]).generate_state(1)[0])


def evaluate_bundle(bundle: PolicyBundle | str | os.PathLike, *, task: str, split: str = "heldout",
                    episodes: int | None = None, seed: int = 0, record: str | os.PathLike | None = None,
                    progress: bool = True, max_steps: int | None = None, settle_steps: int = SETTLE_STEPS,
                    check_task: bool = True, render_every_step: bool = False) -> dict[str, Any]:
    """Run ``bundle`` closed loop on the split's specifications (see the module docstring for the protocol).

    Args:
        bundle: a loaded :class:`PolicyBundle` or its folder.
        task: the task family; split: ``heldout`` (default) or ``train``.
        episodes: only the first N specifications of the split (default all 20).
        seed: base seed (episode seeds, chunk sampling seeds).
        record: write a Rerun recording there (.rrd): per chunk the raw cloud (decimated, camera frame), the
            policy points, the chunk (joint curves and FK tool path) and the policy latency; per episode the
            instruction and the target; episodes follow each other on the ``stamp`` timeline.
        progress: show a progress bar.
        max_steps: episode step limit [control steps] (default the env's, :data:`DEFAULT_MAX_STEPS`).
        settle_steps: consecutive successful steps that end an episode early.
        check_task: refuse a bundle trained on another task.
        render_every_step: render every control step, also those whose observation is never read (slower; the
            same results, see the module docstring).

    Returns:
        JSON-serialisable ``{"task", "split", "variant", "episodes", "success_rate", "mean_final_error_cm",
        "mean_episode_length", "per_spec": [{"spec_id", "spec", "instruction", "success", "final_error_cm",
        "length", "error"?}], "policy_ms_p50", "policy_ms_p90", "policy_calls", "errors", "start_seed",
        "max_steps", "bundle", "fingerprint"}``; final errors in cm, lengths in control steps, latency in ms
        (``bundle.predict`` wall time on this machine).

    Raises:
        EvaluationError: a bundle for another task (with ``check_task``), ``episodes`` < 1, bad step limits.
        ValueError: the bundle does not take the twin's observations (propagated from ``predict``).
    """
    if not isinstance(bundle, PolicyBundle):
        bundle = PolicyBundle.load(bundle)
    task_spec = get_task(task)
    if check_task and bundle.meta.get("task") != task:
        raise EvaluationError(f"the bundle was trained on {bundle.meta.get('task')!r}, not {task!r} "
                              "(pass check_task=False to evaluate it anyway)")
    if settle_steps < 1:
        raise EvaluationError(f"settle_steps must be >= 1, got {settle_steps}")
    jobs = split_jobs(task, split)
    if episodes is not None:
        if episodes < 1:
            raise EvaluationError(f"episodes must be >= 1, got {episodes}")
        jobs = jobs[:episodes]
    cfg = bundle.config
    n_act, n_obs = int(cfg.n_action_steps), int(cfg.n_obs_steps)
    recorder = None
    if record is not None:
        from t3dp_core.viz.recorder import RerunRecorder

        recorder = RerunRecorder("t3dp-sim-eval", rrd_path=Path(record))
    per_spec: list[dict[str, Any]] = []
    latencies: list[float] = []
    try:
        with TwinEnv(task, control_period_s=bundle.control_period_s, seed=seed, max_steps=max_steps) as env:
            period_ns = int(round(env.control_period_s * 1e9))
            skip_unread = not render_every_step and env.camera is not None and env.camera.noise is None
            offset_ns = 0
            bar = tqdm(jobs, desc=f"eval {task}/{split}", unit="ep", disable=not progress)
            for job in bar:
                instruction = task_spec.format_instruction(job.spec)
                condition = bundle.condition(instruction)
                obs = env.reset(spec=job.spec, start=job.start, seed=seed + job.spec_id)
                history: deque[PolicyObservation] = deque([_policy_obs(obs)], maxlen=n_obs)
                if recorder is not None:
                    recorder.instruction(instruction, stamp_ns=offset_ns)
                    target = np.r_[job.spec, 0.0][:3] if task_spec.dim == 2 else np.asarray(job.spec)
                    recorder.target(target, stamp_ns=offset_ns, label=instruction)
                streak, chunk_index, error = 0, 0, None
                while env.steps < env.max_steps and streak < settle_steps and error is None:
                    t0 = time.perf_counter()
                    try:
                        chunk = bundle.predict(list(history), condition,
                                               seed=_chunk_seed(seed, job.spec_id, chunk_index))
                    except RuntimeError as exc:
                        error = f"policy: {exc}"
                        break
                    latency_ms = (time.perf_counter() - t0) * 1e3
                    latencies.append(latency_ms)
                    if recorder is not None:
                        t = offset_ns + obs.stamp_ns
                        if obs.cloud is None or obs.points is None:
                            raise RuntimeError("internal: recording an observation that was not rendered")
                        recorder.raw_cloud(decode_xyz(obs.cloud), env.calibration.T_base_camera, stamp_ns=t)
                        recorder.policy_points(obs.points, stamp_ns=t)
                        recorder.chunk(chunk, stamp_ns=t, period_s=env.control_period_s, executed=n_act)
                        recorder.latency("policy_ms", latency_ms, stamp_ns=t)
                    chunk_index += 1
                    actions = bundle.executable(chunk)
                    for j, action in enumerate(actions):
                        read = not skip_unread or j >= len(actions) - n_obs  # the next chunk's history
                        try:
                            obs, _, done, info = env.step(action, observe=read)
                        except ActionError as exc:
                            error = f"action: {exc}"
                            break
                        if read:
                            history.append(_policy_obs(obs))
                        streak = streak + 1 if info["success"] else 0
                        if done or streak >= settle_steps:
                            break
                entry: dict[str, Any] = {
                    "spec_id": job.spec_id, "spec": [float(v) for v in job.spec], "instruction": instruction,
                    "success": bool(env.success()) and error is None, "final_error_cm": env.final_error() * 100.0,
                    "length": env.steps,
                }
                if error is not None:
                    entry["error"] = error
                per_spec.append(entry)
                offset_ns += (env.max_steps + 10) * period_ns
                bar.set_postfix(success=f"{sum(e['success'] for e in per_spec)}/{len(per_spec)}")
            used_max_steps = env.max_steps
    finally:
        if recorder is not None:
            recorder.close()
    lat = np.asarray(latencies, dtype=np.float64)
    errs = np.asarray([e["final_error_cm"] for e in per_spec])
    return {
        "task": task,
        "split": split,
        "variant": bundle.meta.get("variant"),
        "episodes": len(per_spec),
        "success_rate": float(np.mean([e["success"] for e in per_spec])),
        "mean_final_error_cm": float(errs.mean()),
        "mean_episode_length": float(np.mean([e["length"] for e in per_spec])),
        "per_spec": per_spec,
        "policy_ms_p50": float(np.percentile(lat, 50)) if lat.size else math.nan,
        "policy_ms_p90": float(np.percentile(lat, 90)) if lat.size else math.nan,
        "policy_calls": int(lat.size),
        "errors": sum("error" in e for e in per_spec),
        "start_seed": START_SEEDS[split],
        "max_steps": used_max_steps,
        "bundle": str(bundle.path),
        "fingerprint": bundle.fingerprint,
    }


def format_report(report: dict[str, Any]) -> str:
    """A human-readable table of :func:`evaluate_bundle`'s report."""
    lines = [f"{report['task']} / {report['split']} (variant {report['variant']}): "
             f"success {report['success_rate'] * 100:.0f}% over {report['episodes']} episodes, "
             f"mean final error {report['mean_final_error_cm']:.2f} cm, mean length {report['mean_episode_length']:.1f} "
             f"steps, policy p50 {report['policy_ms_p50']:.1f} ms"]
    for e in report["per_spec"]:
        spec = ", ".join(f"{v * 100:.0f}" for v in e["spec"])
        note = f"  [{e['error']}]" if "error" in e else ""
        lines.append(f"  {e['spec_id']:2d} ({spec}) cm  {'ok  ' if e['success'] else 'FAIL'}  "
                     f"{e['final_error_cm']:6.2f} cm  {e['length']:4d} steps{note}")
    return "\n".join(lines)
