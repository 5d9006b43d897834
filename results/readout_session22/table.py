"""python table.py [--task reach | move_pill_bottle] [--markdown | --nearest]: session 22's `readout` variant
(frozen MiniLM reading numerals by value, a ridge read-out of where the demonstrations ended). reach (default):
`readout` at seeds 0-2, `raw_num` with the standardised condition, seeds 1-2 of the oracle and seed 1 of
`fine_num`, beside session 21's seed-0 rows (read from ../reach_session21); move_pill_bottle: `readout` seed 0
beside sessions 15-18's rows (read from ../move_pill_bottle_session1x). Dev and held-out with 95 % intervals,
then the paired differences the docs report; ``--nearest``: held-out success of the episodes whose target lies
within the success threshold of a training target and of the rest. Run from this folder
(t3dp_core.analysis.tables)."""
import runpy
import sys
from pathlib import Path

from t3dp_core.analysis.tables import nearest_rows, print_seed_table

HERE = Path(__file__).resolve().parent
R = HERE.parent
S21 = R / "reach_session21"
#: task -> variant -> seed -> file stem (``<stem>_dev.json`` / ``<stem>_heldout.json``); a missing file is skipped
REACH = {
    "oracle (spec)": {0: S21 / "r_spec_s0", 1: HERE / "r_spec_s1", 2: HERE / "r_spec_s2"},
    "readout": {0: HERE / "r_readout_s0", 1: HERE / "r_readout_s1", 2: HERE / "r_readout_s2"},
    "raw_num, standardised": {0: HERE / "r_rawnum_std_s0"},
    "global_num": {0: S21 / "r_global_num_s0"},
    "fine_num": {0: S21 / "r_num_s0", 1: HERE / "r_num_s1"},
    "fine (T3DP)": {0: S21 / "r_fine_s0"},
    "global (T2DA)": {0: S21 / "r_global_s0"},
    "raw": {0: S21 / "r_raw_s0"},
    "none (DP3)": {0: S21 / "r_none_s0"},
}
#: sessions 15-18's move_pill_bottle rows, as that session's table reads them, with readout's
PILL = {"oracle (spec)": (S18 := runpy.run_path(str(R / "move_pill_bottle_session18/table.py"))["RUNS"])["oracle (spec)"],
        "readout": {0: HERE / "p_readout_s0"}} | {k: v for k, v in S18.items() if k != "oracle (spec)"}
RUNS = {"reach": REACH, "move_pill_bottle": PILL}
PAIRS = {
    "reach": [("oracle (spec)", "readout"), ("readout", "global_num"), ("readout", "fine_num"), ("readout", "global (T2DA)"),
              ("readout", "raw_num, standardised"), ("raw_num, standardised", "raw"), ("oracle (spec)", "fine_num"),
              ("fine (T3DP)", "global (T2DA)")],
    "move_pill_bottle": [("oracle (spec)", "readout"), ("readout", "fine_num"), ("readout", "global (T2DA)"),
                         ("readout", "fine (T3DP)")],
}


if __name__ == "__main__":
    task = sys.argv[sys.argv.index("--task") + 1] if "--task" in sys.argv else "reach"
    if "--nearest" in sys.argv:
        print("\n".join(nearest_rows(RUNS[task], task=task)))
    else:
        print_seed_table(RUNS[task], PAIRS[task], markdown="--markdown" in sys.argv)
