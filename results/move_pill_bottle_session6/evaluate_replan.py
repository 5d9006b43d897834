"""python evaluate_replan.py BUNDLE SPLIT STARTS REPLAN OUT.json (one worker, the robot's path, replan_every REPLAN)"""
import sys
import json
from t3dp_core.deploy.planner import PlannerConfig
from t3dp_sim.evaluate import evaluate_bundle, format_report
if __name__ == "__main__":
    b, split, starts, replan, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
    r = evaluate_bundle(b, task="move_pill_bottle", split=split, starts=starts, progress=False, seed=1000,
                        planner=PlannerConfig(replan_every=replan))
    open(out, "w").write(json.dumps(r, indent=1))
    print(format_report(r))
