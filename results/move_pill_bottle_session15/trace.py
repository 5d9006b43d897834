import sys, json, numpy as np, torch
torch.set_num_threads(1)
from dataclasses import replace
from t3dp_core.bundle import PolicyBundle
from t3dp_core.deploy.embedding import InstructionEmbedding
from t3dp_core.deploy.loop import ExecutionLoop
from t3dp_core.deploy.planner import PlannerConfig
from t3dp_core.tasks import get_task
from t3dp_sim.demos import split_jobs
from t3dp_sim.env import TwinEnv
from t3dp_sim import evaluate as ev
spec_id, rep, lat = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
split = sys.argv[4] if len(sys.argv) > 4 else "dev"
bundle = PolicyBundle.load("/work/main/bundles/move_pill_bottle_fine_num")
task = get_task("move_pill_bottle")
job = [j for j in split_jobs("move_pill_bottle", split, starts=3) if j.spec_id == spec_id and j.repeat == rep][0]
seed = 1000
env = TwinEnv("move_pill_bottle", control_period_s=bundle.control_period_s, seed=seed)
import os
loop = ExecutionLoop.for_bundle(bundle, planner=replace(PlannerConfig(replan_every=int(os.environ.get("RE","-1"))), seed=ev._planner_seed(seed, job)), latency_steps=lat)
ins = task.format_instruction(job.spec)
loop.start(InstructionEmbedding(vector=bundle.condition(ins), fingerprint=bundle.fingerprint, instruction=ins))
obs = env.reset(spec=job.spec, start=job.start, seed=ev._episode_seed(seed, job))
rows = []
while env.steps < env.max_steps:
    out = loop.step(state=obs.state, now_ns=obs.stamp_ns, observation=ev._policy_obs(obs))
    a = out.command.positions if out.command is not None else env.target
    obs, _, done, info = env.step(a, observe=True)
    op = info.get("object_pose")
    rows.append(dict(k=env.steps, chunk=out.chunk is not None, idx=None if out.command is None else out.command.index,
                     grip_cmd=float(a[6]), grip=float(obs.state[6]), tool=np.round(info["tool_position"], 3).tolist(),
                     obj=np.round(op[:3], 3).tolist(), lifted=env.is_lifted()))
    if done: break
print(ins, "success", env.success(), "err", env.final_error())
for r in rows[:int(sys.argv[5]) if len(sys.argv) > 5 else 140]:
    print(r)
