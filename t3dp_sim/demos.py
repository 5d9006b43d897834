"""Demonstrations from the twin: the scripted expert, rendered, as a dataset and as ROS 2 bags of the real topics.

    t3dp sim demos --task reach --split train --out demos/ --bags [--noise] [--camera 424x240] [--seed 0]

    summary = record_demos("move_pill_bottle", split="train", out="demos", bags=True)
    # demos/move_pill_bottle_train.zarr            the dataset (successful episodes, spec_id = index in the split)
    # demos/bags/move_pill_bottle_train_000/ ...   one MCAP bag per kept episode

Pairing: specification i of the split with start configuration i of
``task.start_configurations(20, seed=START_SEEDS[split])`` (train: seed 0, held-out: seed 1; reach has no
object and no start); episode i runs with seed ``seed + i`` (camera noise and the object's settling).

Bags (what the real robot's graph records; topics from :mod:`t3dp_core.bags.topics`), per frame k at sim time
``t_k = k * control_period`` [ns since the episode start]:

* ``/camera/camera/depth/color/points``: the realsense-layout cloud exactly as rendered
  (``camera_depth_optical_frame``, header stamp ``t_k``);
* ``/joint_states_single``: the measured state (driver names :data:`t3dp_core.robot.JOINT_NAMES`,
  joint1..joint6 [rad], gripper opening [m]) stamped :data:`STATE_LEAD_NS` before the cloud (frame 0, at t = 0,
  shares the cloud's stamp: sim time does not go below 0);
* ``/joint_ctrl_single``: the commanded action (same names and units) stamped ``t_k``;
* ``/t3dp/reward``: the reward after action k, stamped ``t_k`` (it rates the action of frame k);
* ``/t3dp/instruction`` at 0 and ``/t3dp/episode`` (:meth:`EpisodeMeta.to_dict` as JSON) at the last frame's
  stamp, written when the episode has ended.

The twin samples frame k's 512 points with seed k (:meth:`t3dp_sim.env.TwinEnv.reset`), as
:func:`t3dp_core.bags.to_dataset.bags_to_dataset` does, so converting the bags rebuilds the dataset: points
bit-identical, state / action / reward equal at float32.

Depth profiles (:data:`DEPTH_PROFILES`): ``640x480`` (the twin's default stream, 6.1 MB per cloud), ``424x240``
(the D435i's native low-resolution depth mode, 2.0 MB per cloud) and ``212x120`` (424x240 through realsense-ros'
decimation filter with magnitude 2, 0.5 MB per cloud; rendered directly at the decimated size, i.e. a point
sample of each 2 x 2 block instead of its median). Another profile renders the env's physics state through a
copy of the scene whose camera carries that profile's intrinsics (same extrinsic, same bodies).
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from t3dp_core.data import DemoDataset, DemoWriter, Episode
from t3dp_core.pointcloud.synthetic import DEPTH_PROFILES
from t3dp_core.tasks import get_task
from t3dp_sim.camera import DepthCamera, DepthNoise
from t3dp_sim.env import CONTROL_PERIOD_S, TwinEnv
from t3dp_sim.experts import EpisodeRecord, ExpertConfig, ExpertError, plan_expert
from t3dp_sim.scene import D435I_INTRINSICS, build_scene

__all__ = [
    "EXTRA_TRAIN_START_SEED",
    "START_SEEDS",
    "STATE_LEAD_NS",
    "DEPTH_PROFILES",
    "DemoError",
    "Job",
    "split_jobs",
    "make_env",
    "profile_camera",
    "record_episode",
    "record_demos",
]

#: Seed of ``task.start_configurations(20, seed=...)`` per split: specification i runs from start i.
START_SEEDS: dict[str, int] = {"train": 0, "heldout": 1, "dev": 3}  # 2: the experiment's probe starts
#: Start seed of the training specifications beyond the split's 20 (a coverage run's, :func:`split_jobs`).
EXTRA_TRAIN_START_SEED = 4
#: The measured joint state is stamped this long before the cloud it goes with [ns] (1 ms).
STATE_LEAD_NS = 1_000_000


class DemoError(ValueError):
    """A demonstration run was asked for something impossible (unknown split or profile, existing output)."""


@dataclass(frozen=True)
class Job:
    """One episode of a split: ``spec_id`` (index in the split), ``spec`` [m, base_link], object ``start``
    (x, y, yaw) [m, m, rad] or ``None`` (reach)."""

    spec_id: int
    spec: np.ndarray
    start: np.ndarray | None
    #: Which start configuration of this specification (0: the split's own, as the demonstrations use).
    repeat: int = 0


#: Start seed offset of repeat r: start configuration i of repeat r is start i of
#: ``task.start_configurations(n, seed=START_SEEDS[split] + REPEAT_SEED_STRIDE * r)``.
REPEAT_SEED_STRIDE = 1000


def split_jobs(task_name: str, split: str, *, starts: int = 1, coverage: int | None = None) -> list[Job]:
    """Specification i of ``split`` paired with start configuration i (:data:`START_SEEDS`), and with
    ``starts - 1`` further starts drawn with the seeds of :data:`REPEAT_SEED_STRIDE`; specification-major order.

    ``coverage`` (``train`` only): the training specifications of :meth:`t3dp_core.tasks.TaskSpec.coverage`
    instead, in that order. The 20 of the split keep their spec ids and starts (so coverage 10 records exactly
    10 of the standard training demonstrations); the ones beyond them (spec ids 20, ...) draw their starts with
    :data:`EXTRA_TRAIN_START_SEED`.

    Reach has no object, so its repeats differ only by their episode and sampling seeds.
    """
    if split not in START_SEEDS:
        raise DemoError(f"split must be one of {', '.join(START_SEEDS)}, got {split!r}")
    if starts < 1:
        raise DemoError(f"starts must be >= 1, got {starts}")
    if coverage is not None and split != "train":
        raise DemoError(f"coverage chooses training specifications: use it with split 'train', not {split!r}")
    task = get_task(task_name)
    specs = task.splits()[split]
    if coverage is None:
        ids, chosen = np.arange(len(specs)), specs
    else:
        try:
            ids, chosen = task.coverage(coverage)
        except ValueError as exc:
            raise DemoError(str(exc)) from None
    extra = max(0, int(ids.max()) + 1 - len(specs))

    def draws(n: int, seed: int) -> list[np.ndarray | None]:
        return [task.start_configurations(n, seed=seed + REPEAT_SEED_STRIDE * r) if task.object_name and n else None
                for r in range(starts)]

    own, beyond = draws(len(specs), START_SEEDS[split]), draws(extra, EXTRA_TRAIN_START_SEED)

    def start(i: int, r: int) -> np.ndarray | None:
        table, row = (own[r], i) if i < len(specs) else (beyond[r], i - len(specs))
        return None if table is None else table[row].copy()

    return [Job(int(i), spec.copy(), start(int(i), r), r) for i, spec in zip(ids, chosen) for r in range(starts)]


def make_env(task_name: str, *, profile: str = "640x480", noise: DepthNoise | None = None, seed: int = 0,
             max_steps: int | None = None, control_period_s: float = CONTROL_PERIOD_S) -> TwinEnv:
    """A rendering :class:`TwinEnv` whose D435i stream has the depth ``profile`` (:data:`DEPTH_PROFILES`).

    The default profile is the env's own camera; another one renders the env's physics state through a copy of
    the scene whose camera carries that profile's intrinsics (same extrinsic, same bodies and geoms).

    Raises:
        DemoError: unknown profile.
    """
    if profile not in DEPTH_PROFILES:
        raise DemoError(f"unknown depth profile {profile!r}; choose from {', '.join(DEPTH_PROFILES)}")
    env = TwinEnv(task_name, camera_noise=noise, seed=seed, max_steps=max_steps, control_period_s=control_period_s)
    if DEPTH_PROFILES[profile] != D435I_INTRINSICS:
        try:
            camera = profile_camera(env, profile, noise=noise, seed=seed)
        except DemoError:
            env.close()
            raise
        assert env.camera is not None
        env.camera.close()
        env.camera = camera
    return env


def profile_camera(env: TwinEnv, profile: str, *, noise: DepthNoise | None = None, seed: int = 0) -> DepthCamera:
    """A :class:`DepthCamera` that renders ``env``'s physics state with the depth ``profile``'s intrinsics
    (:data:`DEPTH_PROFILES`): a copy of the env's scene whose camera carries them (same extrinsic, bodies, geoms).

    Raises:
        DemoError: unknown profile, or a scene that differs from the env's beyond the camera (a bug).
    """
    if profile not in DEPTH_PROFILES:
        raise DemoError(f"unknown depth profile {profile!r}; choose from {', '.join(DEPTH_PROFILES)}")
    intr = DEPTH_PROFILES[profile]
    if intr == D435I_INTRINSICS:
        return DepthCamera(env.model, env.data, width=intr.width, height=intr.height, noise=noise, seed=seed)
    model, m0 = build_scene(env.task_name, intrinsics=intr), env.model
    if (model.nq, model.nv, model.nbody, model.ngeom, model.ncam, model.nsite) != (
            m0.nq, m0.nv, m0.nbody, m0.ngeom, m0.ncam, m0.nsite):  # build_scene only changes the camera
        raise DemoError(f"the {profile} scene differs from the env's scene beyond the camera")
    return DepthCamera(model, env.data, width=intr.width, height=intr.height, noise=noise, seed=seed)


def _episode_from(rec: EpisodeRecord, *, split: str, spec_id: int, source: str, extra: dict[str, Any]) -> Episode:
    episode = rec.to_episode(split=split, spec_id=spec_id, source=source)
    episode.meta.extra.update(extra)
    return episode


def record_episode(env: TwinEnv, *, spec, start=None, seed: int = 0, split: str = "train", spec_id: int = -1,
                   bag: str | os.PathLike | None = None, max_frames: int | None = None, source: str = "twin",
                   config: ExpertConfig | None = None) -> tuple[EpisodeRecord, Episode]:
    """Play the expert on ``env`` (rendering), recording every frame and optionally a bag of the real topics.

    Args:
        env: a rendering :class:`TwinEnv` (:func:`make_env`).
        spec: specification [m, base_link]; start: object (x, y, yaw) [m, m, rad] or ``None``; seed: episode seed.
        split, spec_id, source: the episode's metadata.
        bag: folder of a new MCAP bag (must not exist), ``None`` for none.
        max_frames: keep only the first ``max_frames`` frames (a truncated episode: ``extra["truncated"]``
            is True and success / final error are those at the truncation).
        config: the expert's timing.

    Returns:
        ``(record, episode)``: the :class:`EpisodeRecord` (as :func:`t3dp_sim.experts.run_expert` returns it) and
        its dataset form, whose metadata is also what ``/t3dp/episode`` carries.

    Raises:
        DemoError: the env does not render, or ``max_frames`` < 1.
        ExpertError: the expert cannot plan the episode.
    """
    from t3dp_core.bags import BagWriter
    from t3dp_core.bags.topics import EPISODE, INSTRUCTION

    if env.camera is None:
        raise DemoError("record_episode needs a rendering env (render=True): the bags and the dataset hold clouds")
    if max_frames is not None and max_frames < 1:
        raise DemoError(f"max_frames must be >= 1, got {max_frames}")
    obs = env.reset(spec=spec, start=start, seed=seed)
    plan = plan_expert(env, config=config)
    full_length = int(plan.shape[0])
    if max_frames is not None:
        plan = plan[:max_frames]
    task = get_task(env.task_name)
    writer = BagWriter(bag) if bag is not None else None
    points, states, actions, rewards, stamps, times = [], [], [], [], [], []
    info: dict[str, Any] = {}
    try:
        if writer is not None:
            writer.string(INSTRUCTION, task.format_instruction(env.spec), stamp_ns=0)
        for action in plan:
            assert obs.cloud is not None and obs.points is not None
            t = int(obs.cloud.stamp_ns)
            points.append(obs.points)
            states.append(obs.state)
            stamps.append(t)
            times.append(obs.stamp_ns * 1e-9)
            actions.append(action)
            if writer is not None:
                writer.joint_state(obs.state, stamp_ns=t - min(STATE_LEAD_NS, t))
                writer.cloud(obs.cloud)
                writer.command(action, stamp_ns=t)
            obs, reward, done, info = env.step(action)
            rewards.append(reward)
            if writer is not None:
                writer.reward(reward, stamp_ns=t)
            if done:
                break
        rec = EpisodeRecord(
            task=env.task_name, spec=np.asarray(env.spec), start=env.start, seed=int(seed),
            points=np.asarray(points, dtype=np.float32), state=np.asarray(states, dtype=np.float64),
            action=np.asarray(actions, dtype=np.float64), reward=np.asarray(rewards, dtype=np.float64),
            cloud_stamp_ns=np.asarray(stamps, dtype=np.int64), timestamp=np.asarray(times, dtype=np.float64),
            success=env.success(), final_error=env.final_error(), control_period_s=env.control_period_s,
            info={k: info[k] for k in ("object_pose", "tool_position") if k in info},
        )
        intr = env.camera.intrinsics
        extra = {"camera": f"{intr.width}x{intr.height}", "noise": env.camera.noise is not None,
                 "truncated": len(rec) < full_length, "plan_length": full_length}
        episode = _episode_from(rec, split=split, spec_id=spec_id, source=source, extra=extra)
        if writer is not None:
            writer.string(EPISODE, json.dumps(episode.meta.to_dict()), stamp_ns=stamps[-1])
    finally:
        if writer is not None:
            writer.close()
    return rec, episode


def record_demos(task_name: str, *, split: str, out: str | os.PathLike, bags: bool = False, noise: bool = False,
                 seed: int = 0, episodes: int | None = None, profile: str = "640x480", max_frames: int | None = None,
                 keep_failed: bool = False, overwrite: bool = False, progress: bool = True,
                 config: ExpertConfig | None = None, starts: int = 1, coverage: int | None = None) -> dict[str, Any]:
    """Run the expert over a split and write ``out/<task>_<split>.zarr`` (and ``out/bags/<task>_<split>_<i:03d>``);
    with ``coverage`` N, over that many training specifications (:func:`split_jobs`) into
    ``out/<task>_train_c<N>.zarr``.

    Args:
        task_name: the task; split: ``train`` or ``heldout``; out: output folder (created).
        bags: also write one bag per kept episode; noise: the D435i noise model (:class:`DepthNoise` defaults).
        seed: base seed (episode i uses ``seed + i``); episodes: only the first N specifications of the split.
        profile: depth profile (:data:`DEPTH_PROFILES`); max_frames: truncate every episode (then nothing
            succeeds: combine with ``keep_failed``).
        keep_failed: keep unsuccessful episodes too (default: only successful ones, as the paper's demos).
        overwrite: replace an existing dataset / bags of this task and split.
        starts: demonstrations per specification, each from another object start (:func:`split_jobs`); repeat r
            of specification i uses episode seed ``seed + i + REPEAT_SEED_STRIDE * r`` (the evaluator's rule).
        coverage: record that many training specifications instead of the split's 20 (``split`` must be
            ``train``; :meth:`t3dp_core.tasks.TaskSpec.coverage`: 1 .. 40).

    Returns:
        ``{"task", "split", "episodes", "successes", "expert_success_rate", "kept", "frames", "dataset",
        "bags": [paths], "failures": [{"spec_id", "reason"}], "camera"}``.

    Raises:
        DemoError: bad arguments, existing output without ``overwrite``, or no episode to keep.
    """
    jobs = split_jobs(task_name, split, starts=starts, coverage=coverage)
    if episodes is not None:
        if coverage is not None:
            raise DemoError("episodes and coverage both choose specifications: give one")
        if episodes < 1:
            raise DemoError(f"episodes must be >= 1, got {episodes}")
        jobs = [j for j in jobs if j.spec_id < episodes]
    out = Path(out)
    name = f"{task_name}_{split}" + (f"_c{coverage}" if coverage is not None else "")
    dataset_path = out / f"{name}.zarr"
    bag_dir = out / "bags"
    existing = [dataset_path] + (sorted(bag_dir.glob(f"{name}_[0-9][0-9][0-9]*")) if bags else [])
    existing = [p for p in existing if p.exists()]
    if existing and not overwrite:
        raise DemoError(f"{existing[0]} exists; pass overwrite=True (--overwrite) to replace it")
    for p in existing:
        shutil.rmtree(p)
    out.mkdir(parents=True, exist_ok=True)
    if bags:
        bag_dir.mkdir(exist_ok=True)
    noise_model = DepthNoise() if noise else None
    kept: list[Episode] = []
    bag_paths: list[str] = []
    failures: list[dict[str, Any]] = []
    successes = 0
    with make_env(task_name, profile=profile, noise=noise_model, seed=seed) as env:
        bar = tqdm(jobs, desc=f"{name} demos", unit="ep", disable=not progress)
        for job in bar:
            tag = f"{job.spec_id:03d}" + (f"_r{job.repeat}" if job.repeat else "")
            final = bag_dir / f"{name}_{tag}"
            partial = bag_dir / f".partial_{name}_{tag}"
            if bags and partial.exists():
                shutil.rmtree(partial)
            try:
                rec, episode = record_episode(env, spec=job.spec, start=job.start,
                                              seed=seed + job.spec_id + REPEAT_SEED_STRIDE * job.repeat, split=split,
                                              spec_id=job.spec_id, bag=partial if bags else None, max_frames=max_frames,
                                              config=config)
            except ExpertError as exc:
                failures.append({"spec_id": job.spec_id, "repeat": job.repeat, "reason": f"expert: {exc}"})
                if partial.exists():
                    shutil.rmtree(partial)
                continue
            successes += int(rec.success)
            if not rec.success:
                failures.append({"spec_id": job.spec_id, "repeat": job.repeat,
                                 "reason": f"final error {rec.final_error * 100:.1f} cm"})
            if rec.success or keep_failed:
                kept.append(episode)
                if bags:
                    partial.rename(final)
                    bag_paths.append(str(final))
            elif partial.exists():
                shutil.rmtree(partial)
            bar.set_postfix(success=f"{successes}/{bar.n + 1}")
    if not kept:
        raise DemoError(f"{name}: no episode to keep (expert successes {successes}/{len(jobs)}); nothing written")
    with DemoWriter(dataset_path) as writer:
        for episode in kept:
            writer.add(episode)
    ds = DemoDataset(dataset_path)
    intr = DEPTH_PROFILES[profile]
    return {
        "task": task_name, "split": split, "episodes": len(jobs), "successes": successes,
        "expert_success_rate": successes / len(jobs), "kept": len(kept), "frames": ds.num_frames,
        "dataset": str(dataset_path), "bags": bag_paths, "failures": failures,
        "camera": f"{intr.width}x{intr.height}", "noise": noise, "starts": starts, "coverage": coverage,
    }
