import numpy as np, torch
torch.set_num_threads(1)
from t3dp_core.bags.io import read_messages
from t3dp_core.bundle import PolicyBundle
from t3dp_core.observation import Observation
from t3dp_core.deploy.planner import PolicyLogic, PlannerConfig, consistency_guide, chunk_rows
from t3dp_core.tasks import get_task
from t3dp_sim.demos import split_jobs
def st(h): return h.stamp.sec*10**9+h.stamp.nanosec
chunks=[]; js=[]
for topic,t,msg in read_messages("/tmp/demo5/bag_1", topics=("/t3dp/action_chunk","/joint_states_single")):
    if topic=="/t3dp/action_chunk": chunks.append((st(msg.header), np.array([p.positions for p in msg.points])))
    else: js.append((st(msg.header), np.array(msg.position)))
t0=chunks[0][0]
state = {round((s-t0)/1e6): p for s,p in js}
b = PolicyBundle.load("/work/main/bundles/move_pill_bottle_fine_num")
task=get_task("move_pill_bottle"); job=split_jobs("move_pill_bottle","heldout")[0]
c = b.condition(task.format_instruction(job.spec))
P0, P7 = np.load("g_pts_0.npy"), np.load("g_pts_700.npy")
o0 = Observation(points=P0, state=state[0], stamp_ns=0, state_stamp_ns=0)
o7 = Observation(points=P7, state=state[700], stamp_ns=700_000_000, state_stamp_ns=700_000_000)
seq0 = b.predict([o0, o0], c, seed=0)
print("chunk0 recompute diff", np.abs(chunk_rows(seq0, n_obs_steps=2) - chunks[0][1]).max())
for lead in (0, 1, 2):
    g = consistency_guide(seq0, 0, 700_000_000, period_ns=100_000_000, n_obs_steps=2, lead=lead, strength=1.0, on="gripper")
    seq1 = b.predict([o0, o7], c, seed=0, guide=g)
    print("lead", lead, "diff to graph chunk1", np.abs(chunk_rows(seq1, n_obs_steps=2) - chunks[1][1]).max())
seq1 = b.predict([o0, o7], c, seed=0)
print("no guide", np.abs(chunk_rows(seq1, n_obs_steps=2) - chunks[1][1]).max())
seq1 = b.predict([o7, o7], c, seed=0)
print("pad newest", np.abs(chunk_rows(seq1, n_obs_steps=2) - chunks[1][1]).max())
for ds in (-40, -20, 20, 40, 60):
    for hist in ("f0",):
        o7b = Observation(points=P7, state=state[700+ds], stamp_ns=700_000_000, state_stamp_ns=700_000_000)
        g = consistency_guide(seq0, 0, 700_000_000, period_ns=100_000_000, n_obs_steps=2, lead=1, strength=1.0, on="gripper")
        seq1 = b.predict([o0, o7b], c, seed=0, guide=g)
        print("state", ds, np.abs(chunk_rows(seq1, n_obs_steps=2) - chunks[1][1]).max())
print("state diffs", {ds: np.abs(state[700+ds]-state[700]).max().round(4) for ds in (-40,-20,20,40)})
print("per joint diff 720-700", np.round(state[720]-state[700], 5))
for j in range(7):
    s = state[700].copy(); s[j] = state[720][j]
    o = Observation(points=P7, state=s, stamp_ns=700_000_000, state_stamp_ns=700_000_000)
    g = consistency_guide(seq0, 0, 700_000_000, period_ns=100_000_000, n_obs_steps=2, lead=1, strength=1.0, on="gripper")
    seq1 = b.predict([o0, o], c, seed=0, guide=g)
    base = b.predict([o0, o7], c, seed=0, guide=g)
    print("joint", j, "alone ->", np.abs(seq1 - base).max().round(4))
