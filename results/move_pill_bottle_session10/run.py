"""Session 10 runs, move_pill_bottle (3 demos per training specification, as sessions 7-9).

    python run.py DATA.zarr VARIANT WIDTH STEPS SEED OUT OBS_STRIDE [ALIGN_DIR] [--snap K ...]

Stages I-II at the ``cpu`` budget (global/fine only; ALIGN_DIR reuses an existing stage II, e.g. session 7's
fine seed 0 = the shipped bundle's), stage III with U-Net (W, 2W, 4W), batch 32, the ``cpu`` optimiser,
``obs_stride`` OBS_STRIDE control periods between the two observation steps, EMA snapshots at --snap steps.
"""
import json
import os
import shutil
import sys
from dataclasses import replace
from pathlib import Path

from t3dp_core.data import DemoDataset
from t3dp_core.training.align import train_align
from t3dp_core.training.behavior import train_behavior
from t3dp_core.training.budgets import BUDGETS
from t3dp_core.training.policy import train_policy

args = sys.argv[1:]
snaps = ()
if "--snap" in args:
    i = args.index("--snap")
    snaps = tuple(int(s) for s in args[i + 1:])
    args = args[:i]
data, variant, width, steps, seed, out, stride = args[0], args[1], int(args[2]), int(args[3]), int(args[4]), args[5], int(args[6])
align_src = args[7] if len(args) > 7 else None
ds = DemoDataset(data)
cfg = BUDGETS["cpu"]
beh = Path(out) / "behavior"
if align_src and not (Path(out) / "align" / "best").is_dir():
    shutil.copytree(Path(align_src) / "best", Path(out) / "align" / "best")
if variant in ("global", "fine") and not (Path(out) / "align" / "best" / "text.json").is_file() and not (beh / "best" / "model.safetensors").is_file():
    print(train_behavior(dataset=ds, out=beh, config=replace(cfg.behavior, seed=0), progress=False), flush=True)
if not (Path(out) / "align" / "best" / "text.json").is_file():
    print(train_align(dataset=ds, behavior=beh / "best", out=out + "/align", config=replace(cfg.align, variant=variant, seed=seed),
                      progress=False), flush=True)
pol = train_policy(dataset=ds, text=out + "/align/best", out=out + "/policy", progress=False, resume=True,
                   config=replace(cfg.policy, variant=variant, seed=seed, steps=steps, down_dims=(width, 2 * width, 4 * width),
                                  eval_every=500, snapshot_steps=snaps, obs_stride=stride,
                                  **({"point_frame": os.environ["POINT_FRAME"]} if os.environ.get("POINT_FRAME") else {}),
                                  # added in session 11 (unset: as session 10 ran)
                                  **({"cond_noise": float(os.environ["COND_NOISE"])} if os.environ.get("COND_NOISE") else {})))
print(json.dumps(pol.to_dict(), indent=1))
