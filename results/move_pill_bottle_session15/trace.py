"""One twin episode step by step, on the robot's execution path (session 15's grasp traces).

    python trace.py --bundle bundles/move_pill_bottle_fine_num --spec 3 --repeat 1 --latency 1 [--replan 4] [--split dev]

Prints per control step: whether a chunk was planned, the chunk row executed, the gripper command and opening
[m], the tool and object positions [m, base_link], and whether the object is lifted. It runs to the step limit
(no early stop on success), so what the arm does after a placement shows too.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import torch

from t3dp_core.bundle import PolicyBundle
from t3dp_core.deploy.embedding import InstructionEmbedding
from t3dp_core.deploy.loop import ExecutionLoop
from t3dp_core.deploy.planner import PlannerConfig
from t3dp_core.tasks import get_task
from t3dp_sim import evaluate as ev
from t3dp_sim.demos import split_jobs
from t3dp_sim.env import TwinEnv


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--bundle", required=True)
    p.add_argument("--spec", type=int, required=True)
    p.add_argument("--repeat", type=int, default=0)
    p.add_argument("--latency", type=int, default=1)
    p.add_argument("--replan", type=int, default=-1)
    p.add_argument("--consistency", type=float, default=PlannerConfig().consistency)
    p.add_argument("--split", default="dev")
    p.add_argument("--seed", type=int, default=1000)
    a = p.parse_args()
    torch.set_num_threads(1)
    bundle = PolicyBundle.load(a.bundle)
    task = get_task(bundle.meta["task"])
    job = next(j for j in split_jobs(task.name, a.split, starts=a.repeat + 1) if j.spec_id == a.spec and j.repeat == a.repeat)
    env = TwinEnv(task.name, control_period_s=bundle.control_period_s, seed=a.seed)
    planner = replace(PlannerConfig(replan_every=a.replan, consistency=a.consistency), seed=ev._planner_seed(a.seed, job))
    loop = ExecutionLoop.for_bundle(bundle, planner=planner, latency_steps=a.latency)
    instruction = task.format_instruction(job.spec)
    loop.start(InstructionEmbedding(vector=bundle.condition(instruction), fingerprint=bundle.fingerprint, instruction=instruction))
    obs = env.reset(spec=job.spec, start=job.start, seed=ev._episode_seed(a.seed, job))
    while env.steps < env.max_steps:
        out = loop.step(state=obs.state, now_ns=obs.stamp_ns, observation=ev._policy_obs(obs))
        action = out.command.positions if out.command is not None else env.target
        obs, _, done, info = env.step(action, observe=True)
        row = None if out.command is None else out.command.index
        print(env.steps, "C" if out.chunk is not None else " ", row, round(float(action[6]), 3), round(float(obs.state[6]), 3),
              np.round(info["tool_position"], 3).tolist(), np.round(info["object_pose"][:3], 3).tolist(), env.is_lifted())
        if done:
            break
    print(instruction, "success", env.success(), "final error [m]", round(env.final_error(), 4))


if __name__ == "__main__":
    main()
