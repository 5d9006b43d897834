"""python evaluate.py BUNDLE SPLIT STARTS OUT.json  (one worker, the robot's execution path)"""
import sys
import json
from t3dp_sim.evaluate import evaluate_bundle, format_report
if __name__ == "__main__":
    b, split, starts, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
    r = evaluate_bundle(b, task="move_pill_bottle", split=split, starts=starts, progress=False, seed=1000)
    open(out, "w").write(json.dumps(r, indent=1))
    print(format_report(r))
