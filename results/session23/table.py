"""python table.py [--task reach | move_pill_bottle | move_stapler] [--markdown | --nearest] | --summary: where every variant
stands at the current recipe (the state floor, 5 demonstrations per training specification, 600-step stage II,
5000-step stage III, one period of latency; sessions 15-23), one table per task over every training seed
measured, dev and held-out with 95 % intervals; the paired differences issue 15 asks for (the best language
variant against the oracle and against `global`, `fine` - `global`); and the paper's ranking none < raw <
global < fine on the held-out point estimates. Without ``--task`` every task is printed. The runs are read from
their sessions' folders (this one holds session 23's: `readout` on move_pill_bottle seeds 1-2, and move_stapler's
`readout` at seeds 0-1, `raw` and `none` at seed 0). ``--summary``: one row per variant, the pooled held-out success on each
task (the number of training seeds in brackets). Session 24's runs (``../session24``) are added as they are found
there, and those of later sessions (``../session25`` .. ``../session27``). Run from this folder (t3dp_core.analysis.tables)."""
import runpy
import sys
from pathlib import Path

from t3dp_core.analysis.tables import nearest_rows, ranking, seed_table

HERE = Path(__file__).resolve().parent
R = HERE.parent
S22 = runpy.run_path(str(R / "readout_session22/table.py"))["RUNS"]
S19 = runpy.run_path(str(R / "move_stapler_session19/table.py"))["RUNS"]
PAPER = ["none (DP3)", "raw", "global (T2DA)", "fine (T3DP)"]
#: task -> variant -> seed -> file stem (``<stem>_dev.json`` / ``<stem>_heldout.json``); a missing file is skipped
RUNS = {
    "reach": S22["reach"],
    "move_pill_bottle": {**S22["move_pill_bottle"],
                         "readout": {0: R / "readout_session22/p_readout_s0", 1: HERE / "p_readout_s1", 2: HERE / "p_readout_s2"},
                         "none (DP3)": {}},
    "move_stapler": {"oracle (spec)": S19["oracle (spec)"], "readout": {0: HERE / "s_readout_s0", 1: HERE / "s_readout_s1"},
                     "fine_num": S19["fine_num"], "fine (T3DP)": S19["fine (T3DP)"], "global (T2DA)": S19["global (T2DA)"],
                     "raw": {0: HERE / "s_raw_s0"}, "none (DP3)": {0: HERE / "s_none_s0"}},
}
#: sessions 24-27's runs (``../session24`` ..., files ``<p>_<variant>_s<k>_{dev,heldout}.json``, p = r / p / s): more
#: seeds of the rows that had fewer than three, and session 25's ``slots``
LATER_SESSIONS = ("session24", "session25", "session26", "session27")
TASK_PREFIX = {"r": "reach", "p": "move_pill_bottle", "s": "move_stapler"}
LABEL = {"spec": "oracle (spec)", "fine": "fine (T3DP)", "global": "global (T2DA)", "none": "none (DP3)"}
for _f in sorted(f for d in LATER_SESSIONS for f in (R / d).glob("*_heldout.json")):
    _p, _rest = _f.name.split("_", 1)
    _v, _k = _rest.removesuffix("_heldout.json").rsplit("_s", 1)
    _rows, _label = RUNS[TASK_PREFIX[_p]], LABEL.get(_v, _v)
    _rows[_label] = {**_rows.get(_label, {}), int(_k): _f.parent / _f.name.removesuffix("_heldout.json")}
PAIRS = {task: [("oracle (spec)", "readout"), ("oracle (spec)", "fine_num"), ("readout", "fine_num"),
                ("readout", "global (T2DA)"), ("fine_num", "global (T2DA)"), ("fine (T3DP)", "global (T2DA)"),
                ("global (T2DA)", "raw"), ("raw", "none (DP3)"), ("slots", "readout")] for task in RUNS}


def report(task: str, *, markdown: bool) -> None:
    rows, _ = seed_table(RUNS[task], PAIRS[task])
    rank = ranking(RUNS[task], PAPER)
    verdict = {True: "holds", False: "broken at " + ", ".join(f"{a} / {b}" for a, b in rank["broken_at"]),
               None: "undecided (a row is missing)"}[rank["holds"]]
    if markdown:
        print(f"### {task}\n")
        print("\n".join(rows))
        print(f"\nThe paper's ranking, held-out point estimates: {rank['line']}: {verdict}.\n")
    else:
        print(task, rank["line"], verdict)


def summary() -> None:
    """One row per variant, one column per task: pooled held-out success [95 %] (training seeds)."""
    data = {t: seed_table(RUNS[t], [])[1]["variants"] for t in RUNS}
    variants = list(dict.fromkeys(v for t in RUNS for v in RUNS[t]))
    print("| held out, pooled over seeds | " + " | ".join(RUNS) + " |\n|---|" + "---|" * len(RUNS))
    for v in variants:
        cells = []
        for t in RUNS:
            rec = data[t].get(v, {}).get("heldout")
            pooled = rec["pooled"] if rec else None
            cells.append(f"{100 * pooled['rate']:.1f} % [{100 * pooled['low']:.1f}, {100 * pooled['high']:.1f}] "
                         f"({len(rec['per_seed'])})" if pooled else "-")
        print(f"| {v} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    if "--summary" in sys.argv:
        summary()
        sys.exit()
    tasks = [sys.argv[sys.argv.index("--task") + 1]] if "--task" in sys.argv else list(RUNS)
    for t in tasks:
        if "--nearest" in sys.argv:
            print(f"### {t}\n\n" + "\n".join(nearest_rows(RUNS[t], task=t)) + "\n")
        else:
            report(t, markdown="--markdown" in sys.argv)
