"""python table.py [--markdown]: move_stapler at the state-floor recipe (seed 0): the oracle, `fine_num`, the paper's
`fine` and `global`, dev and held-out with 95 % intervals, then the paired differences the docs report; session
15's two move_stapler bundles without the floor beside them. Run from this folder (t3dp_core.analysis.tables)."""
import sys
from pathlib import Path

from t3dp_core.analysis.tables import print_seed_table

HERE = Path(__file__).resolve().parent
S15 = HERE.parent / "move_pill_bottle_session15"
#: variant -> seed -> file stem (``<stem>_dev.json`` / ``<stem>_heldout.json``)
RUNS = {
    "oracle (spec)": {0: HERE / "stap_spec_s0_floor"},
    "fine_num": {0: HERE / "stap_num_s0_floor"},
    "fine (T3DP)": {0: HERE / "stap_fine_s0_floor"},
    "global (T2DA)": {0: HERE / "stap_glob_s0_floor"},
    "fine_num, no floor (session 15)": {0: S15 / "stap_num_s0"},
    "fine (T3DP), no floor (session 15)": {0: S15 / "stap_fine_s0"},
}
PAIRS = [("oracle (spec)", "fine_num"), ("oracle (spec)", "fine (T3DP)"), ("fine_num", "fine (T3DP)"),
         ("fine_num", "global (T2DA)"), ("fine (T3DP)", "global (T2DA)"), ("fine_num", "fine_num, no floor (session 15)")]


if __name__ == "__main__":
    print_seed_table(RUNS, PAIRS, markdown="--markdown" in sys.argv)
