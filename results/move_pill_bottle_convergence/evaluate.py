import json
import time
from pathlib import Path
from t3dp_sim.curve import training_curve
from t3dp_sim.evaluate import evaluate_bundle
OUT = Path("OUT/results")
def log(*a): print(time.strftime("%H:%M:%S"), *a, flush=True)
def best(curve):  # rule fixed before the curves were seen: dev success, then train success, then the later step
    return max(curve["points"], key=lambda p: (p["dev"]["success_rate"], p["train"]["success_rate"], p["step"]))
if __name__ == "__main__":
    import sys
    workers = int(sys.argv[1])
    log("fine curve")
    fine = training_curve("OUT/conv_fine32/policy", task="move_pill_bottle", workers=workers, out=OUT / "curve_fine", progress=False)
    spec = json.loads((OUT / "curve_spec" / "curve.json").read_text())
    log("shipped on dev")
    shipped = evaluate_bundle("bundles/move_pill_bottle_fine", task="move_pill_bottle", split="dev", seed=1000, workers=2, progress=False)
    json.dump(shipped, open(OUT / "shipped_dev.json", "w"), indent=1)
    choice = {"spec": best(spec), "fine": best(fine)}
    json.dump({k: {"step": v["step"], "bundle": v["bundle"]} for k, v in choice.items()}, open(OUT / "choice.json", "w"), indent=1)
    for name, p in choice.items():
        log("heldout", name, p["step"])
        rep = evaluate_bundle(p["bundle"], task="move_pill_bottle", split="heldout", starts=3, seed=1000, workers=2, progress=False)
        json.dump(rep, open(OUT / f"heldout_{name}.json", "w"), indent=1)
    log("done")
