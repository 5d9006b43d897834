"""python table.py [--markdown]: move_pill_bottle coverage 10 against coverage 20 (seed 0, the state-floor recipe):
the oracle and `fine_num` trained on 10 of the 20 training specifications (`TaskSpec.coverage(10)`, the same
demonstrations as the 20's), on the same held-out set; coverage 20 is session 17's seed-0 runs. Run from this
folder (t3dp_core.analysis.tables)."""
import sys
from pathlib import Path

from t3dp_core.analysis.tables import print_seed_table

HERE = Path(__file__).resolve().parent
S17 = HERE.parent / "move_pill_bottle_session17"
#: variant -> seed -> file stem (``<stem>_dev.json`` / ``<stem>_heldout.json``)
RUNS = {
    "oracle (spec), coverage 10": {0: HERE / "c10_spec_s0"},
    "oracle (spec), coverage 20": {0: S17 / "spec_s0_floor"},
    "fine_num, coverage 10": {0: HERE / "c10_num_s0"},
    "fine_num, coverage 20": {0: S17 / "num_s0_floor"},
}
PAIRS = [("oracle (spec), coverage 20", "oracle (spec), coverage 10"), ("fine_num, coverage 20", "fine_num, coverage 10"),
         ("oracle (spec), coverage 10", "fine_num, coverage 10")]


if __name__ == "__main__":
    print_seed_table(RUNS, PAIRS, markdown="--markdown" in sys.argv)
