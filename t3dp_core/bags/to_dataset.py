"""Bags -> the training dataset, through the same preprocessing the perception node runs.

    t3dp bag to-dataset bags/pill_000 bags/pill_001 --out demos.zarr [--calibration calibration/twin_d435i.yaml] [--task move_pill_bottle]

Per bag one episode. Frame k is the k-th cloud on ``/camera/camera/depth/color/points`` (header stamp t_k);
with ``control_period_s`` (real recordings: a 30 Hz camera, a 200 Hz teleoperation command stream) only the
clouds at the control rate are frames: for each time t_0 + n * period of a grid starting at the first cloud,
the cloud nearest to it if it lies within 20 % of a period (a period without one, a dropped camera frame, is
skipped; more than 20 % of them means the camera rate is not a multiple of the control rate - 30 or 60 Hz for
10 Hz - and the bag is refused), so frames are one control period apart as the policy is trained and run.
Frames after the last command (the recording went on after the teleoperation stopped) are dropped.
- points: ``CloudPreprocessor(cloud, seed=k)`` with the calibration file (the twin's recorder uses the same seeds,
  so its dataset and the one rebuilt from its bags are identical);
- state: the newest ``/joint_states_single`` with stamp <= t_k, joints matched by name;
- action: the last ``/joint_ctrl_single`` command with stamp in [t_k, t_{k+1}), i.e. the target in force when
  the next frame is taken (the last frame: [t_k, t_k + control_period_s), or the first command at or after t_k
  without a period). The twin commands once per frame, so first and last are the same command there;
- reward: the last ``/t3dp/reward`` message in the same interval (twin recordings). Real recordings have no reward
  topic: pass ``reward="tool_distance"`` to use minus the horizontal distance of the FK tool point to the
  specified target [m] (a proxy; document it with your data).
Episode metadata comes from ``/t3dp/episode`` (JSON, twin recordings) or from the instruction parsed with the
task's template (``task=...``).
"""

from __future__ import annotations

import json
import os
from bisect import bisect_left, bisect_right
from pathlib import Path
from typing import Literal

import numpy as np
from tqdm import tqdm

from t3dp_core.bags.io import BagError, read_messages
from t3dp_core.bags.topics import CLOUD, EPISODE, INSTRUCTION, JOINT_COMMANDS, JOINT_STATES, REWARD
from t3dp_core.data import DemoDataset, DemoWriter, Episode, EpisodeMeta
from t3dp_core.pointcloud import CloudPreprocessor, cloud_from_message
from t3dp_core.deploy.bridge import BridgeConfig, out_of_limits
from t3dp_core.robot import joint_vector
from t3dp_core.stamps import header_stamp_ns
from t3dp_core.tasks import get_task

RewardSource = Literal["topic", "tool_distance"]


