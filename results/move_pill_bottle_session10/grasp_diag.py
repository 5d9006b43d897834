"""python grasp_diag.py BUNDLE SPLIT STARTS OUT.json -> per episode: tool-object offset when the gripper starts closing."""
import json
import sys

import numpy as np
from t3dp_sim import evaluate as ev
from t3dp_sim.demos import split_jobs
from t3dp_core.tasks import get_task
from t3dp_core.bundle import PolicyBundle
import torch

torch.set_num_threads(1)
b, split, starts, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
bundle = PolicyBundle.load(b)
env, skip = ev._open_env(bundle, "move_pill_bottle", seed=1000, max_steps=None, render_every_step=False)
orig = env.step
rows = []
def step(action, observe=True):
    rows.append(dict(t=env.steps, tool=env.tool_position().tolist(), cmd=float(action[6]), obj=env.object_pose()[:3].tolist()))
    return orig(action, observe=observe)
env.step = step
res = []
for job in split_jobs("move_pill_bottle", split, starts=starts):
    rows.clear()
    e = ev._run_episode(bundle, env, get_task("move_pill_bottle"), job, seed=1000, settle_steps=ev.SETTLE_STEPS, skip_unread=skip, latencies=[])
    close = next((r for r in rows if r["cmd"] < 0.05), None)
    d = {"spec_id": job.spec_id, "repeat": job.repeat, "outcome": e["outcome"], "start": None if job.start is None else job.start.tolist()}
    if close:
        tool, obj = np.array(close["tool"]), np.array(close["obj"])
        d.update(t_close=close["t"], dxy_cm=((tool[:2] - obj[:2]) * 100).round(2).tolist(), tool_z_cm=round(tool[2] * 100, 2), obj_z_cm=round(obj[2]*100, 2))
    first = rows[0]
    d["obj_start_cm"] = (np.array(first["obj"][:2]) * 100).round(1).tolist()
    res.append(d)
    print(json.dumps(d), flush=True)
json.dump(res, open(out, "w"), indent=1)
