"""Session 5 convergence runs (as run, stage I-III on the 20 training demos of move_pill_bottle, seed 0):
    python run.py move_pill_bottle spec 32 6000 OUT/conv_spec32 1500,3000,4500,6000   # oracle; resumed once at step 1500 (the
        schedule then followed 6000 steps instead of the 9000 it started with)
    python run.py move_pill_bottle fine 32 3000 OUT/conv_fine32 1500,3000
then evaluate.py (curves on train/dev, the choice by dev, held-out with 3 starts)."""
import sys
import json
from dataclasses import replace
from pathlib import Path
from t3dp_core.data import DemoDataset
from t3dp_core.training.align import train_align
from t3dp_core.training.behavior import train_behavior
from t3dp_core.training.policy import train_policy
from t3dp_sim.experiment import BUDGETS
task, variant, width, steps, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
snaps = tuple(int(x) for x in sys.argv[6].split(","))
ds = DemoDataset(f"data/{task}_train.zarr")
cfg = BUDGETS["cpu"]
beh = Path(out) / "behavior"
if variant in ("global", "fine") and not (beh / "best" / "model.safetensors").is_file():
    print(train_behavior(dataset=ds, out=beh, config=replace(cfg.behavior, seed=0), progress=False), flush=True)
if not (Path(out) / "align" / "best" / "text.json").is_file():
    al = train_align(dataset=ds, behavior=beh / "best", out=out + "/align", config=replace(cfg.align, variant=variant, seed=0), progress=False)
    print(al, flush=True)
pol = train_policy(dataset=ds, text=out + "/align/best", out=out + "/policy", progress=False, resume=True,
    config=replace(cfg.policy, variant=variant, seed=0, steps=steps, down_dims=(width, 2*width, 4*width), snapshot_steps=snaps, eval_every=500))
print(json.dumps(pol, indent=1))
