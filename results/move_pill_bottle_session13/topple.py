"""python topple.py BUNDLE EVAL.json SPLIT STARTS OUT.jsonl: for each toppled episode of EVAL.json, replay it on
the robot path (same seed) and record when the object first tilts past 15 deg: the step, whether it had been
lifted, the gripper opening, the tool's and the object's height, the tool's horizontal offset from the object,
and the object's distance to the target."""
import json
import sys
import numpy as np
from t3dp_sim import evaluate as ev
from t3dp_sim.demos import split_jobs
from t3dp_core.tasks import get_task
from t3dp_core.bundle import PolicyBundle

b, evf, split, starts, out = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5]
bundle = PolicyBundle.load(b)
task = get_task("move_pill_bottle")
toppled = [(e["spec_id"], e["repeat"]) for e in json.load(open(evf))["per_spec"] if e["outcome"] == "toppled"]
with open(out, "w") as fh:
    for sid, rep in toppled:
        env, skip = ev._open_env(bundle, "move_pill_bottle", seed=1000, max_steps=None, render_every_step=False)
        job = [j for j in split_jobs("move_pill_bottle", split, starts=starts) if j.spec_id == sid and j.repeat == rep][0]
        orig = env.step
        state = {"first": None, "lifted": False, "max_z": 0.0}
        def step(action, observe=True, _orig=orig, _env=env, _st=state):
            o = _orig(action, observe=observe)
            pose = _env.object_pose()
            w, x, y, z = pose[3:7]
            tilt = np.degrees(np.arccos(np.clip(1 - 2 * (x * x + y * y), -1, 1)))
            _st["lifted"] = _st["lifted"] or bool(_env.is_lifted())
            tool = _env.tool_position()
            if _st["first"] is None and tilt > 15:
                _st["first"] = dict(step=int(_env.steps), lifted_before=_st["lifted"], grip_mm=round(float(_env.measured_state()[6]) * 1000, 1),
                                    tool_z_cm=round(float(tool[2]) * 100, 1), obj_z_cm=round(float(pose[2]) * 100, 1),
                                    tool_obj_xy_cm=round(float(np.linalg.norm(tool[:2] - pose[:2])) * 100, 1),
                                    obj_to_target_cm=round(float(np.linalg.norm(pose[:2] - np.asarray(job.spec[:2]))) * 100, 1))
            return o
        env.step = step
        e = ev._run_episode(bundle, env, task, job, seed=1000, settle_steps=ev.SETTLE_STEPS, skip_unread=skip, latencies=[])
        rec = dict(spec_id=sid, repeat=rep, outcome=e["outcome"], final_error_cm=round(e["final_error_cm"], 1), **(state["first"] or {}))
        print(json.dumps(rec), flush=True)
        fh.write(json.dumps(rec) + "\n")
        env.close()
