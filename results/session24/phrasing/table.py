"""python table.py: held-out success of bundles given their task's instructions in untrained phrasings (20 episodes
each, one start per specification, evaluation seed 1000), beside the template's (the first start of the same
bundle's 3-start file: the same episodes), with the read-out error of the bundle's text side on those instructions
(geometry.jsonl, [cm]) and the paired difference phrasing - template. Run from this folder."""
import json
from pathlib import Path

from t3dp_core.analysis.stats import paired_difference, success_interval

HERE = Path(__file__).resolve().parent
R = HERE.parents[1]
#: bundle name -> (task, the template's evaluation file, the bundle path as geometry.jsonl names it)
BUNDLES = {
    "p_readout_s1": ("move_pill_bottle", R / "session23/p_readout_s1_heldout.json", "runs/p_readout_s1/policy_readout/bundle"),
    "p_fine_num_shipped": ("move_pill_bottle", HERE / "p_fine_num_shipped_heldout_template.json",
                           "/work/main/t3dp_core/_data/bundles/move_pill_bottle_fine_num"),
    "s_readout_s0": ("move_stapler", R / "session23/s_readout_s0_heldout.json", "runs/s_readout_s0/policy_readout/bundle"),
    "s_raw_s0": ("move_stapler", R / "session23/s_raw_s0_heldout.json", "runs/s_raw_s0/policy_raw/bundle"),
}
PHRASINGS = ("template", "reworded", "swapped", "terse")


def first_start(path: Path) -> list:
    return [e for e in json.loads(path.read_text())["per_spec"] if e.get("repeat", 0) == 0]


def main() -> None:
    geometry = {(g["path"], g["phrasing"]): g["readout_cm"] for g in map(json.loads, (HERE / "geometry.jsonl").read_text().splitlines())}
    print("| bundle | phrasing | held-out success (20) | - template, paired | outcomes | read-out [cm] |\n|---|---|---|---|---|---|")
    for name, (task, template_file, geo_path) in BUNDLES.items():
        if not template_file.is_file():
            continue
        base = first_start(template_file)
        for phrasing in PHRASINGS:
            path = template_file if phrasing == "template" else HERE / f"{name}_heldout_{phrasing}.json"
            if not path.is_file():
                continue
            eps = base if phrasing == "template" else first_start(path)
            iv = success_interval(eps)
            diff = "" if phrasing == "template" else "{:+.1f} [{:+.1f}, {:+.1f}]".format(
                *(100 * paired_difference(eps, base)[k] for k in ("diff", "low", "high")))
            outcomes = ", ".join(f"{k} {n}" for k, n in sorted({e["outcome"]: sum(x["outcome"] == e["outcome"] for x in eps)
                                                                  for e in eps}.items()))
            geo = geometry.get((geo_path, phrasing))
            print(f"| {name} ({task}) | {phrasing} | {100 * iv['rate']:.1f} % [{100 * iv['low']:.1f}, {100 * iv['high']:.1f}] "
                  f"| {diff} | {outcomes} | {'-' if geo is None else f'{geo:.2f}'} |")


if __name__ == "__main__":
    main()
