"""python trace.py BUNDLE SPLIT SPEC REPEAT STARTS -> per-step trace of one episode (robot path)."""
import json
import sys

import numpy as np
from t3dp_sim import evaluate as ev
from t3dp_sim.demos import split_jobs
from t3dp_core.tasks import get_task
from t3dp_core.bundle import PolicyBundle
b, split, sid, rep, starts = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
bundle = PolicyBundle.load(b)
env, skip = ev._open_env(bundle, "move_pill_bottle", seed=1000, max_steps=None, render_every_step=False)
job = [j for j in split_jobs("move_pill_bottle", split, starts=starts) if j.spec_id == sid and j.repeat == rep][0]
orig = env.step
rows = []
def step(action, observe=True):
    out = orig(action, observe=observe)
    st = env.measured_state()
    rows.append(dict(t=env.steps, tool=np.round(env.tool_position() * 100, 1).tolist(), cmd_grip=round(float(action[6]) * 1000, 1),
                     grip=round(float(st[6]) * 1000, 1), obj=np.round(env.object_pose()[:3] * 100, 1).tolist()))
    return out
env.step = step
e = ev._run_episode(bundle, env, get_task("move_pill_bottle"), job, seed=1000, settle_steps=ev.SETTLE_STEPS, skip_unread=skip, latencies=[])
print(json.dumps({k: v for k, v in e.items()}))
for r in rows[::2]:
    print(r)
