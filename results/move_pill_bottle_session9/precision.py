"""How precisely does a stage-III bundle reproduce its own training demonstrations? Feed recorded observations,
compare the predicted chunk's executed rows with the recorded actions (joint rad, tool position cm)."""
import sys
import json
import numpy as np
import torch
from t3dp_core.bundle import PolicyBundle
from t3dp_core.data import DemoDataset
from t3dp_core.observation import Observation
from t3dp_core.kinematics.piper import forward_kinematics
torch.set_num_threads(1)
bundle_dir, data, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
b = PolicyBundle.load(bundle_dir)
ds = DemoDataset(data)
pc, st, ac = ds.array("point_cloud"), ds.array("state"), ds.array("action")
ends = ds.episode_ends
starts = np.concatenate([[0], ends[:-1]])
rng = np.random.default_rng(0)
rows = []
for _ in range(n):
    e = int(rng.integers(len(ends)))
    s, t_end = int(starts[e]), int(ends[e])
    t = int(rng.integers(s + 1, t_end - 9))
    ep = ds.episode(e)
    cond = b.condition(ep.meta.instruction) if b.config.cond_dim else None
    hist = [Observation(points=pc[k], state=st[k]) for k in (t - 1, t)]
    chunk = b.predict(hist, cond, seed=0)
    pred, true = chunk[1:9], ac[t:t + 8]
    jerr = np.abs(pred[:, :6] - true[:, :6]).max(axis=0)
    tp = forward_kinematics(pred)["tool"][:, :3, 3]
    tt = forward_kinematics(true)["tool"][:, :3, 3]
    rows.append((np.linalg.norm(tp - tt, axis=1).mean() * 100, np.linalg.norm(tp[0] - tt[0]) * 100, jerr.max(), abs(pred[:, 6] - true[:, 6]).max() * 1000))
r = np.array(rows)
print(json.dumps({"bundle": bundle_dir, "frames": n, "tool_err_cm_mean": float(r[:, 0].mean()), "tool_err_cm_p90": float(np.percentile(r[:, 0], 90)),
                  "first_row_tool_err_cm_median": float(np.median(r[:, 1])), "joint_err_rad_max_median": float(np.median(r[:, 2])),
                  "gripper_err_mm_median": float(np.median(r[:, 3]))}))
