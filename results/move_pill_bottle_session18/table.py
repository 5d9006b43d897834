"""python table.py [--markdown]: every move_pill_bottle variant at the state-floor recipe, per training seed and
pooled over the seeds it has, dev and held-out, with 95 % intervals; then the paired differences the docs report
(pooled over the seeds both sides have; each specification's success over its 3 starts x the seeds, bootstrap
over specifications: t3dp_core.analysis.stats). Run from this folder; it reads the sessions' result files."""
import sys
from pathlib import Path

from t3dp_core.analysis.tables import print_seed_table

HERE = Path(__file__).resolve().parent
R = HERE.parent
#: variant -> seed -> file stem (``<stem>_dev.json`` / ``<stem>_heldout.json``)
RUNS = {
    "oracle (spec)": {0: R / "move_pill_bottle_session17/spec_s0_floor", 1: R / "move_pill_bottle_session16/spec_s1_floor",
                      2: HERE / "spec_s2_floor"},
    "fine_num": {0: R / "move_pill_bottle_session17/num_s0_floor", 1: R / "move_pill_bottle_session15/floor_s1",
                 2: HERE / "num_s2_floor"},
    "global_num": {1: R / "move_pill_bottle_session17/gnum_s1_floor", 0: HERE / "gnum_s0_floor"},
    "fine (T3DP)": {0: R / "move_pill_bottle_session17/f600_s0_floor", 1: R / "move_pill_bottle_session16/f600_s1_floor",
                    2: HERE / "f600_s2_floor"},
    "global (T2DA)": {0: HERE / "glob_s0_floor", 1: R / "move_pill_bottle_session16/global_s1_floor"},
    "raw": {0: HERE / "raw_s0_floor", 1: R / "move_pill_bottle_session16/raw_s1_floor"},
}
PAIRS = [("oracle (spec)", "fine_num"), ("fine_num", "fine (T3DP)"), ("fine_num", "global (T2DA)"), ("fine_num", "global_num"),
         ("global_num", "global (T2DA)"), ("fine (T3DP)", "global (T2DA)"), ("global (T2DA)", "raw")]


if __name__ == "__main__":
    print_seed_table(RUNS, PAIRS, markdown="--markdown" in sys.argv)
