"""python table.py [--markdown]: move_pill_bottle held-out success against coverage (10 / 20 / 40 training
specifications, seed 0, the state-floor recipe, the same held-out set): the oracle, `fine_num` and the paper's
`fine`. Coverage 10 of the oracle and `fine_num` is session 19's (`../coverage_session19/`), coverage 20 session
17's seed-0 runs (`../move_pill_bottle_session17/`), the rest this folder's. Run from this folder
(t3dp_core.analysis.tables)."""
import sys
from pathlib import Path

from t3dp_core.analysis.tables import print_seed_table

HERE = Path(__file__).resolve().parent
S17 = HERE.parent / "move_pill_bottle_session17"
S19 = HERE.parent / "coverage_session19"
#: variant -> seed -> file stem (``<stem>_dev.json`` / ``<stem>_heldout.json``)
RUNS = {
    "oracle (spec), coverage 10": {0: S19 / "c10_spec_s0"},
    "oracle (spec), coverage 20": {0: S17 / "spec_s0_floor"},
    "oracle (spec), coverage 40": {0: HERE / "c40_spec_s0"},
    "fine_num, coverage 10": {0: S19 / "c10_num_s0"},
    "fine_num, coverage 20": {0: S17 / "num_s0_floor"},
    "fine_num, coverage 40": {0: HERE / "c40_num_s0"},
    "fine, coverage 10": {0: HERE / "c10_fine_s0"},
    "fine, coverage 20": {0: S17 / "f600_s0_floor"},
    "fine, coverage 40": {0: HERE / "c40_fine_s0"},
}
PAIRS = [("fine_num, coverage 20", "fine_num, coverage 10"), ("fine_num, coverage 40", "fine_num, coverage 20"),
         ("fine, coverage 20", "fine, coverage 10"), ("fine, coverage 40", "fine, coverage 20"),
         ("oracle (spec), coverage 10", "fine_num, coverage 10"), ("oracle (spec), coverage 40", "fine_num, coverage 40"),
         ("fine_num, coverage 10", "fine, coverage 10"), ("fine_num, coverage 40", "fine, coverage 40")]


if __name__ == "__main__":
    have = {k: v for k, v in RUNS.items() if Path(f"{v[0]}_heldout.json").is_file()}  # a run not evaluated: no row
    print_seed_table(have, [(a, b) for a, b in PAIRS if a in have and b in have], markdown="--markdown" in sys.argv)
