"""Session 7 runs, move_pill_bottle, seed 0 (the expert that opens in 0.2 s; the bridge allows the full gripper stroke per step).
Stage III only for the oracle (spec needs no stage I/II training):
    python run.py DATA.zarr spec 32 3000 OUT
"""
import sys
import json
from dataclasses import replace
from pathlib import Path
from t3dp_core.data import DemoDataset
from t3dp_core.training.align import train_align
from t3dp_core.training.behavior import train_behavior
from t3dp_core.training.policy import train_policy
from t3dp_core.training.budgets import BUDGETS
data, variant, width, steps, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
ds = DemoDataset(data)
cfg = BUDGETS["cpu"]
beh = Path(out) / "behavior"
if variant in ("global", "fine") and not (beh / "best" / "model.safetensors").is_file():
    print(train_behavior(dataset=ds, out=beh, config=replace(cfg.behavior, seed=0), progress=False), flush=True)
if not (Path(out) / "align" / "best" / "text.json").is_file():
    al = train_align(dataset=ds, behavior=beh / "best", out=out + "/align", config=replace(cfg.align, variant=variant, seed=0), progress=False)
    print(al, flush=True)
pol = train_policy(dataset=ds, text=out + "/align/best", out=out + "/policy", progress=False, resume=True,
    config=replace(cfg.policy, variant=variant, seed=0, steps=steps, down_dims=(width, 2*width, 4*width), eval_every=500))
print(json.dumps(pol, indent=1))
