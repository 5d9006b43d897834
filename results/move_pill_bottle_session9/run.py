"""Session 9 runs, move_pill_bottle (3 demos per training specification, as session 7).

    python run.py DATA.zarr VARIANT WIDTH STEPS SEED OUT [SNAPSHOT_STEPS...]

Stages I-II at the ``cpu`` budget (only for global/fine), stage III with U-Net widths (W, 2W, 4W), batch 32,
the ``cpu`` optimiser, EMA snapshots at the listed steps (OUT/policy/snapshots/step<k>/bundle).
"""
import json
import sys
from dataclasses import replace
from pathlib import Path

from t3dp_core.data import DemoDataset
from t3dp_core.training.align import train_align
from t3dp_core.training.behavior import train_behavior
from t3dp_core.training.budgets import BUDGETS
from t3dp_core.training.policy import train_policy

data, variant, width, steps, seed, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]), sys.argv[6]
snaps = tuple(int(s) for s in sys.argv[7:])
ds = DemoDataset(data)
cfg = BUDGETS["cpu"]
beh = Path(out) / "behavior"
if variant in ("global", "fine") and not (beh / "best" / "model.safetensors").is_file():
    print(train_behavior(dataset=ds, out=beh, config=replace(cfg.behavior, seed=0), progress=False), flush=True)
if not (Path(out) / "align" / "best" / "text.json").is_file():
    print(train_align(dataset=ds, behavior=beh / "best", out=out + "/align", config=replace(cfg.align, variant=variant, seed=seed),
                      progress=False), flush=True)
pol = train_policy(dataset=ds, text=out + "/align/best", out=out + "/policy", progress=False, resume=True,
                   config=replace(cfg.policy, variant=variant, seed=seed, steps=steps, down_dims=(width, 2 * width, 4 * width),
                                  eval_every=500, snapshot_steps=snaps))
print(json.dumps(pol, indent=1))