def select_frames(stamps: list[int], control_period_s: float | None) -> list[int]:
    """Indices of the (sorted) clouds used as frames: all without a period, else one per control period (see
    the module docstring); raises :class:`BagError` when the camera rate does not fit the period."""
    if control_period_s is None:
        return list(range(len(stamps)))
    if not control_period_s > 0:
        raise BagError(f"control_period_s must be > 0 [s], got {control_period_s}")
    period = control_period_s * 1e9
    t = np.asarray(stamps, np.int64)
    n = int((t[-1] - t[0]) // period) + 1
    grid = t[0] + np.round(np.arange(n) * period).astype(np.int64)
    idx = np.clip(np.searchsorted(t, grid), 1, len(t) - 1) if len(t) > 1 else np.zeros(n, np.int64)
    if len(t) > 1:
        idx = np.where(np.abs(t[idx - 1] - grid) <= np.abs(t[idx] - grid), idx - 1, idx)
    near = np.abs(t[idx] - grid) <= 0.2 * period
    if near.mean() < 0.8:
        spacing_ms = float(np.median(np.diff(t))) / 1e6 if len(t) > 1 else float("nan")
        raise BagError(f"{(~near).sum()} of {n} control periods have no cloud within 20 % of a period (clouds every "
                       f"{spacing_ms:.1f} ms, period {control_period_s * 1e3:g} ms): record the camera at a multiple "
                       "of the control rate")
    return sorted(set(int(i) for i in idx[near]))  # a period without a cloud (a dropped frame) is skipped


def episode_from_bag(path: str | os.PathLike, *, preprocessor: CloudPreprocessor, task: str | None = None, split: str | None = None,
                     reward: RewardSource = "topic", control_period_s: float | None = None) -> Episode:
    path = Path(path)
    clouds, states, commands, rewards = [], [], [], []
    instruction, meta_json = None, None
    seen: dict[str, int] = {}
    for topic, t, msg in read_messages(path, topics=(CLOUD, JOINT_STATES, JOINT_COMMANDS, REWARD, INSTRUCTION, EPISODE)):
        n = seen[topic] = seen.get(topic, -1) + 1  # this message's index on its topic
        try:
            if topic == CLOUD:
                clouds.append(msg)
            elif topic == JOINT_STATES:
                states.append((header_stamp_ns(msg), joint_vector(msg.name, msg.position)))
            elif topic == JOINT_COMMANDS:
                commands.append((header_stamp_ns(msg), joint_vector(msg.name, msg.position)))
            elif topic == REWARD:
                rewards.append((t, float(msg.data)))
            elif topic == INSTRUCTION and instruction is None:
                instruction = msg.data
            elif topic == EPISODE and meta_json is None:
                meta_json = json.loads(msg.data)
        except ValueError as exc:  # a bad joint state or command, unparsable metadata: name the bag and the message
            raise BagError(f"{path}: {topic} message {n} (t={t} ns): {exc}") from None
    for name, items in ((CLOUD, clouds), (JOINT_STATES, states), (JOINT_COMMANDS, commands)):
        if not items:
            raise BagError(f"{path}: no messages on {name}")
    if instruction is None:
        raise BagError(f"{path}: no instruction on {INSTRUCTION}")
    meta = _meta(path, instruction, meta_json, task=task, split=split)
    states.sort(key=lambda s: s[0])
    commands.sort(key=lambda c: c[0])
    rewards.sort(key=lambda r: r[0])
    s_t, c_t, r_t = [s[0] for s in states], [c[0] for c in commands], [r[0] for r in rewards]
    clouds.sort(key=header_stamp_ns)
    frames = select_frames([header_stamp_ns(c) for c in clouds], control_period_s)
    clouds = [clouds[f] for f in frames if header_stamp_ns(clouds[f]) <= c_t[-1]]  # no command after: no action
    if not clouds:
        raise BagError(f"{path}: every cloud comes after the last command on {JOINT_COMMANDS}")
    stamps = [header_stamp_ns(c) for c in clouds]
    period_ns = None if control_period_s is None else int(round(control_period_s * 1e9))
    points, st, act, rew = [], [], [], []
    for k, cloud in enumerate(clouds):
        t0 = stamps[k]
        t1 = stamps[k + 1] if k + 1 < len(clouds) else (None if period_ns is None else t0 + period_ns)
        i = bisect_right(s_t, t0) - 1
        if i < 0:
            raise BagError(f"{path}: no joint state at or before frame {k} (t={t0} ns)")
        j = bisect_left(c_t, t0)
        if j >= len(c_t) or (t1 is not None and c_t[j] >= t1):
            raise BagError(f"{path}: no command between frame {k} and the next one")
        if t1 is not None:
            j = bisect_left(c_t, t1) - 1  # the last command before the next frame
        try:
            points.append(preprocessor(cloud_from_message(cloud), seed=k).points)
        except ValueError as exc:  # CloudError: a cloud of the wrong layout, too few points in the workspace
            raise BagError(f"{path}: {CLOUD} frame {k} (t={t0} ns): {exc}") from None
        st.append(states[i][1])
        act.append(commands[j][1])
        if reward == "topic":
            m = bisect_left(r_t, t0)
            if m >= len(r_t) or (t1 is not None and r_t[m] >= t1):
                raise BagError(f"{path}: no {REWARD} for cloud {k}; a real recording needs reward='tool_distance'")
            if t1 is not None:
                m = bisect_left(r_t, t1) - 1  # the last one before the next frame, as the action
            rew.append(rewards[m][1])
        else:
            from t3dp_core.kinematics.piper import tool_position

            rew.append(-float(np.linalg.norm(tool_position(states[i][1]).reshape(-1)[:2] - np.asarray(meta.spec[:2]))))
    tolerance = BridgeConfig().state_tolerance
    for k, (q, a) in enumerate(zip(st, act)):
        problem = out_of_limits(q, tolerance=tolerance) or out_of_limits(a, tolerance=tolerance, what="commanded at")
        if problem is not None:  # an impossible reading (or command) must not become training data
            raise BagError(f"{path}: frame {k} (t={stamps[k]} ns): {problem}")
    ts = (np.asarray(stamps, np.float64) - stamps[0]) / 1e9
    # the period the frames were taken at: the one asked for, else the camera's (median frame spacing); stage III
    # writes it into the bundle, and the bridge executes at it
    if control_period_s is not None:
        meta.control_period_s = float(control_period_s)
    elif len(stamps) > 1:  # from the integer stamps, so a 100 ms camera spacing is 0.1 s exactly
        meta.control_period_s = round(float(np.median(np.diff(np.asarray(stamps, np.int64)))) / 1e9, 9)
    return Episode(point_cloud=np.stack(points), state=np.stack(st), action=np.stack(act), reward=np.asarray(rew), meta=meta, timestamp=ts)


def _meta(path: Path, instruction: str, meta_json: dict | None, *, task: str | None, split: str | None) -> EpisodeMeta:
    if meta_json is not None:
        meta = EpisodeMeta.from_dict({**meta_json, "instruction": instruction})
    else:
        if task is None:
            raise BagError(f"{path}: no {EPISODE} metadata; pass the task to parse the instruction")
        spec = get_task(task).parse_instruction(instruction)
        meta = EpisodeMeta(task=task, spec=tuple(spec), instruction=instruction, split="train", source=str(path))
    if split is not None:
        meta.split = split
    return meta


def bags_to_dataset(bags: list[str | os.PathLike], out: str | os.PathLike, *, preprocessor: CloudPreprocessor, task: str | None = None,
                    split: str | None = None, reward: RewardSource = "topic", control_period_s: float | None = None,
                    overwrite: bool = False, progress: bool = True) -> DemoDataset:
    if not bags:
        raise BagError("no bags given")
    with DemoWriter(out, overwrite=overwrite) as writer:
        for bag in tqdm(sorted(str(b) for b in bags), desc="bags -> dataset", disable=not progress):
            writer.add(episode_from_bag(bag, preprocessor=preprocessor, task=task, split=split, reward=reward,
                                        control_period_s=control_period_s))
    return DemoDataset(out)
