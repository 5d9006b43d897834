"""python table.py [--markdown | --nearest]: reach at the state-floor recipe (seed 0): the oracle,
`fine_num`, `global_num`, the paper's `fine` and `global`, raw MiniLM and DP3 without language, dev and held-out
with 95 % intervals, then the paired differences the docs report; ``--nearest``: held-out success of the episodes whose target lies
within the success threshold (2.5 cm) of a training target and of the rest. Run from this folder
(t3dp_core.analysis.tables)."""
import sys
from pathlib import Path

from t3dp_core.analysis.tables import nearest_rows, print_seed_table

HERE = Path(__file__).resolve().parent
#: variant -> seed -> file stem (``<stem>_dev.json`` / ``<stem>_heldout.json``)
RUNS = {
    "oracle (spec)": {0: HERE / "r_spec_s0"},
    "fine_num": {0: HERE / "r_num_s0"},
    "global_num": {0: HERE / "r_global_num_s0"},
    "fine (T3DP)": {0: HERE / "r_fine_s0"},
    "global (T2DA)": {0: HERE / "r_global_s0"},
    "raw": {0: HERE / "r_raw_s0"},
    "none (DP3)": {0: HERE / "r_none_s0"},
}
PAIRS = [("oracle (spec)", "fine_num"), ("oracle (spec)", "fine (T3DP)"), ("fine_num", "fine (T3DP)"),
         ("fine_num", "global_num"), ("fine (T3DP)", "global (T2DA)"), ("global (T2DA)", "raw"),
         ("raw", "none (DP3)"), ("global_num", "global (T2DA)")]


if __name__ == "__main__":
    if "--nearest" in sys.argv:
        print("\n".join(nearest_rows(RUNS, task="reach")))
    else:
        print_seed_table(RUNS, PAIRS, markdown="--markdown" in sys.argv)
