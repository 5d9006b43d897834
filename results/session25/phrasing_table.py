"""python phrasing_table.py: `slots` against `readout` when the instruction is worded otherwise. Held out, 20
episodes per row (one start per specification, evaluation seed 1000; the template's row is the first start of
the bundle's 3-start file: the same episodes). Each `slots` bundle is paired per specification with the `readout`
bundle of the same task and training seed (session 24's phrasing runs, ../session24/phrasing, and this session's
`s_readout_s0` reworded / terse runs; none on reach), and with its own template row. Run from this folder."""
import json
from pathlib import Path

from t3dp_core.analysis.stats import paired_difference, success_interval

HERE = Path(__file__).resolve().parent
R = HERE.parent
S24 = R / "session24/phrasing"
#: slots bundle -> (task, its readout twin, that twin's template file)
BUNDLES = {"p_slots_s1": ("move_pill_bottle", "p_readout_s1", R / "session23/p_readout_s1_heldout.json"),
           "s_slots_s0": ("move_stapler", "s_readout_s0", R / "session23/s_readout_s0_heldout.json"),
           "r_slots_s0": ("reach", "r_readout_s0", R / "readout_session22/r_readout_s0_heldout.json"),
           "r_slots_s1": ("reach", "r_readout_s1", R / "readout_session22/r_readout_s1_heldout.json"),
           "r_slots_s2": ("reach", "r_readout_s2", R / "readout_session22/r_readout_s2_heldout.json"),
           "p_slots_s0": ("move_pill_bottle", "p_readout_s0", R / "readout_session22/p_readout_s0_heldout.json"),
           "p_slots_s2": ("move_pill_bottle", "p_readout_s2", R / "session23/p_readout_s2_heldout.json"),
           "s_slots_s1": ("move_stapler", "s_readout_s1", R / "session23/s_readout_s1_heldout.json"),
           "s_slots_s2": ("move_stapler", "s_readout_s2", R / "session25/s_readout_s2_heldout.json")}
#: where each bundle's own files are (session 26 ran r_slots_s2, session 27 the other placement seeds)
FOLDER = {"r_slots_s2": R / "session26", **{n: R / "session27" for n in ("p_slots_s0", "p_slots_s2", "s_slots_s1", "s_slots_s2")}}
PHRASINGS = ("template", "reworded", "swapped", "terse")


def first_start(path: Path) -> list | None:
    return [e for e in json.loads(path.read_text())["per_spec"] if e.get("repeat", 0) == 0] if path.is_file() else None


def fmt(iv: dict) -> str:
    return f"{100 * iv['rate']:.1f} % [{100 * iv['low']:.1f}, {100 * iv['high']:.1f}]"


def diff(a: list, b: list) -> str:
    d = paired_difference(a, b)
    return "{:+.1f} [{:+.1f}, {:+.1f}]".format(*(100 * d[k] for k in ("diff", "low", "high")))


def main() -> None:
    print("| bundle | phrasing | `slots` held out (20) | - its template | outcomes | `readout` same seed | `slots` - `readout` |")
    print("|---|---|---|---|---|---|---|")
    for name, (task, twin, twin_template) in BUNDLES.items():
        here = FOLDER.get(name, HERE)
        base = first_start(here / f"{name}_heldout.json")
        if base is None:
            continue
        for phrasing in PHRASINGS:
            eps = base if phrasing == "template" else first_start(here / f"{name}_heldout_{phrasing}.json")
            if eps is None:
                continue
            twin_file = f"{twin}_heldout_{phrasing}.json"
            other = first_start(twin_template if phrasing == "template" else
                                S24 / twin_file if (S24 / twin_file).is_file() else HERE / twin_file)
            outcomes = ", ".join(f"{k} {sum(e['outcome'] == k for e in eps)}" for k in sorted({e["outcome"] for e in eps}))
            print(f"| {name} ({task}) | {phrasing} | {fmt(success_interval(eps))} | "
                  f"{'' if phrasing == 'template' else diff(eps, base)} | {outcomes} | "
                  f"{fmt(success_interval(other)) if other else '-'} | {diff(eps, other) if other else '-'} |")


if __name__ == "__main__":
    main()
