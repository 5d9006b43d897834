"""python evaluate_workers.py BUNDLE SPLIT STARTS WORKERS OUT.json  (the robot's path, evaluation seed 1000)"""
import sys
import json
from t3dp_sim.evaluate import evaluate_bundle, format_report
if __name__ == "__main__":
    b, split, starts, workers, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
    r = evaluate_bundle(b, task="move_pill_bottle", split=split, starts=starts, workers=workers, progress=False, seed=1000)
    open(out, "w").write(json.dumps(r, indent=1))
    print(format_report(r))
